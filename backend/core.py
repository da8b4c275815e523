"""The backend core: perception, workflow, control, safety and scoring assembled over plain messages.

Both shells drive this one class (docs/architecture.md section 2): the live shell (``backend.service``) from zenoh
threads and the wall clock, the lockstep shell (``backend.lockstep``) on a simulated clock. The core
does no I/O and reads no clock: every entry point takes ``now_s``, the caller's time in seconds on the
same clock as the message stamps.

Inputs (``on_*``, ``command``) are thread-safe: one lock guards the state. ``perceive`` and ``score``
hold it only to take their inputs and to store their results, so the heavy work runs beside the
control loop. ``control_step`` runs workflow → controller → safety supervisor and returns the command
the robot must execute; the supervisor's decision always wins.

Event kinds (``drain_events``): "transition" (data: from_state, to_state, reason), "sweep_result"
(sweep_id, axis, tilts_deg, targets_deg, scores, settled, best_deg, best_score, fixed_deg, score_kind),
"lock" (the stored target: R_n_a, x_axis_b, tilt_deg, inplane_deg, force_n, source, exam, view),
"setpoint", "preset", "enable", "disable", "surface_stale", "surface_fresh", "liveliness" (name,
alive), "safety" (action, latched, reasons) and "safety_clear".
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backend.config import BackendConfig
from backend.control import Controller, ControlOutput, ControlTarget, RobotModel, tilt_angles
from backend.control.errors import ControlError
from backend.perception import NormalFilter, Perception, PerceptionResult, StampLagEstimator
from backend.perception.fitting import height_above
from backend.safety import UNTARED_FORCE_BIAS_N, SafetyDecision, SafetyInputs, SafetySupervisor
from backend.scoring import fan_roi_mask, score_intensity, score_s4c
from backend.workflow import CONTACT_STATES, Observation, PresetStore, Refused, Workflow
from bus.calibration import Calibration, load_calibration
from bus.keys import DRIVER_NAMES
from bus.messages import (
    BmodeFrame,
    Command,
    CommandReply,
    ControlStatus,
    Event,
    ImageScore,
    JointVelocityCommand,
    RgbdFrame,
    RobotState,
    SurfaceEstimate,
    TeleopTwist,
    json_safe,
)

# stream name -> the driver whose liveliness token vouches for it
STREAMS: dict[str, str] = {
    "robot": "robot",
    "camera-left": "camera-left",
    "camera-right": "camera-right",
    "ultrasound": "ultrasound",
    "teleop": "spacemouse",
}
CAMERA_STREAM = {"left": "camera-left", "right": "camera-right"}
NAN3 = np.full(3, np.nan)
DEGRADED_FRACTION = 0.8  # a stream below this fraction of its nominal rate is reported as degraded ...
RECOVERED_FRACTION = 0.9  # ... until it is back above this fraction (no flapping at the edge)
TARE_STATES = 50  # robot states averaged for the force tare (50 ms at 1 kHz)
TARE_CLEARANCE_M = 0.002  # the cameras see the tip at least this far above the skin: it is in the air
TARE_SURFACE_MAX_AGE_S = 0.2  # ... judged on a fitted surface no older than this (breathing moves the skin)
APPROACH_AGAIN = "wait for the cameras' view and approach again"
TOUCH_CLEARANCE_M = 0.001  # the cameras see the tip this close to the skin (or in it): it touches
TILT_MAX_GAP_S = 0.1  # a B-mode frame further than this from every control step has no known tilt
TURN_RATE_HALF_S = 0.01  # the probe's angular velocity at an exposure: poses this far before and after


class CoreError(RuntimeError):
    """A call that the core cannot serve (an input of the wrong kind); names the value and what is right."""


class StreamMeter:
    """Arrival times of one input stream: rate over a sliding window and age of the newest arrival."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.arrivals: collections.deque[float] = collections.deque()
        self.count = 0
        self.first_s: float | None = None

    def _drop_before(self, t_s: float) -> None:
        arrivals = self.arrivals
        while arrivals and arrivals[0] <= t_s:
            arrivals.popleft()

    def add(self, now_s: float) -> None:
        if self.first_s is None:
            self.first_s = now_s
        self.arrivals.append(now_s)
        self.count += 1
        self._drop_before(now_s - self.window_s)

    def last_s(self) -> float | None:
        return self.arrivals[-1] if self.arrivals else None

    def age_s(self, now_s: float) -> float:
        """Seconds since the newest arrival (infinity before the first)."""
        last = self.last_s()
        return math.inf if last is None else max(0.0, now_s - last)

    def rate_hz(self, now_s: float) -> float:
        """Arrivals per second over the window ending now (0 when fewer than two arrivals in it).

        Once the stream has been seen for a whole window this is the count in the window over the
        window's length, so a burst after a stall does not read as a fast stream and a stream that
        stops reads slower at once; before that, the count over the span of the arrivals so far."""
        self._drop_before(now_s - self.window_s)
        recent = self.arrivals
        if len(recent) < 2:
            return 0.0
        if self.first_s is not None and now_s - self.first_s >= self.window_s:
            return len(recent) / self.window_s
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0

    def running_s(self, now_s: float) -> float:
        """Seconds since the first arrival (0 before it)."""
        return 0.0 if self.first_s is None else now_s - self.first_s


