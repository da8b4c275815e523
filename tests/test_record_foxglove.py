"""The recorder on a real loopback bus: every bus message is recorded exactly, the Foxglove channels
beside them decode with Foxglove's schemas (protobuf from the schema records, JSON series), each
file carries its configuration, calibration, scenario and recording settings, and at full rates the
writer keeps up (no drops, recorded count = published count per key)."""

from __future__ import annotations

import json
import math
import time

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from backend.config import BackendConfig
from backend.recorder import Recorder, flat_metadata
from bus import keys
from bus import messages as m
from bus.calibration import load_calibration
from bus.session import Bus, open_session
from omnitilt.bench.record import FULL_RATES_HZ, bench
from tests.conftest import poll_until

RNG = np.random.default_rng(3)


def _pose() -> np.ndarray:
    c, s = math.cos(0.3), math.sin(0.3)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # probe z down, into the body
    T[:3, 3] = [0.45, 0.05, 0.22]
    return T


T_B_P = _pose()
NORMAL = np.array([0.0, math.sin(0.1), math.cos(0.1)])
CLOUD = RNG.normal(0.0, 0.05, (500, 3)).astype(np.float32)
CLOUD_RGB = RNG.integers(0, 255, (500, 3), dtype=np.uint8)
PIXELS = cv2.GaussianBlur(RNG.integers(0, 255, (300, 400), dtype=np.uint8), (9, 9), 3.0)
DEPTH = np.full((240, 424), 1500, np.uint16)
DEPTH[:10] = 0  # no data in the first rows
K = np.array([[212.0, 0.0, 212.0], [0.0, 212.0, 120.0], [0.0, 0.0, 1.0]])


def sample_messages(t: float, seq: int) -> list[tuple[keys.Key, m.Message, dict[str, str]]]:
    """One of each message that has a Foxglove view, plus the full-rate robot state and command."""
    state = m.RobotState(
        seq=seq,
        stamp_s=t,
        q=np.zeros(7),
        dq=np.zeros(7),
        T_b_p=T_B_P,
        wrench_p=np.array([0.5, 0, 6.0, 0, 0, 0]),
    )
    return [
        (keys.ROBOT_STATE, state, {}),
        (keys.ROBOT_STATE_LOW, state, {}),
        (keys.ROBOT_COMMAND, m.JointVelocityCommand(seq=seq, stamp_s=t, dq=np.zeros(7)), {}),
        (
            keys.BMODE,
            m.BmodeFrame(
                seq=seq,
                stamp_s=t,
                pixels=PIXELS,
                pixel_spacing_m=np.array([2e-4, 2e-4]),
                fan=np.array([-20.0, 200.0, 0.6, 320.0]),
            ),
            {},
        ),
        (
            keys.SURFACE,
            m.SurfaceEstimate(
                seq=seq,
                stamp_s=t,
                valid=True,
                cloud_b=CLOUD,
                cloud_rgb=CLOUD_RGB,
                T_b_l=T_B_P,
                coeffs=np.zeros(6),
                normal_b=NORMAL,
                tip_b=T_B_P[:3, 3],
            ),
            {},
        ),
        (
            keys.CAMERA_RGBD,
            m.RgbdFrame(
                camera_id="left",
                seq=seq,
                stamp_s=t,
                depth_scale_m=1e-4,
                K=K,
                depth=DEPTH,
                color=np.zeros((240, 424, 3), np.uint8),
            ),
            {"camera_id": "left"},
        ),
        (
            keys.STATUS,
            m.ControlStatus(
                seq=seq,
                stamp_s=t,
                state="track",
                enabled=True,
                force_n=6.0,
                force_setpoint_n=5.0,
                tilt_rad=math.radians(10.0),
                tilt_target_rad=math.radians(12.0),
                inplane_rad=0.0,
                a_cur=T_B_P[:3, 2],
                a_des=-NORMAL,
                normal_b=NORMAL,
                surface_age_s=0.02,
            ),
            {},
        ),
        (
            keys.SCORE,
            m.ImageScore(
                seq=seq, stamp_s=t, frame_stamp_s=t, tilt_rad=0.2, inplane_rad=0.0, score=0.7, intensity=90.0
            ),
            {},
        ),
        (keys.EVENT, m.Event(seq=seq, stamp_s=t, kind="transition", text="sweep → lock: best found"), {}),
        (
            keys.TRUTH,
            m.Truth(
                seq=seq,
                stamp_s=t,
                normal_b=NORMAL,
                contact_b=T_B_P[:3, 3],
                tilt_rad=0.19,
                inplane_rad=0.01,
                force_n=5.8,
                in_contact=True,
                scene="flat",
            ),
            {},
        ),
    ]


