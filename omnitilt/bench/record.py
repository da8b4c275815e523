"""``omnitilt bench record``: the recorder's writer on full-rate traffic.

Offline (default, no bus needed): it writes a full-rate message mix (real messages at the default
device rates, one camera frame in ten as the recorder keeps them) into a real MCAP file with the
recorder's own writer as fast as it can, and reports records per second, how many seconds of
full-rate traffic one second of writing keeps up with, the CPU share full-rate recording costs and
the file size per minute.

Live (``--live``): the whole system on the twin (``omnitilt sim``, abdomen, tracking) is recorded by
its own backend for ``--seconds`` with ``--camera-every`` (default 1: every camera frame), and the
file is checked against what was published: every bus message carries its publisher's sequence
number per key, so for each recorded key the messages published while it recorded are the span of
its sequence numbers, and the ones missing from the file are the gaps in it. Reports per key the
recorded and published counts, the file size per minute and the recorder's own drop count.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

#: default device rates of a full system (Hz): the FR3 state, the joint command, the 100 Hz state
#: copy, the twin's truth, B-mode, each camera, the surface, the status and the scores
FULL_RATES_HZ = {
    "robot/state": 1000.0,
    "robot/command": 1000.0,
    "robot/state_low": 100.0,
    "sim/truth": 100.0,
    "ultrasound/bmode": 25.0,
    "camera/left/rgbd": 30.0,
    "camera/right/rgbd": 30.0,
    "backend/surface": 30.0,
    "backend/status": 20.0,
    "backend/score": 25.0,
}


def full_rate_messages(seconds: float, *, camera: tuple[int, int] = (848, 480)) -> list[tuple[str, bytes]]:
    """``seconds`` of full-rate traffic (relative key, wire bytes) in time order, as the recorder keeps
    it (one camera frame in 10). camera: (width, height) of the depth images."""
    from bus import messages as m

    rng = np.random.default_rng(0)
    w, h = camera
    T = np.eye(4)
    T[:3, 3] = [0.45, 0.0, 0.25]
    K = np.array([[w * 0.5, 0.0, w / 2], [0.0, w * 0.5, h / 2], [0.0, 0.0, 1.0]])
    depth = rng.integers(1000, 3000, (h, w), dtype=np.uint16)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    pixels = rng.integers(0, 255, (300, 400), dtype=np.uint8)  # noise: the JPEG encoder's worst case
    cloud = rng.normal(0.0, 0.05, (8000, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (8000, 3), dtype=np.uint8)
    n = np.array([0.0, 0.0, 1.0])

    def make(key: str, seq: int, t: float) -> Any:
        if key.startswith("robot/state"):
            return m.RobotState(
                seq=seq, stamp_s=t, q=np.zeros(7), dq=np.zeros(7), T_b_p=T, wrench_p=np.zeros(6)
            )
        if key == "robot/command":
            return m.JointVelocityCommand(seq=seq, stamp_s=t, dq=np.zeros(7))
        if key == "sim/truth":
            return m.Truth(
                seq=seq,
                stamp_s=t,
                normal_b=n,
                contact_b=T[:3, 3],
                tilt_rad=0.1,
                inplane_rad=0.0,
                force_n=5.0,
                in_contact=True,
                scene="bench",
            )
        if key == "ultrasound/bmode":
            return m.BmodeFrame(
                seq=seq,
                stamp_s=t,
                pixels=pixels,
                pixel_spacing_m=np.array([2e-4, 2e-4]),
                fan=np.array([-20.0, 200.0, 0.6, 320.0]),
            )
        if key.endswith("/rgbd"):
            return m.RgbdFrame(
                camera_id=key.split("/")[1],
                seq=seq,
                stamp_s=t,
                depth_scale_m=1e-4,
                K=K,
                depth=depth,
                color=color,
            )
        if key == "backend/surface":
            return m.SurfaceEstimate(
                seq=seq,
                stamp_s=t,
                valid=True,
                cloud_b=cloud,
                cloud_rgb=rgb,
                T_b_l=T,
                coeffs=np.zeros(6),
                normal_b=n,
                tip_b=T[:3, 3],
            )
        if key == "backend/status":
            return m.ControlStatus(
                seq=seq,
                stamp_s=t,
                state="track",
                enabled=True,
                force_n=5.0,
                force_setpoint_n=5.0,
                tilt_rad=0.1,
                tilt_target_rad=0.1,
                inplane_rad=0.0,
                a_cur=-n,
                a_des=-n,
                normal_b=n,
                surface_age_s=0.03,
            )
        return m.ImageScore(
            seq=seq, stamp_s=t, frame_stamp_s=t, tilt_rad=0.1, inplane_rad=0.0, score=0.5, intensity=80.0
        )

    events: list[tuple[float, str]] = []
    for key, hz in FULL_RATES_HZ.items():
        every = 10 if key.endswith("/rgbd") else 1
        events += [(i / hz, key) for i in range(0, int(seconds * hz), every)]
    events.sort()
    cache: dict[str, bytes] = {}
    out = []
    for i, (t, key) in enumerate(events):
        if key in ("ultrasound/bmode", "backend/surface") or key.endswith("/rgbd"):
            payload = cache.get(key) or cache.setdefault(key, make(key, i, t).encode())  # big: one encoding
        else:
            payload = make(key, i, 1.7e9 + t).encode()
        out.append((key, payload))
    return out


def bench(
    seconds: float, *, camera: tuple[int, int] = (848, 480), path: Path | None = None
) -> dict[str, Any]:
    """Write ``seconds`` of full-rate traffic with the recorder's writer into an MCAP file and time it.

    Returns records (bus messages), foxglove (Foxglove messages), wall_s, cpu_s (this process's CPU
    time), core_share (the fraction of one core that full-rate recording costs: cpu_s / seconds; on a
    shared machine the wall time depends on what else runs, this does not), records_per_s, the
    full-rate demand (records/s) and realtime_factor = seconds of traffic written per second of wall
    time (> 1: the writer keeps up), the file size (bytes) and rate (MB per minute of traffic), and the
    file's path (kept only when ``path`` is given; otherwise written to a temporary file, then removed)."""
    from backend.recorder import McapRecording
    from bus.calibration import load_calibration

    if path is None:  # a file of its own, removed afterwards
        with tempfile.TemporaryDirectory() as d:
            result = bench(seconds, camera=camera, path=Path(d) / "bench.mcap")
        result["path"] = ""
        return result
    traffic = full_rate_messages(seconds, camera=camera)
    target = path
    cal = load_calibration()
    with open(target, "wb") as f:
        rec = McapRecording(f, prefix="omnitilt", calibration=cal)
        t0, cpu0 = time.perf_counter(), time.process_time()
        last_flush = t0
        for i, (key, payload) in enumerate(traffic):
            rec.write(f"omnitilt/{key}", payload, 1_700_000_000_000_000_000 + i)
            now = time.perf_counter()
            if now - last_flush >= 0.5:
                rec.flush()
                last_flush = now
        rec.finish()
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    size = target.stat().st_size
    return {
        "records": rec.messages,
        "foxglove": rec.foxglove,
        "skipped": rec.skipped,
        "wall_s": wall,
        "cpu_s": cpu,
        "core_share": cpu / seconds,
        "records_per_s": rec.messages / wall,
        "demand_per_s": len(traffic) / seconds,
        "realtime_factor": seconds / wall,
        "bytes": size,
        "mb_per_min": size / seconds * 60.0 / 1e6,
        "path": str(target),
    }