class StampedHistory:
    """Values in stamp order over a sliding horizon, looked up by the stamp nearest a time."""

    def __init__(self, horizon_s: float) -> None:
        self.horizon_s = horizon_s
        self._stamps: collections.deque[float] = collections.deque()
        self._values: collections.deque[Any] = collections.deque()

    def add(self, stamp_s: float, value: Any) -> None:
        """Append a value (stamps must not decrease); values older than the horizon are dropped."""
        self._stamps.append(stamp_s)
        self._values.append(value)
        horizon = stamp_s - self.horizon_s
        while self._stamps and self._stamps[0] < horizon:
            self._stamps.popleft()
            self._values.popleft()

    def nearest(self, stamp_s: float, max_gap_s: float) -> Any | None:
        """The value whose stamp is nearest ``stamp_s``, if within ``max_gap_s`` of it; else None."""
        stamps = self._stamps
        if not stamps:
            return None
        i = bisect.bisect_left(stamps, stamp_s)
        best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - stamp_s))
        if abs(stamps[best] - stamp_s) > max_gap_s:
            return None
        return self._values[best]


@dataclass(frozen=True)
class _Surface:
    """The newest valid surface: outward normal (3,) in {b}, the camera stamp behind it (s), the fit."""

    normal_b: np.ndarray
    stamp_s: float
    estimate: SurfaceEstimate


