"""Every message that crosses the bus, with its wire codec and validation.

This module is the contract between drivers, backend and console. It imports nothing of ours.

Conventions (see the design notes, section 3): SI units (m, s, rad, N, N·m) inside every message;
``T_a_b`` is a 4×4 homogeneous transform mapping coordinates in frame ``{b}`` to frame ``{a}``;
``{b}`` robot base, ``{p}`` probe tip, ``{cl}``/``{cr}`` camera optical frames. Stamps are seconds on
the system clock (``time.time()`` live, the simulated clock in lockstep).

Wire format (little endian)::

    b"OTM1" | u32 header length | header (UTF-8 JSON) | array buffers, concatenated in header order

The header holds ``type``, ``schema`` (the message's schema version), the scalar fields and, for each
array field, its dtype and shape. :func:`decode` checks every field against the message's spec and
raises :class:`MessageError` naming the message type, the field and what was wrong.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np

MAGIC = b"OTM1"
_HEADER_LEN = struct.Struct("<I")
MAX_HEADER_BYTES = 1 << 20


class MessageError(ValueError):
    """A payload that is not a valid message.

    Attributes:
        message_type: the message type being decoded ("?" when the header itself is unreadable).
        field: the offending field ("" for whole-payload problems).
        reason: what was wrong and what was expected.
    """

    def __init__(self, message_type: str, field_name: str, reason: str) -> None:
        self.message_type = message_type
        self.field = field_name
        self.reason = reason
        where = f"{message_type}.{field_name}" if field_name else message_type
        super().__init__(f"{where}: {reason}")


# --------------------------------------------------------------------------------------------------
# Field specs


@dataclass(frozen=True)
class _Spec:
    def check(self, mtype: str, name: str, value: Any) -> Any:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class _Float(_Spec):
    finite: bool = True
    lo: float | None = None
    hi: float | None = None

    def check(self, mtype: str, name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise MessageError(mtype, name, f"expected a number, got {type(value).__name__}")
        v = float(value)
        if self.finite and not math.isfinite(v):
            raise MessageError(mtype, name, f"must be finite, got {v!r}")
        if self.lo is not None and v < self.lo:
            raise MessageError(mtype, name, f"must be >= {self.lo}, got {v!r}")
        if self.hi is not None and v > self.hi:
            raise MessageError(mtype, name, f"must be <= {self.hi}, got {v!r}")
        return v


@dataclass(frozen=True)
class _Int(_Spec):
    lo: int | None = None

    def check(self, mtype: str, name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError(mtype, name, f"expected an integer, got {type(value).__name__}")
        if self.lo is not None and value < self.lo:
            raise MessageError(mtype, name, f"must be >= {self.lo}, got {value!r}")
        return int(value)


@dataclass(frozen=True)
class _Bool(_Spec):
    def check(self, mtype: str, name: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise MessageError(mtype, name, f"expected true/false, got {type(value).__name__}")
        return value


@dataclass(frozen=True)
class _Text(_Spec):
    max_len: int = 4096
    choices: tuple[str, ...] | None = None

    def check(self, mtype: str, name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise MessageError(mtype, name, f"expected a string, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise MessageError(mtype, name, f"longer than {self.max_len} characters ({len(value)})")
        if self.choices is not None and value not in self.choices:
            raise MessageError(mtype, name, f"{value!r} is not one of {list(self.choices)}")
        return value


@dataclass(frozen=True)
class _Json(_Spec):
    """A JSON object (dict) or list of plain JSON values."""

    kind: type = dict

    def check(self, mtype: str, name: str, value: Any) -> Any:
        if not isinstance(value, self.kind):
            raise MessageError(
                mtype, name, f"expected a JSON {self.kind.__name__}, got {type(value).__name__}"
            )
        try:
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise MessageError(mtype, name, f"not plain finite JSON: {exc}") from None
        return value


@dataclass(frozen=True)
class _Array(_Spec):
    """An ndarray with a fixed dtype and a shape pattern (None = any length on that axis)."""

    dtype: str
    shape: tuple[int | None, ...]
    finite: bool = True
    max_elems: int = 50_000_000

    def check(self, mtype: str, name: str, value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            raise MessageError(mtype, name, f"expected a numpy array, got {type(value).__name__}")
        want = np.dtype(self.dtype)
        if value.dtype != want:
            raise MessageError(mtype, name, f"dtype {value.dtype} but {want} is required")
        if value.ndim != len(self.shape) or any(
            s is not None and s != v for s, v in zip(self.shape, value.shape)
        ):
            pattern = "(" + ", ".join("N" if s is None else str(s) for s in self.shape) + ")"
            raise MessageError(mtype, name, f"shape {value.shape} does not match {pattern}")
        if value.size > self.max_elems:
            raise MessageError(mtype, name, f"{value.size} elements exceed the limit {self.max_elems}")
        if self.finite and want.kind == "f" and value.size and not np.isfinite(value).all():
            raise MessageError(mtype, name, "contains NaN or infinity")
        return value


def _f(spec: _Spec, default: Any = dataclasses.MISSING) -> Any:
    if default is dataclasses.MISSING:
        return field(metadata={"spec": spec})
    if isinstance(default, dict | list):
        return field(default_factory=lambda: type(default)(default), metadata={"spec": spec})
    return field(default=default, metadata={"spec": spec})


def num(
    *,
    finite: bool = True,
    lo: float | None = None,
    hi: float | None = None,
    default: Any = dataclasses.MISSING,
) -> Any:
    return _f(_Float(finite, lo, hi), default)


def integer(*, lo: int | None = None, default: Any = dataclasses.MISSING) -> Any:
    return _f(_Int(lo), default)


def flag(*, default: Any = dataclasses.MISSING) -> Any:
    return _f(_Bool(), default)


def text(
    *, max_len: int = 4096, choices: tuple[str, ...] | None = None, default: Any = dataclasses.MISSING
) -> Any:
    return _f(_Text(max_len, choices), default)


def obj(*, kind: type = dict, default: Any = dataclasses.MISSING) -> Any:
    return _f(_Json(kind), default)


def array(dtype: str, shape: tuple[int | None, ...], *, finite: bool = True) -> Any:
    return _f(_Array(dtype, shape, finite))


# --------------------------------------------------------------------------------------------------
# Messages

M = TypeVar("M", bound="Message")
_REGISTRY: dict[str, type[Message]] = {}


class Message:
    """Base of every bus message: a frozen dataclass with a type name and a schema version."""

    TYPE: ClassVar[str]
    SCHEMA: ClassVar[int] = 1

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "TYPE" in cls.__dict__:
            _REGISTRY[cls.TYPE] = cls

    def encode(self) -> bytes:
        return encode(self)

    def validate(self: M) -> M:
        """Check every field against its spec; return self or raise :class:`MessageError`."""
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            f.metadata["spec"].check(self.TYPE, f.name, getattr(self, f.name))
        return self


def message_types() -> dict[str, type[Message]]:
    """All registered message classes by type name."""
    return dict(_REGISTRY)


@dataclass(frozen=True, eq=False, kw_only=True)
class RgbdFrame(Message):
    """One registered depth + colour frame from a D405 (real, simulated or replayed).

    depth: (H, W) uint16, depth units (metres = value · depth_scale_m), 0 = no data.
    color: (H, W, 3) uint8 RGB, registered to depth (the D405 colour comes from the depth imager).
    K: (3, 3) float64 pinhole intrinsics of the depth image in pixels (no distortion on D405 depth).
    """

    TYPE: ClassVar[str] = "rgbd"
    camera_id: str = text(max_len=64)
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    depth_scale_m: float = num(lo=1e-6, hi=1.0)
    K: np.ndarray = array("<f8", (3, 3))
    depth: np.ndarray = array("<u2", (None, None))
    color: np.ndarray = array("|u1", (None, None, 3))

    def validate(self) -> RgbdFrame:
        super().validate()
        if self.depth.shape != self.color.shape[:2]:
            raise MessageError(
                self.TYPE, "color", f"shape {self.color.shape[:2]} differs from depth {self.depth.shape}"
            )
        return self


@dataclass(frozen=True, eq=False, kw_only=True)
class RobotState(Message):
    """Measured robot state.

    q, dq: (7,) joint positions (rad) and velocities (rad/s).
    T_b_p: (4, 4) probe tip pose in {b} (forward kinematics with the probe tool).
    wrench_p: (6,) [fx, fy, fz, tx, ty, tz] in {p}, N and N·m: the wrench the probe exerts on the
        environment, estimated from joint torques (pressing the probe into the body gives fz > 0).
    """

    TYPE: ClassVar[str] = "robot_state"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    q: np.ndarray = array("<f8", (7,))
    dq: np.ndarray = array("<f8", (7,))
    T_b_p: np.ndarray = array("<f8", (4, 4))
    wrench_p: np.ndarray = array("<f8", (6,))
    mode: str = text(max_len=64, default="ok")


@dataclass(frozen=True, eq=False, kw_only=True)
class JointVelocityCommand(Message):
    """Joint velocity command for the arm, (7,) rad/s. All zeros means stop.

    source_stamp_s: stamp of the newest camera frame that shaped this command (for latency), 0 if none.
    """

    TYPE: ClassVar[str] = "joint_velocity"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    dq: np.ndarray = array("<f8", (7,))
    source_stamp_s: float = num(lo=0.0, default=0.0)


@dataclass(frozen=True, eq=False, kw_only=True)
class BmodeFrame(Message):
    """One B-mode image over a curvilinear fan.

    pixels: (H, W) uint8 log-compressed echo intensity.
    pixel_spacing_m: (2,) float64 metres per pixel along rows (depth) and columns (lateral).
    fan: (4,) float64 [apex_row_px, apex_col_px, half_angle_rad, max_radius_px] of the imaging fan;
        the apex may lie above the image (negative row) for a curvilinear array.
    """

    TYPE: ClassVar[str] = "bmode"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    pixels: np.ndarray = array("|u1", (None, None))
    pixel_spacing_m: np.ndarray = array("<f8", (2,))
    fan: np.ndarray = array("<f8", (4,))


@dataclass(frozen=True, eq=False, kw_only=True)
class TeleopTwist(Message):
    """Operator teleoperation input: linear (m/s) and angular (rad/s) velocity in {b}."""

    TYPE: ClassVar[str] = "teleop"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    source: str = text(max_len=64)
    v_b: np.ndarray = array("<f8", (3,))
    w_b: np.ndarray = array("<f8", (3,))
    buttons: int = integer(lo=0, default=0)


@dataclass(frozen=True, eq=False, kw_only=True)
class SurfaceEstimate(Message):
    """The fitted local surface.

    cloud_b: (N, 3) float32 fused points in {b} decimated for display; cloud_rgb: (N, 3) uint8.
    T_b_l: (4, 4) the local fit frame; coeffs (6,) are [a0..a5] of z_l = f(x_l, y_l) in that frame.
    normal_b: (3,) unit surface normal at the tip, out of the body; tip_b: (3,) probe tip in {b}.
    When valid is False, reason says why (too few points, degenerate, ...), and the geometric fields
    hold the last valid values or zeros.
    """

    TYPE: ClassVar[str] = "surface"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    valid: bool = flag()
    reason: str = text(max_len=512, default="")
    model: str = text(max_len=32, default="quadric")
    cloud_b: np.ndarray = array("<f4", (None, 3))
    cloud_rgb: np.ndarray = array("|u1", (None, 3))
    T_b_l: np.ndarray = array("<f8", (4, 4))
    coeffs: np.ndarray = array("<f8", (6,))
    normal_b: np.ndarray = array("<f8", (3,))
    tip_b: np.ndarray = array("<f8", (3,))
    patch_radius_m: float = num(lo=0.0, default=0.0)
    rmse_m: float = num(lo=0.0, default=0.0)
    n_inliers: int = integer(lo=0, default=0)
    n_points: int = integer(lo=0, default=0)
    compute_s: float = num(lo=0.0, default=0.0)


@dataclass(frozen=True, eq=False, kw_only=True)
class ControlStatus(Message):
    """What the backend is doing, published at a few tens of Hz and returned by the status query.

    Angles in rad, forces in N. a_cur, a_des, normal_b: (3,) unit vectors in {b}.
    streams: {name: {"rate_hz": float, "age_s": float, "alive": bool}} for every input stream.
    loop: {"rate_hz", "period_p50_s", "period_p99_s", "jitter_p99_s", "latency_s"} of the control loop.
    safety: list of active safety reasons, each {"code": str, "action": str, "text": str}.
    """

    TYPE: ClassVar[str] = "control_status"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    state: str = text(max_len=64)
    enabled: bool = flag()
    force_n: float = num(finite=False)
    force_setpoint_n: float = num()
    tilt_rad: float = num(finite=False)
    tilt_target_rad: float = num(finite=False)
    inplane_rad: float = num(finite=False)
    a_cur: np.ndarray = array("<f8", (3,), finite=False)
    a_des: np.ndarray = array("<f8", (3,), finite=False)
    normal_b: np.ndarray = array("<f8", (3,), finite=False)
    surface_age_s: float = num(finite=False)
    streams: dict = obj(default={})
    loop: dict = obj(default={})
    safety: list = obj(kind=list, default=[])
    last_event: str = text(max_len=1024, default="")


@dataclass(frozen=True, eq=False, kw_only=True)
class ImageScore(Message):
    """The B-mode score of one frame with the probe tilt (normal-relative, rad) at which it was taken."""

    TYPE: ClassVar[str] = "image_score"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    frame_stamp_s: float = num(lo=0.0)
    tilt_rad: float = num(finite=False)
    inplane_rad: float = num(finite=False)
    score: float = num()
    intensity: float = num()
    sweep_id: int = integer(lo=0, default=0)


@dataclass(frozen=True, eq=False, kw_only=True)
class Event(Message):
    """A workflow transition or safety reaction, for logs and consoles."""

    TYPE: ClassVar[str] = "event"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    kind: str = text(max_len=64)
    text: str = text(max_len=2048)
    data: dict = obj(default={})


COMMAND_NAMES = (
    "enable",
    "disable",
    "approach",
    "start_sweep",
    "abort",
    "pause",
    "resume",
    "lock_expert",
    "lock_at",
    "set_force",
    "set_target_tilt",
    "save_preset",
    "load_preset",
    "list_presets",
    "estop",
    "reset",
    "record_start",
    "record_stop",
    "status",
)


@dataclass(frozen=True, eq=False, kw_only=True)
class Command(Message):
    """A request to the backend. args are the command's keyword arguments (plain JSON).

    issuer: who sent it (console client id or "cli"); role: "operator", "supervisor" or "cli".
    """

    TYPE: ClassVar[str] = "command"
    name: str = text(max_len=64, choices=COMMAND_NAMES)
    args: dict = obj(default={})
    issuer: str = text(max_len=128, default="cli")
    role: str = text(max_len=32, choices=("operator", "supervisor", "cli"), default="cli")
    stamp_s: float = num(lo=0.0, default=0.0)


@dataclass(frozen=True, eq=False, kw_only=True)
class CommandReply(Message):
    """The backend's answer: accepted, or refused and why. data carries command-specific results."""

    TYPE: ClassVar[str] = "command_reply"
    name: str = text(max_len=64)
    accepted: bool = flag()
    reason: str = text(max_len=2048, default="")
    state: str = text(max_len=64, default="")
    data: dict = obj(default={})


