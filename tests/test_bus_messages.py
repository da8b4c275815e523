"""Every bus message round-trips; every class of malformed payload is refused with its reason."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from bus import messages as m


def _examples() -> list[m.Message]:
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.2]
    return [
        m.RgbdFrame(
            camera_id="left",
            seq=3,
            stamp_s=12.5,
            depth_scale_m=1e-4,
            K=np.array([[430.0, 0, 424], [0, 430.0, 240], [0, 0, 1]]),
            depth=rng.integers(0, 5000, (48, 64), dtype=np.uint16),
            color=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
        ),
        m.RobotState(
            seq=1, stamp_s=1.0, q=np.zeros(7), dq=np.ones(7) * 0.1, T_b_p=T, wrench_p=np.arange(6.0)
        ),
        m.JointVelocityCommand(seq=2, stamp_s=2.0, dq=np.full(7, -0.05), source_stamp_s=1.9),
        m.BmodeFrame(
            seq=4,
            stamp_s=3.0,
            pixels=rng.integers(0, 255, (64, 80), dtype=np.uint8),
            pixel_spacing_m=np.array([5e-4, 5e-4]),
            fan=np.array([-100.0, 40.0, 0.61, 400.0]),
        ),
        m.TeleopTwist(
            seq=5, stamp_s=4.0, source="spacemouse", v_b=np.array([0.01, 0, 0]), w_b=np.zeros(3), buttons=2
        ),
        m.SurfaceEstimate(
            seq=6,
            stamp_s=5.0,
            valid=True,
            cloud_b=rng.normal(size=(100, 3)).astype(np.float32),
            cloud_rgb=rng.integers(0, 255, (100, 3), dtype=np.uint8),
            T_b_l=T,
            coeffs=np.arange(6.0),
            normal_b=np.array([0.0, 0.0, 1.0]),
            tip_b=np.array([0.5, 0.0, 0.2]),
            rmse_m=2e-4,
            n_inliers=95,
            n_points=100,
        ),
        m.ControlStatus(
            seq=7,
            stamp_s=6.0,
            state="track",
            enabled=True,
            force_n=7.4,
            force_setpoint_n=7.5,
            tilt_rad=0.7,
            tilt_target_rad=0.72,
            inplane_rad=float("nan"),
            a_cur=np.array([0.0, 0.0, -1.0]),
            a_des=np.array([np.nan, np.nan, np.nan]),
            normal_b=np.array([0.0, 0.0, 1.0]),
            surface_age_s=float("inf"),
            streams={"robot": {"rate_hz": 1000.0, "age_s": 0.001, "alive": True}},
            loop={"rate_hz": 999.0},
            safety=[{"code": "stale_camera", "action": "hold", "text": "camera images are late"}],
        ),
        m.ImageScore(
            seq=8, stamp_s=7.0, frame_stamp_s=6.9, tilt_rad=0.3, inplane_rad=0.0, score=0.8, intensity=0.4
        ),
        m.Event(
            seq=9, stamp_s=8.0, kind="transition", text="idle -> approach: operator", data={"from": "idle"}
        ),
        m.Command(name="set_force", args={"newtons": 7.2}, issuer="client-3", role="operator", stamp_s=9.0),
        m.CommandReply(name="set_force", accepted=False, reason="7.2 N is above the limit", state="idle"),
        m.Truth(
            seq=10,
            stamp_s=10.0,
            normal_b=np.array([0.0, 0.0, 1.0]),
            contact_b=np.zeros(3),
            tilt_rad=0.1,
            inplane_rad=0.0,
            force_n=7.0,
            in_contact=True,
            scene="flat",
        ),
    ]


def _equal(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


def test_every_registered_type_has_an_example() -> None:
    assert {type(x).TYPE for x in _examples()} == set(m.message_types())


@pytest.mark.parametrize("msg", _examples(), ids=lambda x: type(x).__name__)
def test_round_trip(msg: m.Message) -> None:
    out = m.decode(msg.encode(), type(msg))
    assert type(out) is type(msg)
    for name, value in vars(msg).items():
        assert _equal(value, getattr(out, name)), name
    # without an expected type the registry picks the class
    assert type(m.decode(msg.encode())) is type(msg)


def _rewrite_header(payload: bytes, edit) -> bytes:
    (hlen,) = struct.unpack_from("<I", payload, 4)
    header = json.loads(payload[8 : 8 + hlen])
    edit(header)
    hb = json.dumps(header).encode()
    return payload[:4] + struct.pack("<I", len(hb)) + hb + payload[8 + hlen :]


ROBOT = _examples()[1]
GOOD = ROBOT.encode()


def _set(path: tuple[str, ...], value):
    def edit(h):
        d = h
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = value

    return edit


def _del(section: str, key: str):
    def edit(h):
        del h[section][key]

    return edit


MALFORMED = {
    "empty": (b"", "", "too short"),
    "bad magic": (b"XXXX" + GOOD[4:], "", "bad magic"),
    "header length beyond payload": (GOOD[:4] + struct.pack("<I", 10**6) + GOOD[8:], "", "exceeds"),
    "header not json": (GOOD[:4] + struct.pack("<I", 3) + b"{{{", "", "not JSON"),
    "unknown type": (_rewrite_header(GOOD, _set(("type",), "nope")), "type", "unknown message type"),
    "wrong schema version": (_rewrite_header(GOOD, _set(("schema",), 99)), "schema", "schema version 99"),
    "missing scalar": (_rewrite_header(GOOD, _del("fields", "stamp_s")), "stamp_s", "is missing"),
    "wrong scalar type": (
        _rewrite_header(GOOD, _set(("fields", "seq"), "seven")),
        "seq",
        "expected an integer",
    ),
    "negative stamp": (_rewrite_header(GOOD, _set(("fields", "stamp_s"), -1.0)), "stamp_s", ">= 0.0"),
    "non-finite scalar": (
        _rewrite_header(GOOD, _set(("fields", "stamp_s"), float("nan"))),
        "stamp_s",
        "finite",
    ),
    "unknown field": (_rewrite_header(GOOD, _set(("fields", "bogus"), 1)), "bogus", "not a field"),
    "truncated arrays": (GOOD[:-8], "wrench_p", "truncated"),
    "trailing bytes": (GOOD + b"\0\0", "", "trailing bytes"),
    "wrong array shape": (
        _rewrite_header(
            GOOD,
            lambda h: (
                h["arrays"].__setitem__(0, ["q", "<f8", [6]])
                or h["arrays"].__setitem__(1, ["dq", "<f8", [8]])
            ),
        ),
        "q",
        "does not match (7)",
    ),
    "wrong array dtype": (
        _rewrite_header(GOOD, lambda h: h["arrays"].__setitem__(0, ["q", "<f4", [14]])),
        "q",
        "float32",
    ),
    "object dtype": (
        _rewrite_header(GOOD, lambda h: h["arrays"].__setitem__(0, ["q", "|O", [7]])),
        "q",
        "invalid dtype",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_payload_names_the_problem(case: str) -> None:
    payload, field, words = MALFORMED[case]
    with pytest.raises(m.MessageError) as info:
        m.decode(payload, m.RobotState)
    assert info.value.field == field
    assert words in str(info.value)


def test_non_finite_array_refused() -> None:
    bad = GOOD[: len(GOOD) - 8] + struct.pack("<d", float("inf"))
    with pytest.raises(m.MessageError, match="wrench_p: contains NaN or infinity"):
        m.decode(bad, m.RobotState)


def test_empty_arrays_round_trip() -> None:
    est = _examples()[5]
    empty = m.replace(est, cloud_b=np.zeros((0, 3), np.float32), cloud_rgb=np.zeros((0, 3), np.uint8))
    out = m.decode(empty.encode(), m.SurfaceEstimate)
    assert out.cloud_b.shape == (0, 3) and out.cloud_rgb.shape == (0, 3)


def test_type_mismatch_refused() -> None:
    with pytest.raises(m.MessageError, match="where 'joint_velocity' was expected"):
        m.decode(GOOD, m.JointVelocityCommand)


def test_encode_validates() -> None:
    with pytest.raises(m.MessageError, match=r"q: shape \(3,\) does not match \(7\)"):
        m.JointVelocityCommand(seq=0, stamp_s=0.0, dq=np.zeros(3)).encode()
    with pytest.raises(m.MessageError, match="not one of"):
        m.Command(name="launch_missiles").encode()
    with pytest.raises(m.MessageError, match="color"):
        m.RgbdFrame(
            camera_id="left",
            seq=0,
            stamp_s=0.0,
            depth_scale_m=1e-4,
            K=np.eye(3),
            depth=np.zeros((4, 5), np.uint16),
            color=np.zeros((4, 6, 3), np.uint8),
        ).encode()