class BackendCore:
    """The one backend core (see the module docstring).

    Args:
        cfg: the configuration tree; None means every default.
        calibration: a :class:`~bus.calibration.Calibration`, a calibration file path or name, or None
            for ``static/calibration/default.json``.
        presets_dir: where view presets are saved and loaded; None means ``static/presets``.
    """

    def __init__(
        self,
        cfg: BackendConfig | None = None,
        *,
        calibration: Calibration | str | Path | None = None,
        presets_dir: str | Path | None = None,
    ) -> None:
        self.cfg = cfg if cfg is not None else BackendConfig()
        if not isinstance(calibration, Calibration):
            calibration = load_calibration(calibration)
        self.calibration = calibration
        self.model = RobotModel(calibration=calibration)
        self.perception = Perception(self.cfg.perception, calibration)
        self.controller = Controller(self.cfg.control, self.model)
        self.supervisor = SafetySupervisor(self.cfg.safety, self.model)
        cc = self.cfg.control
        self.workflow = Workflow(
            self.cfg.workflow,
            PresetStore(presets_dir),
            force_range_n=(cc.force_setpoint_min_n, cc.force_setpoint_max_n),
            contact_force_n=cc.contact_threshold_n,
            check_target=self._check_target,
            exam=self.cfg.core.exam,
            view=self.cfg.core.view,
        )
        self._lock = threading.RLock()
        co = self.cfg.core
        self._meters = {name: StreamMeter(co.rate_window_s) for name in STREAMS}
        self._alive: dict[str, bool] = {}
        self._robot: RobotState | None = None  # the newest state, its wrench tared
        self._wrenches: collections.deque[np.ndarray] = collections.deque(maxlen=TARE_STATES)
        self._tare = np.zeros(6)
        self._degraded: dict[str, str] = {}
        self._poses = StampedHistory(co.pose_history_s)  # T_b_p (4, 4) by robot state stamp
        self._frames: dict[str, collections.deque[RgbdFrame]] = {
            "left": collections.deque(maxlen=4),
            "right": collections.deque(maxlen=4),
        }
        self._last_pair_stamp = -math.inf
        self._bmode: BmodeFrame | None = None
        self._last_bmode_seq: tuple[float, int] | None = None
        self._teleop: TeleopTwist | None = None
        self._teleop_arrival = -math.inf
        self._surface: _Surface | None = None
        self._estimate: SurfaceEstimate | None = None
        self._tilts = StampedHistory(co.tilt_history_s)  # (tilt, inplane) rad by control step time
        self._out: ControlOutput | None = None
        self._out_normal: np.ndarray | None = None
        self._decision: SafetyDecision | None = None
        self._safety_codes: tuple[str, ...] = ()
        self._estop = False
        self._loop: dict[str, Any] = {}
        self._events: list[Event] = []
        self._last_event = ""
        self._seq: collections.Counter[str] = collections.Counter()
        self._rois: dict[tuple[Any, ...], np.ndarray] = {}
        tau = self.cfg.core.normal_filter_tau_s
        self._normal_filter = NormalFilter(tau) if tau > 0.0 else None
        self._stamp_lag_s = co.camera_stamp_lag_s  # the lag perception places frames with (s)
        self._stamp_lag = StampLagEstimator(co.camera_stamp_lag_s) if co.estimate_stamp_lag else None

    # ----------------------------------------------------------------------------------------------
    # helpers

    def _check_target(self, target: ControlTarget) -> str | None:
        reason = self.supervisor.check_target(target)
        return None if reason is None else reason.text

    def _next_seq(self, kind: str) -> int:
        self._seq[kind] += 1
        return self._seq[kind]

    def _event(self, now_s: float, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        ev = Event(
            seq=self._next_seq("event"),
            stamp_s=max(0.0, now_s),
            kind=kind,
            text=text,
            data=json_safe(data or {}),
        )
        self._events.append(ev)
        self._last_event = text

    def _flush_workflow_events(self) -> None:
        for wev in self.workflow.drain():
            self._event(wev.t_s, wev.kind, wev.text, wev.data)

    # ----------------------------------------------------------------------------------------------
    # inputs

    def on_rgbd(self, frame: RgbdFrame, now_s: float) -> None:
        """A camera frame arrived (``camera_id`` "left" or "right")."""
        stream = CAMERA_STREAM.get(frame.camera_id)
        if stream is None:
            raise CoreError(f"camera_id {frame.camera_id!r} is not one of {sorted(CAMERA_STREAM)}")
        with self._lock:
            self._meters[stream].add(now_s)
            self._frames[frame.camera_id].append(frame)

    def on_robot_state(self, state: RobotState, now_s: float) -> None:
        """A robot state arrived; its pose is kept to place camera frames taken at its stamp, its
        wrench is tared (see :attr:`tare_wrench_p`)."""
        with self._lock:
            self._meters["robot"].add(now_s)
            self._wrenches.append(state.wrench_p)
            if self._tare.any():
                state = dataclasses.replace(state, wrench_p=state.wrench_p - self._tare)
            self._robot = state
            self._poses.add(state.stamp_s, state.T_b_p)

    def on_bmode(self, frame: BmodeFrame, now_s: float) -> None:
        """A B-mode frame arrived; :meth:`score` scores the newest one."""
        with self._lock:
            self._meters["ultrasound"].add(now_s)
            self._bmode = frame

    def on_teleop(self, twist: TeleopTwist, now_s: float) -> None:
        """An operator teleop twist arrived (lateral velocity in {b}); it expires after teleop_timeout_s."""
        with self._lock:
            self._meters["teleop"].add(now_s)
            self._teleop = twist
            self._teleop_arrival = now_s

    def on_liveliness(self, name: str, alive: bool, now_s: float) -> None:
        """A driver's liveliness token appeared (alive) or vanished."""
        with self._lock:
            before = self._alive.get(name)
            self._alive[name] = bool(alive)
            if before is not None and before != alive:
                self._event(
                    now_s,
                    "liveliness",
                    f"driver {name} {'is back' if alive else 'lost'}",
                    {"name": name, "alive": bool(alive)},
                )
                if name == "robot" and alive and self._tare.any():
                    # a restarted robot driver brings its own force offsets: the old tare would read a
                    # probe in the air as pressing (and lift it off, on and on); the next approach tares
                    self._tare = np.zeros(6)
                    self._wrenches.clear()
                    self._event(
                        now_s,
                        "tare",
                        "force tare cleared: the robot driver restarted",
                        {"tare_wrench_p": [0.0] * 6},
                    )

    def command(self, cmd: Command, now_s: float) -> CommandReply:
        """Apply one command; the reply says accepted, or refused and why (a refusal changes nothing)."""
        with self._lock:
            obs = self._observe(now_s)
            tared = False
            try:
                if cmd.name == "enable":
                    self._check_drivers_up()
                elif cmd.name == "approach" and self.workflow.state == "idle":
                    obs, tared = self._tare_in_air(now_s, obs)
                data = self.workflow.command(cmd.name, dict(cmd.args), obs)
            except Refused as exc:
                self._flush_workflow_events()
                return CommandReply(name=cmd.name, accepted=False, reason=str(exc), state=self.workflow.state)
            if cmd.name == "estop":
                self._estop = True
            elif cmd.name == "reset":
                self._estop = False
                self.supervisor.reset()
            elif cmd.name == "approach" and self.workflow.state == "approach" and not tared:
                self._tare_now(now_s)
            self._flush_workflow_events()
            return CommandReply(name=cmd.name, accepted=True, state=self.workflow.state, data=json_safe(data))

    def _check_drivers_up(self) -> None:
        """Refuse (``Refused``) while a required driver has not connected or is gone."""
        required = self.cfg.safety.required_alive
        down = [n for n in required if not self._alive.get(n, False)]
        if down:
            raise Refused(f"cannot enable: {', '.join(down)} not connected; start its driver first")

    def _tare_in_air(self, now_s: float, obs: Observation) -> tuple[Observation, bool]:
        """Tare before the workflow judges contact when the cameras see the probe in the air.

        An untared FR3 reading is off by up to UNTARED_FORCE_BIAS_N, enough to cross the contact
        threshold with the probe in free space (the approach would then skip to ``contact`` and the
        force be regulated on the offset). When a fitted surface no older than TARE_SURFACE_MAX_AGE_S
        puts the tip at least TARE_CLEARANCE_M above the skin, the reading is an offset: tare it now
        and return the observation with the tared force, and True. A reading above the contact
        threshold by more than that bias with the tip in the air is something pressing on the probe
        (a hand, a cable) or a broken estimate: refused (:class:`Refused`, naming both figures).
        With the tip near the skin (a light touch must not be absorbed) nothing is tared here (False):
        the approach tares once it has started (see :meth:`command`). Without such a surface a reading
        the rest offset could explain is neither contact nor free space: refused (wait for the cameras).
        """
        clearance = self._tip_clearance_m(obs)
        if clearance is None and self._ambiguous_contact(obs.force_n):
            raise Refused(
                f"the force reads {obs.force_n:.1f} N, within the arm's rest offset of the "
                f"{self.workflow.contact_force_n:.1f} N contact threshold, and no surface fitted in the last "
                f"{TARE_SURFACE_MAX_AGE_S:.1f} s shows whether the probe touches the skin: " + APPROACH_AGAIN
            )
        if clearance is None or clearance < TARE_CLEARANCE_M or not self._wrenches:
            return obs, False
        raw_n = float(np.mean([w[2] for w in self._wrenches]))
        limit_n = self.workflow.contact_force_n + UNTARED_FORCE_BIAS_N
        if abs(raw_n) > limit_n:
            raise Refused(
                f"the force estimate reads {raw_n:.1f} N (more than {limit_n:.1f} N) while the cameras see "
                f"the probe tip {clearance * 1000:.0f} mm above the skin: something touches the probe or "
                "the estimate is off; clear it before an approach"
            )
        self._tare_now(now_s)
        return self._observe(now_s), True

    def _ambiguous_contact(self, force_n: float) -> bool:
        """A reading the workflow would take for contact that the rest offset of an untared (or
        re-posed) FR3 could explain: at or above the contact threshold by less than UNTARED_FORCE_BIAS_N."""
        threshold = self.workflow.contact_force_n
        return threshold <= force_n < threshold + UNTARED_FORCE_BIAS_N

    def _tip_clearance_m(self, obs: Observation) -> float | None:
        """Height (m) of the probe tip above the newest fitted surface along its local normal, or None
        without a valid fit of at most TARE_SURFACE_MAX_AGE_S or a robot state."""
        s = self._surface
        if s is None or not obs.has_robot or obs.surface_age_s > TARE_SURFACE_MAX_AGE_S:
            return None
        est = s.estimate
        return float(height_above(est.T_b_l, est.coeffs, obs.tip_b)[0])

    def _tare_now(self, now_s: float) -> None:
        """Take the mean wrench of the newest TARE_STATES robot states as the force estimate's offset
        (in free space, just before an approach): the offset of a joint-torque estimate changes with
        the pose, so it is taken where the contact will be made."""
        if not self._wrenches:
            return
        old = self._tare
        self._tare = np.mean(np.stack(self._wrenches), axis=0)
        if self._robot is not None:  # the newest state as if it had come in with this tare
            self._robot = dataclasses.replace(self._robot, wrench_p=self._robot.wrench_p + old - self._tare)
        f = self._tare[:3]
        self._event(
            now_s,
            "tare",
            f"force estimate tared: offset {math.hypot(*f.tolist()):.2f} N before the approach",
            {"tare_wrench_p": self._tare.tolist()},
        )

    @property
    def tare_wrench_p(self) -> np.ndarray:
        """(6,) the wrench offset subtracted from every robot state (N, N·m in {p}; zeros before a tare)."""
        with self._lock:
            return self._tare.copy()

    def set_loop_stats(self, stats: dict) -> None:
        """The live shell's loop statistics (period, jitter, latency), reported in ``status().loop``."""
        with self._lock:
            self._loop = json_safe(dict(stats))

    # ----------------------------------------------------------------------------------------------
    # perception

    def _newest_pair(self) -> tuple[RgbdFrame, RgbdFrame] | None:
        tol = self.cfg.core.pair_tolerance_s
        for left in reversed(self._frames["left"]):
            for right in reversed(self._frames["right"]):
                if abs(left.stamp_s - right.stamp_s) <= tol:
                    return left, right
        return None

    def perceive(self, now_s: float) -> SurfaceEstimate | None:
        """Fit the surface to the newest left+right pair if it is new; None when there is nothing new.

        Each frame's points are placed with the robot pose at its own exposure (its stamp minus the
        camera stamp lag: ``core.camera_stamp_lag_s``, or with ``core.estimate_stamp_lag`` the online
        estimate that starts there, :mod:`backend.perception.stamp_lag`; two free-running cameras
        expose up to half a frame apart); the normal is wanted at the newer frame's pose. The returned
        estimate is invalid (with its reason) when perception refuses the pair; the control loop keeps
        using the newest valid normal and knows its age.
        """
        cc = self.cfg.core
        with self._lock:
            pair = self._newest_pair()
            if pair is None or max(pair[0].stamp_s, pair[1].stamp_s) <= self._last_pair_stamp:
                return None
            stamp = max(pair[0].stamp_s, pair[1].stamp_s)
            self._last_pair_stamp = stamp
            lag = self._stamp_lag_s
            poses = {f.camera_id: self._poses.nearest(f.stamp_s - lag, cc.pose_max_gap_s) for f in pair}
            omega = self._turn_rate(stamp - lag) if self._stamp_lag is not None else None
            seq = self._next_seq("surface")
        newer = max(pair, key=lambda f: f.stamp_s).camera_id
        if any(T is None for T in poses.values()):
            est = self._invalid_estimate(
                seq,
                stamp,
                f"no robot state within {cc.pose_max_gap_s * 1000:.0f} ms of the camera exposure",
            )
        else:
            frames = {f.camera_id: f for f in pair}
            found = {k: T for k, T in poses.items() if T is not None}  # every one, here
            result = self.perception.process(frames, found[newer], frame_poses=found)
            est = self._estimate_from(seq, stamp, result)
        with self._lock:
            fit = result.fit if est.valid else None
            if fit is not None and omega is not None and self._stamp_lag is not None:
                self._stamp_lag_s = self._stamp_lag.observe(stamp - lag, lag, fit.normal, omega)
            self._estimate = est
            if est.valid:
                self._surface = _Surface(normal_b=est.normal_b.copy(), stamp_s=stamp, estimate=est)
        return est

    def _turn_rate(self, t_s: float) -> np.ndarray | None:
        """(3,) the probe's angular velocity in {b} (rad/s) at ``t_s`` from the robot poses
        TURN_RATE_HALF_S before and after it (None when either is not in the history)."""
        h, gap = TURN_RATE_HALF_S, self.cfg.core.pose_max_gap_s
        before, after = self._poses.nearest(t_s - h, gap), self._poses.nearest(t_s + h, gap)
        if before is None or after is None:
            return None
        dR = after[:3, :3] @ before[:3, :3].T
        return np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (4.0 * h)

    @property
    def camera_stamp_lag_s(self) -> float:
        """The camera stamp lag (s) perception places frames with now: ``core.camera_stamp_lag_s``, or
        its online estimate with ``core.estimate_stamp_lag``."""
        return self._stamp_lag_s

    def _invalid_estimate(self, seq: int, stamp: float, reason: str) -> SurfaceEstimate:
        last = self._surface.estimate if self._surface is not None else None
        return SurfaceEstimate(
            seq=seq,
            stamp_s=stamp,
            valid=False,
            reason=reason[:512],
            cloud_b=np.zeros((0, 3), np.float32),
            cloud_rgb=np.zeros((0, 3), np.uint8),
            T_b_l=last.T_b_l if last is not None else np.eye(4),
            coeffs=last.coeffs if last is not None else np.zeros(6),
            normal_b=last.normal_b if last is not None else np.zeros(3),
            tip_b=last.tip_b if last is not None else np.zeros(3),
        )

    def _estimate_from(self, seq: int, stamp: float, result: PerceptionResult) -> SurfaceEstimate:
        cloud = np.ascontiguousarray(result.cloud_b, dtype=np.float32).reshape(-1, 3)
        rgb = np.ascontiguousarray(result.cloud_rgb, dtype=np.uint8).reshape(-1, 3)
        compute = float(sum(result.timings.values()))
        fit = result.fit
        if fit is None:
            est = self._invalid_estimate(seq, stamp, str(result.error))
            return dataclasses.replace(est, cloud_b=cloud, cloud_rgb=rgb, compute_s=compute)
        normal = np.asarray(fit.normal, dtype=np.float64)
        if self._normal_filter is not None:
            normal = self._normal_filter.update(normal, stamp)
        return SurfaceEstimate(
            seq=seq,
            stamp_s=stamp,
            valid=True,
            model=fit.model,
            cloud_b=cloud,
            cloud_rgb=rgb,
            T_b_l=np.asarray(fit.T_b_l, dtype=np.float64),
            coeffs=np.asarray(fit.coeffs, dtype=np.float64).reshape(6),
            normal_b=normal,
            tip_b=np.asarray(fit.tip_on_surface_b, dtype=np.float64),
            patch_radius_m=float(fit.patch_radius_m),
            rmse_m=float(fit.rmse_m),
            n_inliers=int(fit.n_inliers),
            n_points=int(fit.n_points),
            compute_s=compute,
        )

    # ----------------------------------------------------------------------------------------------
    # scoring

    def _roi(self, frame: BmodeFrame) -> np.ndarray:
        key = (frame.pixels.shape, tuple(frame.fan.tolist()))
        roi = self._rois.get(key)
        if roi is None:
            w = self.cfg.workflow
            roi = fan_roi_mask(
                frame.pixels.shape,
                frame.fan,
                r_min_frac=w.roi_r_min_frac,
                r_max_frac=w.roi_r_max_frac,
                half_angle_frac=w.roi_half_angle_frac,
            )
            self._rois = {key: roi}
        return roi

    def _tilt_at(self, stamp_s: float) -> tuple[float, float]:
        """(tilt, inplane) rad measured by the control step nearest ``stamp_s`` (NaN outside history)."""
        found = self._tilts.nearest(stamp_s, TILT_MAX_GAP_S)
        return found if found is not None else (math.nan, math.nan)

    def score(self, now_s: float) -> ImageScore | None:
        """Score the newest B-mode frame if it is new (eq. 11 or eq. 6 on the fan ROI); else None.

        The score carries the normal-relative angles at which the frame was taken and, when a sweep
        counts the frame, that sweep's id.
        """
        with self._lock:
            frame = self._bmode
            if frame is None or (frame.stamp_s, frame.seq) == self._last_bmode_seq:
                return None
            self._last_bmode_seq = (frame.stamp_s, frame.seq)
            roi = self._roi(frame)
            tilt, inplane = self._tilt_at(frame.stamp_s)
        wcfg = self.cfg.workflow
        intensity = float(score_intensity(frame.pixels, roi))
        if wcfg.score == "s4c":
            value = float(score_s4c(frame.pixels, roi, wcfg.s4c_alpha).score)
        else:
            value = intensity
        with self._lock:
            sweep_id = self.workflow.on_score(frame.stamp_s, tilt, inplane, value)
            self._flush_workflow_events()
            return ImageScore(
                seq=self._next_seq("score"),
                stamp_s=max(0.0, now_s),
                frame_stamp_s=frame.stamp_s,
                tilt_rad=tilt,
                inplane_rad=inplane,
                score=value,
                intensity=intensity,
                sweep_id=sweep_id,
            )

    # ----------------------------------------------------------------------------------------------
    # control

    def _observe(self, now_s: float) -> Observation:
        state = self._robot
        if state is None:
            return Observation(
                t_s=now_s,
                force_n=math.nan,
                tip_b=NAN3,
                a_b=NAN3,
                x_b=NAN3,
                normal_b=None,
                tilt_rad=math.nan,
                inplane_rad=math.nan,
                surface_age_s=math.inf,
            )
        T = state.T_b_p
        a_b, x_b = T[:3, 2].copy(), T[:3, 0].copy()
        normal = self._surface.normal_b if self._surface is not None else None
        tilt, inplane = math.nan, math.nan
        out = self._out
        if (
            normal is not None
            and out is not None
            and self._out_normal is normal
            and math.isfinite(out.tilt_rad)
        ):
            # the previous step's angles against this same normal (one control period old)
            tilt, inplane = out.tilt_rad, out.inplane_rad
        elif normal is not None:
            try:
                tilt, inplane = tilt_angles(a_b, normal, x_b)
            except ControlError:
                normal = None
        return Observation(
            t_s=now_s,
            force_n=float(state.wrench_p[2]),
            tip_b=T[:3, 3].copy(),
            a_b=a_b,
            x_b=x_b,
            normal_b=normal,
            tilt_rad=float(tilt),
            inplane_rad=float(inplane),
            surface_age_s=now_s - self._surface.stamp_s if normal is not None and self._surface else math.inf,
        )

    def _stream_report(self, now_s: float) -> dict[str, dict[str, Any]]:
        """Per input stream: rate, age, liveliness; for the watched ones their nominal rate, staleness
        threshold (s and nominal periods) and, when the rate is below DEGRADED_FRACTION of nominal over
        a whole window (and until it is back above RECOVERED_FRACTION), a ``degraded`` sentence ("" when
        it runs at its rate)."""
        safety = self.cfg.safety
        out: dict[str, dict[str, Any]] = {}
        for name, meter in self._meters.items():
            rate = meter.rate_hz(now_s)
            row: dict[str, Any] = {
                "rate_hz": rate,
                "age_s": meter.age_s(now_s),
                "alive": bool(self._alive.get(STREAMS[name], False)),
            }
            kind = safety.stream_kinds.get(name)
            if kind is not None:
                nominal = safety.nominal_hz(kind)
                row["nominal_hz"] = nominal
                row["stale_after_s"] = safety.stale_limit_s(kind)
                row["stale_after_periods"] = safety.stale_periods(kind)
                full = meter.running_s(now_s) >= meter.window_s
                edge = RECOVERED_FRACTION if name in self._degraded else DEGRADED_FRACTION
                low = full and rate < edge * nominal
                row["degraded"] = f"{name} {rate:.0f} Hz, expected {nominal:.0f} Hz" if low else ""
            out[name] = row
        return out

    def _note_degraded(self, now_s: float, streams: dict[str, dict[str, Any]]) -> None:
        """An event when a stream becomes degraded and when it is back at its rate."""
        for name, row in streams.items():
            text = row.get("degraded", "")
            if text and name not in self._degraded:
                self._event(now_s, "stream_degraded", f"stream degraded: {text}", {"stream": name})
            elif not text and name in self._degraded:
                self._event(
                    now_s, "stream_normal", f"stream {name} back at its nominal rate", {"stream": name}
                )
            if text:
                self._degraded[name] = text
            else:
                self._degraded.pop(name, None)

    def _teleop_v(self, now_s: float) -> np.ndarray:
        if self._teleop is None or now_s - self._teleop_arrival > self.cfg.core.teleop_timeout_s:
            return np.zeros(3)
        return np.asarray(self._teleop.v_b, dtype=np.float64)

    def control_step(self, now_s: float) -> JointVelocityCommand:
        """One control period: workflow target → controller (eqs. 7–10) → safety supervisor → command.

        The command says ``contact`` while the probe presses (the tared force above the contact
        threshold) or the workflow is in a contact state: a robot driver that loses the commands
        after one that says so lifts the probe off by itself."""
        with self._lock:
            obs = self._observe(now_s)
            target = self.workflow.step(obs)
            state = self._robot
            surface = self._surface
            source = surface.stamp_s if surface is not None else 0.0
            if state is None:
                self._flush_workflow_events()
                return JointVelocityCommand(
                    seq=self._next_seq("command"),
                    stamp_s=max(0.0, now_s),
                    dq=np.zeros(7),
                    source_stamp_s=source,
                )
            try:
                out = self.controller.step(
                    t=now_s,
                    state=state,
                    normal_b=surface.normal_b if surface is not None else None,
                    target=target,
                    teleop_v_b=self._teleop_v(now_s),
                )
            except ControlError as exc:
                self.workflow.on_safety(now_s, True, f"controller refused the step: {exc}")
                self._flush_workflow_events()
                return JointVelocityCommand(
                    seq=self._next_seq("command"),
                    stamp_s=max(0.0, now_s),
                    dq=np.zeros(7),
                    source_stamp_s=source,
                )
            inputs = self._safety_inputs(now_s, state, obs)
            decision = self.supervisor.check(inputs, out, target)
            self._out = out
            self._out_normal = surface.normal_b if surface is not None else None
            self._decision = decision
            self._note_safety(now_s, decision)
            self._tilts.add(now_s, (float(out.tilt_rad), float(out.inplane_rad)))
            self._flush_workflow_events()
            return JointVelocityCommand(
                seq=self._next_seq("command"),
                stamp_s=max(0.0, now_s),
                dq=np.asarray(decision.dq, dtype=np.float64),
                source_stamp_s=source,
                contact=self._commands_contact(out, inputs.force_n),
            )

    def _commands_contact(self, out: ControlOutput, force_n: float) -> bool:
        """The ``contact`` flag of a command (the robot's reflex lifts the probe when such commands
        stop): in a contact state of the workflow; or the force reading, once tared, above the
        controller's contact threshold; or, before any tare, above it by ``UNTARED_FORCE_BIAS_N`` (an
        FR3 at rest reads a pose-dependent force of about 2 N, which must not count as contact);
        ``force_n`` the magnitude of this step's force reading (N)."""
        if self.workflow.state in CONTACT_STATES:
            return True
        if self._tare.any():
            return bool(out.contact)
        return force_n > self.cfg.control.contact_threshold_n + UNTARED_FORCE_BIAS_N

    def _safety_inputs(self, now_s: float, state: RobotState, obs: Observation) -> SafetyInputs:
        watched = self.cfg.safety.stream_kinds
        return SafetyInputs(
            t=now_s,
            force_n=math.hypot(*state.wrench_p[:3].tolist()),
            q=state.q,
            T_b_p=state.T_b_p,
            tilt_target_rad=self.workflow.target_tilt_rad,
            stream_age_s={name: self._meters[name].age_s(now_s) for name in watched if name in self._meters},
            alive={name: up for name, up in self._alive.items() if name in DRIVER_NAMES},
            estop=self._estop,
            robot_mode=state.mode,
            force_uncertainty_n=self._force_uncertainty_n(obs),
        )

    def _force_uncertainty_n(self, obs: Observation) -> float:
        """How far the force reading may be off (N): 0 once tared; before a tare the arm's rest offset
        UNTARED_FORCE_BIAS_N, unless the cameras see the tip within TOUCH_CLEARANCE_M of the skin (a
        reading there is taken at its word: a light touch must count as pressing)."""
        if self._tare.any():
            return 0.0
        clearance = self._tip_clearance_m(obs)
        return 0.0 if clearance is not None and clearance <= TOUCH_CLEARANCE_M else UNTARED_FORCE_BIAS_N

    def _note_safety(self, now_s: float, decision: SafetyDecision) -> None:
        codes = tuple(sorted(r.code for r in decision.reasons))
        if codes != self._safety_codes:
            self._safety_codes = codes
            if codes:
                text = "; ".join(f"{r.action}: {r.text}" for r in decision.reasons)
                self._event(
                    now_s,
                    "safety",
                    text,
                    {
                        "action": decision.action,
                        "latched": bool(decision.latched),
                        "reasons": [
                            {"code": r.code, "action": r.action, "text": r.text} for r in decision.reasons
                        ],
                    },
                )
            else:
                self._event(now_s, "safety_clear", "no active safety reaction", {})
        if decision.latched:
            self.workflow.on_safety(now_s, True, "; ".join(r.text for r in decision.reasons))

    # ----------------------------------------------------------------------------------------------
    # reporting

    def status(self, now_s: float, *, reply: bool = False) -> ControlStatus:
        """Workflow state, setpoints, measured angles and force, streams, loop statistics and safety.

        reply: for an answer to a ``status`` query rather than the published status stream; the two
        are numbered apart, so the stream's numbers have no gaps (a recording is checked by them)."""
        with self._lock:
            out = self._out
            state = self._robot
            surface = self._surface
            decision = self._decision
            streams = self._stream_report(now_s)
            self._note_degraded(now_s, streams)
            return ControlStatus(
                seq=self._next_seq("status_reply" if reply else "status"),
                stamp_s=max(0.0, now_s),
                state=self.workflow.state,
                enabled=self.workflow.enabled,
                force_n=float(state.wrench_p[2]) if state is not None else math.nan,
                force_setpoint_n=float(self.workflow.force_setpoint_n),
                tilt_rad=float(out.tilt_rad) if out is not None else math.nan,
                tilt_target_rad=float(self.workflow.target_tilt_rad),
                inplane_rad=float(out.inplane_rad) if out is not None else math.nan,
                a_cur=np.asarray(out.a_cur, dtype=np.float64) if out is not None else NAN3,
                a_des=np.asarray(out.a_des, dtype=np.float64) if out is not None else NAN3,
                normal_b=surface.normal_b if surface is not None else NAN3,
                surface_age_s=now_s - surface.stamp_s if surface is not None else math.inf,
                streams=json_safe(streams),
                loop=dict(self._loop),
                safety=[{"code": r.code, "action": r.action, "text": r.text} for r in decision.reasons]
                if decision is not None
                else [],
                last_event=self._last_event[:1024],
            )

    def drain_events(self) -> list[Event]:
        """Workflow transitions, sweep results, locks and safety reactions since the last call."""
        with self._lock:
            self._flush_workflow_events()
            out, self._events = self._events, []
            return out

    @property
    def last_output(self) -> ControlOutput | None:
        """The controller's output of the newest control step (for recording)."""
        with self._lock:
            return self._out

    @property
    def last_decision(self) -> SafetyDecision | None:
        """The supervisor's decision of the newest control step (for recording)."""
        with self._lock:
            return self._decision

    @property
    def robot_state(self) -> RobotState | None:
        """The newest robot state (None before the first)."""
        with self._lock:
            return self._robot

    @property
    def bmode_frame(self) -> BmodeFrame | None:
        """The newest B-mode frame (None before the first)."""
        with self._lock:
            return self._bmode

    @property
    def surface_in_use(self) -> tuple[np.ndarray, float] | None:
        """(normal_b (3,), camera stamp s) of the newest valid surface the control step uses, or None."""
        with self._lock:
            return (self._surface.normal_b, self._surface.stamp_s) if self._surface is not None else None

    @property
    def last_event(self) -> str:
        """Text of the newest event."""
        with self._lock:
            return self._last_event

    @property
    def surface(self) -> SurfaceEstimate | None:
        """The newest surface estimate, valid or not."""
        with self._lock:
            return self._estimate