def published_count(numbers: list[int]) -> int:
    """How many messages a publisher sent over the span of the sequence ``numbers`` it was received
    with (in order): a stream that forwards one message in k of another's numbering (the 100 Hz
    robot state) steps by k, the commonest step; numbering that goes back (a publisher restarted)
    starts a new span."""
    steps = collections.Counter(b - a for a, b in itertools.pairwise(numbers) if b > a)
    step = steps.most_common(1)[0][0] if steps else 1
    published, start = 0, numbers[0]
    for prev, cur in itertools.pairwise(numbers):
        if cur <= prev:
            published += (prev - start) // step + 1
            start = cur
    return published + (numbers[-1] - start) // step + 1


def seq_spans(path: Path) -> dict[str, dict[str, int]]:
    """Per bus key of a recording (exact bus records only): ``recorded`` messages, and for messages
    with a sequence number ``published`` (:func:`published_count` of their numbers) and ``missing``
    (published − recorded)."""
    from bus.messages import MessageError, decode
    from omnitilt.recordings import RAW_ENCODING, RecordReader

    seqs: dict[str, list[int]] = {}
    counts: dict[str, int] = {}
    for rec in RecordReader(path):
        if rec.message_encoding != RAW_ENCODING:
            continue
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
        try:
            seq = getattr(decode(rec.data), "seq", None)
        except MessageError:
            continue
        if isinstance(seq, int):
            seqs.setdefault(rec.topic, []).append(seq)
    out: dict[str, dict[str, int]] = {}
    for key, n in sorted(counts.items()):
        row = {"recorded": n}
        numbers = seqs.get(key)
        if numbers:
            published = published_count(numbers)
            row["published"] = published
            row["missing"] = published - len(numbers)
        out[key] = row
    return out


