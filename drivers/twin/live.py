"""The simulated devices, live: one process serving the twin on the bus in real time.

    python -m drivers.twin.live --scenario abdomen --set respiration.rate_bpm=12 \
        --devices camera,robot,ultrasound --bus tcp/127.0.0.1:7447

Each served device publishes on the keys and with the messages of its real driver and declares its
liveliness token: ``robot`` (``robot/state`` at the scenario's robot rate, ``robot/command``
followed), ``camera-left`` / ``camera-right`` (``camera/<id>/rgbd`` at the camera rate) and
``ultrasound`` (``ultrasound/bmode``). ``sim/truth`` (~100 Hz) comes from the process that serves
the robot. A process that serves cameras or ultrasound but not the robot follows the arm through
``robot/state`` on the bus, so devices split over several processes see one world; the simulated
clock of every process is the wall clock since a shared epoch, so their respiration agrees.

Threads: the main thread paces the physics and the robot state (sleeping to each deadline) and,
when a camera or B-mode frame is due, hands a snapshot of the world at that instant to a render
thread, which draws and publishes it (a frame not yet drawn when the next is due is dropped, as a
real camera drops frames; each frame is stamped with the instant it shows). A process that falls
more than 50 ms behind real time skips the gap instead of racing to fill it (counted as overruns). ``--duration``
ends the run after that many seconds; SIGINT / SIGTERM end it cleanly. On exit one ``stats:`` line
(JSON) reports the published counts and rates, the CPU time and the pacing.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from bus import keys
from bus.calibration import CalibrationError, load_calibration
from bus.messages import JointVelocityCommand, RobotState
from bus.session import DEFAULT_HUB, HUB_ENV, Bus, BusConfigError, hub_endpoint, open_session
from drivers.twin.errors import BmodeUnavailableError, TwinError
from drivers.twin.scenario import load_scenario
from drivers.twin.twin import CAMERA_IDS, Snapshot, Twin

log = logging.getLogger("omnitilt.twin.live")

EPOCH_S = 1_700_000_000.0  # simulated time = wall time - EPOCH_S, the same in every twin process
DEVICES = ("camera", "camera-left", "camera-right", "robot", "ultrasound")
MAX_LAG_S = 0.05  # a physics loop this far behind its schedule skips ahead instead of racing


class LiveError(TwinError):
    """A live-process option or setup that cannot work; the message says what to change."""


@dataclass
class _Counters:
    published: dict[str, int] = field(default_factory=dict)
    first: dict[str, float] = field(default_factory=dict)
    last: dict[str, float] = field(default_factory=dict)

    def count(self, name: str, now: float) -> None:
        self.published[name] = self.published.get(name, 0) + 1
        self.first.setdefault(name, now)
        self.last[name] = now

    def rates(self) -> dict[str, float]:
        out = {}
        for name, n in self.published.items():
            span = self.last[name] - self.first[name]
            out[name] = (n - 1) / span if n > 1 and span > 0 else 0.0
        return out


def parse_devices(text: str) -> tuple[set[str], list[str]]:
    """Parse ``--devices`` into (the device kinds served, the camera ids served)."""
    items = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in items if x not in DEVICES]
    if bad or not items:
        raise LiveError(f"--devices {text!r}: {bad or 'empty'} not in {list(DEVICES)} (comma separated)")
    cams: list[str] = []
    for x in items:
        if x == "camera":
            cams += list(CAMERA_IDS)
        elif x.startswith("camera-"):
            cams.append(x.removeprefix("camera-"))
    kinds = {("camera" if x.startswith("camera") else x) for x in items}
    return kinds, [c for c in CAMERA_IDS if c in cams]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m drivers.twin.live",
        description="Serve the simulated twin's devices on the bus in real time.",
    )
    p.add_argument(
        "--scenario",
        default="abdomen",
        help="scenario name in static/scenarios or a .toml path (default abdomen)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key (repeatable), e.g. respiration.rate_bpm=12",
    )
    p.add_argument(
        "--devices",
        default="camera,robot,ultrasound",
        help="comma list of " + ", ".join(DEVICES) + " (default camera,robot,ultrasound)",
    )
    p.add_argument("--bus", default=None, help=f"zenoh hub endpoint (default ${HUB_ENV} or {DEFAULT_HUB})")
    p.add_argument(
        "--calibration",
        default=None,
        help="wrist calibration name or path (default static/calibration/default.json)",
    )
    p.add_argument(
        "--standoff",
        type=float,
        default=0.02,
        help="start with the probe normal to the skin above the target, this far (m) above it (default 0.02)",
    )
    p.add_argument("--no-place", action="store_true", help="start at the scenario's robot.q_start instead")
    p.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="stop after this many seconds (default: run until SIGINT/SIGTERM)",
    )
    return p


class LiveTwin:
    """The real-time shell around one :class:`Twin`."""

    def __init__(self, twin: Twin, bus: Bus, kinds: set[str], cameras: list[str]) -> None:
        self.twin = twin
        self.bus = bus
        self.kinds = kinds
        self.cameras = cameras
        self._frames_ready = threading.Condition()  # guards the twin and the pending snapshots
        self._pending: dict[str, Snapshot] = {}
        self.stop = threading.Event()
        self.counters = _Counters()
        self.overruns = 0
        self._cmd: np.ndarray | None = None
        self._cmd_lock = threading.Lock()
        self._follow: RobotState | None = None

    # ---------------------------------------------------------------------------------------------
    # bus inputs

    def _on_command(self, msg: JointVelocityCommand) -> None:
        with self._cmd_lock:
            self._cmd = np.array(msg.dq, dtype=float)

    def _on_state(self, msg: RobotState) -> None:
        with self._cmd_lock:
            self._follow = msg

    def _take_command(self) -> np.ndarray | None:
        with self._cmd_lock:
            cmd, self._cmd = self._cmd, None
        return cmd

    # ---------------------------------------------------------------------------------------------
    # loops

    def _schedule_frames(self, due: dict[str, float], periods: dict[str, float]) -> None:
        """Called with the lock held, after a physics tick: hand the render thread a snapshot for each
        frame stream whose next frame time has come (a frame still waiting is replaced: dropped).
        Frames follow their frame clock; one late by a whole period restarts the clock from itself."""
        t = self.twin.t
        fresh = False
        for name, period in periods.items():
            if t + 1e-9 >= due[name]:
                self._pending[name] = self.twin.snapshot()
                # on time: keep the frame clock; a whole frame late: restart the clock from this frame
                due[name] = due[name] + period if t < due[name] + period else t + period
                fresh = True
        if fresh:
            self._frames_ready.notify()

    def physics_loop(self, deadline: float) -> None:
        twin = self.twin
        serve_robot = "robot" in self.kinds
        period = 1.0 / twin.robot_hz if serve_robot else 0.01  # following the bus needs no 1 kHz
        truth_every = max(1, round(twin.robot_hz / twin.truth_hz))
        periods = {}
        if self.cameras:
            periods["camera"] = 1.0 / twin.camera_hz
        if "ultrasound" in self.kinds:
            periods["ultrasound"] = 1.0 / twin.bmode_hz
        tick = 0
        next_t = time.time()
        with self._frames_ready:
            twin.skip(max(0.0, (next_t - EPOCH_S) - twin.t))  # the set-up took a while: start now
        due = {name: twin.t for name in periods}
        while not self.stop.is_set() and (deadline <= 0 or next_t < deadline):
            now = time.time()
            if next_t > now:
                time.sleep(next_t - now)
            now = time.time()
            if now - next_t > MAX_LAG_S:
                self.overruns += 1
                next_t = now
            with self._frames_ready:
                dt = (next_t - EPOCH_S) - twin.t
                if dt > MAX_LAG_S:  # fell behind real time: skip the gap rather than race to fill it
                    twin.skip(dt - period)
                    dt = period
                if serve_robot:
                    if dt > 0:
                        twin.step(dt, self._take_command())
                    state = twin.robot_state()
                    truth = twin.truth() if tick % truth_every == 0 else None
                else:
                    self._follow_bus(next_t)
                    state = truth = None
                self._schedule_frames(due, periods)
            if state is not None:
                self.bus.publish(keys.ROBOT_STATE, state)
                self.counters.count("robot", now)
            if truth is not None:
                self.bus.publish(keys.TRUTH, truth)
                self.counters.count("truth", now)
            tick += 1
            next_t += period
        with self._frames_ready:
            self._frames_ready.notify()

    def _follow_bus(self, wall: float) -> None:
        with self._cmd_lock:
            state, self._follow = self._follow, None
        if state is not None:
            q = np.clip(state.q, self.twin.kinematics.lower, self.twin.kinematics.upper)
            self.twin.set_joint_positions(q)
        t = wall - EPOCH_S
        if t > self.twin.t:
            self.twin.set_time(t)

    def render_loop(self) -> None:
        """Render and publish the snapshots the physics loop hands over, oldest first."""
        twin = self.twin
        while True:
            with self._frames_ready:
                while not self._pending and not self.stop.is_set():
                    self._frames_ready.wait(0.5)
                if self.stop.is_set():
                    return
                name = min(self._pending, key=lambda k: self._pending[k].t)
                snap = self._pending.pop(name)
            if name == "camera":
                for f in twin.camera_frames(at=snap):
                    if f.camera_id in self.cameras:
                        self.bus.publish(keys.CAMERA_RGBD, f, camera_id=f.camera_id)
                        self.counters.count(f"camera-{f.camera_id}", time.time())
            else:
                self.bus.publish(keys.BMODE, twin.bmode(at=snap))
                self.counters.count("ultrasound", time.time())

    def run(self, duration_s: float) -> None:
        if "robot" in self.kinds:
            self.bus.subscribe(keys.ROBOT_COMMAND, self._on_command)
        else:
            self.bus.subscribe(keys.ROBOT_STATE, self._on_state)
        for name in self._alive_names():
            self.bus.declare_alive(name)
        deadline = time.time() + duration_s if duration_s > 0 else 0.0
        render = threading.Thread(target=self.render_loop, name="twin-render", daemon=True)
        render.start()
        try:
            self.physics_loop(deadline)
        finally:
            self.stop.set()
            with self._frames_ready:
                self._frames_ready.notify()
            render.join(timeout=5.0)

    def _alive_names(self) -> list[str]:
        names = [f"camera-{c}" for c in self.cameras]
        names += [k for k in ("robot", "ultrasound") if k in self.kinds]
        return names


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        kinds, cameras = parse_devices(args.devices)
        scenario = load_scenario(args.scenario, args.overrides)
        calibration = load_calibration(args.calibration) if args.calibration else None
        twin = Twin(scenario, calibration=calibration)
        if "ultrasound" in kinds:
            twin.bmode_simulator()
        if cameras:
            twin.cameras  # noqa: B018 - build the cameras (noise banks, textures) before the clock runs
        twin.set_time(time.time() - EPOCH_S)
        twin.stamp_offset_s = EPOCH_S
        if not args.no_place:
            twin.place_probe(standoff_m=args.standoff)
        if not (math.isfinite(args.duration) and args.duration >= 0):
            raise LiveError(f"--duration {args.duration!r} must be >= 0 s")
    except BmodeUnavailableError as exc:
        print(f"error: {exc}; serve the other devices with --devices camera,robot", file=sys.stderr)
        return 2
    except (TwinError, CalibrationError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop_signals = (signal.SIGINT, signal.SIGTERM)
    # the 1 kHz physics thread must get the interpreter back within a fraction of its period while the
    # render thread works (the default hand-over interval is 5 ms)
    sys.setswitchinterval(2e-4)
    try:
        with open_session(args.bus) as session:
            bus = Bus(session)
            live = LiveTwin(twin, bus, kinds, cameras)
            for sig in stop_signals:
                signal.signal(sig, lambda *_: live.stop.set())
            served = ",".join(live._alive_names())
            print(
                f"ready: twin scenario={scenario.name} devices={served} bus={hub_endpoint(args.bus)}",
                flush=True,
            )
            cpu0, wall0 = time.process_time(), time.time()
            live.run(args.duration)
            cpu, wall = time.process_time() - cpu0, time.time() - wall0
            bus.close()
    except BusConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stats = {
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "cpu_share": round(cpu / wall, 3) if wall > 0 else 0.0,
        "published": live.counters.published,
        "rates_hz": {k: round(v, 2) for k, v in live.counters.rates().items()},
        "overruns": live.overruns,
        "pid": os.getpid(),
    }
    print("stats: " + json.dumps(stats, sort_keys=True), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