@pytest.fixture
def two_buses(bus_endpoint):
    """(publishing bus, recording session): two sessions on a fresh loopback hub."""
    with open_session(bus_endpoint) as rec_session, open_session(bus_endpoint) as pub_session:
        pub = Bus(pub_session)
        time.sleep(0.3)  # the two peers connect
        yield pub, rec_session
        pub.close()


def _record(
    tmp_path, rec_session, pub: Bus, publish, *, rgbd_every: int = 1, expect: int
) -> tuple[Recorder, str]:
    rec = Recorder(
        rec_session,
        keys.PREFIX,
        tmp_path,
        rgbd_every=rgbd_every,
        calibration=load_calibration(),
        metadata={"config": flat_metadata(BackendConfig())},
    )
    info = rec.start("fox", scenario={"name": "flat", "profile": "bench"})
    probe = pub.session.declare_publisher(f"{keys.PREFIX}/probe")  # any key under the recorder's prefix
    try:  # the recorder's subscription has reached the publishing session: nothing sent is lost
        assert poll_until(lambda: probe.matching_status.matching, 10.0), "the recorder never subscribed"
    finally:
        probe.undeclare()
    publish()
    assert poll_until(lambda: rec.info()["messages"] >= expect, 10.0), rec.info()
    end = rec.stop()
    assert end["dropped"] == 0 and end["messages"] == expect, end
    return rec, info["path"]


