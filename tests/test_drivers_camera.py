"""D405 camera driver, tested against RealSense recordings made here with rs.software_device + rs.recorder
(pyrealsense2 2.59 writes ROS 2 .db3) and played back through the driver's own pipeline code path."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs
import pytest

from bus import keys
from bus.messages import RgbdFrame
from bus.session import Bus, open_session
from drivers.base import DriverConfigError, DriverConnectionError, EndOfRecording, MissingSDKError
from drivers.camera import RealSenseCameraConfig, RealSenseReplayConfig, make_camera, parse_mode
from drivers.camera.d405 import D405Mode
from drivers.camera.realsense import select_serial
from drivers.camera.service import serve

W, H, FPS = 424, 240, 30
DEPTH_UNITS = 1e-4
N_FRAMES = 6


def _intrinsics(fx: float, fy: float, ppx: float, ppy: float) -> rs.intrinsics:
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, fx, fy, ppx, ppy
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


def _frames(seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Depth (H, W) uint16 mostly 0.1–0.5 m with a near patch below min-Z, colour (H, W, 3) uint8; the
    frame index is written into both (depth[0, 0] = 1000 + i, colour[0, 0] = i) to check pairing."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(N_FRAMES):
        depth = rng.integers(1000, 5000, size=(H, W), dtype=np.uint16)
        depth[100:110, 100:110] = 250  # 25 mm: closer than the 424x240 min-Z (40 mm)
        depth[0, 0] = 1000 + i
        color = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        color[0, 0] = i
        out.append((depth, color))
    return out


def record(
    path: Path,
    frames: list[tuple[np.ndarray, np.ndarray]],
    *,
    depth_intr: rs.intrinsics,
    color_intr: rs.intrinsics | None = None,
    with_color: bool = True,
) -> None:
    """Write a D405-like recording: one "Stereo Module" sensor with z16 depth and rgb8 colour."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Intel RealSense D405")
    dev.register_info(rs.camera_info.serial_number, "000000000001")
    sensor = dev.add_sensor("Stereo Module")
    sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS)

    def stream(
        kind: rs.stream, uid: int, fmt: rs.format, bpp: int, intr: rs.intrinsics
    ) -> rs.video_stream_profile:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = (
            kind,
            0,
            uid,
            W,
            H,
            FPS,
            bpp,
            fmt,
        )
        vs.intrinsics = intr
        return sensor.add_video_stream(vs)

    dp = stream(rs.stream.depth, 0, rs.format.z16, 2, depth_intr)
    profiles = [dp]
    if with_color:
        cp = stream(rs.stream.color, 1, rs.format.rgb8, 3, color_intr or depth_intr)
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        dp.register_extrinsics_to(cp, ext)
        profiles.append(cp)
    profiles = [p.as_video_stream_profile() for p in profiles]
    recorder = rs.recorder(str(path), dev)
    sensor.open(profiles)
    sensor.start(lambda _f: None)
    for i, (depth, color) in enumerate(frames):
        for prof, arr, bpp in zip(profiles, (depth, color), (2, 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = arr, bpp, W * bpp
            f.timestamp, f.frame_number, f.profile = i * 1000.0 / FPS, i, prof
            f.domain = rs.timestamp_domain.hardware_clock
            if bpp == 2:
                f.depth_units = DEPTH_UNITS
            sensor.on_video_frame(f)
    sensor.stop()
    sensor.close()
    del recorder  # closing the recorder finishes the file


K_DEPTH = (300.5, 301.25, 211.75, 119.5)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[np.ndarray, np.ndarray]]]:
    frames = _frames(seed=7)
    path = tmp_path_factory.mktemp("rec") / "left.db3"
    record(path, frames, depth_intr=_intrinsics(*K_DEPTH))
    return path, frames


def _replay(path: Path, **kw: object) -> object:
    return make_camera(RealSenseReplayConfig(camera_id="left", file=path, realtime=False, **kw))  # type: ignore[arg-type]


def test_replay_round_trips_frames_intrinsics_and_depth_scale(recording: tuple[Path, list]) -> None:
    path, frames = recording
    cam = _replay(path)
    got: list[RgbdFrame] = []
    with cam:  # type: ignore[attr-defined]
        assert "424x240@30" in cam.describe() and "colour registered" in cam.describe()  # type: ignore[attr-defined]
        with pytest.raises(EndOfRecording, match=f"after {N_FRAMES} frames"):
            while True:
                got.append(cam.read())  # type: ignore[attr-defined]
    assert [f.seq for f in got] == list(range(N_FRAMES))
    fx, fy, cx, cy = K_DEPTH
    for (depth, color), f in zip(frames, got):
        assert f.camera_id == "left"
        assert f.depth_scale_m == pytest.approx(DEPTH_UNITS, rel=1e-6)
        np.testing.assert_allclose(f.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], rtol=1e-6)
        want = depth.copy()
        want[want < 400] = 0  # below min-Z 40 mm → no data
        np.testing.assert_array_equal(f.depth, want)
        np.testing.assert_array_equal(f.color, color)
        assert f.stamp_s > time.time() - 60  # replay stamps are the present, not the recording's past
        f.validate()


def test_min_z_mask_can_be_turned_off(recording: tuple[Path, list]) -> None:
    path, frames = recording
    with _replay(path, mask_below_min_z=False) as cam:  # type: ignore[attr-defined]
        f = cam.read()
    np.testing.assert_array_equal(f.depth, frames[0][0])


