"""The simulated devices, live: one process serving the twin on the bus in real time.

    python -m drivers.twin.live --scenario abdomen --set respiration.rate_bpm=12 \
        --devices camera,robot,ultrasound --bus tcp/127.0.0.1:7447

Each served device publishes on the keys and with the messages of its real driver and declares its
liveliness token: ``robot`` (``robot/state`` at the scenario's robot rate, ``robot/command``
followed), ``camera-left`` / ``camera-right`` (``camera/<id>/rgbd`` at the camera rate) and
``ultrasound`` (``ultrasound/bmode``). ``sim/truth`` (~100 Hz) comes from the process that serves
the robot. A process that serves cameras or ultrasound but not the robot follows the arm through
``robot/state_low`` on the bus (it keeps the newest payload and decodes only the one it renders at), so
devices split over several processes see one world; the simulated clock of every process is the wall
clock since a shared epoch, so their respiration agrees.

The robot device is a driver like the FR3's: its reflex layer (:mod:`drivers.robot.reflex`) watches the
force estimate, the commands' age and the joint limits every physics tick and, when the force passes
its limit or the commands stop while the probe presses, lifts the probe a bounded distance along its
axis (on the nominal arm's kinematics, as a real driver would) and halts, reporting it in
``RobotState.mode``, whatever the backend does.

SIGUSR1 starts the scenario's push (``push.*``: the patient rises toward the probe), a fault the
benchmarks inject; they signal every twin process at once so that all of them see one world.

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
import dataclasses
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus import keys
from bus.calibration import CalibrationError, load_calibration
from bus.credentials import CredentialsError
from bus.lifecycle import COMPUTE_RT_PRIORITY, announce_ready, background_priority, request_realtime
from bus.messages import JointVelocityCommand, MessageError, RobotState, decode
from bus.session import DEFAULT_HUB, HUB_ENV, Bus, BusConfigError, hub_endpoint, open_session
from drivers.robot.kinematics import ProbeArm
from drivers.robot.reflex import Reflex, ReflexConfig
from drivers.twin.errors import BmodeUnavailableError, TwinError
from drivers.twin.scenario import load_scenario
from drivers.twin.twin import CAMERA_IDS, Snapshot, Twin

log = logging.getLogger("omnitilt.twin.live")

EPOCH_S = 1_700_000_000.0  # simulated time = wall time - EPOCH_S, the same in every twin process
DEVICES = ("camera", "camera-left", "camera-right", "robot", "ultrasound")
MAX_LAG_S = 0.05  # a physics loop this far behind its schedule skips ahead instead of racing
#: the robot's 1 kHz physics wakes once per this many ticks and runs them back to back (each on its own
#: tick time, the first published up to (n - 1) ms after it): on a virtual machine a thread that sleeps
#: every millisecond wakes to cold caches and pays ~3x the tick's compute (measured 280 µs against 90 µs)
ROBOT_TICKS_PER_WAKE = 2
#: a physics tick this late means the twin's own process stood still (the machine starved it); the
#: robot's command watchdog then counts command age from the moment it runs again, as a real arm
#: controller, which nothing starves, would have kept receiving (every stall is counted in the stats)
STALL_S = 0.02
ROBOT_RT_PRIORITY = 60  # above the backend's control loop (50): the arm's controller is never starved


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
        "--rt-priority",
        type=int,
        default=ROBOT_RT_PRIORITY,
        help="SCHED_FIFO priority of the robot's physics loop (1-99; 0 = normal scheduling): the twin "
        "stands in for the arm's own controller, which a loaded workstation cannot starve; a process "
        "serving only cameras or the scanner runs at the lowest real-time priority unless this is 0",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="stop after this many seconds (default: run until SIGINT/SIGTERM)",
    )
    return p


class LiveTwin:
    """The real-time shell around one :class:`Twin`."""

    def __init__(
        self,
        twin: Twin,
        bus: Bus,
        kinds: set[str],
        cameras: list[str],
        reflex: ReflexConfig | None = None,
    ) -> None:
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
        self._cmd_new = False
        self._cmd_issued = -math.inf  # wall time the newest command was issued or arrived (the older)
        self._cmd_contact = False  # the newest command said the backend regulates a contact
        self._cmd_lock = threading.Lock()
        # wall time the physics loop last resumed from a stall of its own (module STALL_S): commands that
        # waited in the bus meanwhile were not lost by the backend, so their age counts from here
        self._resumed_at = -math.inf
        self.stalls = 0
        self._follow_raw: bytes | None = None
        self.dropped_states = 0  # followed robot states that did not decode
        kin = twin.kinematics
        self.reflex = Reflex(reflex or ReflexConfig(), kin.lower, kin.upper)
        cal = twin.calibration
        self._arm = ProbeArm(cal.T_f_p, cal.flange_link)  # the nominal arm, as the real driver knows it
        self._state: RobotState | None = None
        self._subscriptions: list[Any] = []  # zenoh subscribers, undeclared at the end
        self.push_requested = threading.Event()  # set by SIGUSR1: start the scenario's push
        self.rt_priority = 0  # SCHED_FIFO priority granted to the physics loop (0: normal)

    # ---------------------------------------------------------------------------------------------
    # bus inputs

    def _on_command(self, msg: JointVelocityCommand) -> None:
        now = time.time()
        with self._cmd_lock:
            self._cmd = np.array(msg.dq, dtype=float)
            self._cmd_new = True
            self._cmd_issued = min(now, msg.stamp_s)
            self._cmd_contact = msg.contact

    def _on_state_sample(self, sample: object) -> None:
        payload = sample.payload.to_bytes()  # type: ignore[attr-defined]
        with self._cmd_lock:
            self._follow_raw = payload

    def _command_for(self, now: float) -> np.ndarray | None:
        """The reflex's verdict on the newest command: the joint velocity (7,) to hand the arm this
        tick, or None to let the arm keep following the command it has."""
        with self._cmd_lock:
            cmd, new, issued, contact = self._cmd, self._cmd_new, self._cmd_issued, self._cmd_contact
            self._cmd_new = False
        state = self._state
        if state is None:
            return cmd if new else None
        decision = self.reflex.decide(
            now,
            force_n=math.hypot(*state.wrench_p[:3].tolist()),
            q=state.q,
            T_b_p=state.T_b_p,
            command=cmd,
            command_age_s=now - max(issued, self._resumed_at),
            contact=contact,
        )
        if decision.action == "follow":
            return cmd if new else None
        if decision.action == "retract":
            assert decision.v_b is not None
            return self._arm.joint_velocity(state.q, decision.v_b)
        return decision.dq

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
        batch = (ROBOT_TICKS_PER_WAKE - 1) * period if serve_robot else 0.0
        truth_every = max(1, round(twin.robot_hz / twin.truth_hz))
        low_every = keys.low_rate_every(twin.robot_hz)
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
                time.sleep(next_t - now + batch)
            now = time.time()
            if now - next_t > STALL_S:  # this process stood still (starved): it is not the backend's fault
                self.stalls += 1
                self._resumed_at = now
            if now - next_t > MAX_LAG_S:
                self.overruns += 1
                next_t = now
            with self._frames_ready:
                if self.push_requested.is_set():
                    self.push_requested.clear()
                    twin.push()
                dt = (next_t - EPOCH_S) - twin.t
                if dt > MAX_LAG_S:  # fell behind real time: skip the gap rather than race to fill it
                    twin.skip(dt - period)
                    dt = period
                if serve_robot:
                    if dt > 0:
                        twin.step(dt, self._command_for(now))
                    robot = twin.robot_state()
                    if self.reflex.mode != robot.mode:
                        robot = dataclasses.replace(robot, mode=self.reflex.mode)
                    self._state = robot
                    state: RobotState | None = robot
                    truth = twin.truth() if tick % truth_every == 0 else None
                else:
                    self._follow_bus(next_t)
                    state = truth = None
                self._schedule_frames(due, periods)
            if state is not None:
                self.bus.publish(keys.ROBOT_STATE, state)
                if tick % low_every == 0:
                    self.bus.publish(keys.ROBOT_STATE_LOW, state)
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
            raw, self._follow_raw = self._follow_raw, None
        if raw is not None:
            try:
                state = decode(raw, RobotState)
            except MessageError:
                self.dropped_states += 1
            else:
                q = np.clip(state.q, self.twin.kinematics.lower, self.twin.kinematics.upper)
                self.twin.set_joint_positions(q)
        t = wall - EPOCH_S
        if t > self.twin.t:
            self.twin.set_time(t)

    def render_loop(self) -> None:
        """Render and publish the snapshots the physics loop hands over, oldest first."""
        background_priority()  # rendering must never delay the physics or the bus, nor be real-time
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

    def run(self, duration_s: float, rt_priority: int = 0) -> None:
        if "robot" in self.kinds:
            self.bus.subscribe(keys.ROBOT_COMMAND, self._on_command)
        else:  # the newest payload only, of the ≈ 100 Hz stream: a follower renders at 30 Hz
            sub = self.bus.session.declare_subscriber(
                self.bus.key(keys.ROBOT_STATE_LOW), self._on_state_sample
            )
            self._subscriptions.append(sub)
        for name in self._alive_names():
            self.bus.declare_alive(name)
        deadline = time.time() + duration_s if duration_s > 0 else 0.0
        render = threading.Thread(target=self.render_loop, name="twin-render", daemon=True)
        render.start()
        if rt_priority and "robot" in self.kinds:  # main() asked already, before the session opened
            self.rt_priority = request_realtime(rt_priority, "the twin's robot physics loop")
        try:
            self.physics_loop(deadline)
        finally:
            self.stop.set()
            with self._frames_ready:
                self._frames_ready.notify()
            render.join(timeout=5.0)
            for sub in self._subscriptions:
                sub.undeclare()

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
        if not 0 <= args.rt_priority <= 99:
            raise LiveError(f"--rt-priority {args.rt_priority} must be 0 (normal scheduling) or 1-99")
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
    # zenoh's threads (the commands' path, the frames' way out) inherit what the main thread gets here
    if args.rt_priority and "robot" in kinds:
        request_realtime(args.rt_priority, "the twin's robot and its bus threads")
    elif args.rt_priority:
        # the cameras and the scanner this process stands for run on their own silicon: their bus
        # threads at the lowest real-time priority (below the 1 kHz loops), so a browser or a build on
        # the workstation cannot delay a frame's way out; the rendering thread is a compute thread
        # (see background_priority: real-time rendering filled a CPU and let the kernel's fair server stop
        # the robot's loop for 50 ms)
        request_realtime(COMPUTE_RT_PRIORITY, "the twin's devices and their bus threads")
    try:
        with open_session(args.bus) as session:
            bus = Bus(session)
            live = LiveTwin(twin, bus, kinds, cameras)
            for sig in stop_signals:
                signal.signal(sig, lambda *_: live.stop.set())
            signal.signal(signal.SIGUSR1, lambda *_: live.push_requested.set())
            served = ",".join(live._alive_names())
            announce_ready("twin", f"scenario={scenario.name} devices={served} bus={hub_endpoint(args.bus)}")
            cpu0, wall0 = time.process_time(), time.time()
            live.run(args.duration, args.rt_priority)
            cpu, wall = time.process_time() - cpu0, time.time() - wall0
            bus.close()
    except (BusConfigError, CredentialsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stats = {
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "cpu_share": round(cpu / wall, 3) if wall > 0 else 0.0,
        "published": live.counters.published,
        "rates_hz": {k: round(v, 2) for k, v in live.counters.rates().items()},
        "overruns": live.overruns,
        "stalls": live.stalls,
        "reflex_retracts": live.reflex.retracts,
        "rt_priority": live.rt_priority,
        "dropped_states": live.dropped_states,
        "pid": os.getpid(),
    }
    print("stats: " + json.dumps(stats, sort_keys=True), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
