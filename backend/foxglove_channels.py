"""Foxglove-schema views of bus messages, written beside the exact bus records of a recording.

The recorder's writer thread hands every recorded bus message to :meth:`FoxgloveChannels.convert`,
which returns the Foxglove messages it implies (topic, schema, encoded bytes). The exact omnitilt
records stay in the file for replay; these channels are for common robotics viewers (Foxglove's 3D,
image, plot and log panels) and for any MCAP reader with a protobuf or JSON decoder.

Topics (all under ``/foxglove/``), frames as Foxglove frame ids: ``base`` {b}, ``flange`` {f}, ``probe``
{p}, ``camera_left`` {cl}, ``camera_right`` {cr}, ``surface`` (the local fit frame {l} of the surface
estimate). A Foxglove ``FrameTransform`` from parent to child is ``T_parent_child``.

========================  ==========================  ========================================================
topic                     schema (encoding)           from
========================  ==========================  ========================================================
/foxglove/bmode           foxglove.CompressedImage    ultrasound/bmode (JPEG of the log-compressed pixels)
/foxglove/surface/cloud   foxglove.PointCloud         backend/surface (fused cloud in {b}, x y z f32, rgb u8)
/foxglove/<camera>/cloud  foxglove.PointCloud         camera/<id>/rgbd (depth deprojected in the camera frame)
/foxglove/tf              foxglove.FrameTransforms    robot/state_low (base→flange→probe→cameras, with the
                                                      calibration) and backend/surface (base→surface)
/foxglove/arrows          foxglove.SceneUpdate        surface normal (backend/surface), probe axis and its
                                                      target (backend/status), true normal (sim/truth)
/foxglove/events          foxglove.Log                backend/event
/foxglove/series/force    omnitilt.ForceSample        robot/state_low: wrench in {p}, N (JSON)
/foxglove/series/control  omnitilt.ControlSample      backend/status: force and setpoint (N), tilt and target,
                                                      in-plane angle (degrees, for display), state (JSON)
/foxglove/series/score    omnitilt.ScoreSample        backend/score (JSON)
/foxglove/series/truth    omnitilt.TruthSample        sim/truth (JSON)
========================  ==========================  ========================================================

Protobuf messages are built and encoded by the Foxglove SDK (``foxglove.messages``), whose
``get_schema()`` gives the schema record; the JSON series carry a JSON Schema so that Foxglove's plot
panel lists their fields.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import foxglove.messages as fm
import numpy as np

from bus.calibration import Calibration
from bus.messages import (
    BmodeFrame,
    ControlStatus,
    Event,
    ImageScore,
    Message,
    RgbdFrame,
    RobotState,
    SurfaceEstimate,
    Truth,
)

TOPIC_PREFIX = "/foxglove"
BMODE_TOPIC = f"{TOPIC_PREFIX}/bmode"
SURFACE_CLOUD_TOPIC = f"{TOPIC_PREFIX}/surface/cloud"
TF_TOPIC = f"{TOPIC_PREFIX}/tf"
ARROWS_TOPIC = f"{TOPIC_PREFIX}/arrows"
EVENTS_TOPIC = f"{TOPIC_PREFIX}/events"
FORCE_TOPIC = f"{TOPIC_PREFIX}/series/force"
CONTROL_TOPIC = f"{TOPIC_PREFIX}/series/control"
SCORE_TOPIC = f"{TOPIC_PREFIX}/series/score"
TRUTH_TOPIC = f"{TOPIC_PREFIX}/series/truth"
CAMERA_FRAMES = {"left": "camera_left", "right": "camera_right"}

JPEG_QUALITY = 90  # B-mode display images: visually lossless, ≈ 10× smaller than the raw pixels
CAMERA_CLOUD_STEP = 4  # every 4th depth pixel in each direction: ≈ 25k points at 848×480
ARROW_LENGTH_M = 0.05
ARROW_SHAFT_M = 0.003
COLORS = {  # RGBA in [0, 1]
    "normal": (0.1, 0.5, 1.0, 1.0),
    "target": (1.0, 0.6, 0.0, 1.0),
    "probe_axis": (0.9, 0.9, 0.9, 1.0),
    "truth_normal": (0.1, 0.8, 0.2, 1.0),
}
EVENT_LEVELS = {"safety": fm.LogLevel.Warning, "fault": fm.LogLevel.Error}

_F = fm.PackedElementField
_T = fm.PackedElementFieldNumericType
# one packed point: x, y, z float32 (m), red, green, blue, alpha uint8
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "u1", (4,))])
POINT_FIELDS = [
    _F(name="x", offset=0, type=_T.Float32),
    _F(name="y", offset=4, type=_T.Float32),
    _F(name="z", offset=8, type=_T.Float32),
    _F(name="red", offset=12, type=_T.Uint8),
    _F(name="green", offset=13, type=_T.Uint8),
    _F(name="blue", offset=14, type=_T.Uint8),
    _F(name="alpha", offset=15, type=_T.Uint8),
]


def _json_schema(title: str, fields: dict[str, str]) -> bytes:
    """A JSON Schema (draft 2020-12) of a flat object: {name: "number" | "string" | "boolean"}."""
    props = {name: {"type": kind} for name, kind in fields.items()}
    return json.dumps({"title": title, "type": "object", "properties": props}).encode()


#: JSON series: schema name -> (JSON Schema bytes)
JSON_SCHEMAS: dict[str, bytes] = {
    "omnitilt.ForceSample": _json_schema(
        "wrench the probe exerts, in {p} (N, N·m)",
        {"stamp_s": "number", "fx_n": "number", "fy_n": "number", "fz_n": "number", "force_n": "number"},
    ),
    "omnitilt.ControlSample": _json_schema(
        "control status: forces in N, angles in degrees",
        {
            "stamp_s": "number",
            "state": "string",
            "enabled": "boolean",
            "force_n": "number",
            "force_setpoint_n": "number",
            "tilt_deg": "number",
            "tilt_target_deg": "number",
            "inplane_deg": "number",
        },
    ),
    "omnitilt.ScoreSample": _json_schema(
        "B-mode score of one frame and the tilt it was taken at (degrees)",
        {"stamp_s": "number", "score": "number", "intensity": "number", "tilt_deg": "number"},
    ),
    "omnitilt.TruthSample": _json_schema(
        "simulated twin's ground truth: angles in degrees, force in N",
        {
            "stamp_s": "number",
            "tilt_deg": "number",
            "inplane_deg": "number",
            "force_n": "number",
            "in_contact": "boolean",
        },
    ),
}


@dataclass(frozen=True)
class SchemaInfo:
    """A schema record: name, schema encoding ("protobuf" or "jsonschema"), schema data, and the
    message encoding of the channels that use it ("protobuf" or "json")."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