@dataclass(frozen=True, eq=False, kw_only=True)
class Truth(Message):
    """Simulated-twin ground truth (sim only; the backend never reads it).

    normal_b: (3,) true outward surface normal at the contact point; contact_b: (3,) that point.
    tilt_rad: true signed angle between probe z and -normal about probe x; inplane_rad about probe y.
    force_n: true contact force along the probe axis (N, pressing positive).
    """

    TYPE: ClassVar[str] = "truth"
    seq: int = integer(lo=0)
    stamp_s: float = num(lo=0.0)
    normal_b: np.ndarray = array("<f8", (3,))
    contact_b: np.ndarray = array("<f8", (3,))
    tilt_rad: float = num()
    inplane_rad: float = num()
    force_n: float = num()
    in_contact: bool = flag()
    scene: str = text(max_len=64, default="")


# --------------------------------------------------------------------------------------------------
# Codec


def encode(msg: Message) -> bytes:
    """Serialise a message (validated first) to bytes."""
    msg.validate()
    scalars: dict[str, Any] = {}
    arrays: list[tuple[str, np.ndarray]] = []
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        v = getattr(msg, f.name)
        if isinstance(f.metadata["spec"], _Array):
            arrays.append((f.name, np.ascontiguousarray(v)))
        else:
            scalars[f.name] = v
    header = {
        "type": msg.TYPE,
        "schema": msg.SCHEMA,
        "fields": scalars,
        "arrays": [[name, a.dtype.str, list(a.shape)] for name, a in arrays],
    }
    hb = json.dumps(header, separators=(",", ":"), allow_nan=True).encode()
    parts: list[bytes | memoryview] = [MAGIC, _HEADER_LEN.pack(len(hb)), hb]
    parts.extend(memoryview(a.reshape(-1).view(np.uint8)) for _, a in arrays)  # type: ignore[arg-type]
    return b"".join(parts)