def live(
    seconds: float, camera_every: int, scenario: str = "abdomen", keep: Path | None = None
) -> dict[str, Any]:
    """Record the whole system on the twin for ``seconds`` (see the module docstring); the file is
    checked once the system has stopped, then removed (kept at ``keep`` when given)."""
    from bus.messages import Command
    from omnitilt.bench.system import _command, bring_to_tracking
    from omnitilt.livesystem import LiveSystem

    with tempfile.TemporaryDirectory(prefix="omnitilt-bench-record-") as d:
        with LiveSystem(["--scenario", scenario]) as system:
            workflow = bring_to_tracking(system, 20.0)
            assert system.bus is not None
            start = Command(
                name="record_start", args={"name": "bench", "rgbd_every": camera_every}, issuer="bench"
            )
            reply = system.bus.request(start, timeout_s=10.0)
            if not reply.accepted:
                raise RuntimeError(f"record_start refused: {reply.reason}")
            t0 = time.monotonic()
            while (left := seconds - (time.monotonic() - t0)) > 0:
                time.sleep(min(30.0, left))
                print(
                    f"  recording: {time.monotonic() - t0:.0f} of {seconds:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
            info = dict(_command(system, "record_stop").data)
            state = str(system.status().get("state", ""))
            path = Path(shutil.move(info["path"], keep if keep is not None else Path(d)))
        print(f"  checking {path} against the published sequence numbers", file=sys.stderr, flush=True)
        size = path.stat().st_size
        keys = seq_spans(path)
    missing = sum(k.get("missing", 0) for k in keys.values())
    return {
        "scenario": scenario,
        "seconds": seconds,
        "camera_every": camera_every,
        "workflow": workflow,
        "final_state": state,
        "bytes": size,
        "mb_per_min": size / seconds * 60.0 / 1e6,
        "recorder_dropped": info.get("dropped", 0),
        "keys": keys,
        "missing": missing,
    }


def live_report(r: dict[str, Any]) -> str:
    lines = [
        f"the whole system recorded for {r['seconds']:.0f} s ({r['scenario']}, state {r['final_state']}, "
        f"one camera frame in {r['camera_every']} kept): {r['bytes'] / 1e9:.2f} GB, "
        f"{r['mb_per_min']:.0f} MB per minute; the recorder dropped {r['recorder_dropped']}",
        "",
        f"{'key':<34} {'recorded':>9} {'published':>9} {'missing':>8}",
    ]
    for key, k in r["keys"].items():
        pub = k.get("published")
        lines.append(
            f"{key:<34} {k['recorded']:>9} {'—' if pub is None else pub:>9} {k.get('missing', '—'):>8}"
        )
    lines.append(
        f"\nmessages missing from the file: {r['missing']} (target 0: {'met' if r['missing'] == 0 else 'NOT met'})"
    )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="omnitilt bench record", description=__doc__)
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds of full-rate traffic to write")
    parser.add_argument("--camera", default="848x480", help="depth image size WxH")
    parser.add_argument("--out", default=None, metavar="FILE", help="keep the written MCAP file here")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--live", action="store_true", help="record the whole system on the twin instead")
    parser.add_argument(
        "--camera-every", type=int, default=1, metavar="N", help="--live: keep one frame in N of each camera"
    )
    args = parser.parse_args(argv)
    if args.live:
        r = live(args.seconds, args.camera_every, keep=Path(args.out) if args.out else None)
        print(json.dumps(r, indent=2) if args.json else live_report(r))
        return 0 if r["missing"] == 0 else 1
    try:
        w, h = (int(x) for x in args.camera.lower().split("x"))
    except ValueError:
        parser.error(f"--camera {args.camera!r} is not WxH, e.g. 848x480")
    result = bench(args.seconds, camera=(w, h), path=Path(args.out) if args.out else None)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"{result['records']} bus records + {result['foxglove']} Foxglove messages in "
            f"{result['wall_s']:.2f} s: {result['records_per_s']:.0f} records/s sustained, "
            f"full rate needs {result['demand_per_s']:.0f}/s (real-time factor "
            f"{result['realtime_factor']:.2f}); CPU {result['cpu_s']:.2f} s = "
            f"{result['core_share']:.2f} of a core at full rate; {result['mb_per_min']:.0f} MB per minute"
        )
    return 0
