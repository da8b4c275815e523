"""Scenarios: every parameter of the simulated world, as a frozen dataclass tree read from TOML.

A scenario file (``static/scenarios/<name>.toml``) sets any subset of the keys below; the rest keep
their defaults. ``base = "<name>"`` at the top of a file starts from another scenario. A scenario
describes the scene (shape, tissue, respiration); an error profile (``static/profiles/<name>.toml``,
:mod:`drivers.twin.profiles`) is laid over it and sets the error models. Overrides
(``["respiration.rate_bpm=15", "seed=3"]`` or ``{"respiration.rate_bpm": 15}``) are applied last; a
value is read as TOML (``body.shape=plane`` or ``cameras.mode=424x240`` may stay unquoted because those
keys are strings). Unknown keys and values of the wrong type or range are refused with a
:class:`ScenarioError` that lists the valid keys or the allowed range.

The dataclass defaults are the ``ideal`` profile's values (the twin before error profiles).

Frames (see the design notes, section 3): ``{b}`` robot base; ``{pt}`` the patient (table) frame, z up
out of the table, x lateral, y along the body; ``{body}`` the frame at the scenario's target point on
the skin, z along the outward surface normal there, x along patient x projected onto the tangent plane.
The B-mode simulator slices its anatomy in ``{body}``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.d405 import RESOLUTIONS
from drivers.twin.errors import ScenarioError
from drivers.twin.profiles import DEFAULT_PROFILE, PROFILES, read_profile

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "static" / "scenarios"
SHAPES = ("plane", "cylinder", "ellipsoid")
ANATOMIES = ("flat", "abdomen", "forearm", "phantom")
FREE_SECTIONS = ("ultrasound", "anatomy")  # passed on to the B-mode simulator and the anatomy model


def _require(ok: bool, key: str, value: Any, what: str) -> None:
    if not ok:
        raise ScenarioError(f"{key} = {value!r}: {what}")


@dataclass(frozen=True)
class Rates:
    """Publish rates (Hz) of the simulated devices."""

    robot_hz: float = 1000.0  # robot state (the FR3 streams at 1 kHz)
    camera_hz: float = 30.0  # each D405; must be a frame rate of the camera mode
    bmode_hz: float = 25.0  # B-mode frames
    truth_hz: float = 100.0  # ground truth (sim only key)

    def __post_init__(self) -> None:
        for name in ("robot_hz", "camera_hz", "bmode_hz", "truth_hz"):
            v = getattr(self, name)
            _require(0.0 < v <= 5000.0, f"rates.{name}", v, "must be in (0, 5000] Hz")


@dataclass(frozen=True)
class Body:
    """The patient surface, in the patient frame {pt} (z up, top of the body at z = 0).

    plane: z = 0 inside the footprint. cylinder: axis along y at z = -radius (a limb on the table).
    ellipsoid: semi-axes (x, y, z) centred at z = -semi_axes_m[2] (a torso or a domed block).
    Outside the footprint ``|x| <= half_extent_m[0], |y| <= half_extent_m[1]`` the cameras see the
    table, a plane at z = -table_depth_m.
    """

    shape: str = "plane"
    anatomy: str = "flat"  # tissue model the B-mode simulator uses
    semi_axes_m: tuple[float, float, float] = (0.16, 0.35, 0.12)
    radius_m: float = 0.035
    half_extent_m: tuple[float, float] = (0.2, 0.2)
    table_depth_m: float = 0.05
    target_xy_m: tuple[float, float] = (0.0, 0.0)  # the target point on the skin, {pt} x, y

    def __post_init__(self) -> None:
        _require(self.shape in SHAPES, "body.shape", self.shape, f"choose one of {list(SHAPES)}")
        _require(self.anatomy in ANATOMIES, "body.anatomy", self.anatomy, f"choose one of {list(ANATOMIES)}")
        _require(
            all(0.01 <= a <= 5.0 for a in self.semi_axes_m),
            "body.semi_axes_m",
            self.semi_axes_m,
            "each in [0.01, 5] m",
        )
        _require(0.005 <= self.radius_m <= 1.0, "body.radius_m", self.radius_m, "must be in [0.005, 1] m")
        _require(
            all(0.02 <= h <= 2.0 for h in self.half_extent_m),
            "body.half_extent_m",
            self.half_extent_m,
            "each in [0.02, 2] m",
        )
        _require(
            0.005 <= self.table_depth_m <= 1.0,
            "body.table_depth_m",
            self.table_depth_m,
            "must be in [0.005, 1] m",
        )
        x, y = self.target_xy_m
        _require(
            abs(x) < 0.8 * self.half_extent_m[0] and abs(y) < 0.8 * self.half_extent_m[1],
            "body.target_xy_m",
            self.target_xy_m,
            f"must lie well inside the footprint ±{list(self.half_extent_m)} m (80 %)",
        )
        if self.shape == "cylinder":
            _require(
                abs(x) < 0.7 * self.radius_m,
                "body.target_xy_m",
                self.target_xy_m,
                f"|x| must be < 0.7 · radius_m = {0.7 * self.radius_m:.4f} m",
            )
        if self.shape == "ellipsoid":
            ax, ay, _ = self.semi_axes_m
            _require(
                (x / ax) ** 2 + (y / ay) ** 2 < 0.5,
                "body.target_xy_m",
                self.target_xy_m,
                "must lie near the top of the ellipsoid ((x/ax)² + (y/ay)² < 0.5)",
            )


@dataclass(frozen=True)
class Placement:
    """Where the patient is in {b}: the target point's position and the patient frame's orientation."""

    target_b_m: tuple[float, float, float] = (0.5, 0.0, 0.15)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # {pt} in {b}: R = Rz(yaw) Ry(pitch) Rx(roll)

    def __post_init__(self) -> None:
        r = math.hypot(*self.target_b_m[:2])
        _require(
            0.25 <= r <= 0.75,
            "placement.target_b_m",
            self.target_b_m,
            f"horizontal reach {r:.3f} m must be in [0.25, 0.75] m",
        )
        _require(
            -0.3 <= self.target_b_m[2] <= 0.6,
            "placement.target_b_m",
            self.target_b_m,
            "height must be in [-0.3, 0.6] m",
        )
        _require(
            all(abs(a) <= 180.0 for a in self.rpy_deg),
            "placement.rpy_deg",
            self.rpy_deg,
            "each in [-180, 180] deg",
        )


@dataclass(frozen=True)
class Tissue:
    """Contact mechanics of the skin under the probe face.

    Normal force over the whole face in flat contact: ``k·δ + k2·δ² + c·dδ/dt`` (never pulling), with δ
    the indentation along the surface normal; lateral friction ``μ·F_n`` (Coulomb, regularised below
    ``friction_slip_speed_m_s``) plus ``friction_viscous_n_s_per_m · v_t``.

    Viscoelastic relaxation (quasi-linear, one Prony term): under a held indentation the elastic force
    decays as ``1 − g·(1 − exp(−t/τ))`` with g = ``relaxed_fraction`` and τ = ``relaxation_time_s``.
    The cameras see the dimple the face presses in: the contact model's indentation under the face,
    spreading outside it over ``dimple_decay_m`` (0: the cameras see the undeformed skin).
    """

    stiffness_n_per_m: float = 500.0
    stiffening_n_per_m2: float = 0.0
    damping_n_s_per_m: float = 20.0
    friction_coefficient: float = 0.3
    friction_viscous_n_s_per_m: float = 5.0
    friction_slip_speed_m_s: float = 0.002
    relaxed_fraction: float = 0.0
    relaxation_time_s: float = 1.0
    dimple_decay_m: float = 0.0

    def __post_init__(self) -> None:
        _require(
            10.0 <= self.stiffness_n_per_m <= 1e6,
            "tissue.stiffness_n_per_m",
            self.stiffness_n_per_m,
            "must be in [10, 1e6] N/m",
        )
        for name in (
            "stiffening_n_per_m2",
            "damping_n_s_per_m",
            "friction_coefficient",
            "friction_viscous_n_s_per_m",
        ):
            v = getattr(self, name)
            _require(v >= 0.0, f"tissue.{name}", v, "must be >= 0")
        _require(
            self.friction_slip_speed_m_s > 0.0,
            "tissue.friction_slip_speed_m_s",
            self.friction_slip_speed_m_s,
            "must be > 0",
        )
        _require(
            0.0 <= self.relaxed_fraction <= 0.9,
            "tissue.relaxed_fraction",
            self.relaxed_fraction,
            "must be in [0, 0.9]",
        )
        _require(
            0.01 <= self.relaxation_time_s <= 100.0,
            "tissue.relaxation_time_s",
            self.relaxation_time_s,
            "must be in [0.01, 100] s",
        )
        _require(
            0.0 <= self.dimple_decay_m <= 0.1,
            "tissue.dimple_decay_m",
            self.dimple_decay_m,
            "must be in [0, 0.1] m",
        )


@dataclass(frozen=True)
class Respiration:
    """Breathing: the body frame rises along its normal and tilts about its x axis, and the skin bulges.

    Waveform ``s(t) = sin^(2·exponent)(π·rate·t + phase) ∈ [0, 1]`` (0 end of expiration, 1 end of
    inspiration); lift = ``lift_mm · s``, tilt = ``tilt_deg · s`` (both peak to peak); the skin's
    curvature is multiplied by ``1 + curvature_change_fraction · s`` (a deformation, not a motion).
    Each breath's amplitude is scaled by ``1 + variability · N(0, 1)`` (seeded, clipped to [0.5, 1.5]).
    """

    enabled: bool = False
    rate_bpm: float = 15.0
    lift_mm: float = 10.0
    tilt_deg: float = 3.0
    exponent: int = 2
    phase_rad: float = 0.0
    variability: float = 0.0
    curvature_change_fraction: float = 0.0

    def __post_init__(self) -> None:
        _require(
            1.0 <= self.rate_bpm <= 60.0,
            "respiration.rate_bpm",
            self.rate_bpm,
            "must be in [1, 60] breaths/min",
        )
        _require(0.0 <= self.lift_mm <= 50.0, "respiration.lift_mm", self.lift_mm, "must be in [0, 50] mm")
        _require(
            0.0 <= abs(self.tilt_deg) <= 20.0,
            "respiration.tilt_deg",
            self.tilt_deg,
            "must be in [-20, 20] deg",
        )
        _require(
            1 <= self.exponent <= 5, "respiration.exponent", self.exponent, "must be an integer in [1, 5]"
        )
        _require(
            0.0 <= self.variability <= 0.5, "respiration.variability", self.variability, "must be in [0, 0.5]"
        )
        _require(
            -0.5 <= self.curvature_change_fraction <= 0.5,
            "respiration.curvature_change_fraction",
            self.curvature_change_fraction,
            "must be in [-0.5, 0.5]",
        )


@dataclass(frozen=True)
class Robot:
    """The FR3 joint-velocity servo: delay, first-order lag, acceleration and URDF limits."""

    lag_s: float = 0.015  # time constant of the velocity tracking
    delay_s: float = 0.002  # transport delay of a command
    command_timeout_s: float = 0.1  # a command older than this counts as zero (motion duration)
    physics_dt_s: float = 0.001  # internal integration step
    accel_limit_rad_s2: tuple[float, float, float, float, float, float, float] = (
        15.0,
        7.5,
        10.0,
        12.5,
        15.0,
        20.0,
        20.0,
    )
    q_start: tuple[float, float, float, float, float, float, float] = (
        0.0,
        -0.785398,
        0.0,
        -2.356194,
        0.0,
        1.570796,
        0.785398,
    )

    def __post_init__(self) -> None:
        _require(0.0 < self.lag_s <= 0.5, "robot.lag_s", self.lag_s, "must be in (0, 0.5] s")
        _require(0.0 <= self.delay_s <= 0.1, "robot.delay_s", self.delay_s, "must be in [0, 0.1] s")
        _require(
            0.0 < self.command_timeout_s <= 2.0,
            "robot.command_timeout_s",
            self.command_timeout_s,
            "must be in (0, 2] s",
        )
        _require(
            1e-4 <= self.physics_dt_s <= 0.005,
            "robot.physics_dt_s",
            self.physics_dt_s,
            "must be in [1e-4, 5e-3] s",
        )
        _require(
            all(a > 0.0 for a in self.accel_limit_rad_s2),
            "robot.accel_limit_rad_s2",
            self.accel_limit_rad_s2,
            "each must be > 0",
        )


@dataclass(frozen=True)
class Arm:
    """The true FR3 against the controller's kinematic model (the URDF the robot and the backend use).

    Each of the 7 joints' zero is off by ``N(0, joint_offset_rad)`` and each joint placement's
    translation (the links) by ``N(0, link_length_m)`` per axis, drawn per seed. The robot reports
    what its model computes from its encoders; contact, cameras, B-mode and truth see the true arm.
    """

    joint_offset_rad: float = 0.0
    link_length_m: float = 0.0

    def __post_init__(self) -> None:
        _require(
            0.0 <= self.joint_offset_rad <= 0.02,
            "arm.joint_offset_rad",
            self.joint_offset_rad,
            "must be in [0, 0.02] rad",
        )
        _require(
            0.0 <= self.link_length_m <= 0.01,
            "arm.link_length_m",
            self.link_length_m,
            "must be in [0, 0.01] m",
        )


@dataclass(frozen=True)
class Wrench:
    """The FR3-like external wrench estimate (from joint torques) in {p}.

    estimate = lowpass(true, lag_s) + constant bias (random direction, the given magnitude) + the
    gravity of an unmodelled payload mass (changes with the probe orientation) + the joint-torque
    model error mapped to the tip (a link-gravity model error whose wrench has RMS
    ``pose_bias_force_n`` over the arm's working poses, so it changes with the pose, plus a
    joint-friction residual ``±joint_friction_nm`` per joint whose sign follows the direction of the
    joint's last motion faster than ``friction_speed_rad_s``: hysteresis) + white noise.
    """

    lag_s: float = 0.01
    noise_force_n: float = 0.2
    noise_torque_nm: float = 0.01
    bias_force_n: float = 0.6
    bias_torque_nm: float = 0.03
    payload_error_kg: float = 0.04
    payload_com_p_m: tuple[float, float, float] = (0.0, 0.0, -0.1)  # its centre of mass in {p}
    pose_bias_force_n: float = 0.0
    joint_friction_nm: float = 0.0
    friction_speed_rad_s: float = 0.005

    def __post_init__(self) -> None:
        _require(0.0 < self.lag_s <= 0.5, "wrench.lag_s", self.lag_s, "must be in (0, 0.5] s")
        for name in (
            "noise_force_n",
            "noise_torque_nm",
            "bias_force_n",
            "bias_torque_nm",
            "pose_bias_force_n",
        ):
            v = getattr(self, name)
            _require(0.0 <= v <= 20.0, f"wrench.{name}", v, "must be in [0, 20]")
        _require(
            0.0 <= self.joint_friction_nm <= 5.0,
            "wrench.joint_friction_nm",
            self.joint_friction_nm,
            "must be in [0, 5] N·m",
        )
        _require(
            0.0 < self.friction_speed_rad_s <= 1.0,
            "wrench.friction_speed_rad_s",
            self.friction_speed_rad_s,
            "must be in (0, 1] rad/s",
        )
        _require(
            abs(self.payload_error_kg) <= 1.0,
            "wrench.payload_error_kg",
            self.payload_error_kg,
            "must be in [-1, 1] kg",
        )


@dataclass(frozen=True)
class Cameras:
    """The two wrist D405s: mode, depth artefacts and colours.

    Depth noise from the stereo relation ``σ_z = z²·σ_d / (f·B)``: ``subpixel_noise_px`` σ_d, f the
    mode's focal length (px), B the D405's baseline; spatially correlated with a Gaussian
    autocorrelation that falls to 1/e at ``noise_correlation_px`` (0: white). Each camera's depth is
    scaled by ``1 + ε``, ε uniform in ±``depth_scale_error_fraction`` (drawn per seed). Then
    quantisation to the depth unit (0.1 mm); depth below the mode's min-Z or beyond ``max_range_m``
    reads 0. ``hole_fraction`` of the image is lost in blobs about ``hole_size_px`` across;
    ``flying_pixel_fraction`` of the pixels beside a depth jump larger than ``edge_jump_m`` take a
    depth between the two sides. Ultrasound gel lies on the skin within ``gel_radius_m`` of the probe
    tip (in the patient frame's x–y): there the hole fraction is ``gel_hole_fraction`` and a further
    ``gel_false_depth_fraction`` of the pixels read 0.5–1.5 × ``gel_false_depth_m`` too far (a
    specular reflection's mirror image lies behind the surface).
    """

    mode: str = "424x240"
    subpixel_noise_px: float = 0.0321698  # σ_z = 0.08 mm at 10 cm at 424×240 (f = 223.4 px)
    noise_correlation_px: float = 0.0
    depth_scale_error_fraction: float = 0.0
    max_range_m: float = 0.6
    hole_fraction: float = 0.01
    hole_size_px: int = 6
    flying_pixel_fraction: float = 0.3
    edge_jump_m: float = 0.01
    gel_radius_m: float = 0.035
    gel_hole_fraction: float = 0.0
    gel_false_depth_fraction: float = 0.0
    gel_false_depth_m: float = 0.003
    skin_rgb: tuple[int, int, int] = (222, 170, 140)
    skin_texture: float = 0.06
    background_rgb: tuple[int, int, int] = (40, 46, 58)
    housing_rgb: tuple[int, int, int] = (206, 208, 212)

    def __post_init__(self) -> None:
        _require(
            self.mode in RESOLUTIONS, "cameras.mode", self.mode, f"choose a D405 mode: {list(RESOLUTIONS)}"
        )
        _require(
            0.0 <= self.subpixel_noise_px <= 1.0,
            "cameras.subpixel_noise_px",
            self.subpixel_noise_px,
            "must be in [0, 1] px",
        )
        _require(
            0.0 <= self.noise_correlation_px <= 16.0,
            "cameras.noise_correlation_px",
            self.noise_correlation_px,
            "must be in [0, 16] px",
        )
        _require(
            0.0 <= self.depth_scale_error_fraction <= 0.05,
            "cameras.depth_scale_error_fraction",
            self.depth_scale_error_fraction,
            "must be in [0, 0.05]",
        )
        _require(
            0.1 <= self.max_range_m <= 5.0, "cameras.max_range_m", self.max_range_m, "must be in [0.1, 5] m"
        )
        for name in ("hole_fraction", "gel_hole_fraction", "gel_false_depth_fraction"):
            v = getattr(self, name)
            _require(0.0 <= v <= 0.5, f"cameras.{name}", v, "must be in [0, 0.5]")
        _require(
            1 <= self.hole_size_px <= 64, "cameras.hole_size_px", self.hole_size_px, "must be in [1, 64] px"
        )
        _require(
            0.0 <= self.flying_pixel_fraction <= 1.0,
            "cameras.flying_pixel_fraction",
            self.flying_pixel_fraction,
            "must be in [0, 1]",
        )
        _require(self.edge_jump_m > 0.0, "cameras.edge_jump_m", self.edge_jump_m, "must be > 0 m")
        _require(
            0.005 <= self.gel_radius_m <= 0.2,
            "cameras.gel_radius_m",
            self.gel_radius_m,
            "must be in [0.005, 0.2] m",
        )
        _require(
            0.0 <= self.gel_false_depth_m <= 0.02,
            "cameras.gel_false_depth_m",
            self.gel_false_depth_m,
            "must be in [0, 0.02] m",
        )
        for name in ("skin_rgb", "background_rgb", "housing_rgb"):
            v = getattr(self, name)
            _require(all(0 <= c <= 255 for c in v), f"cameras.{name}", v, "each channel in [0, 255]")
        _require(
            0.0 <= self.skin_texture <= 0.5, "cameras.skin_texture", self.skin_texture, "must be in [0, 0.5]"
        )


@dataclass(frozen=True)
class Mounting:
    """Where the probe and the cameras truly sit, against the calibration file the backend reads.

    Each error is a rigid perturbation of the given size (a random axis and a random direction,
    drawn per seed): ``probe_*`` of the probe tip in the flange (``T_f_p``); ``pair_*`` common to both
    cameras (the camera pair's holder on the flange); ``camera_*`` each camera on its own
    (:mod:`drivers.twin.mounting`).
    """

    probe_translation_m: float = 0.0
    probe_rotation_deg: float = 0.0
    pair_translation_m: float = 0.0
    pair_rotation_deg: float = 0.0
    camera_translation_m: float = 0.0005
    camera_rotation_deg: float = 0.2

    def __post_init__(self) -> None:
        for part in ("probe", "pair", "camera"):
            t, r = getattr(self, f"{part}_translation_m"), getattr(self, f"{part}_rotation_deg")
            _require(0.0 <= t <= 0.01, f"mounting.{part}_translation_m", t, "must be in [0, 0.01] m")
            _require(0.0 <= r <= 5.0, f"mounting.{part}_rotation_deg", r, "must be in [0, 5] deg")


@dataclass(frozen=True)
class Timing:
    """The cameras' clocks against the robot's, and the delivery latencies.

    A camera driver stamps a frame after its exposure: each camera's stamp lags its exposure by
    ``exposure_lag_s · (1 + spread·u)`` (u uniform in ±1 per camera and seed, spread =
    ``exposure_lag_spread_fraction``) plus a per-frame jitter (half-normal of scale
    ``exposure_jitter_s``, at most 4 scales). The two cameras run unsynchronised: one exposes
    ``φ`` earlier than the other, |φ| uniform up to ``camera_phase_max_periods`` frame periods (per seed).
    Delivery (read by the shells): a robot state reaches the backend ``robot_state_latency_s`` after its
    stamp, a camera frame ``camera_latency_s`` after its stamp.
    """

    exposure_lag_s: float = 0.0
    exposure_lag_spread_fraction: float = 0.0
    exposure_jitter_s: float = 0.0
    camera_phase_max_periods: float = 0.0
    robot_state_latency_s: float = 0.0
    camera_latency_s: float = 0.015

    def __post_init__(self) -> None:
        _require(
            0.0 <= self.exposure_lag_s <= 0.2,
            "timing.exposure_lag_s",
            self.exposure_lag_s,
            "must be in [0, 0.2] s",
        )
        _require(
            0.0 <= self.exposure_lag_spread_fraction <= 1.0,
            "timing.exposure_lag_spread_fraction",
            self.exposure_lag_spread_fraction,
            "must be in [0, 1]",
        )
        _require(
            0.0 <= self.exposure_jitter_s <= 0.02,
            "timing.exposure_jitter_s",
            self.exposure_jitter_s,
            "must be in [0, 0.02] s",
        )
        _require(
            0.0 <= self.camera_phase_max_periods <= 0.5,
            "timing.camera_phase_max_periods",
            self.camera_phase_max_periods,
            "must be in [0, 0.5] frame periods",
        )
        _require(
            0.0 <= self.robot_state_latency_s <= 0.1,
            "timing.robot_state_latency_s",
            self.robot_state_latency_s,
            "must be in [0, 0.1] s",
        )
        _require(
            0.0 <= self.camera_latency_s <= 0.5,
            "timing.camera_latency_s",
            self.camera_latency_s,
            "must be in [0, 0.5] s",
        )


@dataclass(frozen=True)
class Probe:
    """The probe beyond what the calibration file says (footprint and housing radius come from there)."""

    face_radius_m: float = 0.05  # radius of curvature of the curvilinear face (along probe x)
    housing_length_m: float = 0.18  # the housing cylinder, from just above the face towards the flange
    face_samples: tuple[int, int] = (7, 3)  # contact sample points along probe x and y
    x_axis_body: tuple[float, float, float] = (1.0, 0.0, 0.0)  # array direction place_probe aims for, {body}

    def __post_init__(self) -> None:
        _require(
            0.01 <= self.face_radius_m <= 1.0,
            "probe.face_radius_m",
            self.face_radius_m,
            "must be in [0.01, 1] m",
        )
        _require(
            0.02 <= self.housing_length_m <= 0.3,
            "probe.housing_length_m",
            self.housing_length_m,
            "must be in [0.02, 0.3] m",
        )
        _require(
            all(1 <= n <= 15 for n in self.face_samples),
            "probe.face_samples",
            self.face_samples,
            "each in [1, 15]",
        )
        _require(
            math.hypot(*self.x_axis_body[:2]) > 0.5 * math.hypot(*self.x_axis_body),
            "probe.x_axis_body",
            self.x_axis_body,
            "must lie mostly in the body x-y plane",
        )


@dataclass(frozen=True)
class Phantom:
    """Cardiac phantom parameters shared with the anatomy model."""

    s4c_tilt_deg: float = 20.0  # the true normal-relative tilt of the subcostal four-chamber view
    window_xy_m: tuple[float, float] = (
        0.0,
        0.0,
    )  # the subcostal window in {body} x, y (place_probe's target)

    def __post_init__(self) -> None:
        _require(
            -60.0 <= self.s4c_tilt_deg <= 60.0,
            "phantom.s4c_tilt_deg",
            self.s4c_tilt_deg,
            "must be in [-60, 60] deg",
        )


@dataclass(frozen=True)
class Push:
    """A fault for the benchmarks: the patient pushes toward the probe (sits up, coughs, tenses).

    When :meth:`drivers.twin.Twin.push` starts it, the body rises ``lift_mm`` along its normal over
    ``rise_s`` (smoothly), holds ``hold_s`` and sinks back over ``rise_s``. It never happens by itself.
    """

    lift_mm: float = 10.0
    rise_s: float = 1.0
    hold_s: float = 2.0

    def __post_init__(self) -> None:
        _require(0.0 < self.lift_mm <= 50.0, "push.lift_mm", self.lift_mm, "must be in (0, 50] mm")
        _require(0.05 <= self.rise_s <= 10.0, "push.rise_s", self.rise_s, "must be in [0.05, 10] s")
        _require(0.0 <= self.hold_s <= 60.0, "push.hold_s", self.hold_s, "must be in [0, 60] s")


@dataclass(frozen=True)
class Scenario:
    """Every parameter of one simulated world. Build it with :func:`load_scenario`.

    ``ultrasound`` is handed to the B-mode simulator as its configuration and ``anatomy`` to the
    anatomy model as extra parameters; both check their own keys.
    """

    name: str = "custom"
    description: str = ""
    seed: int = 0
    profile: str = "ideal"  # the error profile laid over the scene (the defaults are ideal's values)
    rates: Rates = field(default_factory=Rates)
    body: Body = field(default_factory=Body)
    placement: Placement = field(default_factory=Placement)
    tissue: Tissue = field(default_factory=Tissue)
    respiration: Respiration = field(default_factory=Respiration)
    robot: Robot = field(default_factory=Robot)
    arm: Arm = field(default_factory=Arm)
    wrench: Wrench = field(default_factory=Wrench)
    cameras: Cameras = field(default_factory=Cameras)
    mounting: Mounting = field(default_factory=Mounting)
    timing: Timing = field(default_factory=Timing)
    probe: Probe = field(default_factory=Probe)
    phantom: Phantom = field(default_factory=Phantom)
    push: Push = field(default_factory=Push)
    ultrasound: dict[str, Any] = field(default_factory=dict)
    anatomy: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _require(0 <= self.seed < 2**63, "seed", self.seed, "must be an integer in [0, 2^63)")
        _require(self.profile in PROFILES, "profile", self.profile, f"choose one of {list(PROFILES)}")
        fps = RESOLUTIONS[self.cameras.mode].fps
        _require(
            self.rates.camera_hz in fps,
            "rates.camera_hz",
            self.rates.camera_hz,
            f"the D405 mode {self.cameras.mode} runs at {list(fps)} fps",
        )

    def to_dict(self) -> dict[str, Any]:
        """All parameters as plain JSON-able values (tuples become lists)."""
        return _plain(dataclasses.asdict(self))


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


# --------------------------------------------------------------------------------------------------
# Building the tree from plain data, with type checks


def valid_keys() -> list[str]:
    """Every settable dotted key (``ultrasound.*`` and ``anatomy.*`` are checked by the B-mode simulator
    and the anatomy model)."""
    out = []
    for f in dataclasses.fields(Scenario):
        default = _default(f)
        if dataclasses.is_dataclass(default):
            out += [f"{f.name}.{g.name}" for g in dataclasses.fields(default)]
        elif f.name in FREE_SECTIONS:
            out.append(f"{f.name}.*")
        else:
            out.append(f.name)
    return out


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()  # type: ignore[misc,operator]


def _coerce(key: str, default: Any, value: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"{key} = {value!r}: expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{key} = {value!r}: expected an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ScenarioError(f"{key} = {value!r}: expected a finite number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ScenarioError(f"{key} = {value!r}: expected a string")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple) or len(value) != len(default):
            raise ScenarioError(
                f"{key} = {value!r}: expected a list of {len(default)} values like {list(default)}"
            )
        return tuple(_coerce(f"{key}[{i}]", d, x) for i, (d, x) in enumerate(zip(default, value)))
    raise ScenarioError(f"{key}: unsupported parameter type {type(default).__name__}")  # pragma: no cover


def _build(data: Mapping[str, Any]) -> Scenario:
    top: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(Scenario)}
    for name, value in data.items():
        if name not in fields:
            raise ScenarioError(f"unknown scenario key {name!r}; valid keys: {', '.join(valid_keys())}")
        default = _default(fields[name])
        if dataclasses.is_dataclass(default):
            if not isinstance(value, Mapping):
                raise ScenarioError(f"{name} must be a table of keys, got {value!r}")
            sub_fields = {g.name: g for g in dataclasses.fields(default)}
            kwargs = {}
            for k, v in value.items():
                if k not in sub_fields:
                    raise ScenarioError(
                        f"unknown scenario key '{name}.{k}'; valid keys in [{name}]: {', '.join(sub_fields)}"
                    )
                kwargs[k] = _coerce(f"{name}.{k}", getattr(default, k), v)
            section: Any = type(default)
            top[name] = section(**kwargs)
        elif name in FREE_SECTIONS:
            if not isinstance(value, Mapping):
                raise ScenarioError(f"{name} must be a table of keys, got {value!r}")
            top[name] = dict(value)
        else:
            top[name] = _coerce(name, default, value)
    return Scenario(**top)


def _merge(into: dict[str, Any], update: Mapping[str, Any]) -> None:
    for k, v in update.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        elif isinstance(v, Mapping):
            into[k] = {}
            _merge(into[k], v)
        else:
            into[k] = v


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word; accepted only where the parameter is a string (checked in _coerce)


def _overrides_tree(overrides: list[str] | Mapping[str, Any] | None) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    if overrides is None:
        return tree
    if isinstance(overrides, Mapping):
        items = list(overrides.items())
    else:
        items = []
        for item in overrides:
            key, eq, text = str(item).partition("=")
            if not eq or not key.strip():
                raise ScenarioError(f"override {item!r} is not 'key=value', e.g. 'respiration.rate_bpm=15'")
            items.append((key.strip(), _parse_value(text.strip())))
    for key, value in items:
        if isinstance(value, Mapping):
            _merge(tree, {key: value})
            continue
        parts = key.split(".")
        if len(parts) > 2 and parts[0] not in FREE_SECTIONS:
            raise ScenarioError(
                f"override key {key!r} has too many parts; valid keys: {', '.join(valid_keys())}"
            )
        node = tree
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"override key {key!r} conflicts with another override")
        node[parts[-1]] = value
    return tree


def scenario_names() -> list[str]:
    """The scenario files shipped in ``static/scenarios``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file {str(p)!r} does not exist")
        return p
    q = SCENARIO_DIR / f"{name_or_path}.toml"
    if not q.is_file():
        raise ScenarioError(
            f"unknown scenario {name_or_path!r}; choose one of {scenario_names()} or give a .toml path"
        )
    return q


def _read(name_or_path: str, seen: tuple[str, ...] = ()) -> dict[str, Any]:
    path = _resolve(name_or_path)
    if str(path) in seen:
        raise ScenarioError(f"scenario {str(path)!r} extends itself through 'base' ({' -> '.join(seen)})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    base = data.pop("base", None)
    out: dict[str, Any] = {}
    if base is not None:
        if not isinstance(base, str):
            raise ScenarioError(f"{path}: base = {base!r} must be a scenario name or path")
        out = _read(base, (*seen, str(path)))
    _merge(out, data)
    if "name" not in data:
        out["name"] = path.stem
    return out


def load_scenario(
    name_or_path: str = "flat",
    overrides: list[str] | Mapping[str, Any] | None = None,
    *,
    profile: str = DEFAULT_PROFILE,
) -> Scenario:
    """Read ``static/scenarios/<name>.toml`` (or a ``.toml`` path), lay the error profile over it, then
    apply ``overrides``, and check everything.

    profile: ``ideal``, ``bench`` or ``harsh`` (:mod:`drivers.twin.profiles`); a ``profile=NAME``
    override picks it instead (overrides come last). The scenario records it in ``Scenario.profile``.
    Raises :class:`ScenarioError` for an unknown scenario, profile, key, a value of the wrong type or
    range, or a scenario file that names a profile (the scene and its errors are chosen apart).
    """
    data = _read(name_or_path)
    if "profile" in data:
        raise ScenarioError(
            f"scenario {name_or_path!r} sets profile = {data['profile']!r}: a scenario describes the scene; "
            "choose the profile with load_scenario(profile=...) or the override profile=NAME"
        )
    tree = _overrides_tree(overrides)
    chosen = tree.pop("profile", profile)
    if not isinstance(chosen, str):
        raise ScenarioError(f"profile = {chosen!r}: expected a profile name, one of {list(PROFILES)}")
    _merge(data, read_profile(chosen))
    _merge(data, tree)
    data["profile"] = chosen
    return _build(data)