def decode(payload: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """Parse and validate a payload; raise :class:`MessageError` naming what was wrong.

    expect: the message class the caller subscribed for; a payload of another type is refused.
    Array fields are read-only views into ``payload`` when it is immutable bytes.
    """
    want = expect.TYPE if expect is not None else "?"
    buf = memoryview(payload).cast("B") if not isinstance(payload, bytes) else payload
    if len(buf) < len(MAGIC) + _HEADER_LEN.size:
        raise MessageError(want, "", f"payload of {len(buf)} bytes is too short for a message")
    if bytes(buf[:4]) != MAGIC:
        raise MessageError(want, "", f"bad magic {bytes(buf[:4])!r}, expected {MAGIC!r}")
    (hlen,) = _HEADER_LEN.unpack_from(buf, 4)
    if hlen > MAX_HEADER_BYTES or 8 + hlen > len(buf):
        raise MessageError(want, "", f"header length {hlen} exceeds the payload ({len(buf)} bytes)")
    try:
        header = json.loads(bytes(buf[8 : 8 + hlen]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(want, "", f"header is not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise MessageError(want, "", "header is not a JSON object")
    raw_type = header.get("type")
    cls = _REGISTRY.get(raw_type) if isinstance(raw_type, str) else None
    if cls is None:
        raise MessageError(want, "type", f"unknown message type {raw_type!r}; known: {sorted(_REGISTRY)}")
    mtype = cls.TYPE
    if expect is not None and cls is not expect:
        raise MessageError(want, "type", f"got a {mtype!r} message where {want!r} was expected")
    if header.get("schema") != cls.SCHEMA:
        raise MessageError(
            mtype, "schema", f"schema version {header.get('schema')!r}, this build reads {cls.SCHEMA}"
        )
    scalars = header.get("fields")
    descs = header.get("arrays")
    if not isinstance(scalars, dict) or not isinstance(descs, list):
        raise MessageError(mtype, "", "header lacks 'fields' object or 'arrays' list")
    specs = {f.name: f.metadata["spec"] for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    offset = 8 + hlen
    for desc in descs:
        if not (isinstance(desc, list) and len(desc) == 3 and isinstance(desc[0], str)):
            raise MessageError(mtype, "", f"malformed array descriptor {desc!r}")
        name, dtype_s, shape = desc
        spec = specs.get(name)
        if not isinstance(spec, _Array):
            raise MessageError(mtype, name, "is not an array field of this message")
        try:
            dtype = np.dtype(dtype_s)
        except TypeError:
            raise MessageError(mtype, name, f"unknown dtype {dtype_s!r}") from None
        if (
            dtype.hasobject
            or not isinstance(shape, list)
            or not all(isinstance(s, int) and s >= 0 for s in shape)
        ):
            raise MessageError(mtype, name, f"invalid dtype/shape {dtype_s!r} {shape!r}")
        count = math.prod(shape)
        if count > spec.max_elems:
            raise MessageError(mtype, name, f"{count} elements exceed the limit {spec.max_elems}")
        nbytes = count * dtype.itemsize
        if offset + nbytes > len(buf):
            raise MessageError(mtype, name, f"truncated: needs {nbytes} bytes, {len(buf) - offset} left")
        values[name] = np.frombuffer(buf, dtype=dtype, count=count, offset=offset).reshape(shape)
        offset += nbytes
    if offset != len(buf):
        raise MessageError(mtype, "", f"{len(buf) - offset} trailing bytes after the last array")
    for name, spec in specs.items():
        if isinstance(spec, _Array):
            continue
        if name in scalars:
            values[name] = scalars[name]
    unknown = set(scalars) - set(specs)
    if unknown:
        raise MessageError(mtype, sorted(unknown)[0], "is not a field of this message")
    defaults = {
        f.name
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
    }
    for name in specs:
        if name not in values and name not in defaults:
            raise MessageError(mtype, name, "is missing")
    msg = cls(**values)
    return msg.validate()  # type: ignore[return-value]


def json_safe(value: Any) -> Any:
    """``value`` with numpy types made plain and non-finite floats replaced by None (JSON has no NaN)."""
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def to_dict(msg: Message) -> dict[str, Any]:
    """A plain-JSON view of a message (arrays as nested lists, NaN/inf as None), for logs and
    ``status --json``."""
    out: dict[str, Any] = {"type": msg.TYPE}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        out[f.name] = json_safe(getattr(msg, f.name))
    return out


def replace(msg: M, **changes: Any) -> M:
    """A copy of ``msg`` with some fields changed (validated)."""
    return dataclasses.replace(msg, **changes).validate()  # type: ignore[type-var]
