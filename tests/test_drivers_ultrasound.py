"""Ultrasound driver: B-mode frames from a video written here with cv2.VideoWriter, and from a folder."""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from bus import keys
from bus.messages import BmodeFrame
from bus.session import Bus, open_session
from drivers.base import DriverConfigError, DriverConnectionError, EndOfRecording
from drivers.ultrasound import GrabberConfig, UltrasoundReplayConfig, make_ultrasound, parse_capture
from drivers.ultrasound.bmode import default_fan
from drivers.ultrasound.service import serve

W, H, N = 96, 72, 5
CROP = (16, 8, 64, 48)  # x, y, width, height
SPACING = (0.3e-3, 0.25e-3)


def _pictures(seed: int) -> list[np.ndarray]:
    """Scanner screen grabs (H, W, 3) BGR: a gray image area with the frame index in its corner,
    surrounded by a coloured UI border that the crop removes."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(N):
        pic = np.zeros((H, W, 3), np.uint8)
        pic[:, :] = (0, 120, 255)  # orange UI
        area = rng.integers(0, 256, size=(CROP[3], CROP[2]), dtype=np.uint8)
        area[0, 0] = 40 * i
        pic[CROP[1] : CROP[1] + CROP[3], CROP[0] : CROP[0] + CROP[2]] = area[:, :, None]
        out.append(pic)
    return out


def _expected(pic: np.ndarray) -> np.ndarray:
    x, y, w, h = CROP
    return cv2.cvtColor(pic[y : y + h, x : x + w], cv2.COLOR_BGR2GRAY)


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[np.ndarray]]:
    pics = _pictures(seed=3)
    path = tmp_path_factory.mktemp("us") / "scan.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (W, H))  # lossless
    assert writer.isOpened()
    for p in pics:
        writer.write(p)
    writer.release()
    return path, pics


def _read_all(cfg: UltrasoundReplayConfig, n: int | None = None) -> list[BmodeFrame]:
    out: list[BmodeFrame] = []
    with make_ultrasound(cfg) as us:
        while n is None or len(out) < n:
            try:
                out.append(us.read())
            except EndOfRecording:
                break
    return out


def test_video_replay_crops_grays_and_attaches_geometry(video: tuple[Path, list[np.ndarray]]) -> None:
    path, pics = video
    fan = (-20.0, 31.5, math.radians(35.0), 70.0)
    frames = _read_all(UltrasoundReplayConfig(file=path, spacing_m=SPACING, crop=CROP, fan=fan))
    assert [f.seq for f in frames] == list(range(N))
    for pic, f in zip(pics, frames):
        assert f.pixels.shape == (CROP[3], CROP[2]) and f.pixels.dtype == np.uint8
        np.testing.assert_array_equal(f.pixels, _expected(pic))
        np.testing.assert_allclose(f.pixel_spacing_m, SPACING)
        np.testing.assert_allclose(f.fan, fan)
        f.validate()
    stamps = [f.stamp_s for f in frames]
    assert stamps == sorted(stamps) and stamps[0] > time.time() - 60


def test_default_fan_reaches_the_bottom_corners(video: tuple[Path, list[np.ndarray]]) -> None:
    path, _ = video
    (f,) = _read_all(UltrasoundReplayConfig(file=path, spacing_m=SPACING, crop=CROP), n=1)
    row, col, half, radius = f.fan
    h, w = f.pixels.shape
    assert (row, col) == (0.0, (w - 1) / 2)
    assert math.tan(half) == pytest.approx((w / 2) / h)
    assert radius == pytest.approx(math.hypot(h, w / 2))
    assert tuple(f.fan) == default_fan(h, w)


def test_folder_replay_in_name_order_and_loop(tmp_path: Path) -> None:
    pics = _pictures(seed=5)
    for i, p in enumerate(pics):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), p)
    (tmp_path / "notes.txt").write_text("not an image")
    frames = _read_all(
        UltrasoundReplayConfig(file=tmp_path, fps=200.0, loop=True, spacing_m=SPACING, crop=CROP), n=2 * N + 1
    )
    order = [int(f.pixels[0, 0]) for f in frames]
    want = [int(_expected(p)[0, 0]) for p in pics]
    assert order == want + want + want[:1]
    assert [f.seq for f in frames] == list(range(2 * N + 1))


def test_whole_picture_without_crop(video: tuple[Path, list[np.ndarray]]) -> None:
    path, pics = video
    (f,) = _read_all(UltrasoundReplayConfig(file=path, spacing_m=SPACING), n=1)
    np.testing.assert_array_equal(f.pixels, cv2.cvtColor(pics[0], cv2.COLOR_BGR2GRAY))


def test_crop_outside_the_picture_is_refused_at_connect(video: tuple[Path, list[np.ndarray]]) -> None:
    path, _ = video
    us = make_ultrasound(UltrasoundReplayConfig(file=path, spacing_m=SPACING, crop=(50, 0, 64, 48)))
    with pytest.raises(DriverConfigError, match=r"crop \(50, 0, 64, 48\).*exceeds the 96x72 picture"):
        us.connect()


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"spacing_m": (0.0, 0.3e-3)}, "pixel spacing"),
        ({"spacing_m": SPACING, "crop": (0, 0, 0, 10)}, "crop"),
        ({"spacing_m": SPACING, "fan": (0.0, 10.0, math.radians(95), 50.0)}, "half angle in"),
    ],
)
def test_bad_geometry_is_refused(video: tuple[Path, list[np.ndarray]], kwargs: dict, needle: str) -> None:
    with pytest.raises(DriverConfigError, match=needle):
        UltrasoundReplayConfig(file=video[0], **kwargs)


def test_replay_source_checks(tmp_path: Path) -> None:
    with pytest.raises(DriverConfigError, match="does not exist"):
        UltrasoundReplayConfig(file=tmp_path / "missing.avi", spacing_m=SPACING)
    with pytest.raises(DriverConfigError, match="needs --fps"):
        UltrasoundReplayConfig(file=tmp_path, spacing_m=SPACING)
    with pytest.raises(DriverConfigError, match="holds no images"):
        UltrasoundReplayConfig(file=tmp_path, spacing_m=SPACING, fps=10.0)


def test_grabber_options_and_a_missing_device() -> None:
    assert GrabberConfig(device="2", spacing_m=SPACING).source == 2
    with pytest.raises(DriverConfigError, match="not a /dev/videoN path or an index"):
        GrabberConfig(device="video0", spacing_m=SPACING)
    assert str(parse_capture("1920x1080@30")) == "1920x1080@30"
    with pytest.raises(DriverConfigError, match="WIDTHxHEIGHT@FPS"):
        parse_capture("1920x1080")
    us = make_ultrasound(GrabberConfig(device="/dev/video-none", spacing_m=SPACING))
    with pytest.raises(DriverConnectionError, match="cannot open the frame grabber /dev/video-none"):
        us.connect()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_publishes_bmode_frames(video: tuple[Path, list[np.ndarray]]) -> None:
    path, pics = video
    us = make_ultrasound(UltrasoundReplayConfig(file=path, spacing_m=SPACING, crop=CROP))
    hub = f"tcp/127.0.0.1:{_free_port()}"
    got: list[BmodeFrame] = []
    alive: list[tuple[str, bool]] = []
    with open_session(hub=hub) as s_drv, open_session(hub=hub) as s_cli:
        drv, cli = Bus(s_drv), Bus(s_cli)
        cli.subscribe(keys.BMODE, got.append)
        cli.watch_alive(lambda name, up: alive.append((name, up)))
        time.sleep(0.3)  # let the subscriber's declaration reach the driver's session
        assert serve(us, drv, threading.Event()) == 0
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and len(got) < N:
            time.sleep(0.01)
        drv.close()
        cli.close()
    assert [f.seq for f in got] == list(range(N))
    np.testing.assert_array_equal(got[-1].pixels, _expected(pics[-1]))
    assert ("ultrasound", True) in alive
