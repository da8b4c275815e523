"""``omnitilt console``: the browser operator console (viser).

It subscribes to the bus (robot state, surface, status, score, events, B-mode, liveliness), renders
the live 3D scene, the B-mode picture and the plots from its own threads at display rate, and sends
every command through ``Bus.request(Command(...))`` to the backend's queryable, showing the reply.
Bus callbacks only store the newest message: a slow or stalled browser never delays the bus.

Access: viser has no authentication, so the console adds roles (:mod:`app.roles`): every browser is
an observer until it presents the operator or supervisor token (wrong tokens lead to a lockout);
command widgets exist only in a signed-in browser's own GUI and every callback re-checks the role and
the control lease server-side; an event for a widget the browser does not have is refused, audited
and shown to it; every command is appended to the audit log. viser's "share" tunnel is refused. The
websocket accepts only pages of the console's own origin (and of ``--allowed-origin``, for a reverse
proxy), so no other web page open in the browser can read the images (:mod:`app.webserver`). Tokens
are never printed into a log: generated ones go to a file only its owner can read (``--token-file``)
and to the terminal, when there is one.

Remote supervision: the console binds 127.0.0.1 unless ``--host`` says otherwise. Keep it there and
let a TLS reverse proxy on the same machine carry browsers from the network (tokens and images then
travel encrypted). With nginx, for example::

    server {
        listen 443 ssl;
        ssl_certificate     /etc/ssl/omnitilt.crt;
        ssl_certificate_key /etc/ssl/omnitilt.key;
        location / {
            proxy_pass http://127.0.0.1:8080;
            proxy_http_version 1.1;
            proxy_set_header Upgrade $http_upgrade;      # viser talks over a websocket
            proxy_set_header Connection "upgrade";
            proxy_read_timeout 1h;
        }
    }

``--host 0.0.0.0`` (or an interface address) serves the network directly, in clear text: the console
warns at start.
"""

from __future__ import annotations

import argparse
import ipaddress
import itertools
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import viser

from app.audit import AuditLog
from app.backend_info import BackendInfo
from app.bmode import render_bmode
from app.cloud import BYTES_PER_POINT
from app.commands import CommandGateway
from app.errors import ConsoleConfigError, ConsoleError
from app.live import LiveState
from app.panels import ClientPanel
from app.plots import PlotsView
from app.roles import AccessControl, Tokens, generate_token
from app.scene import SceneView
from app.webserver import (
    ForgedEventGuard,
    check_origin,
    install_loop_safe_events,
    own_origins,
    websocket_origins,
)
from app.wording import status_html
from bus import keys
from bus.calibration import load_calibration, newest_calibration_path
from bus.messages import BmodeFrame, Command, ImageScore, TeleopTwist
from bus.session import Bus

log = logging.getLogger("omnitilt.console")

OPERATOR_TOKEN_ENV = "OMNITILT_OPERATOR_TOKEN"
SUPERVISOR_TOKEN_ENV = "OMNITILT_SUPERVISOR_TOKEN"
AUDIT_LOG_ENV = "OMNITILT_CONSOLE_AUDIT_LOG"
STATUS_PANEL_HZ = 2.0
PLOTS_HZ = 2.0
INFO_PERIOD_S = 2.0