@dataclass(frozen=True)
class Converted:
    """One Foxglove message: its topic, schema and encoded bytes."""

    topic: str
    schema: SchemaInfo
    data: bytes


def _protobuf_schema(cls: Any) -> SchemaInfo:
    s = cls.get_schema()
    return SchemaInfo(s.name, s.encoding, bytes(s.data), "protobuf")


def _schema_table() -> dict[str, SchemaInfo]:
    table = {
        cls.__name__: _protobuf_schema(cls)
        for cls in (fm.CompressedImage, fm.PointCloud, fm.FrameTransforms, fm.SceneUpdate, fm.Log)
    }
    for name, data in JSON_SCHEMAS.items():
        table[name] = SchemaInfo(name, "jsonschema", data, "json")
    return table


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) unit quaternion of a (3, 3) rotation matrix (w >= 0)."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    n = math.sqrt(sum(c * c for c in q))
    sign = -1.0 if q[3] < 0.0 else 1.0
    return (sign * q[0] / n, sign * q[1] / n, sign * q[2] / n, sign * q[3] / n)


def arrow_quaternion(direction: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) rotation taking +x (a Foxglove arrow's axis) onto the (3,) ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    w = 1.0 + d[0]
    if w < 1e-9:  # opposite to +x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    q = np.array([0.0, -d[2], d[1], w])  # (x × d, 1 + x·d), normalised
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _stamp(stamp_s: float) -> fm.Timestamp:
    return fm.Timestamp.from_epoch_secs(max(0.0, float(stamp_s)))


def _frame_transform(stamp: fm.Timestamp, parent: str, child: str, T: np.ndarray) -> fm.FrameTransform:
    """Foxglove transform parent → child from ``T_parent_child`` (4, 4), metres."""
    x, y, z, w = quaternion(T[:3, :3])
    p = T[:3, 3]
    return fm.FrameTransform(
        timestamp=stamp,
        parent_frame_id=parent,
        child_frame_id=child,
        translation=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        rotation=fm.Quaternion(x=x, y=y, z=z, w=w),
    )


def _finite(x: float) -> float | None:
    """JSON has no NaN: a missing value is null."""
    return float(x) if math.isfinite(x) else None


def _deg(x: float) -> float | None:
    return math.degrees(x) if math.isfinite(x) else None


def packed_points(points: np.ndarray, rgb: np.ndarray) -> bytes:
    """Points (N, 3) m and colours (N, 3) uint8 packed as :data:`POINT_DTYPE` (16 bytes per point)."""
    out = np.empty(len(points), POINT_DTYPE)
    out["x"], out["y"], out["z"] = points[:, 0], points[:, 1], points[:, 2]
    out["rgba"][:, :3] = rgb
    out["rgba"][:, 3] = 255
    return out.tobytes()


def point_cloud(stamp_s: float, frame_id: str, points: np.ndarray, rgb: np.ndarray) -> fm.PointCloud:
    """A Foxglove point cloud of (N, 3) points (m, in ``frame_id``) with (N, 3) uint8 colours."""
    return fm.PointCloud(
        timestamp=_stamp(stamp_s),
        frame_id=frame_id,
        pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=fm.Quaternion(w=1.0)),
        point_stride=POINT_DTYPE.itemsize,
        fields=POINT_FIELDS,
        data=packed_points(points, rgb),
    )


