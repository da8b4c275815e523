"""``omnitilt bench console``: what one browser costs the console, and what it receives.

It starts the real system on the simulated twin (``omnitilt sim`` on free loopback ports), attaches a
headless Chromium (the browser whose cost the console must bear) and a wire-level client that decodes
everything viser sends one browser, and measures over a window:

- the console process's CPU (cores, from ``/proc`` through psutil) and resident memory;
- bytes per second to that client, in total on the wire and per stream (point cloud, B-mode, the rest
  of the scene, plots, status);
- the B-mode frame rate and 3D update rate delivered to the client;
- the console's own render cost per B-mode frame and per scene update.

Run: ``omnitilt bench console [--seconds 20] [--json PATH] [--plots DIR]``.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
TARGETS = {"console_cores": 0.5, "scene_hz": 15.0, "bmode_fps": 25.0}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -------------------------------------------------------------------------------------------------
# a client that speaks viser's wire format


@dataclass
class StreamCount:
    """Messages and payload bytes of one stream, and the arrival time of each websocket frame that
    carried at least one of its messages (viser sends the newest state per frame: one update each)."""

    messages: int = 0
    bytes: int = 0
    times: list[float] = field(default_factory=list)


def _classify(msg: dict[str, Any]) -> str:
    """Which stream a server → client message belongs to."""
    kind = msg.get("type", "")
    raw_updates = msg.get("updates")
    updates: dict[str, Any] = raw_updates if isinstance(raw_updates, dict) else {}
    if kind in ("SceneNodeUpdateMessage", "SetOrientationMessage", "SetPositionMessage"):
        name = str(msg.get("name", ""))
        if name == "/surface/cloud":
            return "cloud"
        if name.startswith("/robot/"):
            return "robot"
        return "scene"
    if kind == "GuiUpdateMessage":
        data = updates.get("_data")
        if isinstance(data, bytes | bytearray) and bytes(data[:2]) == b"\xff\xd8":
            return "bmode"
        if "data" in updates:
            return "plots"
        if "content" in updates:
            return "status"
        return "gui"
    return "other"


class WireClient:
    """A minimal viser client over a raw websocket: it registers like a browser (one camera message),
    decodes every frame the server sends it, counts bytes per stream, and can send any viser message.

    It is an observer like any browser without a token: what it sends goes through the same checks.
    """

    def __init__(self, url: str) -> None:
        import viser
        from websockets.sync.client import connect

        ws_url = url.replace("http://", "ws://").rstrip("/")
        from websockets.typing import Subprotocol

        self._ws = connect(ws_url, subprotocols=[Subprotocol(f"viser-v{viser.__version__}")], max_size=None)
        self.counts: dict[str, StreamCount] = collections.defaultdict(StreamCount)
        self.wire_bytes = 0
        self.frames = 0
        self.scene_nodes: set[str] = set()  # names of the scene nodes the server created for this client
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True, name="wire-client")
        self._thread.start()
        self.send_camera()

    def send(self, message: Any) -> None:
        """Send one viser message (an instance of a ``viser._messages`` class) as a browser would."""
        import msgspec

        self._ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def send_camera(self) -> None:
        from viser import _messages as vm

        self.send(
            vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(1.0, -1.0, 1.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=720,
                image_width=1280,
                look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def _receive(self) -> None:
        import msgspec
        import zstandard

        dctx = zstandard.ZstdDecompressor()
        while not self._stop.is_set():
            try:
                raw = self._ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # the server closed the connection
                return
            if not isinstance(raw, bytes) or len(raw) < 16:
                continue
            now = time.monotonic()
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            inner = dctx.decompress(raw[16 : 16 + n_comp], max_output_size=n_inner)
            payload = msgspec.msgpack.decode(inner)
            sizes = payload.get("binaryBufferLengths", [])
            with self._lock:
                self.wire_bytes += len(raw)
                self.frames += 1
                seen: set[str] = set()
                for msg in payload.get("messages", []):
                    if "props" in msg and isinstance(msg.get("name"), str):
                        self.scene_nodes.add(msg["name"])
                    size = len(msgspec.msgpack.encode(msg)) + sum(sizes[i] for i in _binary_indices(msg))
                    stream = _classify(msg)
                    c = self.counts[stream]
                    c.messages += 1
                    c.bytes += size
                    if stream not in seen:
                        seen.add(stream)
                        c.times.append(now)

    def reset(self) -> None:
        with self._lock:
            self.counts.clear()
            self.wire_bytes = 0
            self.frames = 0

    def snapshot(self) -> tuple[int, dict[str, StreamCount]]:
        with self._lock:
            return self.wire_bytes, {
                k: StreamCount(v.messages, v.bytes, list(v.times)) for k, v in self.counts.items()
            }

    def close(self) -> None:
        self._stop.set()
        try:
            self._ws.close()
        finally:
            self._thread.join(timeout=2.0)


def _binary_indices(value: Any) -> list[int]:
    if isinstance(value, dict):
        if "__binary_index" in value and "dtype" in value:
            return [int(value["__binary_index"])]
        return [i for v in value.values() for i in _binary_indices(v)]
    if isinstance(value, list | tuple):
        return [i for v in value for i in _binary_indices(v)]
    return []


# -------------------------------------------------------------------------------------------------
# the system under test


class SimSystem:
    """``omnitilt sim`` on free ports, as a child process; stopped on exit, never left behind."""

    def __init__(
        self, *, scenario: str, token: str, audit_log: Path | None = None, extra: list[str] | None = None
    ):
        self.bus = f"tcp/127.0.0.1:{free_port()}"
        self.port = free_port()
        self.token = token
        cmd = [
            sys.executable,
            "-m",
            "omnitilt.cli",
            "sim",
            "--bus",
            self.bus,
            "--port",
            str(self.port),
            "--operator-token",
            token,
            "--scenario",
            scenario,
            *(extra or []),
        ]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if audit_log is not None:
            env["OMNITILT_CONSOLE_AUDIT_LOG"] = str(audit_log)
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self.lines: collections.deque[str] = collections.deque(maxlen=400)
        self.url = ""
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            found = re.search(r"launcher: open (http://\S+) in a browser", line)
            if found:
                self.url = found.group(1)
                self._ready.set()

    def wait_ready(self, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self._ready.wait(0.2):
                return self.url
            if self.proc.poll() is not None:
                break
        tail = "\n".join(list(self.lines)[-20:])
        raise RuntimeError(f"omnitilt sim did not become ready within {timeout_s:.0f} s:\n{tail}")

    def pid_of(self, child: str) -> int | None:
        for line in self.lines:
            found = re.search(rf"launcher: started {re.escape(child)} \(pid (\d+)\)", line)
            if found:
                return int(found.group(1))
        return None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(2)  # SIGINT: the launcher stops its children cleanly
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# -------------------------------------------------------------------------------------------------
# the benchmark


def open_browsers(pw: Any, url: str, n: int) -> list[Any]:
    """``n`` headless Chromium browsers (playwright ``pw``), each with one 1280×800 page on ``url``."""
    browsers = []
    for _ in range(n):
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        b.new_page(viewport={"width": 1280, "height": 800}).goto(url)
        browsers.append(b)
    return browsers


def _rate(times: list[float], t0: float, t1: float) -> float:
    inside = [t for t in times if t0 <= t <= t1]
    return len(inside) / (t1 - t0) if t1 > t0 else 0.0


class SyntheticLoad:
    """Publishes the console's inputs at the rates its targets name, on a bus of its own: robot state
    (200 Hz, the arm moving), status (20 Hz), a surface with a ``cloud_points``-point cloud (30 Hz),
    B-mode frames 480×640 (30 fps) and their scores. Valid messages, the real keys; no backend."""

    def __init__(self, hub: str, *, cloud_points: int = 20_000, seed: int = 3) -> None:
        import numpy as np

        from bus.session import Bus, open_session

        self._np = np
        self.rng = np.random.default_rng(seed)
        self.cloud_points = cloud_points
        self._session = open_session(hub)
        self.bus = Bus(self._session)
        for name in ("robot", "camera-left", "camera-right", "ultrasound", "backend"):
            self.bus.declare_alive(name)
        self._stop = threading.Event()
        rows, cols = np.mgrid[0:480, 0:640]
        r, a = np.hypot(rows + 40.0, cols - 320.0), np.arctan2(cols - 320.0, rows + 40.0)
        self.fan = np.array([-40.0, 320.0, 0.6, 540.0])
        self.mask = ((r <= 540.0) & (np.abs(a) <= 0.6)).astype(np.uint8)
        self._threads = [
            threading.Thread(target=self._loop, args=(hz, fn), daemon=True)
            for hz, fn in (
                (200.0, self._robot),
                (20.0, self._status),
                (30.0, self._surface),
                (30.0, self._bmode),
            )
        ]
        self._seq: collections.Counter[str] = collections.Counter()
        self._t0 = time.time()
        for t in self._threads:
            t.start()

    def _loop(self, hz: float, fn: Any) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            fn()
            next_t += 1.0 / hz
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _next(self, name: str) -> int:
        self._seq[name] += 1
        return self._seq[name]

    def _pose(self) -> tuple[Any, Any]:
        np = self._np
        t = time.time() - self._t0
        q = np.array([0.3 * math.sin(0.7 * t), -0.35, 0.0, -2.3, 0.0, 1.95, 0.785])
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = [0.5 + 0.05 * math.sin(0.7 * t), 0.0, 0.15]
        return q, T

    def _robot(self) -> None:
        from bus import keys
        from bus import messages as m

        np = self._np
        q, T = self._pose()
        self.bus.publish(
            keys.ROBOT_STATE_LOW,
            m.RobotState(
                seq=self._next("robot"),
                stamp_s=time.time(),
                q=q,
                dq=np.zeros(7),
                T_b_p=T,
                wrench_p=np.array([0, 0, 7.0, 0, 0, 0]),
            ),
        )

    def _status(self) -> None:
        from bus import keys
        from bus import messages as m

        np = self._np
        _, T = self._pose()
        msg = m.ControlStatus(
            seq=self._next("status"),
            stamp_s=time.time(),
            state="track",
            enabled=True,
            force_n=7.0,
            force_setpoint_n=7.0,
            tilt_rad=0.3,
            tilt_target_rad=0.3,
            inplane_rad=0.0,
            a_cur=T[:3, 2].copy(),
            a_des=T[:3, 2].copy(),
            normal_b=np.array([0.0, 0.0, 1.0]),
            surface_age_s=0.03,
        )
        self.bus.publish(keys.STATUS, msg)

    def _surface(self) -> None:
        from bus import keys
        from bus import messages as m

        np = self._np
        _, T = self._pose()
        xy = self.rng.uniform(-0.08, 0.08, (self.cloud_points, 2))
        z = 0.12 - 2.0 * (xy**2).sum(axis=1)
        cloud = np.column_stack([xy + T[:2, 3], z]).astype(np.float32)
        rgb = np.full((len(cloud), 3), 200, np.uint8)
        T_b_l = np.eye(4)
        T_b_l[:3, 3] = [T[0, 3], T[1, 3], 0.12]
        msg = m.SurfaceEstimate(
            seq=self._next("surface"),
            stamp_s=time.time(),
            valid=True,
            cloud_b=cloud,
            cloud_rgb=rgb,
            T_b_l=T_b_l,
            coeffs=np.array([0.0, 0.0, 0.0, -2.0, 0.0, -2.0]),
            normal_b=np.array([0.0, 0.0, 1.0]),
            tip_b=T_b_l[:3, 3].copy(),
            patch_radius_m=0.04,
            n_points=len(cloud),
            n_inliers=len(cloud),
        )
        self.bus.publish(keys.SURFACE, msg)

    def _bmode(self) -> None:
        from bus import keys
        from bus import messages as m

        np = self._np
        pixels = self.rng.integers(30, 220, (480, 640), dtype=np.uint8) * self.mask
        now = time.time()
        seq = self._next("bmode")
        self.bus.publish(
            keys.BMODE,
            m.BmodeFrame(
                seq=seq,
                stamp_s=now,
                pixels=pixels,
                pixel_spacing_m=np.array([3e-4, 3e-4]),
                fan=self.fan.copy(),
            ),
        )
        self.bus.publish(
            keys.SCORE,
            m.ImageScore(
                seq=seq,
                stamp_s=now,
                frame_stamp_s=now,
                tilt_rad=0.3,
                inplane_rad=0.0,
                score=0.5,
                intensity=80.0,
            ),
        )

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.bus.close()
        self._session.close()


def _drive_workflow(bus_endpoint: str) -> list[str]:
    """Enable, approach, and start a sweep on the real system so the arm moves while we measure."""
    from bus.messages import Command
    from bus.session import Bus, open_session

    said: list[str] = []
    with open_session(bus_endpoint, listen_hub=False) as s:
        bus = Bus(s)
        time.sleep(0.5)
        for cmd in ("enable", "approach"):
            r = bus.request(Command(name=cmd, issuer="bench"), timeout_s=5.0)
            said.append(f"{cmd}: {'accepted' if r.accepted else 'refused: ' + r.reason}")
        end = time.monotonic() + 40.0
        while time.monotonic() < end:
            st = bus.request(Command(name="status", issuer="bench"), timeout_s=5.0)
            if st.data.get("state") == "contact":
                break
            time.sleep(0.5)
        r = bus.request(
            Command(name="start_sweep", args={"range_deg": 30.0, "step_deg": 1.0}, issuer="bench")
        )
        said.append(f"start_sweep: {'accepted' if r.accepted else 'refused: ' + r.reason}")
        bus.close()
    return said


def _measure(
    url: str, console_pid: int, seconds: float, before_window: Any = None, offered: Any = None
) -> dict[str, Any]:
    """Attach Chromium and a wire client to ``url`` and measure the console process for ``seconds``."""
    import psutil
    from playwright.sync_api import sync_playwright

    console = psutil.Process(console_pid)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        page.get_by_role("button", name="Sign in").wait_for(timeout=120_000)
        wire = WireClient(url)
        time.sleep(5.0)  # the initial scene and the meshes arrive
        notes = before_window() if before_window is not None else []
        wire.reset()
        offered0 = dict(offered()) if offered is not None else {}
        cpu0, t0 = console.cpu_times(), time.monotonic()
        time.sleep(seconds)
        cpu1, t1 = console.cpu_times(), time.monotonic()
        offered1 = dict(offered()) if offered is not None else {}
        wire_bytes, counts = wire.snapshot()
        rss = console.memory_info().rss
        wire.close()
        browser.close()
    span = t1 - t0
    streams = {
        name: {
            "bytes_per_s": c.bytes / span,
            "messages_per_s": c.messages / span,
            "updates_hz": _rate(c.times, t0, t1),
        }
        for name, c in counts.items()
    }
    return {
        "window_s": span,
        "load_average_1min": os.getloadavg()[0],
        "offered_hz": {k: (offered1[k] - offered0.get(k, 0)) / span for k in offered1},
        "console_cores": ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / span,
        "console_rss_mb": rss / 1e6,
        "wire_bytes_per_s": wire_bytes / span,
        "streams": streams,
        "bmode_fps": streams.get("bmode", {}).get("updates_hz", 0.0),
        "cloud_updates_hz": streams.get("cloud", {}).get("updates_hz", 0.0),
        "scene_frames_hz": streams.get("robot", {}).get("updates_hz", 0.0),
        "notes": notes,
    }


def run_system(seconds: float, scenario: str) -> dict[str, Any]:
    """The real system on the twin, the workflow sweeping while we measure."""
    system = SimSystem(scenario=scenario, token="bench-operator-token")
    try:
        url = system.wait_ready(180.0)
        pid = system.pid_of("console")
        if pid is None:
            raise RuntimeError("the launcher did not report the console's pid")
        result = _measure(url, pid, seconds, before_window=lambda: _drive_workflow(system.bus))
    finally:
        system.stop()
    return {"source": f"omnitilt sim --scenario {scenario}", **result}


def run_target_load(seconds: float, cloud_points: int) -> dict[str, Any]:
    """The console alone (its own process) fed at the target rates by :class:`SyntheticLoad`."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    load = SyntheticLoad(hub, cloud_points=cloud_points)
    cmd = [
        sys.executable,
        "-m",
        "omnitilt.cli",
        "console",
        "--bus",
        hub,
        "--port",
        str(port),
        "--operator-token",
        "bench-operator-token",
        "--scene-hz",
        "30",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = ""
        assert proc.stdout is not None
        for line in proc.stdout:
            found = re.match(r"console: (http://\S+)", line)
            if found:
                url = found.group(1)
                break
        if not url:
            raise RuntimeError("the console exited before printing its URL")
        threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
        result = _measure(url, proc.pid, seconds, offered=lambda: load._seq)
    finally:
        proc.send_signal(2)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        load.close()
    return {
        "source": f"synthetic: 200 Hz robot, 30 Hz {cloud_points}-point cloud, 30 fps 640x480 B-mode",
        **result,
    }


def _table(title: str, r: dict[str, Any]) -> str:
    rows = [
        ("console CPU", f"{r['console_cores']:.2f} cores", f"target <= {TARGETS['console_cores']} core"),
        ("console memory", f"{r['console_rss_mb']:.0f} MB", ""),
        ("to one browser, total", f"{r['wire_bytes_per_s'] / 1e3:.0f} kB/s", ""),
        ("3D arm updates", f"{r['scene_frames_hz']:.1f} Hz", f"target >= {TARGETS['scene_hz']:.0f} Hz"),
        ("B-mode frames", f"{r['bmode_fps']:.1f} fps", f"target >= {TARGETS['bmode_fps']:.0f} fps"),
        ("cloud updates", f"{r['cloud_updates_hz']:.1f} Hz", ""),
    ]
    for name in ("cloud", "bmode", "robot", "scene", "plots", "status", "gui", "other"):
        s = r["streams"].get(name)
        if s:
            rows.append(
                (f"  {name}", f"{s['bytes_per_s'] / 1e3:.1f} kB/s", f"{s['updates_hz']:.1f} updates/s")
            )
    w = max(len(a) for a, _, _ in rows)
    lines = [
        f"{title} — {r['source']}, {r['window_s']:.0f} s, one headless Chromium attached, "
        f"machine load average {r['load_average_1min']:.1f} on {os.cpu_count()} cores"
    ]
    if r.get("offered_hz"):
        offered = ", ".join(f"{k} {v:.1f} Hz" for k, v in sorted(r["offered_hz"].items()))
        lines.append(f"  offered to the console: {offered}")
    lines += [f"  {a:<{w}}  {b:>14}  {c}" for a, b, c in rows]
    lines += [f"  ({n})" for n in r.get("notes", [])]
    return "\n".join(lines)


def _plot(results: dict[str, dict[str, Any]], out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["cloud", "bmode", "robot", "scene", "plots", "status"]
    fig, ax = plt.subplots(figsize=(7, 3.4))
    height = 0.38
    for k, (label, r) in enumerate(results.items()):
        values = [r["streams"].get(n, {}).get("bytes_per_s", 0.0) / 1e3 for n in names]
        ys = [y + k * height for y in range(len(names))]
        ax.barh(ys, values, height=height, label=f"{label} ({r['console_cores']:.2f} cores)")
        for y, v in zip(ys, values):
            ax.text(v, y, f" {v:.0f}", va="center", fontsize=7)
    ax.set_yticks([y + height / 2 for y in range(len(names))], names)
    ax.set_xlabel("kB/s to one browser")
    ax.set_title("console → one browser, per stream")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "console_bandwidth.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def encode_cost(frames: int = 60) -> dict[str, float]:
    """The console's own B-mode path on one 640×480 speckle frame (worst case for JPEG): drawing the
    overlays, then viser's JPEG encoding at the console's default quality. Milliseconds per frame."""
    import numpy as np
    from viser._image_encoding import cv2_imencode_with_fallback

    from app.bmode import FanRoi, render_bmode
    from app.console import ConsoleOptions

    quality = ConsoleOptions().bmode_quality
    rng = np.random.default_rng(1)
    pixels = rng.integers(30, 220, (480, 640), dtype=np.uint8)
    fan, spacing = np.array([-40.0, 320.0, 0.6, 540.0]), np.array([3e-4, 3e-4])
    roi = FanRoi(-40.0, 320.0, 160.0, 380.0, 0.3)
    t0 = time.perf_counter()
    for _ in range(frames):
        image = render_bmode(pixels, fan, spacing, roi=roi, caption="score 0.500 | tilt +10.0 deg | frame 1")
    t1 = time.perf_counter()
    for _ in range(frames):
        data = cv2_imencode_with_fallback("jpeg", image, quality, "rgb")
    t2 = time.perf_counter()
    per_frame = (t2 - t0) / frames
    return {
        "draw_ms": (t1 - t0) / frames * 1e3,
        "jpeg_ms": (t2 - t1) / frames * 1e3,
        "max_fps": 1.0 / per_frame,
        "jpeg_kb": len(data) / 1e3,
        "quality": float(quality),
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="omnitilt bench console", description="Console CPU and per-browser bandwidth."
    )
    p.add_argument("--seconds", type=float, default=20.0, help="measurement window per part (s)")
    p.add_argument("--scenario", default="phantom", help="twin scenario for the real-system part")
    p.add_argument("--cloud-points", type=int, default=20_000, help="cloud size of the synthetic load")
    p.add_argument("--skip-system", action="store_true", help="only the synthetic target load")
    p.add_argument("--json", default=None, help="write the results as JSON here")
    p.add_argument("--plots", default=None, help="write a bandwidth plot (PNG) into this directory")
    args = p.parse_args(argv)
    results: dict[str, dict[str, Any]] = {}
    enc = encode_cost()
    print(
        f"B-mode path (one 640x480 speckle frame, JPEG quality {enc['quality']:.0f}): draw {enc['draw_ms']:.2f} ms + "
        f"JPEG {enc['jpeg_ms']:.2f} ms = {enc['max_fps']:.0f} fps on one core, {enc['jpeg_kb']:.0f} kB per frame",
        flush=True,
    )
    results["target load"] = run_target_load(args.seconds, args.cloud_points)
    print(_table("target load", results["target load"]), flush=True)
    if not args.skip_system:
        results["real system"] = run_system(args.seconds, args.scenario)
        print(_table("real system", results["real system"]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"targets": TARGETS, "bmode_encode": enc, **results}, indent=2))
    if args.plots:
        print(f"plot: {_plot(results, Path(args.plots))}")
    return 0
