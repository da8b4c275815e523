"""Scenarios: every parameter of the simulated world, as a frozen dataclass tree read from TOML.

A scenario file (``static/scenarios/<name>.toml``) sets any subset of the keys below; the rest keep
their defaults. ``base = "<name>"`` at the top of a file starts from another scenario. Overrides
(``["respiration.rate_bpm=15", "seed=3"]`` or ``{"respiration.rate_bpm": 15}``) are applied last; a
value is read as TOML (``body.shape=plane`` or ``cameras.mode=424x240`` may stay unquoted because those
keys are strings). Unknown keys and values of the wrong type or range are refused with a
:class:`ScenarioError` that lists the valid keys or the allowed range.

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

from drivers.twin.camera import D405_MODES
from drivers.twin.errors import ScenarioError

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
    """

    stiffness_n_per_m: float = 500.0
    stiffening_n_per_m2: float = 0.0
    damping_n_s_per_m: float = 20.0
    friction_coefficient: float = 0.3
    friction_viscous_n_s_per_m: float = 5.0
    friction_slip_speed_m_s: float = 0.002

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


@dataclass(frozen=True)
class Respiration:
    """Breathing: the body frame rises along its normal and tilts about its x axis.

    Waveform ``s(t) = sin^(2·exponent)(π·rate·t + phase) ∈ [0, 1]`` (0 end of expiration, 1 end of
    inspiration); lift = ``lift_mm · s``, tilt = ``tilt_deg · s`` (both peak to peak). Each breath's
    amplitude is scaled by ``1 + variability · N(0, 1)`` (seeded, clipped to [0.5, 1.5]).
    """

    enabled: bool = False
    rate_bpm: float = 15.0
    lift_mm: float = 10.0
    tilt_deg: float = 3.0
    exponent: int = 2
    phase_rad: float = 0.0
    variability: float = 0.0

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
class Wrench:
    """The FR3-like external wrench estimate (from joint torques) in {p}.

    estimate = lowpass(true, lag_s) + constant bias (random direction, the given magnitude) + the
    gravity of an unmodelled payload mass (changes with the probe orientation) + white noise.
    """

    lag_s: float = 0.01
    noise_force_n: float = 0.2
    noise_torque_nm: float = 0.01
    bias_force_n: float = 0.6
    bias_torque_nm: float = 0.03
    payload_error_kg: float = 0.04
    payload_com_p_m: tuple[float, float, float] = (0.0, 0.0, -0.1)  # its centre of mass in {p}

    def __post_init__(self) -> None:
        _require(0.0 < self.lag_s <= 0.5, "wrench.lag_s", self.lag_s, "must be in (0, 0.5] s")
        for name in ("noise_force_n", "noise_torque_nm", "bias_force_n", "bias_torque_nm"):
            v = getattr(self, name)
            _require(0.0 <= v <= 20.0, f"wrench.{name}", v, "must be in [0, 20]")
        _require(
            abs(self.payload_error_kg) <= 1.0,
            "wrench.payload_error_kg",
            self.payload_error_kg,
            "must be in [-1, 1] kg",
        )


@dataclass(frozen=True)
class Cameras:
    """The two wrist D405s: mode, depth artefacts, colours and unknown mounting errors.

    Depth noise σ_z = ``depth_noise_m · (z / 0.1 m)²``, then quantisation to the depth unit (0.1 mm);
    depth below the mode's min-Z or beyond ``max_range_m`` reads 0. ``hole_fraction`` of the image
    is lost in blobs about ``hole_size_px`` across; ``flying_pixel_fraction`` of the pixels beside a
    depth jump larger than ``edge_jump_m`` take a depth between the two sides.
    """

    mode: str = "424x240"
    depth_noise_m: float = 8e-5
    max_range_m: float = 0.6
    hole_fraction: float = 0.01
    hole_size_px: int = 6
    flying_pixel_fraction: float = 0.3
    edge_jump_m: float = 0.01
    calib_translation_error_m: float = 0.0005
    calib_rotation_error_deg: float = 0.2
    skin_rgb: tuple[int, int, int] = (222, 170, 140)
    skin_texture: float = 0.06
    background_rgb: tuple[int, int, int] = (40, 46, 58)
    housing_rgb: tuple[int, int, int] = (206, 208, 212)

    def __post_init__(self) -> None:
        _require(
            self.mode in D405_MODES, "cameras.mode", self.mode, f"choose a D405 mode: {list(D405_MODES)}"
        )
        _require(
            0.0 <= self.depth_noise_m <= 0.01,
            "cameras.depth_noise_m",
            self.depth_noise_m,
            "must be in [0, 0.01] m",
        )
        _require(
            0.1 <= self.max_range_m <= 5.0, "cameras.max_range_m", self.max_range_m, "must be in [0.1, 5] m"
        )
        _require(
            0.0 <= self.hole_fraction <= 0.5,
            "cameras.hole_fraction",
            self.hole_fraction,
            "must be in [0, 0.5]",
        )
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
            0.0 <= self.calib_translation_error_m <= 0.01,
            "cameras.calib_translation_error_m",
            self.calib_translation_error_m,
            "must be in [0, 0.01] m",
        )
        _require(
            0.0 <= self.calib_rotation_error_deg <= 5.0,
            "cameras.calib_rotation_error_deg",
            self.calib_rotation_error_deg,
            "must be in [0, 5] deg",
        )
        for name in ("skin_rgb", "background_rgb", "housing_rgb"):
            v = getattr(self, name)
            _require(all(0 <= c <= 255 for c in v), f"cameras.{name}", v, "each channel in [0, 255]")
        _require(
            0.0 <= self.skin_texture <= 0.5, "cameras.skin_texture", self.skin_texture, "must be in [0, 0.5]"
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
class Scenario:
    """Every parameter of one simulated world. Build it with :func:`load_scenario`.

    ``ultrasound`` is handed to the B-mode simulator as its configuration and ``anatomy`` to the
    anatomy model as extra parameters; both check their own keys.
    """

    name: str = "custom"
    description: str = ""
    seed: int = 0
    rates: Rates = field(default_factory=Rates)
    body: Body = field(default_factory=Body)
    placement: Placement = field(default_factory=Placement)
    tissue: Tissue = field(default_factory=Tissue)
    respiration: Respiration = field(default_factory=Respiration)
    robot: Robot = field(default_factory=Robot)
    wrench: Wrench = field(default_factory=Wrench)
    cameras: Cameras = field(default_factory=Cameras)
    probe: Probe = field(default_factory=Probe)
    phantom: Phantom = field(default_factory=Phantom)
    ultrasound: dict[str, Any] = field(default_factory=dict)
    anatomy: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _require(0 <= self.seed < 2**63, "seed", self.seed, "must be an integer in [0, 2^63)")
        fps = D405_MODES[self.cameras.mode].fps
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
    return f.default_factory()  # type: ignore[misc]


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
            top[name] = type(default)(**kwargs)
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
    name_or_path: str = "flat", overrides: list[str] | Mapping[str, Any] | None = None
) -> Scenario:
    """Read ``static/scenarios/<name>.toml`` (or a ``.toml`` path), apply ``overrides``, check everything.

    Raises :class:`ScenarioError` for an unknown scenario, key, a value of the wrong type or range.
    """
    data = _read(name_or_path)
    _merge(data, _overrides_tree(overrides))
    return _build(data)