def depth_points(frame: RgbdFrame, step: int = CAMERA_CLOUD_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Deproject every ``step``-th pixel of a depth image: (N, 3) float32 points in the camera optical
    frame (m; x right, y down, z forward) and their (N, 3) uint8 colours; pixels without depth dropped."""
    depth = frame.depth[::step, ::step]
    v, u = np.nonzero(depth)
    z = depth[v, u].astype(np.float32) * np.float32(frame.depth_scale_m)
    K = frame.K
    us, vs = u.astype(np.float32) * step, v.astype(np.float32) * step
    x = (us - np.float32(K[0, 2])) * z / np.float32(K[0, 0])
    y = (vs - np.float32(K[1, 2])) * z / np.float32(K[1, 1])
    rgb = frame.color[::step, ::step][v, u]
    return np.stack([x, y, z], axis=1), rgb


class FoxgloveChannels:
    """Turns decoded bus messages into Foxglove messages (see the module docstring for the table).

    calibration: the wrist calibration the backend runs with (T_f_p, T_p_cl, T_cl_cr) for the frame
    tree; None leaves out the flange and camera frames (the probe is then a child of the base).
    """

    def __init__(self, calibration: Calibration | None) -> None:
        self.calibration = calibration
        self.schemas = _schema_table()
        self._T_p_f = None if calibration is None else np.linalg.inv(calibration.T_f_p)
        self._tip_b: np.ndarray | None = None  # the newest probe tip in {b} (m), for arrows
        self._handlers: dict[type[Message], Callable[[Any, str], list[Converted]]] = {
            BmodeFrame: self._bmode,
            SurfaceEstimate: self._surface,
            RgbdFrame: self._rgbd,
            RobotState: self._robot_state,
            ControlStatus: self._status,
            ImageScore: self._score,
            Event: self._event,
            Truth: self._truth,
        }

    def wants(self, relative_key: str) -> bool:
        """Whether a bus key (relative to the prefix) has a Foxglove view: every key but the full-rate
        robot state and the joint command (their 100 Hz display rate is ``robot/state_low``)."""
        return relative_key not in ("robot/state", "robot/command") and not relative_key.startswith(
            ("teleop/", "alive/")
        )

    def convert(self, msg: Message, relative_key: str) -> list[Converted]:
        """The Foxglove messages for one decoded bus message (possibly none)."""
        handler = self._handlers.get(type(msg))
        return handler(msg, relative_key) if handler is not None else []

    def _out(self, topic: str, schema: str, message: Any) -> Converted:
        return Converted(topic, self.schemas[schema], message.encode())

    def _json(self, topic: str, schema: str, values: dict[str, Any]) -> Converted:
        data = json.dumps(values, separators=(",", ":"), allow_nan=False).encode()
        return Converted(topic, self.schemas[schema], data)

    # -- per message type

    def _bmode(self, msg: BmodeFrame, key: str) -> list[Converted]:
        ok, jpeg = cv2.imencode(
            ".jpg", np.ascontiguousarray(msg.pixels), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
        )
        if not ok:
            raise ValueError(f"JPEG encoding of a {msg.pixels.shape} B-mode frame failed")
        image = fm.CompressedImage(
            timestamp=_stamp(msg.stamp_s), frame_id="probe", data=jpeg.tobytes(), format="jpeg"
        )
        return [self._out(BMODE_TOPIC, "CompressedImage", image)]

    def _surface(self, msg: SurfaceEstimate, key: str) -> list[Converted]:
        out: list[Converted] = []
        if len(msg.cloud_b):
            cloud = point_cloud(msg.stamp_s, "base", msg.cloud_b, msg.cloud_rgb)
            out.append(self._out(SURFACE_CLOUD_TOPIC, "PointCloud", cloud))
        if msg.valid:
            stamp = _stamp(msg.stamp_s)
            tf = fm.FrameTransforms(transforms=[_frame_transform(stamp, "base", "surface", msg.T_b_l)])
            out.append(self._out(TF_TOPIC, "FrameTransforms", tf))
            if np.any(msg.normal_b):
                out.append(self._arrow(msg.stamp_s, "normal", msg.tip_b, msg.normal_b))
        return out

    def _rgbd(self, msg: RgbdFrame, key: str) -> list[Converted]:
        frame = CAMERA_FRAMES.get(msg.camera_id, f"camera_{msg.camera_id}")
        points, rgb = depth_points(msg)
        cloud = point_cloud(msg.stamp_s, frame, points, rgb)
        return [self._out(f"{TOPIC_PREFIX}/{frame}/cloud", "PointCloud", cloud)]

    def _robot_state(self, msg: RobotState, key: str) -> list[Converted]:
        T_b_p = msg.T_b_p
        self._tip_b = np.array(T_b_p[:3, 3])
        stamp = _stamp(msg.stamp_s)
        cal = self.calibration
        if cal is None or self._T_p_f is None:
            transforms = [_frame_transform(stamp, "base", "probe", T_b_p)]
        else:
            transforms = [
                _frame_transform(stamp, "base", "flange", T_b_p @ self._T_p_f),
                _frame_transform(stamp, "flange", "probe", cal.T_f_p),
                _frame_transform(stamp, "probe", "camera_left", cal.T_p_cl),
                _frame_transform(stamp, "camera_left", "camera_right", cal.T_cl_cr),
            ]
        f = msg.wrench_p
        force = {
            "stamp_s": msg.stamp_s,
            "fx_n": float(f[0]),
            "fy_n": float(f[1]),
            "fz_n": float(f[2]),
            "force_n": math.hypot(float(f[0]), float(f[1]), float(f[2])),
        }
        return [
            self._out(TF_TOPIC, "FrameTransforms", fm.FrameTransforms(transforms=transforms)),
            self._json(FORCE_TOPIC, "omnitilt.ForceSample", force),
        ]

    def _status(self, msg: ControlStatus, key: str) -> list[Converted]:
        values = {
            "stamp_s": msg.stamp_s,
            "state": msg.state,
            "enabled": msg.enabled,
            "force_n": _finite(msg.force_n),
            "force_setpoint_n": _finite(msg.force_setpoint_n),
            "tilt_deg": _deg(msg.tilt_rad),
            "tilt_target_deg": _deg(msg.tilt_target_rad),
            "inplane_deg": _deg(msg.inplane_rad),
        }
        out = [self._json(CONTROL_TOPIC, "omnitilt.ControlSample", values)]
        if self._tip_b is not None:
            for name, axis in (("probe_axis", msg.a_cur), ("target", msg.a_des)):
                if np.isfinite(axis).all():
                    out.append(self._arrow(msg.stamp_s, name, self._tip_b - ARROW_LENGTH_M * axis, axis))
        return out

    def _score(self, msg: ImageScore, key: str) -> list[Converted]:
        values = {
            "stamp_s": msg.frame_stamp_s,
            "score": msg.score,
            "intensity": msg.intensity,
            "tilt_deg": _deg(msg.tilt_rad),
        }
        return [self._json(SCORE_TOPIC, "omnitilt.ScoreSample", values)]

    def _event(self, msg: Event, key: str) -> list[Converted]:
        log = fm.Log(
            timestamp=_stamp(msg.stamp_s),
            level=EVENT_LEVELS.get(msg.kind, fm.LogLevel.Info),
            message=msg.text,
            name=msg.kind,
        )
        return [self._out(EVENTS_TOPIC, "Log", log)]

    def _truth(self, msg: Truth, key: str) -> list[Converted]:
        values = {
            "stamp_s": msg.stamp_s,
            "tilt_deg": math.degrees(msg.tilt_rad),
            "inplane_deg": math.degrees(msg.inplane_rad),
            "force_n": msg.force_n,
            "in_contact": msg.in_contact,
        }
        return [
            self._json(TRUTH_TOPIC, "omnitilt.TruthSample", values),
            self._arrow(msg.stamp_s, "truth_normal", msg.contact_b, msg.normal_b),
        ]

    def _arrow(self, stamp_s: float, name: str, origin: np.ndarray, direction: np.ndarray) -> Converted:
        """A SceneUpdate replacing entity ``name``: an arrow in {b} from ``origin`` (3,) m along the
        unit ``direction`` (3,)."""
        x, y, z, w = arrow_quaternion(direction)
        r, g, b, a = COLORS[name]
        arrow = fm.ArrowPrimitive(
            pose=fm.Pose(
                position=fm.Vector3(x=float(origin[0]), y=float(origin[1]), z=float(origin[2])),
                orientation=fm.Quaternion(x=x, y=y, z=z, w=w),
            ),
            shaft_length=ARROW_LENGTH_M * 0.8,
            shaft_diameter=ARROW_SHAFT_M,
            head_length=ARROW_LENGTH_M * 0.2,
            head_diameter=ARROW_SHAFT_M * 2.5,
            color=fm.Color(r=r, g=g, b=b, a=a),
        )
        entity = fm.SceneEntity(timestamp=_stamp(stamp_s), frame_id="base", id=name, arrows=[arrow])
        return self._out(ARROWS_TOPIC, "SceneUpdate", fm.SceneUpdate(entities=[entity]))
