"""The simulated twin: patient, FR3 with the probe, two wrist D405s and the scanner, on a simulated clock.

``Twin.step(dt, dq_cmd)`` advances the world; the device read-outs (:meth:`Twin.robot_state`,
:meth:`Twin.camera_frames`, :meth:`Twin.bmode`) return the same messages the real drivers publish,
and :meth:`Twin.truth` what no sensor can see. Nothing here reads the wall clock: the lockstep shell
steps it as fast as the CPU allows, the live process (``drivers.twin.live``) in real time.

Stamps are ``t + stamp_offset_s`` (the live process sets the offset so that stamps are wall time).

What is true and what is reported: the twin moves the true arm (:func:`drivers.twin.robot.true_arm_model`)
with the probe and the cameras where they truly sit (:mod:`drivers.twin.mounting`); contact, cameras,
B-mode and the truth (:mod:`drivers.twin.truth`) use that true pose. The robot state reports what the
FR3 would: its encoders and the pose its own model (the URDF with the calibration file's tool)
computes from them. Each camera renders the world at its own exposure instant and stamps what its
driver would (:mod:`drivers.twin.timing`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from bus.calibration import Calibration, CalibrationError, load_calibration
from bus.d405 import RESOLUTIONS
from bus.messages import BmodeFrame, RgbdFrame, RobotState, Truth
from drivers.twin import geometry as g
from drivers.twin import kernels
from drivers.twin.board import TableBoard
from drivers.twin.body import Patient
from drivers.twin.camera import D405, Housing, SkinTexture
from drivers.twin.contact import NO_CONTACT, ContactModel, ContactState, face_half_length, face_points
from drivers.twin.errors import BmodeUnavailableError, ScenarioError
from drivers.twin.imprint import FaceImprint
from drivers.twin.mounting import true_mounting
from drivers.twin.robot import Fr3Kinematics, JointVelocityServo, true_arm_model
from drivers.twin.scenario import Scenario
from drivers.twin.timing import CameraClock, Exposure
from drivers.twin.truth import skin_truth
from drivers.twin.wrench import WrenchEstimator

CAMERA_IDS = ("left", "right")
HOUSING_GAP_M = 0.004  # the housing cylinder starts this far behind the face centre
CONTACT_REACH_M = 0.05  # beyond this first-order distance above the skin no face point can touch
# anatomy parameters the twin derives from its own geometry (set them through body.* / phantom.*)
DERIVED_ANATOMY_KEYS = (
    "window_xy_m",
    "surface_radius_x_m",
    "surface_radius_y_m",
    "radius_m",
    "block_half_size_m",
    "block_depth_m",
    "s4c_tilt_deg",
)


@dataclass(frozen=True)
class Snapshot:
    """The state the cameras and the scanner need, frozen at one instant (for rendering off-thread).

    t: simulated time (s); T_b_p, T_b_body: (4, 4) the true probe tip and the body frame in {b};
    force_n: true contact force along the probe axis (N); exposures: each camera's exposure relative
    to t, in ``CAMERA_IDS`` order (:class:`drivers.twin.timing.Exposure`); empty: every camera exposes
    and stamps at t.
    """

    t: float
    T_b_p: np.ndarray
    T_b_body: np.ndarray
    force_n: float
    exposures: tuple[Exposure, ...] = ()


class Twin:
    """The simulated world of one scenario.

    Attributes: ``t`` simulated time (s); ``q`` (7,) joint positions (rad, the encoders); ``robot_hz``,
    ``camera_hz``, ``bmode_hz``, ``truth_hz`` the device rates (Hz); ``kinematics`` the true arm with
    the true probe (``T_f_p_true``); ``reported_kinematics`` the FR3's own model (the URDF with the
    calibration file's tool), from which the robot state's pose comes; ``T_p_c_true`` the cameras'
    true mounting in the true {p}; ``clock`` the cameras' exposure clock.

    The probe touches only the skin (inside the body's footprint); the table is seen by the cameras
    but is no contact surface. The arm is stiff kinematics: contact forces show in the wrench, not in
    the motion.
    """

    def __init__(self, scenario: Scenario, *, calibration: Calibration | None = None) -> None:
        sc = scenario
        self.scenario = sc
        self.calibration = cal = calibration if calibration is not None else load_calibration()
        self.robot_hz = sc.rates.robot_hz
        self.camera_hz = sc.rates.camera_hz
        self.bmode_hz = sc.rates.bmode_hz
        self.truth_hz = sc.rates.truth_hz
        self.stamp_offset_s = 0.0
        self.T_f_p_true, self.T_p_c_true = true_mounting(cal, sc.mounting, CAMERA_IDS, sc.seed)
        self.kinematics = Fr3Kinematics(self.T_f_p_true, cal.flange_link, true_arm_model(sc.arm, sc.seed))
        self.reported_kinematics = Fr3Kinematics(cal.T_f_p, cal.flange_link)
        self.servo = JointVelocityServo(sc.robot, self.kinematics, np.array(sc.robot.q_start))
        self.patient = Patient(sc.body, sc.placement, sc.respiration, sc.seed)
        probe = self._probe_geometry(cal)
        face = (probe["footprint_x_m"], probe["footprint_y_m"], sc.probe.face_radius_m, sc.probe.face_samples)
        self.contact = ContactModel(sc.tissue, face_points(*face))
        self.imprint = FaceImprint(
            self.contact.points_p,
            face_half_length(probe["footprint_x_m"], sc.probe.face_radius_m),
            probe["footprint_y_m"],
            sc.probe.face_radius_m,
            sc.tissue.dimple_decay_m,
        )
        self.wrench = WrenchEstimator(sc.wrench, sc.robot, self.reported_kinematics, sc.seed)
        self.clock = CameraClock(sc.timing, sc.rates.camera_hz, CAMERA_IDS, sc.seed)
        self._housing = Housing(
            probe["housing_radius_m"], -HOUSING_GAP_M, -HOUSING_GAP_M - sc.probe.housing_length_m
        )
        self._cameras: dict[str, D405] | None = None
        #: a calibration board on the table, drawn in the colour images (None: none; :meth:`place_board`)
        self.board: TableBoard | None = None
        self._window_xy = sc.phantom.window_xy_m if sc.body.anatomy == "phantom" else (0.0, 0.0)
        self._bmode_sim = None
        self._t_ns = 0
        self._step = 0
        self._seq = {"robot": 0, "truth": 0, "bmode": 0, "left": 0, "right": 0}
        self._T_b_body0 = self.patient.T_b_body(0.0)
        self._T_b_body_now, self._T_b_body_ns = self._T_b_body0, 0  # T_b_body() at _t_ns (cached)
        self._physics_dt_ns = round(sc.robot.physics_dt_s * 1e9)
        self._T_pt_b = self.patient.T_pt_b(0.0)
        self._curvature = 1.0  # the skin's curvature factor now (breathing)
        self._pose_version = 0  # counts the arm's poses (each _update_pose), keys the reported pose
        self._reported = (-1, np.eye(4))  # (pose version, the reported T_b_p at it)
        self._update_pose()
        self.clock.clear(self._t_ns, self._T_b_p)
        self._contact = self._evaluate_contact(None)
        self.wrench.reset(self._contact.wrench_p, self.servo.q)

    @property
    def cameras(self) -> dict[str, D405]:
        """The two simulated D405s by id (built on first use: their noise banks take a moment)."""
        if self._cameras is None:
            sc = self.scenario
            texture = SkinTexture(self.patient.half_extent, sc.cameras.skin_texture, sc.seed)
            mode = RESOLUTIONS[sc.cameras.mode]
            self._cameras = {
                cid: D405(cid, mode, self.T_p_c_true[cid], sc.cameras, self._housing, texture, sc.seed, i)
                for i, cid in enumerate(CAMERA_IDS)
            }
        return self._cameras

    @staticmethod
    def _probe_geometry(cal: Calibration) -> dict[str, float]:
        need = ("footprint_x_m", "footprint_y_m", "housing_radius_m")
        missing = [k for k in need if k not in cal.probe]
        if missing:
            raise CalibrationError(
                f"calibration {cal.source!r}: probe section lacks {missing} (needs {list(need)})"
            )
        out = {k: float(cal.probe[k]) for k in need}
        if not all(0.001 <= v <= 0.2 for v in out.values()):
            raise CalibrationError(
                f"calibration {cal.source!r}: probe sizes {out} m must each be in [0.001, 0.2] m"
            )
        return out

    # ------------------------------------------------------------------------------------------
    # clock and state

    @property
    def t(self) -> float:
        """Simulated time, s."""
        return self._t_ns * 1e-9

    @property
    def q(self) -> np.ndarray:
        """(7,) joint positions, rad (a copy; what the encoders read: the true arm's joint errors are
        in its kinematics)."""
        return self.servo.q

    @property
    def dq(self) -> np.ndarray:
        """(7,) true joint velocities, rad/s (a copy)."""
        return self.servo.dq

    @property
    def T_b_p(self) -> np.ndarray:
        """(4, 4) true probe tip pose in {b} (a copy; the robot state reports the model's pose)."""
        return self._T_b_p.copy()

    def snapshot(self) -> Snapshot:
        """The state the cameras and the scanner render from, frozen now, with each camera's exposure."""
        T_b_body = self._body_pose()
        exposures = (
            self.clock.exposures(self._t_ns, self._T_b_p, T_b_body, self.patient.T_b_body)
            if self.clock.active
            else ()
        )
        return Snapshot(
            self.t, self._T_b_p.copy(), T_b_body.copy(), float(self._contact.wrench_p[2]), exposures
        )

    def T_b_body(self) -> np.ndarray:
        """(4, 4) the body frame in {b} now (moves with respiration; a copy)."""
        return self._body_pose().copy()

    def _body_pose(self) -> np.ndarray:
        """(4, 4) the body frame in {b} now, computed once per instant (not to be modified)."""
        if self.patient.moves and self._T_b_body_ns != self._t_ns:
            self._T_b_body_now = self.patient.T_b_body(self.t)
            self._T_b_body_ns = self._t_ns
        return self._T_b_body_now

    def T_body_p(self) -> np.ndarray:
        """(4, 4) the probe tip in the body frame now."""
        out = np.empty((4, 4))
        kernels.compose(self.patient.T_body_pt, self._T_pt_p, out)
        return out

    def _update_pose(self) -> None:
        self._T_b_p = T_b_p = self.kinematics.T_b_p(self.servo.q)
        self._pose_version += 1
        if self.patient.moves:
            t = self._t_ns * 1e-9
            self._T_pt_b = self.patient.T_pt_b(t)
            self._curvature = self.patient.curvature(t)
        self._T_pt_p = T_pt_p = np.empty((4, 4))
        kernels.compose(self._T_pt_b, T_b_p, T_pt_p)

    def _evaluate_contact(self, dt_s: float | None) -> ContactState:
        curvature = self._curvature
        if not self.patient.may_touch(self._T_pt_p[:3, 3], CONTACT_REACH_M, curvature):
            self.contact.reset()
            return NO_CONTACT
        return self.contact.evaluate(self.patient.shape, self._T_pt_p, dt_s, curvature=curvature)

    def step(self, dt: float, dq_cmd: np.ndarray | None) -> None:
        """Advance the world by ``dt`` s; ``dq_cmd`` (7,) rad/s is a new joint velocity command issued now
        (None: no new command; the last one holds until it is older than the command timeout).

        The step is integrated in physics steps of at most ``robot.physics_dt_s``.
        """
        if not (isinstance(dt, int | float) and math.isfinite(dt) and 0.0 < dt <= 10.0):
            raise ValueError(f"dt must be a number of seconds in (0, 10], got {dt!r}")
        if dq_cmd is not None:
            self.servo.command(dq_cmd, self._t_ns)
        total_ns = round(dt * 1e9)
        n = max(1, math.ceil(total_ns / self._physics_dt_ns - 1e-9))
        start = t0 = self._t_ns
        advance, update_pose, evaluate, filter_wrench = (
            self.servo.advance,
            self._update_pose,
            self._evaluate_contact,
            self.wrench.update,
        )
        record = self.clock.record if self.clock.active else None
        q, dq = self.servo.position_view, self.servo.velocity_view
        for i in range(1, n + 1):
            t1 = start + (total_ns * i) // n
            h = (t1 - t0) * 1e-9
            advance(t0, h)
            self._t_ns = t0 = t1
            update_pose()
            self._contact = contact = evaluate(h)
            filter_wrench(contact.wrench_p, h, q, dq)
            if record is not None:
                record(t1, self._T_b_p)
        self._step += n

    # ------------------------------------------------------------------------------------------
    # device read-outs

    def reported_T_b_p(self) -> np.ndarray:
        """(4, 4) the probe pose the FR3 reports now: its model's forward kinematics of the encoders
        (a copy)."""
        version, T = self._reported
        if version != self._pose_version:
            T = self.reported_kinematics.T_b_p(self.servo.q)
            self._reported = (self._pose_version, T)
        return T.copy()

    def robot_state(self) -> RobotState:
        """The robot state as the FR3 driver publishes it: encoders, the model's pose of them, and the
        wrench estimate (it lags, is noisy and biased)."""
        seq = self._seq["robot"]
        self._seq["robot"] = seq + 1
        return RobotState(
            seq=seq,
            stamp_s=self.t + self.stamp_offset_s,
            q=self.servo.q,
            dq=self.servo.dq,
            T_b_p=self.reported_T_b_p(),
            wrench_p=self.wrench.estimate(self._T_b_p[:3, :3], self._step),
            mode="ok",
        )

    def camera_frames(self, at: Snapshot | None = None) -> list[RgbdFrame]:
        """Both cameras' frames (``left``, ``right``) rendered now, or at snapshot ``at``: each camera
        sees the world at its exposure and carries the stamp its driver writes."""
        snap = at if at is not None else self.snapshot()
        frames = []
        for i, cid in enumerate(CAMERA_IDS):
            if snap.exposures:
                e = snap.exposures[i]
                T_b_p, T_b_body = snap.T_b_p @ e.T_p_pe, snap.T_b_body @ e.T_body_bodye
                t_exposure, stamp = snap.t + e.exposure_dt_s, snap.t + e.stamp_dt_s
            else:
                T_b_p, T_b_body, t_exposure, stamp = snap.T_b_p, snap.T_b_body, snap.t, snap.t
            curvature = self.patient.curvature(t_exposure)
            scene = self.patient.scene(T_b_body, curvature)
            T_body_p = g.inv(T_b_body) @ T_b_p
            skin = self.imprint.at(self.patient, self.patient.T_pt_body @ T_body_p, curvature)
            seq = self._seq[cid]
            self._seq[cid] = seq + 1
            board = None if self.board is None else (self.board, g.inv(T_b_p) @ self.board.T_b_bd)
            frames.append(
                self.cameras[cid].render(seq, stamp + self.stamp_offset_s, T_body_p, scene, skin, board)
            )
        return frames

    def bmode_simulator(self):
        """The B-mode simulator of this scenario (built on first use).

        Raises :class:`BmodeUnavailableError` when ``drivers.twin.ultrasound`` cannot be imported.
        """
        if self._bmode_sim is None:
            try:
                from drivers.twin.anatomy import make_anatomy
                from drivers.twin.ultrasound import BmodeSimulator
            except ImportError as exc:
                raise BmodeUnavailableError(
                    f"the B-mode simulator (drivers.twin.ultrasound) is not available: {exc}; "
                    "the cameras, the robot and the truth work without it"
                ) from exc
            sc = self.scenario
            config = dict(sc.ultrasound)
            if "radius_of_curvature_m" in config:
                raise ScenarioError(
                    "ultrasound.radius_of_curvature_m is set by probe.face_radius_m; set that instead"
                )
            config["radius_of_curvature_m"] = sc.probe.face_radius_m
            anatomy = make_anatomy(sc.body.anatomy, self.anatomy_params())
            self._bmode_sim = BmodeSimulator(
                anatomy, config, seed=int(np.random.SeedSequence([sc.seed, 600]).generate_state(1)[0])
            )
        return self._bmode_sim

    def anatomy_params(self) -> dict:
        """The parameters the anatomy model gets: the scenario's ``anatomy.*`` keys plus the window, the
        skin shape and (phantom) the S4C tilt, all derived from the twin's own geometry."""
        sc = self.scenario
        params = dict(sc.anatomy)
        clash = sorted(set(params) & set(DERIVED_ANATOMY_KEYS))
        if clash:
            raise ScenarioError(
                f"anatomy.{clash[0]} is derived from the scene geometry; set body.* or phantom.* instead"
            )
        params["window_xy_m"] = list(self._window_xy)
        name = sc.body.anatomy
        if name == "abdomen":
            rx, ry = self.skin_radii_m()
            params["surface_radius_x_m"], params["surface_radius_y_m"] = float(rx), float(ry)
        elif name == "forearm":
            params["radius_m"] = sc.body.radius_m
        elif name == "phantom":
            params["s4c_tilt_deg"] = sc.phantom.s4c_tilt_deg
            params["block_half_size_m"] = min(sc.body.half_extent_m)
            params["block_depth_m"] = sc.body.table_depth_m
        return params

    def skin_radii_m(self) -> tuple[float, float]:
        """Radii of curvature (m) of the skin at the body origin along body x and y (inf: flat)."""
        skin = self.patient.skin_body
        bz = float(np.linalg.norm(skin.b))
        ax, ay = skin.A[0, 0], skin.A[1, 1]
        return (bz / (2 * ax) if ax > 0 else math.inf, bz / (2 * ay) if ay > 0 else math.inf)

    def bmode(self, at: Snapshot | None = None) -> BmodeFrame:
        """A B-mode frame sliced now (or at snapshot ``at``) with the true contact force.

        Raises :class:`BmodeUnavailableError` when the B-mode simulator module is absent.
        """
        sim = self.bmode_simulator()
        snap = at if at is not None else self.snapshot()
        T_body_p = g.inv(snap.T_b_body) @ snap.T_b_p
        frame = sim.render(T_body_p, max(snap.force_n, 0.0), snap.t)
        seq = self._seq["bmode"]
        self._seq["bmode"] = seq + 1
        return dataclasses.replace(frame, seq=seq, stamp_s=snap.t + self.stamp_offset_s)

    def truth(self) -> Truth:
        """Ground truth now (:mod:`drivers.twin.truth`): the outward normal and the point of the
        undeformed skin nearest the true tip, the true probe's tilt (about probe x) and in-plane angle
        relative to that normal, the true contact force."""
        out = skin_truth(self.patient, self._curvature, self._T_pt_p, self._body_pose(), self._T_b_p[:3, :3])
        seq = self._seq["truth"]
        self._seq["truth"] = seq + 1
        contact = self._contact
        return Truth(
            seq=seq,
            stamp_s=self.t + self.stamp_offset_s,
            normal_b=out[0:3],
            contact_b=out[3:6],
            tilt_rad=float(out[6]),
            inplane_rad=float(out[7]),
            force_n=float(contact.wrench_p[2]),
            in_contact=contact.in_contact,
            scene=self.scenario.name,
        )

    def contact_state(self) -> ContactState:
        """The true contact now (wrench the probe exerts in {p}, normal force, indentation)."""
        return self._contact

    # ------------------------------------------------------------------------------------------
    # setting up

    def target_b(self) -> np.ndarray:
        """(3,) the scenario's target point on the skin (the anatomy's window) in {b}, now."""
        wx, wy = self._window_xy
        skin = self.patient.skin_body_at(self._curvature)
        down = skin.ray_entry(np.array([wx, wy, 0.5]), np.array([[0.0], [0.0], [-1.0]]))
        p_body = np.array([wx, wy, 0.5 - float(down[0])])
        T_b_body = self.T_b_body()
        return T_b_body[:3, :3] @ p_body + T_b_body[:3, 3]

    def probe_pose_for(
        self, point_on_skin_b: np.ndarray | None = None, tilt_rad: float = 0.0, standoff_m: float = 0.01
    ) -> np.ndarray:
        """(4, 4) the probe pose in {b} that :meth:`place_probe` aims for (see there)."""
        p = self.target_b() if point_on_skin_b is None else np.asarray(point_on_skin_b, dtype=float)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(
                f"point_on_skin_b must be a finite (3,) point in metres, got {point_on_skin_b!r}"
            )
        T_b_body = self.T_b_body()
        p_body = g.inv(T_b_body) @ np.append(p, 1.0)
        X, N, _ = self.patient.skin_body_at(self._curvature).foot(p_body[None, :3], iterations=6)
        if not self.patient.inside_footprint(X)[0]:
            raise ValueError(
                f"point {np.round(p, 4).tolist()} m is not over the body (footprint ±{list(self.patient.half_extent)} m)"
            )
        R = T_b_body[:3, :3]
        n_b = R @ N[0]
        x_hint = R @ np.asarray(self.scenario.probe.x_axis_body, dtype=float)
        R0 = g.frame_from_z_x(-n_b, x_hint)
        point_b = R @ X[0] + T_b_body[:3, 3]
        return g.transform(R0 @ g.rot_x(tilt_rad), point_b + standoff_m * n_b)

    def place_probe(
        self, point_on_skin_b: np.ndarray | None = None, tilt_rad: float = 0.0, standoff_m: float = 0.01
    ) -> None:
        """Move the arm (instantly, at rest) so that the probe is normal to the skin above a point.

        point_on_skin_b: (3,) a point in {b} (projected onto the skin); None: the scenario's target.
        tilt_rad: probe tilt about its x axis relative to the normal (the truth's tilt). The probe's x
        axis follows ``probe.x_axis_body``. standoff_m: tip height above the skin along the normal
        (0 touches, negative presses in). Raises :class:`IKError` when the FR3 cannot reach the pose.
        """
        if not (math.isfinite(tilt_rad) and abs(tilt_rad) < math.radians(80)):
            raise ValueError(f"tilt_rad must be finite and within ±80 deg, got {tilt_rad!r}")
        if not (math.isfinite(standoff_m) and -0.05 <= standoff_m <= 0.3):
            raise ValueError(f"standoff_m must be in [-0.05, 0.3] m, got {standoff_m!r}")
        T = self.probe_pose_for(point_on_skin_b, tilt_rad, standoff_m)
        q_rest = np.array(self.scenario.robot.q_start)
        q = self.kinematics.solve_ik(T, [self.servo.q, q_rest], q_rest=q_rest)
        self.servo.reset(q)
        self._settle(unload=True)
        self.clock.clear(self._t_ns, self._T_b_p)

    def place_board(self, board: TableBoard | None) -> None:
        """Lay a calibration board on the table (its pose is its own ``T_b_bd``), or take it away
        (None). The cameras draw it from the next frame on (in :meth:`camera_frames`; the render worker
        process draws no board)."""
        self.board = board

    def set_joint_positions(self, q: np.ndarray) -> None:
        """Put the arm at joint positions ``q`` (7,) rad, at rest (within the FR3 limits); the cameras'
        history keeps the earlier pose (a process following the arm calls this for each state)."""
        self.servo.reset(q)
        self._settle(unload=True)

    def push(self) -> None:
        """Start the scenario's push now: the patient rises toward the probe (``push.*``; a fault the
        benchmarks inject, never part of a scene)."""
        self.patient.start_push(self.t, self.scenario.push)

    def set_time(self, t_s: float) -> None:
        """Jump the simulated clock to ``t_s`` (s, >= 0) with the arm at rest where it is (pending
        commands are dropped). The live process puts the clock on a shared epoch with it."""
        if not (math.isfinite(t_s) and 0.0 <= t_s < 9e9):
            raise ValueError(f"t_s must be a time in [0, 9e9) s, got {t_s!r}")
        self._t_ns = round(t_s * 1e9)
        self.servo.reset(self.servo.q)
        self._settle(unload=False)

    def skip(self, dt: float) -> None:
        """Move the clock forward by ``dt`` s without integrating the arm (it keeps its joint positions).

        The live process uses it when it falls behind real time, instead of racing to catch up."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be a finite number of seconds >= 0, got {dt!r}")
        self._t_ns += round(dt * 1e9)
        self._update_pose()
        if self.clock.active:
            self.clock.record(self._t_ns, self._T_b_p)
        self.contact.reset()
        self._contact = self._evaluate_contact(None)

    def _settle(self, *, unload: bool) -> None:
        """After the arm was put somewhere at rest: pose, contact (``unload``: a fresh indentation,
        the tissue's relaxation forgotten), the wrench filter, the cameras' history."""
        self._update_pose()
        if self.clock.active:
            self.clock.record(self._t_ns, self._T_b_p)
        self.contact.reset()
        if unload:
            self.contact.unload()
        self._contact = self._evaluate_contact(None)
        self.wrench.reset(self._contact.wrench_p, self.servo.q)
