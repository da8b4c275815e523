"""The safety supervisor: called inside every control step, it decides which joint velocity goes out.

Whatever the controller proposed, the decision's ``dq`` is what is sent. Reactions (docs/architecture.md,
section 4), strongest first:

- e-stop → stop, latched until :meth:`SafetySupervisor.reset`;
- a non-finite value anywhere → stop (latched);
- a driver's liveliness lost (a driver whose token was seen and is gone) → stop (latched); a required
  driver never seen yet → stop, not latched (the system is still starting: nothing was lost);
- the robot driver reports a reaction of its own (its reflex retracting or halted, an arm error: any
  ``RobotState.mode`` other than ``ok``) → stop (latched), showing the driver's words;
- force above ``force_limit_n`` → retract along -a (the probe axis at the fault) and then stop
  (latched). The retract always moves the probe off: while the robot state is fresh it is closed loop
  on the measured tip; when the state is late it goes on open loop with the last command for the
  distance still to go (at the retract speed), and it ends after ``retract_max_s`` in any case;
- the probe presses (force above ``force_release_n``) while nothing regulates the force and nothing
  stopped the arm (idle, or just after a reset) → lift it off with the same bounded retract; a new
  stop for a stream that did not recover or for a driver other than the robot gone lifts a pressing
  probe off the same way before it halts (the arm's own state is still trusted); after a latched stop
  the arm does not move until a reset, and the pressing force is shown as a reason of its own; a
  reading that does not fall while the probe lifts is no contact: the arm stops and says so;
- camera, robot or B-mode stream stale (each kind's threshold is a number of its nominal periods) →
  hold (orientation kept, force regulation only while the robot stream is fresh), then stop (latched)
  after ``hold_then_stop_s``, lifting a pressing probe off first. A stale stream must stay well
  inside its threshold (``stale_recover_fraction`` of it) for ``stale_recover_s`` before the hold
  ends, so a stream at the edge of its threshold holds (and then stops) instead of flapping between
  hold and clear;
- target tilt beyond the maximum → refuse (hold instead of following it);
- joint or workspace limit approached → slow down (whole dq scaled, direction kept), then stop (latched)
  where the next step would reach the margin.

"Stop" is zero joint velocity in the very step the fault is seen. Every reaction carries a
:class:`SafetyReason` whose text is written for the clinician at the console; a decision carries at
most one reason per code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from backend.control import ControlOutput, ControlTarget, RobotModel, TwistMapper, rate_limit
from backend.control.geometry import rotation_angle
from backend.control.vectors import all_finite, all_set

ACTIONS = ("none", "hold", "stop", "retract")
STREAM_KINDS = ("camera", "robot", "bmode")
_WHAT = {"camera": "camera view", "robot": "robot arm state", "bmode": "ultrasound image"}
ROBOT_MODE_OK = "ok"
#: stops that lift a pressing probe off first: the arm's own state is still trusted (see _stop_or_lift)
LIFT_AFTER = frozenset({"stale_timeout", "stale_camera", "stale_bmode", "liveliness_lost"})
_TABLES = ("stream_kinds", "required_alive", "workspace_min_b_m", "workspace_max_b_m")


class SafetyError(Exception):
    """Base of the supervisor's errors."""


class SafetyConfigError(SafetyError, ValueError):
    """A threshold or stream table the supervisor cannot use, or inputs that do not match it."""