@dataclass(frozen=True)
class ConsoleOptions:
    """Everything ``omnitilt console`` can be told. Rates in Hz, sizes in points / pixels."""

    host: str = "127.0.0.1"
    port: int = 8080
    tokens: Tokens = field(default_factory=lambda: Tokens(generate_token(), generate_token()))
    audit_log: Path | None = None
    cloud_points: int = 6000
    cloud_hz: float = 15.0
    scene_hz: float = 20.0
    bmode_fps: float = 30.0
    bmode_quality: int = 75
    bmode_width_px: int = 640
    calibration: str | None = None
    show_robot: bool = True
    allowed_origins: tuple[str, ...] = ()  # origins besides the console's own (a reverse proxy's)

    def __post_init__(self) -> None:
        for origin in self.allowed_origins:
            check_origin(origin)
        if not 1 <= self.cloud_points <= 200_000:
            raise ConsoleConfigError(f"--cloud-points {self.cloud_points} must lie in 1..200000")
        if not 1.0 <= self.cloud_hz <= 60.0:
            raise ConsoleConfigError(f"--cloud-hz {self.cloud_hz} must lie in 1..60")
        if not 5.0 <= self.scene_hz <= 60.0:
            raise ConsoleConfigError(f"--scene-hz {self.scene_hz} must lie in 5..60")
        if not 1.0 <= self.bmode_fps <= 60.0:
            raise ConsoleConfigError(f"--bmode-fps {self.bmode_fps} must lie in 1..60")
        if not 20 <= self.bmode_quality <= 95:
            raise ConsoleConfigError(f"--bmode-quality {self.bmode_quality} must lie in 20..95")
        if not 0 <= self.port <= 65535:
            raise ConsoleConfigError(f"--port {self.port} must lie in 0..65535")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Console:
    """The console process's parts, wired together. ``start()`` serves; ``stop()`` ends everything."""

    def __init__(self, options: ConsoleOptions, bus: Bus) -> None:
        self.options = options
        self.bus = bus
        self.calibration = load_calibration(options.calibration or newest_calibration_path())
        self.access = AccessControl(options.tokens)
        self.audit = AuditLog(options.audit_log)
        self.gateway = CommandGateway(self.access, self.audit, bus.request)
        self.live = LiveState()
        self.backend_info = BackendInfo()
        self.panels: dict[int, ClientPanel] = {}
        self._panels_lock = threading.Lock()
        self._teleop_seq = itertools.count()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.server: viser.ViserServer | None = None
        self.bmode_frames = 0  # frames rendered and handed to viser (for the benchmark)
        self.render_s: dict[str, float] = {"scene": 0.0, "bmode": 0.0}

    # -- lifecycle ----------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        if self.server is None:
            raise ConsoleError("the console is not started")
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.options.host
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{self.port}/"

    def start(self) -> str:
        """Bind the web server, build the shared view, subscribe to the bus, start the render threads."""
        install_loop_safe_events()
        origins: list[str | None] = []  # refuses every handshake until the port is known
        with websocket_origins(origins):
            server = viser.ViserServer(host=self.options.host, port=self.options.port, verbose=False)
        self.server = server
        self.origins = own_origins(self.options.host, server.get_port()) + [
            o.lower() for o in self.options.allowed_origins
        ]
        origins += [*self.origins, None]  # None: a program that sends no Origin (never a browser)
        self.forged = ForgedEventGuard(server, self._client_gui, self._on_forged)
        # viser's share button opens a public tunnel through a third-party relay: never allowed here.
        server.request_share_url = self._refuse_share_url  # type: ignore[method-assign]
        server.gui.configure_theme(
            dark_mode=True, control_width="large", show_logo=False, show_share_button=False
        )
        server.gui.set_panel_label("omnitilt · operator console")
        # Plain lighting: viser's two directional lights without shadows and no environment map. The
        # view is technical (arm, points, arrows); in a browser without a GPU (software WebGL, as on a
        # supervisor's laptop or a virtual machine) the default environment map stalls the page for
        # over ten seconds when it loads and the shadow passes multiply the cost of every frame.
        server.scene.configure_environment_map(None)
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)
        server.initial_camera.position = (1.05, -0.7, 0.55)
        server.initial_camera.look_at = (0.5, 0.0, 0.15)
        self.scene = SceneView(
            server,
            self.calibration,
            cloud_points=self.options.cloud_points,
            cloud_hz=min(self.options.cloud_hz, self.options.scene_hz),
            show_robot=self.options.show_robot,
            on_sweep_click=self._on_sweep_click,
        )
        main = server.gui.main_panel
        main.dock_right()
        main.set_width(410)
        self.status_view = server.gui.add_html(status_html(self.live.snapshot()), order=0.0)
        imaging = server.gui.add_panel()
        tab = imaging.add_tab("Ultrasound", viser.Icon.WAVE_SINE)
        with tab:
            blank = np.zeros((360, self.options.bmode_width_px, 3), np.uint8)
            self.bmode_view = server.gui.add_image(
                blank, format="jpeg", jpeg_quality=self.options.bmode_quality, order=0.0
            )
            self.bmode_note = server.gui.add_html("", order=1.0)
        self.plots = PlotsView(
            server.gui, tab, order=2.0
        )  # enters the tab itself, also when replacing a chart
        imaging.dock_left()
        imaging.set_width(450)
        self.access.on_change(self._on_access_change)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self.live.attach(self.bus)
        for name, target in (
            ("render", self._render_loop),
            ("bmode", self._bmode_loop),
            ("info", self._info_loop),
        ):
            t = threading.Thread(target=target, name=f"console-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self.url

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.live.close()
        if self.server is not None:
            self.server.stop()
        self.audit.close()

    def _refuse_share_url(self, *_: Any, **__: Any) -> None:
        log.warning("a browser asked for a public share link; refused (the console never leaves this host)")
        return None

    # -- clients ------------------------------------------------------------------------------------
    def _on_connect(self, client: viser.ClientHandle) -> None:
        self.access.connect(client.client_id)
        self.forged.track(client.gui)
        panel = ClientPanel(self, client)
        with self._panels_lock:
            self.panels[client.client_id] = panel
        self.scene.add_client(client)
        panel.refresh()
        panel.set_jog_note(bool(self.live.snapshot().drivers.get("spacemouse")))
        log.info("client %d connected (observer)", client.client_id)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self.access.disconnect(client.client_id)
        self.forged.forget(client.client_id)
        self.scene.remove_client(client.client_id)
        with self._panels_lock:
            panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.close()
        log.info("client %d disconnected", client.client_id)

    def _client_gui(self, client_id: int) -> Any:
        with self._panels_lock:
            panel = self.panels.get(client_id)
        return None if panel is None else panel.client.gui

    def _on_forged(self, client_id: int, kind: str, uuid: str, notice: bool) -> None:
        """A client sent an event for a widget it does not have: audit it, and tell that client."""
        self.gateway.console_action(
            client_id,
            "forged_event",
            {"kind": kind, "widget": uuid},
            False,
            "refused: an event for a control this browser was never given",
        )
        with self._panels_lock:
            panel = self.panels.get(client_id)
        if panel is not None and notice:
            panel.say("refused", "That control is not yours: the event was refused and logged.", ok=False)

    def _on_access_change(self, client_ids: set[int]) -> None:
        with self._panels_lock:
            panels = [self.panels[c] for c in client_ids if c in self.panels]
        for panel in panels:
            panel.refresh()

    def _on_sweep_click(self, client: viser.ClientHandle, tilt_rad: float, score: float) -> None:
        with self._panels_lock:
            panel = self.panels.get(client.client_id)
        if panel is not None:
            panel.choose_tilt(tilt_rad, score)

    # -- teleop -------------------------------------------------------------------------------------
    def jog_direction(self, axis: str) -> np.ndarray:
        """Unit direction (3,) in {b} of the probe's x ("x") or y ("y") axis, projected onto the skin's
        tangent plane (normal from the newest status, else the plane ⊥ the probe axis)."""
        snap = self.live.snapshot()
        if snap.robot is None:
            raise ConsoleError("no robot state received yet; cannot jog")
        R = snap.robot.T_b_p[:3, :3]
        d = R[:, 0] if axis == "x" else R[:, 1]
        n = snap.status.normal_b if snap.status is not None else np.full(3, np.nan)
        n = n if np.isfinite(n).all() and np.linalg.norm(n) > 0.5 else R[:, 2]
        n = n / np.linalg.norm(n)
        d = d - float(np.dot(d, n)) * n
        return d / np.linalg.norm(d)

    def publish_teleop(self, v_b: np.ndarray) -> None:
        """Publish a lateral teleop twist (m/s in {b}) from the on-screen jog."""
        msg = TeleopTwist(
            seq=next(self._teleop_seq),
            stamp_s=time.time(),
            source="console",
            v_b=np.asarray(v_b, dtype=np.float64),
            w_b=np.zeros(3),
        )
        self.bus.publish(keys.TELEOP, msg)

    # -- render threads -----------------------------------------------------------------------------
    def _render_loop(self) -> None:
        period = 1.0 / self.options.scene_hz
        next_t = time.monotonic()
        last_status = last_plots = 0.0
        last_html = ""
        spacemouse: bool | None = None
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                snap = self.live.snapshot()
                self.scene.update(snap)
                now = time.monotonic()
                if now - last_status >= 1.0 / STATUS_PANEL_HZ:
                    last_status = now
                    html = status_html(snap)
                    if html != last_html:
                        self.status_view.content = html
                        last_html = html
                    sm = bool(snap.drivers.get("spacemouse"))
                    if sm != spacemouse:
                        spacemouse = sm
                        with self._panels_lock:
                            panels = list(self.panels.values())
                        for panel in panels:
                            panel.set_jog_note(sm)
                if now - last_plots >= 1.0 / PLOTS_HZ:
                    last_plots = now
                    self.plots.update(snap)
            except Exception:
                log.exception("scene update failed")
            self.render_s["scene"] += time.perf_counter() - t0
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 5 * period:
                next_t = time.monotonic()

    def _bmode_loop(self) -> None:
        period = 1.0 / self.options.bmode_fps
        shown = -1
        next_t = time.monotonic()
        while not self._stop.is_set():
            seq = self.live.seq("bmode")
            if seq != shown:
                shown = seq
                t0 = time.perf_counter()
                try:
                    self._show_bmode()
                except Exception:
                    log.exception("B-mode update failed")
                self.render_s["bmode"] += time.perf_counter() - t0
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 5 * period:
                next_t = time.monotonic()

    def _show_bmode(self) -> None:
        frame, score = self.live.newest("bmode"), self.live.newest("score")
        if not isinstance(frame, BmodeFrame):
            return
        parts = [f"frame {frame.seq}"]
        if isinstance(score, ImageScore):
            parts.insert(0, f"score {score.score:.3f}")
            if math.isfinite(score.tilt_rad):
                parts.insert(1, f"tilt {math.degrees(score.tilt_rad):+.1f} deg")
        roi = self.backend_info.roi
        image = render_bmode(
            frame.pixels,
            frame.fan,
            frame.pixel_spacing_m,
            roi=roi,
            caption="  |  ".join(parts),
            max_width_px=self.options.bmode_width_px,
        )
        self.bmode_view.image = image
        self.bmode_frames += 1
        note = (
            '<div style="font-size:.85em;padding:0 4px">Orange: the region the image score is computed in.</div>'
            if roi is not None
            else f'<div style="font-size:.85em;padding:0 4px;color:#fcc419">{self.backend_info.roi_problem}.</div>'
        )
        if note != self.bmode_note.content:
            self.bmode_note.content = note

    def _info_loop(self) -> None:
        while not self._stop.is_set():
            try:
                reply = self.bus.request(Command(name="status", issuer="console", role="cli"), timeout_s=1.5)
            except (TimeoutError, RuntimeError) as exc:
                log.debug("status poll: %s", exc)
            else:
                if reply.accepted and self.backend_info.update(reply.data):
                    with self._panels_lock:
                        panels = list(self.panels.values())
                    for panel in panels:
                        panel.rebuild_controls()
            self._stop.wait(INFO_PERIOD_S)


# -------------------------------------------------------------------------------------------------
# the command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omnitilt console",
        description="Run the browser operator console (viser). Prints 'console: <url>' when ready.",
        epilog="Binding anything but loopback exposes the console to that network: keep 127.0.0.1 and put "
        "a TLS reverse proxy (for example nginx or caddy with a certificate) in front for remote supervisors.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8080, help="port (a busy port moves to the next free one)")
    p.add_argument("--bus", default=os.environ.get("OMNITILT_BUS"), help="zenoh hub endpoint")
    p.add_argument(
        "--operator-token", default=None, help=f"operator token (else ${OPERATOR_TOKEN_ENV}, else generated)"
    )
    p.add_argument(
        "--supervisor-token",
        default=None,
        help=f"supervisor token (else ${SUPERVISOR_TOKEN_ENV}, else generated)",
    )
    p.add_argument(
        "--audit-log",
        default=os.environ.get(AUDIT_LOG_ENV),
        help=f"append every command as a JSON line to this file (default ${AUDIT_LOG_ENV})",
    )
    p.add_argument("--cloud-points", type=int, default=6000, help="display budget: points per cloud update")
    p.add_argument("--cloud-hz", type=float, default=15.0, help="display budget: cloud updates per second")
    p.add_argument("--scene-hz", type=float, default=20.0, help="3D scene update rate (Hz)")
    p.add_argument("--bmode-fps", type=float, default=30.0, help="maximum B-mode frame rate to the browsers")
    p.add_argument("--bmode-quality", type=int, default=75, help="B-mode JPEG quality (20-95)")
    p.add_argument(
        "--calibration",
        default=None,
        help="wrist calibration file (default: the newest in static/calibration/, as the backend's)",
    )
    p.add_argument("--no-robot-model", action="store_true", help="do not load the FR3 meshes (faster start)")
    p.add_argument(
        "--allowed-origin",
        action="append",
        default=[],
        metavar="URL",
        help="another origin browsers may come from, e.g. a TLS reverse proxy's https://console.example",
    )
    p.add_argument(
        "--token-file",
        default=os.path.join("runs", "console-tokens"),
        help="where generated tokens are written, readable by this user only (default runs/console-tokens)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def options_from_args(args: argparse.Namespace) -> tuple[ConsoleOptions, dict[str, bool]]:
    """Options, and which tokens were generated (those are printed)."""
    op = args.operator_token or os.environ.get(OPERATOR_TOKEN_ENV) or ""
    sup = args.supervisor_token or os.environ.get(SUPERVISOR_TOKEN_ENV) or ""
    generated = {"operator": not op, "supervisor": not sup}
    tokens = Tokens(op or generate_token(), sup or generate_token())
    options = ConsoleOptions(
        host=args.host,
        port=args.port,
        tokens=tokens,
        audit_log=Path(args.audit_log) if args.audit_log else None,
        cloud_points=args.cloud_points,
        cloud_hz=args.cloud_hz,
        scene_hz=args.scene_hz,
        bmode_fps=args.bmode_fps,
        bmode_quality=args.bmode_quality,
        calibration=args.calibration,
        show_robot=not args.no_robot_model,
        allowed_origins=tuple(args.allowed_origin),
    )
    return options, generated


def write_tokens(path: Path, tokens: Tokens, roles: list[str]) -> None:
    """Write the tokens of ``roles`` to ``path`` (replaced), readable by this user only."""
    from bus.credentials import write_private

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.unlink(missing_ok=True)
        write_private(path, "".join(f"{r} {getattr(tokens, r)}\n" for r in roles))
    except OSError as exc:
        raise ConsoleConfigError(f"cannot write the token file {str(path)!r}: {exc}") from None


def main(argv: list[str]) -> int:
    from bus.lifecycle import freeze_heap, shutdown_event
    from bus.session import open_session

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        options, generated = options_from_args(args)
        made = [role for role, was_generated in generated.items() if was_generated]
        if made:
            write_tokens(Path(args.token_file), options.tokens, made)
    except ConsoleConfigError as exc:
        print(f"omnitilt console: {exc}", file=sys.stderr)
        return 2
    if not is_loopback(options.host):
        print(
            f"console: WARNING: binding {options.host}: every machine that reaches it can open the console "
            "(read-only without a token, and tokens travel in clear text without TLS). Prefer 127.0.0.1 "
            "behind a TLS reverse proxy.",
            flush=True,
        )
    stop = shutdown_event()
    try:
        session = open_session(args.bus)
    except ValueError as exc:  # an endpoint or a credential file refused
        print(f"omnitilt console: {exc}", file=sys.stderr)
        return 2
    with session:
        bus = Bus(session)
        console = Console(options, bus)
        try:
            url = console.start()
            if made:
                print(
                    f"console: generated {' and '.join(made)} token(s) in {args.token_file} (this user only)"
                )
            if made and sys.stdout.isatty():  # shown to the person at the terminal, never into a log
                for role in made:
                    print(f"console: {role} token: {getattr(options.tokens, role)}", flush=True)
            budget = options.cloud_points * BYTES_PER_POINT * min(options.cloud_hz, options.scene_hz)
            print(
                f"console: cloud budget {options.cloud_points} points x {BYTES_PER_POINT} B x "
                f"{min(options.cloud_hz, options.scene_hz):g} Hz = {budget / 1e3:.0f} kB/s per browser",
                flush=True,
            )
            freeze_heap()
            print(f"console: {url}", flush=True)
            while not stop.wait(0.2):
                pass
        finally:
            console.stop()
            bus.close()
    return 0
