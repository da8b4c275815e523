"""The lockstep shell: the simulated twin and the backend core stepped together on a simulated clock.

Each control period (default 1 ms) the shell

1. delivers what the twin's devices produced, at their own rates and with the delivery latencies the
   twin's scenario states (``timing.robot_state_latency_s``; the camera frames ``timing.exposure_lag_s
   + timing.camera_latency_s`` after their capture, then ``core.perceive``), and the B-mode frame
   (captured at the B-mode rate, handed over ``bmode_latency_s`` later, then ``core.score``);
2. runs ``core.control_step`` and hands the command to the robot driver's reflex layer
   (:mod:`drivers.robot.reflex`, as the live robot driver does), which follows it, rests, or lifts the
   probe off by itself; then steps the twin by one period with what the reflex let through.

Faults for tests and benchmarks: :meth:`Lockstep.pause_backend` freezes the core (no inputs, no new
commands: a starved or dead backend) while the twin and the reflex run on.

Rendering (``LockstepConfig.render``): "inline" renders each frame in this process at its capture
instant; "process" hands a snapshot of the twin at the capture instant to a render worker process
(:class:`drivers.twin.render_worker.RenderWorker`) and collects the frame when it is due, so the
cameras and the scanner render on the other core while this one steps the physics and the core. Both
modes give identical recordings for a seed. A process-mode shell owns a child process: end it with
:meth:`Lockstep.close` or ``with Lockstep(...) as ls:`` (it also ends when the shell is garbage
collected, when the interpreter exits and when this process dies). As with any spawned process, a
script that builds one at import time needs the ``if __name__ == "__main__":`` guard.

It runs as fast as the CPU allows and records a time series of truth and estimates into numpy arrays
(:class:`Recording`) for experiments and tests. The same core code runs in the live shell.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from backend.core import BackendCore
from backend.safety import ACTIONS
from backend.workflow import STATES
from bus.messages import (
    BmodeFrame,
    Command,
    CommandReply,
    Event,
    ImageScore,
    JointVelocityCommand,
    RgbdFrame,
    SurfaceEstimate,
)
from drivers.robot.kinematics import ProbeArm
from drivers.robot.reflex import Reflex, ReflexConfig
from drivers.twin.render_worker import RenderWorker, RenderWorkerError

SAFETY_ACTIONS = ACTIONS  # the supervisor's reactions, in the order the recording codes them
RENDER_MODES = ("inline", "process")
# the parts of a lockstep step whose wall time (s) is accumulated in ``Lockstep.timings``, per render
# mode. Inline: ``camera_render`` / ``bmode_render`` render at the capture instant. Process:
# ``render_submit`` snapshots the twin and sends the requests, ``camera_wait`` / ``bmode_wait`` take
# in a due frame (waiting for it if the worker has not finished it, then copying it out of shared
# memory); the worker's own rendering (on the other core, not part of this process's wall time) is
# reported as ``worker_camera_render`` / ``worker_bmode_render``.
TIMED: dict[str, tuple[str, ...]] = {
    "inline": (
        "robot_state",
        "camera_render",
        "perceive",
        "bmode_render",
        "score",
        "control_step",
        "record",
        "twin_step",
    ),
    "process": (
        "robot_state",
        "render_submit",
        "camera_wait",
        "perceive",
        "bmode_wait",
        "score",
        "control_step",
        "record",
        "twin_step",
        "worker_camera_render",
        "worker_bmode_render",
    ),
}
DRIVERS = ("robot", "camera-left", "camera-right", "ultrasound")  # the drivers the twin stands in for


class LockstepError(RuntimeError):
    """A lockstep run that cannot proceed (bad period, a wait that timed out, a failed render worker);
    says what and why."""


@dataclass(frozen=True)
class LockstepConfig:
    """control_period_s: simulated control period (s). bmode_latency_s: B-mode capture to the frame reaching the core (s; a frame grabber's delivery; the
    core scores a frame at the angles of its stamp, so a sweep does not depend on it).
    record_period_s: sampling period of the recorded time series (s; a multiple of the control period).
    render: "inline" (render in this process) or "process" (a render worker process; see the module
    docstring). render_timeout_s: the longest wait (s) for one frame from the worker, its start-up
    included.
    """

    control_period_s: float = 0.001
    bmode_latency_s: float = 0.02
    record_period_s: float = 0.01
    render: str = "inline"
    render_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        if not 1e-4 <= self.control_period_s <= 0.02:
            raise LockstepError(f"control_period_s {self.control_period_s} must lie in [1e-4, 0.02] s")
        value = self.bmode_latency_s
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise LockstepError(f"bmode_latency_s {value} must lie in [0, 1] s")
        if self.render not in RENDER_MODES:
            raise LockstepError(f"render {self.render!r} is not one of {list(RENDER_MODES)}")
        if not self.render_timeout_s > 0.0:
            raise LockstepError(f"render_timeout_s {self.render_timeout_s} must be > 0 s")
        if self.record_period_s < self.control_period_s:
            raise LockstepError(
                f"record_period_s {self.record_period_s} must be >= control_period_s {self.control_period_s}"
            )


# recorded channels: name -> width (1 = scalar)
CHANNELS: dict[str, int] = {
    "t": 1,
    "truth_tilt": 1,
    "truth_inplane": 1,
    "truth_normal": 3,
    "truth_force": 1,
    "in_contact": 1,
    "est_tilt": 1,
    "est_inplane": 1,
    "est_normal": 3,
    "force": 1,
    "force_setpoint": 1,
    "target_tilt": 1,
    "surface_age": 1,
    "state": 1,
    "safety": 1,
    "a_cur": 3,
    "tip": 3,
    "dq_norm": 1,
}


@dataclass
class Recording:
    """A lockstep run's time series (one row per record period) plus its discrete outputs.

    Arrays (length T): t (s); truth_tilt, truth_inplane (rad, the twin's true normal-relative angles);
    truth_normal (T, 3) in {b}; truth_force (N); in_contact (0/1); est_tilt, est_inplane (rad, relative
    to the estimated normal, as the controller saw them); est_normal (T, 3) in {b} (the normal in use);
    force (N, measured along the probe axis); force_setpoint (N); target_tilt (rad, NaN when none);
    surface_age (s); state (index into ``backend.workflow.STATES``); safety (index into
    ``SAFETY_ACTIONS``); a_cur (T, 3) probe axis in {b}; tip (T, 3) probe tip in {b} (m); dq_norm (rad/s).
    scores: one row per scored B-mode frame: [stamp, frame_stamp, tilt, inplane, score, intensity,
    sweep_id, truth_tilt] (truth_tilt: the true tilt when the frame was taken). events: every core
    event. surfaces: one row per perceived pair: [camera stamp, valid, rmse_m, n_inliers, compute_s].
    """

    arrays: dict[str, np.ndarray]
    scores: np.ndarray
    events: list[Event]
    surfaces: np.ndarray

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def window(self, t0: float, t1: float) -> np.ndarray:
        """Boolean mask of the samples with t0 <= t < t1."""
        t = self.arrays["t"]
        return (t >= t0) & (t < t1)

    def state_names(self) -> list[str]:
        return [STATES[int(i)] for i in self.arrays["state"]]

    def save(self, path: str) -> None:
        """Write every array to one ``.npz`` file (events as JSON text)."""
        import json

        from bus.messages import to_dict

        arrays: dict[str, Any] = {
            **self.arrays,
            "scores": self.scores,
            "surfaces": self.surfaces,
            "events": np.array(json.dumps([to_dict(e) for e in self.events])),
        }
        np.savez_compressed(path, **arrays)


@contextlib.contextmanager
def _worker_errors() -> Iterator[None]:
    """Re-raise a render worker's failure as a :class:`LockstepError`."""
    try:
        yield
    except RenderWorkerError as exc:
        raise LockstepError(f"render worker: {exc}") from None


class Lockstep:
    """Steps ``twin`` and ``core`` together (see the module docstring).

    Args:
        twin: a ``drivers.twin.Twin`` (its ``t``, ``step``, ``robot_state``, ``snapshot``,
            ``camera_frames``, ``bmode``, ``truth``, rates ``robot_hz``, ``camera_hz``, ``bmode_hz``,
            ``scenario.timing``, ``kinematics`` and ``calibration``;
            with ``render="process"`` also ``scenario``, ``calibration`` and ``stamp_offset_s``, from
            which the worker builds its own twin: set up the twin's devices before this shell starts).
        core: the backend core to drive.
        cfg: periods, latencies and the render mode.
        on_event: called with every core event as it happens (progress lines, tests).
        reflex: the robot driver's reflex thresholds (its defaults when None).

    Attributes:
        timings: wall time (s) spent in each part of the step (see ``TIMED`` for the render mode), for
            speed reports.
        wall_s: wall time (s) spent in :meth:`run` / :meth:`run_until`.
        worker: the render worker (``render="process"``), else None.
        closed: True after :meth:`close`.
    """

    def __init__(
        self,
        twin: Any,
        core: BackendCore,
        cfg: LockstepConfig | None = None,
        *,
        on_event: Callable[[Event], None] | None = None,
        reflex: ReflexConfig | None = None,
    ) -> None:
        self.twin = twin
        self.core = core
        kin, cal = twin.kinematics, twin.calibration
        self.reflex = Reflex(reflex or ReflexConfig(), kin.lower, kin.upper)
        self._arm = ProbeArm(cal.T_f_p, cal.flange_link)
        self._state: Any = None  # the newest robot state (what the robot driver measures)
        timing = twin.scenario.timing
        self._state_latency_s = float(timing.robot_state_latency_s)
        self._camera_delivery_s = float(timing.exposure_lag_s + timing.camera_latency_s)
        self._pending_states: collections.deque[tuple[float, Any]] = collections.deque()
        self._backend_paused_until = -math.inf
        self.cfg = cfg if cfg is not None else LockstepConfig()
        self.on_event = on_event
        self.dt = self.cfg.control_period_s
        self._dq = np.zeros(7)
        t0 = float(twin.t)
        self._next_robot = t0
        self._next_camera = t0
        self._next_bmode = t0
        # captured frames not yet handed to the core: (due time, frames or a worker request id)
        self._pending_camera: collections.deque[tuple[float, list[RgbdFrame] | int]] = collections.deque()
        # (due time, true tilt at capture, frame or a worker request id)
        self._pending_bmode: collections.deque[tuple[float, float, BmodeFrame | int]] = collections.deque()
        self._rows: dict[str, list[Any]] = {k: [] for k in CHANNELS}
        self._next_record = t0
        self.timings: dict[str, float] = dict.fromkeys(TIMED[self.cfg.render], 0.0)
        self._scores: list[list[float]] = []
        self._surfaces: list[list[float]] = []
        self._events: list[Event] = []
        self.last_command: JointVelocityCommand | None = None
        self.last_score: ImageScore | None = None
        self.last_surface: SurfaceEstimate | None = None
        self.steps = 0
        self.wall_s = 0.0
        self.worker: RenderWorker | None = None
        self.closed = False
        if self.cfg.render == "process":
            missing = [a for a in ("scenario", "calibration", "stamp_offset_s") if not hasattr(twin, a)]
            if missing:
                raise LockstepError(
                    f"render='process' builds the worker's twin from the twin's {missing}, which "
                    f"{type(twin).__name__} lacks; use render='inline' for it"
                )
            with _worker_errors():
                self.worker = RenderWorker(
                    twin.scenario,
                    twin.calibration,
                    stamp_offset_s=twin.stamp_offset_s,
                    timeout_s=self.cfg.render_timeout_s,
                )
        for name in DRIVERS:
            core.on_liveliness(name, True, t0)

    @property
    def t(self) -> float:
        """The simulated clock (s): the twin's time."""
        return float(self.twin.t)

    @property
    def events(self) -> list[Event]:
        return list(self._events)

    @property
    def worker_startup_s(self) -> float | None:
        """Wall time (s) from starting the render worker until it was ready (None: inline, or not yet)."""
        return self.worker.startup_s if self.worker is not None else None

    def command(self, command: str, /, **args: Any) -> CommandReply:
        """Send one command (with its keyword arguments) to the core at the current simulated time."""
        reply = self.core.command(Command(name=command, args=args), self.t)
        self._collect_events()
        return reply

    def close(self) -> None:
        """End the render worker, if any (idempotent); the shell cannot step after this."""
        self.closed = True
        if self.worker is not None:
            self.worker.close()

    def __enter__(self) -> Lockstep:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _collect_events(self) -> None:
        for ev in self.core.drain_events():
            self._events.append(ev)
            if self.on_event is not None:
                self.on_event(ev)

    # ----------------------------------------------------------------------------------------------

    def _rendered(self, item: Any, wait: str) -> Any:
        """A captured frame: itself (inline) or the worker's answer to request ``item``, waited for."""
        if self.worker is None:
            return item
        worker, cost = self.worker, self.timings
        w = time.perf_counter()
        with _worker_errors():
            value = worker.result(item)
        cost[wait] += time.perf_counter() - w
        cost["worker_camera_render"] = worker.render_s["camera"]
        cost["worker_bmode_render"] = worker.render_s["bmode"]
        return value

    def _capture(self, t: float) -> None:
        """Snapshot (process) or render (inline) the frames whose capture instant has come."""
        twin, cost, clock, eps = self.twin, self.timings, time.perf_counter, 1e-9
        camera_due = t + eps >= self._next_camera
        bmode_due = t + eps >= self._next_bmode
        if not (camera_due or bmode_due):
            return
        w0 = clock()
        worker = self.worker
        snap = twin.snapshot() if worker is not None else None
        if camera_due:
            due = t + self._camera_delivery_s
            with _worker_errors():
                item = (
                    worker.submit("camera", snap, due_s=due)
                    if worker is not None and snap is not None
                    else twin.camera_frames()
                )
            self._pending_camera.append((due, item))
            self._next_camera += 1.0 / twin.camera_hz
            if worker is None:
                w1 = clock()
                cost["camera_render"] += w1 - w0
                w0 = w1
        if bmode_due:
            truth_tilt = twin.truth().tilt_rad
            due = t + self.cfg.bmode_latency_s
            with _worker_errors():
                item = (
                    worker.submit("bmode", snap, due_s=due)
                    if worker is not None and snap is not None
                    else twin.bmode()
                )
            self._pending_bmode.append((due, truth_tilt, item))
            self._next_bmode += 1.0 / twin.bmode_hz
            if worker is None:
                cost["bmode_render"] += clock() - w0
        if worker is not None:
            cost["render_submit"] += clock() - w0

    def pause_backend(self, seconds: float) -> None:
        """From now on for ``seconds`` the core gets no inputs and issues no commands (a starved or
        crashed backend); the twin and the robot driver's reflex run on."""
        if not (math.isfinite(seconds) and seconds > 0.0):
            raise LockstepError(f"pause_backend seconds {seconds!r} must be finite and > 0")
        self._backend_paused_until = self.t + seconds

    def _robot_driver(self, t: float) -> np.ndarray | None:
        """The reflex's verdict on the newest command: the joint velocity (7,) for the arm this period,
        or None to let the arm keep the one it has."""
        state, cmd = self._state, self.last_command
        if state is None:
            return None
        decision = self.reflex.decide(
            t,
            force_n=math.hypot(*state.wrench_p[:3].tolist()),
            q=state.q,
            T_b_p=state.T_b_p,
            command=None if cmd is None else self._dq,
            command_age_s=math.inf if cmd is None else t - cmd.stamp_s,
            contact=cmd is not None and cmd.contact,
        )
        if decision.action == "follow":
            return decision.dq
        if decision.action == "retract":
            assert decision.v_b is not None
            return self._arm.joint_velocity(state.q, decision.v_b)
        return decision.dq

    def step(self) -> None:
        """One control period: deliver due sensor data, run the core, advance the twin by one period."""
        if self.closed:
            raise LockstepError("this lockstep shell is closed: build a new one to step on")
        twin, core, cost = self.twin, self.core, self.timings
        clock = time.perf_counter
        t = float(twin.t)
        eps = 1e-9
        backend = t >= self._backend_paused_until
        w0 = clock()
        if t + eps >= self._next_robot:
            state = twin.robot_state()
            if state.mode != self.reflex.mode:
                state = dataclasses.replace(state, mode=self.reflex.mode)
            self._state = state
            self._pending_states.append((t + self._state_latency_s, state))
            self._next_robot += 1.0 / twin.robot_hz
        while self._pending_states and self._pending_states[0][0] <= t + eps:
            arrived = self._pending_states.popleft()[1]
            if backend:
                core.on_robot_state(arrived, t)
        cost["robot_state"] += clock() - w0
        if not backend:  # frames captured now would reach nobody: skip their capture instants
            twin_hz = (twin.camera_hz, twin.bmode_hz)
            while self._next_camera <= t + eps:
                self._next_camera += 1.0 / twin_hz[0]
            while self._next_bmode <= t + eps:
                self._next_bmode += 1.0 / twin_hz[1]
            self._drive_twin(t, clock)
            return
        self._capture(t)
        while self._pending_camera and self._pending_camera[0][0] <= t + eps:
            frames = self._rendered(self._pending_camera.popleft()[1], "camera_wait")
            w1 = clock()
            for frame in frames:
                core.on_rgbd(frame, t)
            est = core.perceive(t)
            if est is not None:
                self.last_surface = est
                self._surfaces.append(
                    [est.stamp_s, float(est.valid), est.rmse_m, est.n_inliers, est.compute_s]
                )
            cost["perceive"] += clock() - w1
        while self._pending_bmode and self._pending_bmode[0][0] <= t + eps:
            _, truth_tilt, item = self._pending_bmode.popleft()
            frame = self._rendered(item, "bmode_wait")
            w1 = clock()
            core.on_bmode(frame, t)
            sc = core.score(t)
            if sc is not None:
                self.last_score = sc
                self._scores.append(
                    [
                        sc.stamp_s,
                        sc.frame_stamp_s,
                        sc.tilt_rad,
                        sc.inplane_rad,
                        sc.score,
                        sc.intensity,
                        sc.sweep_id,
                        truth_tilt,
                    ]
                )
            cost["score"] += clock() - w1
        w1 = clock()
        cmd = core.control_step(t)
        self.last_command = cmd
        self._dq = np.asarray(cmd.dq, dtype=np.float64)
        cost["control_step"] += clock() - w1
        self._collect_events()
        self._drive_twin(t, clock)

    def _drive_twin(self, t: float, clock: Callable[[], float]) -> None:
        """Record, then advance the twin by one period with what the robot driver's reflex lets through."""
        cost = self.timings
        w2 = clock()
        if t + 1e-9 >= self._next_record:
            self._record(t)
            self._next_record += self.cfg.record_period_s
        w3 = clock()
        cost["record"] += w3 - w2
        self.twin.step(self.dt, self._robot_driver(t))
        cost["twin_step"] += clock() - w3
        self.steps += 1

    def _record(self, t: float) -> None:
        core = self.core
        truth = self.twin.truth()
        out = core.last_output
        decision = core.last_decision
        state = core.robot_state
        surface = core.surface_in_use
        rows = self._rows
        rows["t"].append(t)
        rows["truth_tilt"].append(truth.tilt_rad)
        rows["truth_inplane"].append(truth.inplane_rad)
        rows["truth_normal"].append(truth.normal_b)
        rows["truth_force"].append(truth.force_n)
        rows["in_contact"].append(float(truth.in_contact))
        rows["est_tilt"].append(out.tilt_rad if out is not None else math.nan)
        rows["est_inplane"].append(out.inplane_rad if out is not None else math.nan)
        rows["est_normal"].append(surface[0] if surface is not None else np.full(3, np.nan))
        rows["force"].append(float(state.wrench_p[2]) if state is not None else math.nan)
        rows["force_setpoint"].append(core.workflow.force_setpoint_n)
        rows["target_tilt"].append(core.workflow.target_tilt_rad)
        rows["surface_age"].append(t - surface[1] if surface is not None else math.inf)
        rows["state"].append(float(STATES.index(core.workflow.state)))
        action = decision.action if decision is not None else "none"
        rows["safety"].append(float(SAFETY_ACTIONS.index(action)))
        rows["a_cur"].append(state.T_b_p[:3, 2] if state is not None else np.full(3, np.nan))
        rows["tip"].append(state.T_b_p[:3, 3] if state is not None else np.full(3, np.nan))
        rows["dq_norm"].append(float(np.linalg.norm(self._dq)))

    # ----------------------------------------------------------------------------------------------

    def run(self, duration_s: float) -> None:
        """Step for ``duration_s`` simulated seconds."""
        self.run_until(lambda: False, duration_s, require=False)

    def run_until(self, done: Callable[[], bool], timeout_s: float, *, require: bool = True) -> float:
        """Step until ``done()`` is true (checked every period) or ``timeout_s`` simulated seconds pass.

        Returns the simulated time it took. With ``require`` a timeout raises :class:`LockstepError`
        naming the workflow state and the last event.
        """
        start = self.t
        n = round(timeout_s / self.dt)
        wall = time.perf_counter()
        try:
            for _ in range(n):
                if done():
                    return self.t - start
                self.step()
        finally:
            self.wall_s += time.perf_counter() - wall
        if done():
            return self.t - start
        if require:
            raise LockstepError(
                f"condition not met within {timeout_s:.2f} s simulated (state {self.core.workflow.state!r}, "
                f"last event {self.core.last_event!r})"
            )
        return self.t - start

    def wait_state(self, state: str, timeout_s: float) -> float:
        """Step until the workflow is in ``state``; returns the simulated time it took."""
        if state not in STATES:
            raise LockstepError(f"state {state!r} is not one of {list(STATES)}")
        return self.run_until(lambda: self.core.workflow.state == state, timeout_s)

    def recording(self) -> Recording:
        """The time series so far as numpy arrays."""
        arrays: dict[str, np.ndarray] = {}
        for name, width in CHANNELS.items():
            data = np.asarray(self._rows[name], dtype=np.float64)
            arrays[name] = data.reshape(-1, width) if width > 1 else data.reshape(-1)
        scores = np.asarray(self._scores, dtype=np.float64).reshape(-1, 8)
        surfaces = np.asarray(self._surfaces, dtype=np.float64).reshape(-1, 5)
        return Recording(arrays=arrays, scores=scores, events=list(self._events), surfaces=surfaces)