def test_foxglove_channels_decode_beside_the_exact_bus_messages(tmp_path, two_buses):
    pub, rec_session = two_buses
    sent = sample_messages(1.7e9, 1)
    rec, path = _record(
        tmp_path,
        rec_session,
        pub,
        lambda: [pub.publish(k, msg, **parts) for k, msg, parts in sent],
        expect=len(sent),
    )
    assert rec.info()["skipped"] == 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        topics = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        metadata = {md.name: md.metadata for md in reader.iter_metadata()}
        decoded = {}
        raw = {}
        for _schema, channel, _message, proto in reader.iter_decoded_messages(
            topics=[t for t in topics if t.startswith("/foxglove/") and topics[t].startswith("foxglove.")]
        ):
            decoded.setdefault(channel.topic, []).append(proto)
        for _schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                decoded.setdefault(channel.topic, []).append(json.loads(message.data))
            elif channel.message_encoding == "omnitilt-otm1":
                raw[channel.topic] = message.data

    assert {t: n for t, n in topics.items() if t.startswith("/foxglove/")} == {
        "/foxglove/bmode": "foxglove.CompressedImage",
        "/foxglove/surface/cloud": "foxglove.PointCloud",
        "/foxglove/camera_left/cloud": "foxglove.PointCloud",
        "/foxglove/tf": "foxglove.FrameTransforms",
        "/foxglove/arrows": "foxglove.SceneUpdate",
        "/foxglove/events": "foxglove.Log",
        "/foxglove/series/force": "omnitilt.ForceSample",
        "/foxglove/series/control": "omnitilt.ControlSample",
        "/foxglove/series/score": "omnitilt.ScoreSample",
        "/foxglove/series/truth": "omnitilt.TruthSample",
    }
    # the exact bus messages are there, under their keys, and decode to what was sent
    for key, msg, parts in sent:
        got = m.decode(raw[key.full(**parts)])
        assert type(got) is type(msg) and got.seq == msg.seq

    (image,) = decoded["/foxglove/bmode"]
    assert image.format == "jpeg" and image.frame_id == "probe"
    pixels = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert pixels.shape == PIXELS.shape and np.abs(pixels.astype(int) - PIXELS).mean() < 2.0

    (cloud,) = decoded["/foxglove/surface/cloud"]
    assert cloud.frame_id == "base" and cloud.point_stride == 16
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "red", "green", "blue", "alpha"]
    pts = np.frombuffer(cloud.data, np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)]))
    np.testing.assert_array_equal(pts["xyz"], CLOUD)
    np.testing.assert_array_equal(pts["rgba"][:, :3], CLOUD_RGB)

    (camera,) = decoded["/foxglove/camera_left/cloud"]
    cam = np.frombuffer(camera.data, np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)]))["xyz"]
    assert camera.frame_id == "camera_left" and len(cam) == 60 * 106 - 3 * 106  # step 4; rows 0, 4, 8 empty
    np.testing.assert_allclose(cam[:, 2], 0.15, rtol=1e-6)  # 1500 units of 0.1 mm

    transforms = {
        (t.parent_frame_id, t.child_frame_id): t for msg in decoded["/foxglove/tf"] for t in msg.transforms
    }
    assert set(transforms) == {
        ("base", "flange"),
        ("flange", "probe"),
        ("probe", "camera_left"),
        ("camera_left", "camera_right"),
        ("base", "surface"),
    }

    def matrix(t) -> np.ndarray:
        return pose_matrix(t.translation, t.rotation)

    def pose_matrix(p, q) -> np.ndarray:
        """(4, 4) from a Foxglove translation / position and quaternion."""
        x, y, z, w = q.x, q.y, q.z, q.w
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [p.x, p.y, p.z]
        return T

    cal = load_calibration()
    T_b_p = matrix(transforms["base", "flange"]) @ matrix(transforms["flange", "probe"])
    np.testing.assert_allclose(T_b_p, T_B_P, atol=1e-9)  # the chain base → flange → probe is T_b_p
    np.testing.assert_allclose(matrix(transforms["probe", "camera_left"]), cal.T_p_cl, atol=1e-9)

    arrows = {e.id: e for msg in decoded["/foxglove/arrows"] for e in msg.entities}
    assert set(arrows) == {"normal", "probe_axis", "target", "truth_normal"}
    normal_pose = arrows["normal"].arrows[0].pose
    axis = pose_matrix(normal_pose.position, normal_pose.orientation)
    np.testing.assert_allclose(axis[:3, 0], NORMAL, atol=1e-9)  # the arrow's +x is the normal
    (log,) = decoded["/foxglove/events"]
    assert log.message == "sweep → lock: best found" and log.name == "transition"

    (control,) = decoded["/foxglove/series/control"]
    assert control["tilt_deg"] == pytest.approx(10.0) and control["tilt_target_deg"] == pytest.approx(12.0)
    assert control["force_n"] == 6.0 and control["force_setpoint_n"] == 5.0 and control["state"] == "track"
    (force,) = decoded["/foxglove/series/force"]
    assert force["fz_n"] == 6.0 and force["force_n"] == pytest.approx(math.hypot(0.5, 6.0))
    (truth,) = decoded["/foxglove/series/truth"]
    assert truth["tilt_deg"] == pytest.approx(math.degrees(0.19)) and truth["in_contact"] is True

    # the file says what produced it
    assert {"config", "calibration", "recording", "scenario", "scenario_observed"} <= set(metadata)
    assert (
        json.loads(metadata["config"]["workflow.sweep_step_deg"]) == BackendConfig().workflow.sweep_step_deg
    )
    np.testing.assert_allclose(json.loads(metadata["calibration"]["T_f_p"]), cal.T_f_p)
    assert metadata["scenario"] == {"name": "flat", "profile": "bench"}
    assert metadata["scenario_observed"]["scene"] == "flat"
    assert metadata["recording"]["rgbd_every"] == "1"


