"""One browser's own widgets: sign-in, the control lease, the e-stop, the workflow's controls, jog and
display settings.

Command widgets are created only in a signed-in client's own GUI (``client.gui``), never in the
shared GUI, so an observer's browser never receives them; every callback still goes through the
:class:`~app.commands.CommandGateway`, which re-checks the client's role and lease server-side.
"""

from __future__ import annotations

import html
import math
import threading
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np
import viser

from app.backend_info import BackendInfo, Bounds, calibration_text
from app.cloud import COLOURINGS
from app.commands import CommandGateway, Outcome
from app.roles import AccessControl, Action, Role
from app.scene import SceneView
from bus.calibration import Calibration


class PanelContext(Protocol):
    """What a client's panel needs of the console process (:class:`app.console.Console` is one):
    the access control and command gateway it acts through, the backend's limits and settings, the
    shared 3D scene, the wrist calibration it names, and the jog and teleop path of the arm."""

    access: AccessControl
    gateway: CommandGateway
    backend_info: BackendInfo
    scene: SceneView
    calibration: Calibration

    def jog_direction(self, axis: str) -> np.ndarray:
        """Unit direction (3,) in {b} of the probe's x ("x") or y ("y") axis along the skin."""
        ...

    def publish_teleop(self, v_b: np.ndarray) -> None:
        """Publish a lateral teleop twist (3,) in m/s in {b}, as the SpaceMouse would."""
        ...


JOG_HZ = 20.0
SWEEP_AXES = ("out", "in", "both")