def test_looping_replay_keeps_depth_and_colour_paired(recording: tuple[Path, list]) -> None:
    path, _ = recording
    with _replay(path, loop=True) as cam:  # type: ignore[attr-defined]
        got = [cam.read() for _ in range(2 * N_FRAMES + 2)]
    assert [f.seq for f in got] == list(range(len(got)))
    indices = [int(f.color[0, 0, 0]) for f in got]
    assert indices[: N_FRAMES + 2] == [*range(N_FRAMES), 0, 1]
    for f in got:  # the frameset the SDK's syncer emits at the wrap (new depth + old colour) is dropped
        assert int(f.depth[0, 0]) - 1000 == int(f.color[0, 0, 0])


def test_colour_with_other_intrinsics_is_aligned_to_depth(tmp_path: Path) -> None:
    depth = np.full((H, W), 3000, np.uint16)
    color = np.zeros((H, W, 3), np.uint8)
    color[:, 262:287] = 200  # colour camera fx 250; the same rays land on depth columns 272..301 (fx 300)
    path = tmp_path / "unregistered.db3"
    record(
        path,
        [(depth, color)] * 3,
        depth_intr=_intrinsics(300, 300, 212, 120),
        color_intr=_intrinsics(250, 250, 212, 120),
    )
    with _replay(path) as cam:  # type: ignore[attr-defined]
        assert "aligned to depth" in cam.describe()
        f = cam.read()
    row = f.color[120, :, 0]
    assert f.color.shape == (H, W, 3)
    assert row[275:299].min() == 200 and row[:268].max() == 0 and row[306:].max() == 0


def test_recording_without_colour_is_refused_listing_its_streams(tmp_path: Path) -> None:
    path = tmp_path / "depth_only.db3"
    record(path, _frames(seed=1)[:2], depth_intr=_intrinsics(*K_DEPTH), with_color=False)
    cam = _replay(path)
    with pytest.raises(
        DriverConfigError, match=r"no z16 depth \+ rgb8 colour; it offers: Depth z16 424x240@30$"
    ):
        cam.connect()  # type: ignore[attr-defined]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_publishes_every_frame_on_the_camera_key(recording: tuple[Path, list]) -> None:
    path, frames = recording
    cam = make_camera(RealSenseReplayConfig(camera_id="right", file=path, realtime=False))
    hub = f"tcp/127.0.0.1:{_free_port()}"
    got: list[RgbdFrame] = []
    alive: list[tuple[str, bool]] = []
    with open_session(hub=hub) as s_drv, open_session(hub=hub) as s_cli:
        drv, cli = Bus(s_drv), Bus(s_cli)
        cli.subscribe(keys.CAMERA_RGBD, got.append, camera_id="right")
        cli.watch_alive(lambda name, up: alive.append((name, up)))
        time.sleep(0.3)  # let the subscriber's declaration reach the driver's session
        assert serve(cam, drv, threading.Event()) == 0  # ends with the recording
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and len(got) < N_FRAMES:
            time.sleep(0.01)
        drv.close()
        cli.close()
    assert [f.seq for f in got] == list(range(N_FRAMES))
    assert [int(f.color[0, 0, 0]) for f in got] == list(range(N_FRAMES))
    assert all(f.camera_id == "right" for f in got)
    np.testing.assert_array_equal(got[-1].color, frames[-1][1])
    assert ("camera-right", True) in alive


def test_select_serial() -> None:
    d405 = ("Intel RealSense D405", "123")
    d435 = ("Intel RealSense D435", "456")
    assert select_serial([d405, d435], None) == "123"
    assert select_serial([d405, d435], "123") == "123"
    with pytest.raises(DriverConfigError, match="is a Intel RealSense D435, not a RealSense D405"):
        select_serial([d405, d435], "456")
    with pytest.raises(DriverConnectionError, match=r"serial 999 .*connected: Intel RealSense D405 \[123\]"):
        select_serial([d405], "999")
    with pytest.raises(DriverConnectionError, match="no RealSense D405 is connected"):
        select_serial([d435], None)
    with pytest.raises(DriverConfigError, match=r"several D405.*pass --serial"):
        select_serial([d405, ("Intel RealSense D405", "789")], None)


def test_modes_and_options_are_checked() -> None:
    assert parse_mode("848x480@30") == D405Mode(848, 480, 30)
    assert parse_mode("1280x720@15").min_z_m == pytest.approx(0.100)
    with pytest.raises(DriverConfigError, match="valid: 1280x720, 848x480"):
        parse_mode("1920x1080@30")
    with pytest.raises(DriverConfigError, match="not a D405 frame rate"):
        parse_mode("848x480@25")
    with pytest.raises(DriverConfigError, match="WIDTHxHEIGHT@FPS"):
        parse_mode("848*480")
    with pytest.raises(DriverConfigError, match=r"must end in \.db3"):
        RealSenseCameraConfig(camera_id="left", record=Path("/tmp/x.bag"))
    with pytest.raises(DriverConfigError, match="not one of: left, right"):
        RealSenseCameraConfig(camera_id="centre")
    with pytest.raises(DriverConfigError, match="not a RealSense recording"):
        RealSenseReplayConfig(camera_id="left", file=Path("/tmp/x.mp4"))


def test_missing_sdk_names_the_extra(monkeypatch: pytest.MonkeyPatch, recording: tuple[Path, list]) -> None:
    monkeypatch.setitem(__import__("sys").modules, "pyrealsense2", None)
    with pytest.raises(MissingSDKError, match=r"pip install 'omnitilt\[realsense\]'"):
        _replay(recording[0])