def _default_stream_kinds() -> dict[str, str]:
    return {"camera-left": "camera", "camera-right": "camera", "robot": "robot", "ultrasound": "bmode"}


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the supervisor (units in the names; {b} is the robot base).

    period_s: nominal control period (dt of the first check); max_step_s: longest dt used for the
        acceleration limit.
    force_limit_n: contact force magnitude above which the probe is retracted. The robot driver's own
        reflex acts a little above it, and both lie below the 25 N that must never be reached.
    force_release_n, retract_distance_m: a retract ends once the force is below force_release_n and the
        tip has moved retract_distance_m back along the axis (or, with a late robot state, once it has
        been commanded that far), or after retract_max_s; then stop. Above force_release_n the probe
        counts as pressing (the threshold lies above the noise and the pose-dependent drift of a tared
        joint-torque force estimate).
    retract_speed_mps: retract speed along -a.
    camera_hz, robot_hz, bmode_hz: nominal rates of the streams of each kind.
    stale_camera_periods, stale_robot_periods, stale_bmode_periods: a stream older than this many of
        its nominal periods is stale (the limit in seconds is :meth:`stale_limit_s`).
    stale_recover_s, stale_recover_fraction: a stale stream must stay younger than
        stale_recover_fraction × its threshold for stale_recover_s before its hold ends (hysteresis).
    hold_then_stop_s: a stale stream that does not recover within this long turns the hold into a stop.
    tilt_max_rad: largest normal-relative target angle accepted.
    joint_margin_rad: reaching this distance from a joint limit while moving toward it stops the arm;
        joint_slow_zone_rad: within this distance the whole command is slowed, linearly with the distance
        down to slow_min_fraction of it at the margin (so the arm creeps to the margin, then stops).
        These lie inside the controller's own joint stop margin: they act only when a command that did
        not come from the controller's limiter (or an overshoot) drives a joint on.
    workspace_min_b_m, workspace_max_b_m: (3,) the box in {b} the probe tip must stay in;
        workspace_margin_m, workspace_slow_zone_m: as for joints, in metres from the faces.
    slow_min_fraction: the slowest fraction of the command kept inside a slow zone.
    dq_max_rad_s: (7,) joint speed limit of the supervisor's own hold and retract commands.
    ddq_max_rad_s2: (7,) acceleration limit of hold commands and of resuming after a hold.
    sigma_damping_threshold, damping_max: pseudo-inverse damping of the supervisor's own commands.
    stream_kinds: every stream the supervisor watches and its kind ("camera", "robot", "bmode");
        a stream missing from ``SafetyInputs.stream_age_s`` counts as stale.
    required_alive: drivers whose liveliness token must have appeared before the arm moves.
    """

    period_s: float = 0.001
    max_step_s: float = 0.005
    force_limit_n: float = 20.0
    force_release_n: float = 2.0
    retract_speed_mps: float = 0.04
    retract_distance_m: float = 0.02
    retract_max_s: float = 3.0
    camera_hz: float = 30.0
    robot_hz: float = 1000.0
    bmode_hz: float = 25.0
    stale_camera_periods: float = 9.0
    stale_robot_periods: float = 50.0
    stale_bmode_periods: float = 12.5
    stale_recover_s: float = 0.3
    stale_recover_fraction: float = 0.5
    hold_then_stop_s: float = 2.0
    tilt_max_rad: float = math.radians(60.0)
    joint_margin_rad: float = 0.01
    joint_slow_zone_rad: float = 0.04
    workspace_min_b_m: tuple[float, float, float] = (0.15, -0.6, 0.0)
    workspace_max_b_m: tuple[float, float, float] = (0.85, 0.6, 0.9)
    workspace_margin_m: float = 0.005
    workspace_slow_zone_m: float = 0.03
    slow_min_fraction: float = 0.1
    dq_max_rad_s: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.5, 1.5, 1.5)
    ddq_max_rad_s2: tuple[float, ...] = (5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0)
    sigma_damping_threshold: float = 0.04
    damping_max: float = 0.04
    stream_kinds: dict[str, str] = field(default_factory=_default_stream_kinds)
    required_alive: tuple[str, ...] = ("camera-left", "camera-right", "robot", "ultrasound")

    def __post_init__(self) -> None:
        bad = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in _TABLES:
                continue
            values = v if isinstance(v, tuple) else (v,)
            if not all(isinstance(x, int | float) and math.isfinite(x) and x > 0 for x in values):
                bad[f.name] = v
        if bad:
            raise SafetyConfigError(f"safety config values must be finite and > 0: {bad}")
        for name in ("dq_max_rad_s", "ddq_max_rad_s2"):
            if len(getattr(self, name)) != 7:
                raise SafetyConfigError(f"{name} needs 7 values (one per joint), got {getattr(self, name)}")
        lo, hi = np.asarray(self.workspace_min_b_m, float), np.asarray(self.workspace_max_b_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi - lo > 2 * self.workspace_slow_zone_m):
            raise SafetyConfigError(
                f"workspace box min {self.workspace_min_b_m} / max {self.workspace_max_b_m} must be 3-vectors "
                f"with max - min > 2 × workspace_slow_zone_m ({self.workspace_slow_zone_m})"
            )
        if not self.joint_margin_rad < self.joint_slow_zone_rad:
            raise SafetyConfigError(
                f"joint_margin_rad {self.joint_margin_rad} must be < joint_slow_zone_rad {self.joint_slow_zone_rad}"
            )
        if not self.workspace_margin_m < self.workspace_slow_zone_m:
            raise SafetyConfigError(
                f"workspace_margin_m {self.workspace_margin_m} must be < workspace_slow_zone_m "
                f"{self.workspace_slow_zone_m}"
            )
        if not self.stale_recover_fraction <= 1.0:
            raise SafetyConfigError(f"stale_recover_fraction {self.stale_recover_fraction} must be <= 1")
        if not self.force_release_n < self.force_limit_n:
            raise SafetyConfigError(
                f"force_release_n {self.force_release_n} must be < force_limit_n {self.force_limit_n}"
            )
        wrong = {k: v for k, v in self.stream_kinds.items() if v not in STREAM_KINDS}
        if wrong:
            raise SafetyConfigError(f"stream kinds {wrong} are not among {list(STREAM_KINDS)}")

    def nominal_hz(self, kind: str) -> float:
        """The nominal rate (Hz) of a stream kind."""
        return {"camera": self.camera_hz, "robot": self.robot_hz, "bmode": self.bmode_hz}[kind]

    def stale_periods(self, kind: str) -> float:
        """The staleness threshold of a stream kind in its nominal periods."""
        return {
            "camera": self.stale_camera_periods,
            "robot": self.stale_robot_periods,
            "bmode": self.stale_bmode_periods,
        }[kind]

    def stale_limit_s(self, kind: str) -> float:
        """The staleness threshold (s) of a stream kind."""
        return self.stale_periods(kind) / self.nominal_hz(kind)


@dataclass(frozen=True)
class SafetyReason:
    """One active safety condition.

    code: machine name (e.g. "force_limit", "stale_camera", "estop"); action: "slow" | "hold" |
    "refuse" | "retract" | "stop"; text: what happened and what the arm does, for the clinician.
    """

    code: str
    action: str
    text: str

    def as_dict(self) -> dict[str, str]:
        """{"code", "action", "text"} as carried by ``ControlStatus.safety``."""
        return {"code": self.code, "action": self.action, "text": self.text}


UNTARED_FORCE_BIAS_N = 3.0  # an untared FR3 force reading may be off by this much at rest (N)


@dataclass(eq=False)
class SafetyInputs:
    """What the supervisor looks at in one step.

    t: time of the step, s (strictly increasing). force_n: magnitude of the force the probe exerts on
        the body, N (|wrench_p[:3]|). q: (7,) joint positions, rad. T_b_p: (4, 4) measured probe pose.
    tilt_target_rad: the normal-relative tilt the operator commanded, rad (nan when none); checked
        against tilt_max_rad together with the control target's own angle.
    stream_age_s: {stream name: seconds since its newest valid message} for the streams of
        ``SafetyConfig.stream_kinds``. alive: {driver name: liveliness token present}.
    estop: an e-stop is pressed on an authorised console. values_finite: the shell found every number
        it decoded this step finite. robot_mode: the robot driver's ``RobotState.mode`` ("ok" unless it
        reacts by itself or is in error). force_uncertainty_n: how far the force reading may be off, N
        (before a tare an FR3's reading carries its rest offset, up to UNTARED_FORCE_BIAS_N).
    """

    t: float
    force_n: float
    q: np.ndarray
    T_b_p: np.ndarray
    tilt_target_rad: float = math.nan
    stream_age_s: dict[str, float] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)
    estop: bool = False
    values_finite: bool = True
    robot_mode: str = ROBOT_MODE_OK
    force_uncertainty_n: float = 0.0


@dataclass(frozen=True, eq=False)
class SafetyDecision:
    """The supervisor's verdict for one step.

    dq: (7,) the joint velocity to send, rad/s. action: "none" | "hold" | "stop" | "retract" (the
    strongest reaction in force; "none" may still be slowed, see reasons). reasons: every active
    condition, one per code. latched: a stop is latched until ``SafetySupervisor.reset``.
    """

    dq: np.ndarray
    action: str
    reasons: list[SafetyReason]
    latched: bool


@dataclass
class _Retract:
    """A retract in progress along -a0_b (3,) from tip p0_b (3,), started at t0_s.

    code: "force_limit" (over-force: ends in a latched stop) or "pressing" (lifting a probe that presses
    while nothing regulates it). f0_n: the force when it began; peak_n: the largest since. dq: the
    newest retract command (7,) rad/s, repeated while the robot state is late. moved_m: distance along
    -a0 measured at the newest fresh state, at time fresh_s.
    """

    code: str
    t0_s: float
    p0_b: np.ndarray
    a0_b: np.ndarray
    f0_n: float
    peak_n: float
    dq: np.ndarray
    moved_m: float = 0.0
    fresh_s: float = 0.0


def target_angle_rad(target: ControlTarget) -> float:
    """The normal-relative angle (rad, ≥ 0) between -n_s and the target's a_des.

    R_n_a targets: the rotation angle of R_n_a; direct targets: acos(cos tilt · cos inplane).
    """
    if target.R_n_a is not None:
        return rotation_angle(np.asarray(target.R_n_a, dtype=np.float64))
    c = math.cos(target.tilt_rad) * math.cos(target.inplane_rad)
    return math.acos(min(1.0, max(-1.0, c)))


class SafetySupervisor:
    """Runs :meth:`check` once per control step, after ``Controller.step`` and before sending."""

    def __init__(self, cfg: SafetyConfig, model: RobotModel) -> None:
        self.cfg = cfg
        self.model = model
        self._ddq = np.asarray(cfg.ddq_max_rad_s2, dtype=np.float64)
        self._dq_max = np.asarray(cfg.dq_max_rad_s, dtype=np.float64)
        self._ws_lo = np.asarray(cfg.workspace_min_b_m, dtype=np.float64)
        self._ws_hi = np.asarray(cfg.workspace_max_b_m, dtype=np.float64)
        # inside these, no joint or workspace limit is within its slow zone
        self._q_clear_lo = model.q_min + cfg.joint_slow_zone_rad
        self._q_clear_hi = model.q_max - cfg.joint_slow_zone_rad
        self._p_clear = [
            (lo + cfg.workspace_slow_zone_m, hi - cfg.workspace_slow_zone_m)
            for lo, hi in zip(self._ws_lo.tolist(), self._ws_hi.tolist(), strict=True)
        ]
        self._streams = [(n, k, cfg.stale_limit_s(k)) for n, k in cfg.stream_kinds.items()]
        self._stream_names = frozenset(cfg.stream_kinds)
        self._robot_streams = [n for n, k in cfg.stream_kinds.items() if k == "robot"]
        self.mapper = TwistMapper(
            q_min=model.q_min,
            q_max=model.q_max,
            dq_max=self._dq_max,
            ddq_brake=self._ddq,
            stop_margin=cfg.joint_margin_rad,
            slow_zone=cfg.joint_slow_zone_rad,
            sigma_threshold=cfg.sigma_damping_threshold,
            damping_max=cfg.damping_max,
        )
        self.reset()

    def reset(self) -> None:
        """Clear a latched stop, a retract in progress and the stale-stream timers; the next command
        starts from rest.

        A cause that persists (an e-stop still pressed, a driver still gone, a probe still pressing)
        reacts again at the next check.
        """
        self._t_prev: float | None = None
        self._dq_out = np.zeros(7)
        self._latched: dict[str, SafetyReason] = {}
        self._stale_since: float | None = None
        self._stale: dict[str, float | None] = {}  # stale stream -> since when it is fresh again
        self._retract: _Retract | None = None

    @property
    def latched(self) -> bool:
        """A stop is latched (until :meth:`reset`)."""
        return bool(self._latched)

    def check_target(self, target: ControlTarget, tilt_target_rad: float = math.nan) -> SafetyReason | None:
        """A "refuse" reason when the target's normal-relative angle (track mode) or ``tilt_target_rad``
        exceeds tilt_max_rad; None when acceptable. The workflow calls this before accepting a command."""
        angle = target_angle_rad(target) if target.mode == "track" else 0.0
        if math.isfinite(tilt_target_rad):
            angle = max(angle, abs(tilt_target_rad))
        if angle <= self.cfg.tilt_max_rad:
            return None
        return SafetyReason(
            "tilt_limit",
            "refuse",
            f"The requested probe angle of {math.degrees(angle):.1f}° from the surface normal is beyond the "
            f"allowed {math.degrees(self.cfg.tilt_max_rad):.0f}°: request refused, the probe holds its angle.",
        )

    # ------------------------------------------------------------------------------------------------
    def _dt(self, t: float) -> float:
        if not math.isfinite(t):
            raise SafetyError(f"safety check time t must be finite, got {t}")
        if self._t_prev is None:
            dt = self.cfg.period_s
        else:
            dt = t - self._t_prev
            if not dt > 0.0:
                raise SafetyError(f"safety check time must increase: t={t} s after t={self._t_prev} s")
        self._t_prev = t
        return min(dt, self.cfg.max_step_s)

    def _decision(
        self, dq: np.ndarray, action: str, reasons: list[SafetyReason], latched: bool
    ) -> SafetyDecision:
        """A decision with one reason per code (latched ones first, the newest text of each code)."""
        merged: dict[str, SafetyReason] = dict(self._latched)
        for r in reasons:
            merged[r.code] = r
        return SafetyDecision(dq, action, list(merged.values()), latched)

    def _stop(self, reasons: list[SafetyReason]) -> SafetyDecision:
        for r in reasons:
            if r.action in ("stop", "retract"):
                self._latched[r.code] = r
        self._retract = None
        self._dq_out = np.zeros(7)
        return self._decision(np.zeros(7), "stop", reasons, True)

    def check(self, inputs: SafetyInputs, proposed: ControlOutput, target: ControlTarget) -> SafetyDecision:
        """Decide the joint velocity (7,) rad/s to send this step; see the module docstring for the rules."""
        t = float(inputs.t)
        dt = self._dt(t)
        unknown = inputs.stream_age_s.keys() - self._stream_names
        if unknown:
            raise SafetyConfigError(
                f"streams {sorted(unknown)} are not in SafetyConfig.stream_kinds {sorted(self.cfg.stream_kinds)}"
            )
        reasons = self._latching_faults(inputs, proposed)
        q = np.asarray(inputs.q, dtype=np.float64)
        T_b_p = np.asarray(inputs.T_b_p, dtype=np.float64)
        force = float(inputs.force_n)

        if self._retract is None and force > self.cfg.force_limit_n and not reasons:
            self._retract = self._new_retract("force_limit", t, q, T_b_p, force)
        if self._retract is None and self._should_lift(inputs, target, reasons):
            self._retract = self._new_retract("pressing", t, q, T_b_p, force)
        if self._retract is not None and not any(r.code == "estop" for r in reasons):
            return self._retracting(self._retract, t, q, T_b_p, force, inputs, reasons)
        if reasons or self._latched:
            return self._stop_or_lift(reasons, t, q, T_b_p, force, inputs, target)
        waiting = self._not_connected(inputs)
        if waiting is not None:
            self._dq_out = np.zeros(7)
            return self._decision(np.zeros(7), "stop", [waiting], False)

        stale, robot_fresh = self._stale_streams(t, inputs, target, reasons)
        if stale and self._stale_since is not None and t - self._stale_since >= self.cfg.hold_then_stop_s:
            names = ", ".join(f"{_WHAT[k]} ({n})" for n, k in stale)
            reasons.append(
                SafetyReason(
                    "stale_timeout",
                    "stop",
                    f"The {names} did not recover within {self.cfg.hold_then_stop_s:.1f} s: the arm is stopped.",
                )
            )
            return self._stop_or_lift(reasons, t, q, T_b_p, force, inputs, target)
        refuse = self.check_target(target, inputs.tilt_target_rad)
        if refuse is not None:
            reasons.append(refuse)

        _, J = self.model.kinematics(q)  # the controller's pass at this q (no recomputation)
        if stale or refuse is not None:
            action = "hold"
            v_f = float(proposed.v_force_mps) if robot_fresh else 0.0
            a_now = T_b_p[:3, 2]
            twist = np.concatenate([v_f * a_now, np.zeros(3)]) if target.mode != "stop" else np.zeros(6)
            dq = self.mapper.solve(q, J, twist).dq
        else:
            action = "none"
            dq = np.asarray(proposed.dq, dtype=np.float64)
        dq, stop_now = self._limits(q, T_b_p, J, dq, reasons)
        if stop_now:
            return self._stop(reasons)
        dq, _ = rate_limit(dq, self._dq_out, self._ddq, dt)
        self._dq_out = dq
        return self._decision(dq, action, reasons, False)

    # ------------------------------------------------------------------------------------------------
    # the checks

    def _latching_faults(self, inputs: SafetyInputs, proposed: ControlOutput) -> list[SafetyReason]:
        """E-stop, non-finite values, lost drivers and the robot driver's own reactions."""
        reasons: list[SafetyReason] = []
        if inputs.estop:
            reasons.append(
                SafetyReason(
                    "estop", "stop", "Emergency stop pressed: the arm is stopped. Release it and reset."
                )
            )
        bad = self._nonfinite(inputs, proposed)
        if bad:
            reasons.append(
                SafetyReason(
                    "non_finite",
                    "stop",
                    f"An invalid measurement or command ({', '.join(bad)}) was seen: the arm is stopped.",
                )
            )
        lost = sorted(n for n, ok in inputs.alive.items() if not ok)
        if lost:
            reasons.append(
                SafetyReason(
                    "liveliness_lost",
                    "stop",
                    f"Lost connection to {', '.join(lost)}: the arm is stopped until the device is back and reset.",
                )
            )
        if inputs.robot_mode != ROBOT_MODE_OK:
            reasons.append(
                SafetyReason(
                    "robot_reaction",
                    "stop",
                    f"The robot driver reports '{inputs.robot_mode}': the backend stops commanding the arm "
                    "until reset.",
                )
            )
        return reasons

    def _not_connected(self, inputs: SafetyInputs) -> SafetyReason | None:
        """A stop (not latched: nothing was lost) while a required driver has never been seen."""
        missing = [n for n in self.cfg.required_alive if n not in inputs.alive]
        if not missing:
            return None
        return SafetyReason(
            "not_connected",
            "stop",
            f"Waiting for {', '.join(missing)} to connect: the arm does not move until every required device is up.",
        )

    def _robot_fresh(self, inputs: SafetyInputs) -> bool:
        limit = self.cfg.stale_limit_s("robot")
        return all(float(inputs.stream_age_s.get(n, math.inf)) <= limit for n in self._robot_streams)

    def _should_lift(self, inputs: SafetyInputs, target: ControlTarget, reasons: list[SafetyReason]) -> bool:
        """The probe presses while nothing regulates the force and nothing has stopped the arm (idle,
        or just reset): lift it off. After a stop the arm stays still until a reset. A reading that may
        be off (``force_uncertainty_n``: an untared FR3 in the air reads ≈ 2 N) presses only above the
        release threshold plus that: lifting on the offset alone would be a reaction to no fault."""
        limit = self.cfg.force_release_n + inputs.force_uncertainty_n
        if inputs.force_n <= limit or target.mode != "stop":
            return False
        if reasons or self._latched:
            return False
        return self._robot_trusted(inputs)

    def _robot_trusted(self, inputs: SafetyInputs) -> bool:
        """The robot driver is up and its state fresh: a retract can be closed on the measured tip."""
        return all(inputs.alive.get(n, False) for n in self._robot_streams) and self._robot_fresh(inputs)

    def _stop_or_lift(
        self,
        reasons: list[SafetyReason],
        t: float,
        q: np.ndarray,
        T_b_p: np.ndarray,
        force: float,
        inputs: SafetyInputs,
        target: ControlTarget,
    ) -> SafetyDecision:
        """A latched stop for ``reasons``. A new stop whose every cause leaves the arm's own state
        trustworthy (module LIFT_AFTER: a stream that did not recover, a driver other than the robot
        gone) while the probe presses in a contact task (target "track" or "hold") is first a lift-off:
        the bounded retract along -a, ending in the stop. An e-stop, a non-finite value, the robot's own
        reaction, a stop already latched or a stop outside a contact task (an approach still in the air
        reads an untared force) never moves the arm; a probe that still presses is then shown as a reason
        of its own."""
        lift = (
            not self._latched
            and target.mode in ("track", "hold")
            and bool(reasons)
            and all(r.code in LIFT_AFTER for r in reasons)
            and force > self.cfg.force_release_n
            and self._robot_trusted(inputs)
        )
        if lift:
            for r in reasons:
                if r.action == "stop":
                    self._latched[r.code] = r
            self._retract = self._new_retract("pressing", t, q, T_b_p, force)
            return self._retracting(self._retract, t, q, T_b_p, force, inputs, reasons)
        if force > self.cfg.force_release_n:
            reasons.append(self._pressing_reason(force, inputs))
        return self._stop(reasons)

    def _pressing_reason(self, force: float, inputs: SafetyInputs) -> SafetyReason:
        held = "the e-stop holds the arm" if inputs.estop else "the arm is stopped"
        return SafetyReason(
            "pressing",
            "stop",
            f"The probe still presses {force:.1f} N on the patient and {held}: it cannot be lifted now.",
        )

    def _stale_streams(
        self, t: float, inputs: SafetyInputs, target: ControlTarget, reasons: list[SafetyReason]
    ) -> tuple[list[tuple[str, str]], bool]:
        """The stale streams (name, kind) with a hold reason each, and whether the robot stream is fresh.

        Hysteresis: a stream that went stale stays stale until its age has stayed below
        stale_recover_fraction of its threshold for stale_recover_s."""
        if target.mode == "stop":
            self._stale.clear()
            self._stale_since = None
            return [], True
        ages = inputs.stream_age_s
        stale: list[tuple[str, str]] = []
        for name, kind, limit in self._streams:
            if target.mode == "retract" and kind != "robot":
                continue
            age = float(ages.get(name, math.inf))
            if age > limit:
                self._stale[name] = None
            elif name in self._stale:
                if age > self.cfg.stale_recover_fraction * limit:
                    self._stale[name] = None
                else:
                    since = self._stale[name]
                    if since is None:
                        self._stale[name] = since = t
                    if t - since >= self.cfg.stale_recover_s:
                        del self._stale[name]
            if name not in self._stale:
                continue
            stale.append((name, kind))
            if self._stale_since is None:
                self._stale_since = t
            left = self.cfg.hold_then_stop_s - (t - self._stale_since)
            since_text = (
                f"has not updated for {age:.2f} s"
                if age > limit
                else f"is back but not yet steady for {self.cfg.stale_recover_s:.1f} s"
            )
            if not math.isfinite(age):
                since_text = "has not been received"
            reasons.append(
                SafetyReason(
                    f"stale_{kind}",
                    "hold",
                    f"The {_WHAT[kind]} ({name}) {since_text}: holding the probe; the arm "
                    f"stops in {max(0.0, left):.1f} s unless it recovers.",
                )
            )
        if not stale:
            self._stale_since = None
        return stale, all(kind != "robot" for _, kind in stale)

    def _nonfinite(self, inputs: SafetyInputs, proposed: ControlOutput) -> list[str]:
        q = np.asarray(inputs.q, dtype=np.float64)
        T = np.asarray(inputs.T_b_p, dtype=np.float64)
        dq = np.asarray(proposed.dq, dtype=np.float64)
        if q.shape != (7,) or T.shape != (4, 4) or dq.shape != (7,):
            raise SafetyConfigError(
                f"q must be (7,), T_b_p (4, 4) and proposed dq (7,), got {q.shape}, {T.shape}, {dq.shape}"
            )
        bad = []
        if not inputs.values_finite:
            bad.append("decoded data")
        if not math.isfinite(inputs.force_n):
            bad.append("contact force")
        if not all_finite(q):
            bad.append("joint positions")
        if not all_finite(T):
            bad.append("probe pose")
        if not all_finite(dq):
            bad.append("joint velocity command")
        if not all_finite(np.asarray(proposed.twist_b, dtype=np.float64)):
            bad.append("tip velocity command")
        if not math.isfinite(proposed.v_force_mps):
            bad.append("force regulation")
        return bad

    # ------------------------------------------------------------------------------------------------
    # the retract

    def _new_retract(self, code: str, t: float, q: np.ndarray, T_b_p: np.ndarray, force: float) -> _Retract:
        return _Retract(
            code=code,
            t0_s=t,
            p0_b=T_b_p[:3, 3].copy(),
            a0_b=T_b_p[:3, 2].copy(),
            f0_n=force,
            peak_n=force,
            dq=np.zeros(7),
            fresh_s=t,
        )

    def _retracting(
        self,
        r: _Retract,
        t: float,
        q: np.ndarray,
        T_b_p: np.ndarray,
        force: float,
        inputs: SafetyInputs,
        reasons: list[SafetyReason],
    ) -> SafetyDecision:
        """One step of a retract: closed loop on a fresh state, open loop on the newest command when late."""
        cfg = self.cfg
        fresh = self._robot_fresh(inputs)
        if fresh:
            r.peak_n = max(r.peak_n, force)
            r.moved_m = float((r.p0_b - T_b_p[:3, 3]) @ r.a0_b)
            r.fresh_s = t
            moved = r.moved_m
        else:
            moved = r.moved_m + cfg.retract_speed_mps * (t - r.fresh_s)
        reasons.append(self._retract_reason(r, fresh))
        elapsed = t - r.t0_s
        released = force < cfg.force_release_n or r.code == "pressing"  # an over-force lift goes on until
        if moved >= cfg.retract_distance_m and (not fresh or released):  # the force is gone (deep tissue)
            return self._end_retract(r, moved, fresh, force, reasons)
        if elapsed >= cfg.retract_max_s:
            return self._end_retract(r, moved, fresh, force, reasons)
        if fresh:
            _, J = self.model.kinematics(q)
            twist = np.concatenate([-cfg.retract_speed_mps * r.a0_b, np.zeros(3)])
            dq = self.mapper.solve(q, J, twist).dq
            dq, stop_now = self._limits(q, T_b_p, J, dq, reasons)
            if stop_now:
                return self._stop(reasons)
            r.dq = dq
        self._dq_out = r.dq
        return self._decision(r.dq, "retract", reasons, r.code == "force_limit" or bool(self._latched))

    def _retract_reason(self, r: _Retract, fresh: bool) -> SafetyReason:
        cfg = self.cfg
        late = "" if fresh else " (the arm state is late: lifting on the last command)"
        if r.code == "force_limit":
            text = (
                f"Contact force reached {r.peak_n:.1f} N, above the {cfg.force_limit_n:.0f} N limit: "
                f"lifting the probe off the patient, then stopping{late}."
            )
        elif self._latched:
            text = f"The arm stops; the probe pressed {r.f0_n:.1f} N on the patient, so it is lifted off first{late}."
        else:
            text = (
                f"The probe pressed {r.f0_n:.1f} N on the patient while no contact task regulates the force: "
                f"lifting it off{late}."
            )
        return SafetyReason(r.code, "retract", text)

    def _end_retract(
        self, r: _Retract, moved: float, fresh: bool, force: float, reasons: list[SafetyReason]
    ) -> SafetyDecision:
        cfg = self.cfg
        self._retract = None
        how = f"{1000 * moved:.0f} mm" if fresh else f"about {1000 * moved:.0f} mm (commanded)"
        if fresh and force >= cfg.force_release_n and force > 0.5 * r.f0_n:
            reasons.append(
                SafetyReason(
                    "force_unexplained",
                    "stop",
                    f"The force reading stayed at {force:.1f} N while the probe lifted {how}: it is not a "
                    "contact force (check the force sensor's offset); the arm is stopped.",
                )
            )
            return self._stop(reasons)
        if r.code == "force_limit":
            reasons.append(
                SafetyReason(
                    "retract_done",
                    "stop",
                    f"The probe was lifted {how} off after excessive force: the arm is stopped. Reset to continue.",
                )
            )
            return self._stop(reasons)
        self._dq_out = np.zeros(7)
        if self._latched:
            return self._stop([])
        return self._decision(np.zeros(7), "none", [], False)

    # ------------------------------------------------------------------------------------------------
    # joint and workspace limits

    def _slow(self, d: np.ndarray, margin: float, zone: float) -> np.ndarray:
        """Speed fraction at distances d from a limit: 1 outside the zone, ≥ slow_min_fraction inside, 0 at the margin."""
        s = np.clip((d - margin) / (zone - margin), self.cfg.slow_min_fraction, 1.0)
        return np.where(d <= margin, 0.0, s)

    def _limits(
        self, q: np.ndarray, T_b_p: np.ndarray, J: np.ndarray, dq: np.ndarray, reasons: list[SafetyReason]
    ) -> tuple[np.ndarray, bool]:
        """Slow dq (whole vector) near joint and workspace limits; report a stop where motion is blocked."""
        cfg = self.cfg
        p = T_b_p[:3, 3]
        if all_set((q > self._q_clear_lo) & (q < self._q_clear_hi)) and all(
            lo < x < hi for x, (lo, hi) in zip(p.tolist(), self._p_clear, strict=True)
        ):
            return dq, False  # far from every limit: nothing to slow or stop
        scale = 1.0
        # joints: distance to the limit each joint moves toward
        toward_up = dq > 1e-9
        toward_dn = dq < -1e-9
        d = np.where(toward_up, self.model.q_max - q, np.where(toward_dn, q - self.model.q_min, np.inf))
        s_j = self._slow(d, cfg.joint_margin_rad, cfg.joint_slow_zone_rad)
        worst = int(np.argmin(s_j))
        if s_j[worst] <= 0.0:
            reasons.append(
                SafetyReason(
                    "joint_limit",
                    "stop",
                    f"Arm joint {worst + 1} reached the end of its travel: the arm is stopped.",
                )
            )
            return np.zeros(7), True
        if s_j[worst] < 1.0:
            scale = float(s_j[worst])
            reasons.append(
                SafetyReason(
                    "joint_limit_near",
                    "slow",
                    f"Arm joint {worst + 1} is close to the end of its travel: slowing down.",
                )
            )
        # workspace box: distance to each face the tip moves toward
        v = J[:3] @ dq
        d_ws = np.where(v > 1e-9, self._ws_hi - p, np.where(v < -1e-9, p - self._ws_lo, np.inf))
        s_w = self._slow(d_ws, cfg.workspace_margin_m, cfg.workspace_slow_zone_m)
        axis = int(np.argmin(s_w))
        if s_w[axis] <= 0.0:
            reasons.append(
                SafetyReason(
                    "workspace_limit",
                    "stop",
                    f"The probe reached the edge of the allowed workspace ({'xyz'[axis]} = {p[axis]:.3f} m): "
                    "the arm is stopped.",
                )
            )
            return np.zeros(7), True
        if s_w[axis] < 1.0:
            scale = min(scale, float(s_w[axis]))
            reasons.append(
                SafetyReason(
                    "workspace_near",
                    "slow",
                    f"The probe is close to the edge of the allowed workspace ({'xyz'[axis]} = {p[axis]:.3f} m): "
                    "slowing down.",
                )
            )
        return dq * scale, False