class ClientPanel:
    """The widgets of one connected browser. Thread-safe: rebuilt from viser's callback threads."""

    def __init__(self, console: PanelContext, client: viser.ClientHandle) -> None:
        self.console = console
        self.client = client
        self.cid = client.client_id
        self._lock = threading.RLock()
        self._access: viser.GuiFolderHandle | None = None
        self._controls: viser.GuiFolderHandle | None = None
        self._estop_panel: viser.PanelHandle | None = None
        self._estop_command: viser.CommandHandle | None = None
        self._lease_bound: list[Any] = []  # widgets disabled while this client lacks the lease
        self._widgets: dict[str, Any] = {}
        self._jog_seq = 0
        self._jogging: str | None = None
        gui = client.gui
        self._reply = gui.add_html("", order=1.0)
        self._calibration = gui.add_html(calibration_html(console.calibration), order=1.5)
        with gui.add_folder("Display", order=20.0, expand_by_default=False):
            colouring = gui.add_dropdown("Point colours", COLOURINGS, initial_value="texture")

            @colouring.on_update
            def _(_: viser.GuiEvent) -> None:
                console.scene.set_colouring(self.cid, colouring.value)

    # -- feedback -----------------------------------------------------------------------------------
    def show(self, outcome: Outcome) -> None:
        """Show a command's outcome in this client's reply line and as a notification."""
        self.say(outcome.command, outcome.headline(), ok=outcome.accepted)

    def say(self, title: str, text: str, *, ok: bool) -> None:
        colour = "#51cf66" if ok else "#ff6b6b"
        self._reply.content = (
            f'<div data-testid="reply" style="padding:2px 4px;color:{colour}">{html.escape(text)}</div>'
        )
        self.client.add_notification(
            title, text, color="green" if ok else "red", auto_close_seconds=4.0 if ok else 8.0
        )

    def send(self, name: str, args: dict[str, Any] | None = None) -> Outcome:
        outcome = self.console.gateway.send(self.cid, name, args)
        self.show(outcome)
        return outcome

    # -- (re)building -------------------------------------------------------------------------------
    def refresh(self) -> None:
        """Rebuild the sign-in / lease section and add or remove the command widgets for the current role."""
        access = self.console.access
        role = access.role(self.cid)
        holder = access.holder()
        with self._lock:
            if self._access is not None:
                self._access.remove()
            self._access = self._build_access(role, holder, access.requests())
            if role is Role.OBSERVER:
                self._remove_commands()
            else:
                if self._controls is None:
                    self._build_estop()
                    self._controls = self._build_controls()
                for w in self._lease_bound:
                    w.disabled = holder != self.cid

    def _remove_commands(self) -> None:
        if self._controls is not None:
            self._controls.remove()
            self._controls = None
        if self._estop_panel is not None:
            self._estop_panel.remove()
            self._estop_panel = None
        if self._estop_command is not None:
            self._estop_command.remove()
            self._estop_command = None
        self._lease_bound = []
        self._widgets = {}

    def _build_access(self, role: Role, holder: int | None, requests: list[int]) -> viser.GuiFolderHandle:
        gui, access, gateway = self.client.gui, self.console.access, self.console.gateway
        folder = gui.add_folder("Access", order=2.0)
        with folder:
            if role is Role.OBSERVER:
                gui.add_html(
                    '<div data-testid="role" style="padding:2px 4px">You are <b>observing</b> (read-only). '
                    "Enter the operator or supervisor token to control.</div>"
                )
                token = gui.add_text("Token", "", hint="printed by the console at start")
                sign_in = gui.add_button("Sign in", icon=viser.Icon.LOGIN)

                @sign_in.on_click
                def _(_: viser.GuiEvent) -> None:
                    outcome = gateway.sign_in(self.cid, token.value)
                    if not outcome.accepted:
                        self.show(Outcome("sign in", False, outcome.reason))

                return folder
            who = "nobody" if holder is None else "you" if holder == self.cid else f"client {holder}"
            gui.add_html(
                f'<div data-testid="role" style="padding:2px 4px">Signed in as <b>{role.value}</b> '
                f"(client {self.cid}). Control: <b data-testid='holder'>{who}</b>.</div>"
            )
            buttons: list[tuple[str, Any]] = []
            if holder is None:
                buttons.append(("Take control", lambda: access.acquire(self.cid)))
            elif holder == self.cid:
                buttons.append(("Release control", lambda: access.release(self.cid)))
                for other in requests:
                    buttons.append(
                        (
                            f"Hand over to client {other}",
                            lambda other=other: access.hand_over(self.cid, other),
                        )
                    )
            else:
                if self.cid in requests:
                    gui.add_html('<div style="padding:2px 4px;opacity:.8">Waiting for the hand-over…</div>')
                else:
                    buttons.append(("Request control", lambda: access.request(self.cid)))
                if role is Role.SUPERVISOR:
                    buttons.append(("Take over (supervisor)", lambda: access.take_over(self.cid)))
            buttons.append(("Sign out", lambda: access.sign_out(self.cid)))
            for label, act in buttons:
                button = gui.add_button(label, color="orange" if "over" in label else None)
                action = label.lower().replace(" ", "_").replace("(", "").replace(")", "")

                def on_click(_: viser.GuiEvent, act: Any = act, action: str = action) -> None:
                    decision = act()
                    gateway.console_action(self.cid, action, {}, decision.allowed, decision.reason)
                    if not decision.allowed:
                        self.show(Outcome(action, False, decision.reason))

                button.on_click(on_click)
        return folder

    def _build_estop(self) -> None:
        gui = self.client.gui
        panel = gui.add_panel()
        with panel.add_tab("Emergency stop", viser.Icon.ALERT_OCTAGON):
            button = gui.add_button("STOP", color="red", icon=viser.Icon.HAND_STOP, hint="also: Esc key")
        panel.float(x=12, y=-12, width=240)  # bottom left of the 3D view: notifications use the top
        command = gui.add_command("Emergency stop", description="stop all motion", hotkey="escape")

        @button.on_click
        def _(_: viser.GuiEvent) -> None:
            self.send("estop")

        @command.on_trigger
        def _(_: Any) -> None:
            self.send("estop")

        self._estop_panel = panel
        self._estop_command = command

    def _lease(self, widget: Any) -> Any:
        self._lease_bound.append(widget)
        return widget

    def _button(self, label: str, name: str, args: Any = None, **kw: Any) -> viser.GuiButtonHandle:
        """A lease-bound button that sends backend command ``name`` (``args``: dict or callable → dict)."""
        button = self._lease(self.client.gui.add_button(label, **kw))

        @button.on_click
        def _(_: viser.GuiEvent) -> None:
            self.send(name, args() if callable(args) else dict(args or {}))

        self._widgets[name] = button
        return button

    def _bounded(self, label: str, bounds: Bounds | None, initial: float) -> Any:
        """A slider bounded as the backend bounds the value, or, while the backend has not reported its
        bounds, a plain number field (the backend still refuses values outside them, with the reason)."""
        gui = self.client.gui
        if bounds is None:
            return gui.add_number(
                label, initial, hint="the backend has not reported its bounds; it checks them"
            )
        value = min(max(bounds.initial, bounds.lo), bounds.hi)
        return gui.add_slider(label, bounds.lo, bounds.hi, bounds.step, value)

    def _number(self, label: str, bounds: Bounds | None, initial: float) -> Any:
        """A number field, bounded as the backend bounds the value once it has reported its bounds."""
        gui = self.client.gui
        if bounds is None:
            return gui.add_number(
                label, initial, hint="the backend has not reported its bounds; it checks them"
            )
        value = min(max(bounds.initial, bounds.lo), bounds.hi)
        return gui.add_number(label, value, min=bounds.lo, max=bounds.hi, step=bounds.step)

    def rebuild_controls(self) -> None:
        """Recreate the command widgets (after the backend reported new bounds)."""
        with self._lock:
            if self._controls is None:
                return
            self._controls.remove()
            self._lease_bound = []
            self._controls = self._build_controls()
            holder = self.console.access.holder()
            for w in self._lease_bound:
                w.disabled = holder != self.cid

    def _build_controls(self) -> viser.GuiFolderHandle:
        gui, info = self.client.gui, self.console.backend_info
        folder = gui.add_folder("Controls", order=3.0)
        with folder:
            with gui.add_folder("Motion"):
                self._button("Enable", "enable", icon=viser.Icon.PLAYER_PLAY)
                self._button("Disable", "disable", icon=viser.Icon.PLAYER_STOP)
                self._button("Approach the skin", "approach", icon=viser.Icon.ARROW_DOWN)
                self._button("Pause", "pause", icon=viser.Icon.PLAYER_PAUSE)
                self._button("Resume", "resume", icon=viser.Icon.PLAYER_TRACK_NEXT)
                self._button("Abort (lift off)", "abort", icon=viser.Icon.ARROW_UP)
                self._button("Reset after a stop", "reset", icon=viser.Icon.REFRESH)
            with gui.add_folder("Sweep"):
                sweep_range = self._lease(self._number("Range (°)", info.bounds("sweep_range_deg"), 30.0))
                sweep_step = self._lease(self._number("Step (°)", info.bounds("sweep_step_deg"), 1.0))
                axis = self._lease(gui.add_dropdown("Axis", SWEEP_AXES, initial_value="out"))
                self._button(
                    "Start sweep",
                    "start_sweep",
                    lambda: {
                        "range_deg": float(sweep_range.value),
                        "step_deg": float(sweep_step.value),
                        "axis": axis.value,
                    },
                    icon=viser.Icon.PLAYER_PLAY,
                )
            with gui.add_folder("Lock the view"):
                self._button("Lock expert angle", "lock_expert", icon=viser.Icon.LOCK)
                chosen = self._lease(gui.add_number("Chosen tilt (°)", 0.0, step=0.1))
                self._widgets["chosen"] = chosen
                self._button("Lock at chosen tilt", "lock_at", lambda: {"tilt_deg": float(chosen.value)})
            with gui.add_folder("Targets"):
                tilt_slider = self._lease(
                    self._bounded("Target tilt (°)", info.bounds("target_tilt_deg"), 0.0)
                )
                self._button(
                    "Set target tilt", "set_target_tilt", lambda: {"degrees": float(tilt_slider.value)}
                )
                force_slider = self._lease(
                    self._bounded("Force setpoint (N)", info.bounds("force_setpoint_n"), 7.0)
                )
                self._button("Set force", "set_force", lambda: {"newtons": float(force_slider.value)})
            with gui.add_folder("View presets", expand_by_default=False):
                name = self._lease(gui.add_text("Preset name", "s4c"))
                self._button("Save locked view", "save_preset", lambda: {"name": name.value.strip()})
                presets = self._lease(gui.add_dropdown("Saved presets", ("(refresh the list)",)))
                refresh = self._lease(gui.add_button("Refresh list", icon=viser.Icon.REFRESH))

                @refresh.on_click
                def _(_: viser.GuiEvent) -> None:
                    outcome = self.send("list_presets")
                    names = [p["name"] for p in (outcome.data or {}).get("presets", []) if "name" in p]
                    presets.options = tuple(names) if names else ("(no saved presets)",)

                self._button("Load preset", "load_preset", lambda: {"name": presets.value})
            with gui.add_folder("Recording", expand_by_default=False):
                rec_name = self._lease(gui.add_text("Recording name", ""))
                self._button("Start recording", "record_start", lambda: {"name": rec_name.value.strip()})
                self._button("Stop recording", "record_stop")
            self._build_jog()
        return folder

    # -- jog ----------------------------------------------------------------------------------------
    def _build_jog(self) -> None:
        gui = self.client.gui
        with gui.add_folder("Jog (hold to move)", expand_by_default=False):
            self._jog_note = gui.add_html("")
            speed = self._lease(gui.add_slider("Speed (mm/s)", 1.0, 20.0, 1.0, 5.0))
            for label, direction in (
                ("◀ along the array", ("x", -1.0)),
                ("along the array ▶", ("x", 1.0)),
                ("▲ across the array", ("y", 1.0)),
                ("▼ across the array", ("y", -1.0)),
            ):
                button = self._lease(gui.add_button(label))

                def held(
                    _: viser.GuiEvent, direction: tuple[str, float] = direction, label: str = label
                ) -> None:
                    self.jog(direction, float(speed.value) / 1000.0, label)

                def released(_: viser.GuiEvent) -> None:
                    self.jog_stop()

                button.on_hold(held, callback_hz=JOG_HZ)
                button.on_click(released)

    def jog(self, direction: tuple[str, float], speed_mps: float, label: str) -> None:
        """Publish one teleop twist along the probe's x or y axis, projected onto the skin's tangent plane."""
        gateway = self.console.gateway
        decision = self.console.access.authorize(self.cid, Action.JOG)
        if self._jogging != label:  # log each press once, not every tick
            self._jogging = label
            gateway.console_action(
                self.cid,
                "jog",
                {"direction": label, "speed_mps": speed_mps},
                decision.allowed,
                decision.reason,
            )
            if not decision.allowed:
                self.show(Outcome("jog", False, decision.reason))
        if not decision.allowed:
            return
        v = self.console.jog_direction(direction[0]) * direction[1] * speed_mps
        self.console.publish_teleop(v)

    def jog_stop(self) -> None:
        if self._jogging is None:
            return
        self._jogging = None
        if self.console.access.authorize(self.cid, Action.JOG).allowed:
            self.console.publish_teleop(np.zeros(3))

    def set_jog_note(self, spacemouse: bool) -> None:
        note = getattr(self, "_jog_note", None)
        if note is not None:
            note.content = (
                '<div style="padding:2px 4px;opacity:.8">A SpaceMouse is attached; it moves the probe too.</div>'
                if spacemouse
                else ""
            )

    # -- sweep marker clicks ------------------------------------------------------------------------
    def choose_tilt(self, tilt_rad: float, score: float) -> None:
        """A click on a sweep marker: fill in the chosen tilt; the lock itself takes one more click."""
        deg = math.degrees(tilt_rad)
        decision = self.console.access.authorize(self.cid, Action.COMMAND)
        self.console.gateway.console_action(
            self.cid,
            "choose_tilt",
            {"tilt_deg": round(deg, 3), "score": round(score, 4)},
            decision.allowed,
            decision.reason,
        )
        if not decision.allowed:
            self.show(Outcome("choose tilt", False, decision.reason))
            return
        chosen = self._widgets.get("chosen")
        if chosen is not None:
            chosen.value = round(deg, 2)
        self.say("tilt chosen", f"chose {deg:.1f}° (score {score:.3f}); press 'Lock at chosen tilt'", ok=True)

    def close(self) -> None:
        """The browser went away: forget its widgets (its connection and GUI are gone with it)."""
        with self._lock:
            self._jogging = None
            self._controls = self._access = self._estop_panel = self._estop_command = None
            self._lease_bound = []
            self._widgets = {}


def calibration_html(calibration: Calibration) -> str:
    """The calibration line (and its warning, in red) as HTML: the console's wrist calibration file,
    its procedure and age. The connected cameras' serials are not on the bus (the frames carry the
    camera id only), so the serial warning has nothing to compare yet."""
    line, warning = calibration_text(calibration.provenance, calibration.source, datetime.now(UTC), None)
    out = f'<div data-testid="calibration" style="padding:2px 4px">{html.escape(line)}</div>'
    if warning:
        out += f'<div data-testid="calibration-warning" style="padding:2px 4px;color:#ff6b6b">{html.escape(warning)}</div>'
    return out