def test_full_rates_through_the_bus_lose_no_message(tmp_path, two_buses):
    """Two seconds of every key at its device rate, published through zenoh: the recorder writes every
    one (per key) and drops none; the figures are printed."""
    pub, rec_session = two_buses
    seconds = 2.0
    ticks = int(seconds * 1000)
    per_tick: dict[int, list[int]] = {}
    rates = {
        keys.ROBOT_STATE: 1000.0,
        keys.ROBOT_COMMAND: 1000.0,
        keys.ROBOT_STATE_LOW: 100.0,
        keys.TRUTH: 100.0,
        keys.BMODE: 25.0,
        keys.CAMERA_RGBD: 60.0,  # two cameras at 30 Hz
        keys.SURFACE: 30.0,
        keys.STATUS: 20.0,
        keys.SCORE: 25.0,
    }
    templates = {k: (msg, parts) for k, msg, parts in sample_messages(1.7e9, 0)}
    payloads = {k: templates[k][0].encode() for k in rates}
    for i, (_key, hz) in enumerate(rates.items()):
        every = round(1000.0 / hz)
        for tick in range(0, ticks, every):
            per_tick.setdefault(tick, []).append(i)
    key_list = list(rates)
    expected = {
        k.full(**templates[k][1]): len(range(0, ticks, round(1000.0 / hz))) for k, hz in rates.items()
    }
    total = sum(expected.values())
    published = {"wall_s": 0.0}

    def publish() -> None:
        s = pub.session
        names = [k.full(**templates[k][1]) for k in key_list]
        start = time.perf_counter()
        for tick in range(ticks):
            for i in per_tick.get(tick, ()):
                s.put(names[i], payloads[key_list[i]])
            delay = start + (tick + 1) * 1e-3 - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        published["wall_s"] = time.perf_counter() - start

    rgbd = keys.CAMERA_RGBD.full(camera_id="left")
    kept = -(-expected[rgbd] // 10)  # one frame in 10 of each camera is kept, the first of them too
    rec, path = _record(
        tmp_path, rec_session, pub, publish, rgbd_every=10, expect=total - expected[rgbd] + kept
    )
    from omnitilt.recordings import scan

    counts = scan(path).topics()
    expected[rgbd] = kept
    assert {k: counts.get(k, 0) for k in expected} == expected
    print(
        f"\nfull rates: {total} messages published in {published['wall_s']:.2f} s "
        f"({total / published['wall_s']:.0f}/s), recorded {rec.info()['messages']} bus + "
        f"{rec.info()['foxglove']} Foxglove messages, dropped {rec.info()['dropped']}"
    )


def test_the_writer_sustains_more_than_full_rate(tmp_path):
    """The writer alone on two seconds of full-rate traffic (848×480 cameras): the records per second
    it sustains, against what full rate needs."""
    result = bench(2.0, path=tmp_path / "bench.mcap")
    demand = sum(hz / (10 if k.endswith("/rgbd") else 1) for k, hz in FULL_RATES_HZ.items())
    assert result["demand_per_s"] == pytest.approx(demand)
    assert result["skipped"] == 0 and result["records"] == int(demand * 2.0)
    print(
        f"\nwriter: {result['records_per_s']:.0f} records/s sustained (+{result['foxglove']} Foxglove "
        f"messages), full rate {demand:.0f}/s, real-time factor {result['realtime_factor']:.2f}, "
        f"{result['core_share']:.2f} of a core, {result['mb_per_min']:.0f} MB/min"
    )
    # CPU time, not wall time: the machine is shared, and a starved process is slow at anything
    assert result["core_share"] < 0.5


def test_quaternions_of_rotations_and_arrow_directions():
    """The frame transforms' quaternions are the rotations' (every branch of the conversion), and an
    arrow's +x lands on its direction, also opposite to +x."""
    from scipy.spatial.transform import Rotation

    from backend.foxglove_channels import arrow_quaternion, quaternion

    rng = np.random.default_rng(0)
    turns = [Rotation.from_rotvec(np.pi * np.eye(3)[i]) for i in range(3)]  # trace -1: the other branches
    for r in [*turns, *Rotation.random(200, random_state=rng)]:
        want = r.as_quat()
        want = want if want[3] >= 0 else -want
        got = np.array(quaternion(r.as_matrix()))
        assert np.allclose(got, want, atol=1e-9) or np.allclose(got, -want, atol=1e-9)
    for d in ([1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.3, -0.4, 0.5]):
        d = np.array(d) / np.linalg.norm(d)
        np.testing.assert_allclose(
            Rotation.from_quat(arrow_quaternion(d)).apply([1.0, 0.0, 0.0]), d, atol=1e-9
        )
