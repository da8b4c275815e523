"""SpaceMouse driver: raw HID reports through pyspacemouse's real parser → TeleopTwist in {b}."""

from __future__ import annotations

import socket
import struct
import threading
import time
from typing import Any

import numpy as np
import pyspacemouse
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import keys
from bus.messages import TeleopTwist
from bus.session import Bus, open_session
from drivers.base import DriverConfigError, DriverConnectionError
from drivers.spacemouse import PySpaceMouseConfig, make_spacemouse, parse_axes
from drivers.spacemouse.hid import HidSpaceMouse
from drivers.spacemouse.mapping import apply_deadband, buttons_mask, twist_from_axes
from drivers.spacemouse.service import serve

FULL = 350  # raw HID counts at full deflection (pyspacemouse's axis_scale)


class FakeHid:
    """Stands in for an easyhid device: ``read(n)`` hands out queued raw HID reports, then b""."""

    product_string = "SpaceNavigator"
    manufacturer_string = "3Dconnexion"
    release_number = 0x0431
    serial_number = ""

    def __init__(self) -> None:
        self.reports: list[bytes] = []
        self.opened = False
        self.reads_left: int | None = None  # fail (as if unplugged) after this many reads

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.opened = False

    def set_nonblocking(self, _flag: bool) -> None:
        pass

    def read(self, _size: int) -> bytes:
        if self.reads_left is not None:
            if self.reads_left <= 0:
                raise OSError("device unplugged")
            self.reads_left -= 1
        return self.reports.pop(0) if self.reports else b""

    # SpaceNavigator reports: channel 1 translation, 2 rotation, 3 buttons (HID axes: +x right,
    # +y toward the user, +z down)
    def push_translation(self, x: int, y: int, z: int) -> None:
        self.reports.append(bytes([1]) + struct.pack("<hhh", x, y, z))

    def push_rotation(self, rx: int, ry: int, rz: int) -> None:
        self.reports.append(bytes([2]) + struct.pack("<hhh", rx, ry, rz))

    def push_buttons(self, bits: int) -> None:
        self.reports.append(bytes([3, bits, 0, 0, 0, 0, 0]))


def _mouse(**cfg: Any) -> tuple[HidSpaceMouse, FakeHid]:
    """A driver on pyspacemouse's own SpaceMouseDevice and parser, fed by a fake HID device."""
    spec = pyspacemouse.get_device_specs()["SpaceNavigator"]
    info = pyspacemouse.apply_axis_convention(spec, pyspacemouse.AxisConvention.HID_Z_UP)
    hid = FakeHid()
    return HidSpaceMouse(PySpaceMouseConfig(**cfg), device=pyspacemouse.SpaceMouseDevice(info, hid)), hid


def test_raw_reports_become_lateral_twist_in_base_frame() -> None:
    mouse, hid = _mouse(deadband=0.0)
    with mouse:
        assert hid.opened
        # half deflection to the right (+x) and toward the user (HID +y = away is negative in z-up)
        hid.push_translation(FULL // 2, FULL // 2, -FULL)
        hid.push_rotation(0, 0, FULL)
        hid.push_buttons(0b10)
        tw = mouse.read()
    assert isinstance(tw, TeleopTwist)
    np.testing.assert_allclose(tw.v_b, [0.5 * 0.010, -0.5 * 0.010, 0.0], atol=1e-4)  # z not mapped by default
    np.testing.assert_allclose(tw.w_b, 0.0)  # rotations not mapped by default
    assert tw.buttons == 0b10  # second button (RIGHT)
    assert tw.source == "spacemouse"
    assert not hid.opened  # closed on exit


def test_every_queued_report_is_taken_in_by_one_read() -> None:
    mouse, hid = _mouse(deadband=0.0)
    with mouse:
        for x in range(0, FULL + 1, 10):
            hid.push_translation(x, 0, 0)
        tw = mouse.read()
        assert not hid.reports
        np.testing.assert_allclose(tw.v_b[0], 0.010, atol=1e-6)  # the newest report, not the oldest
        seq0 = tw.seq
        assert mouse.read().seq == seq0 + 1


def test_axis_map_signs_angular_and_speed() -> None:
    mouse, hid = _mouse(
        axes=parse_axes("x=-y,y=x,rz=yaw"), deadband=0.0, max_speed_mps=0.02, max_angular_rad_s=0.2
    )
    with mouse:
        hid.push_translation(FULL, -FULL // 2, 0)  # right, and away from the user
        hid.push_rotation(0, 0, -FULL)  # HID yaw clockwise-from-above negative → z-up yaw positive
        tw = mouse.read()
    np.testing.assert_allclose(tw.v_b, [-0.5 * 0.02, 1.0 * 0.02, 0.0], atol=1e-4)
    np.testing.assert_allclose(tw.w_b, [0.0, 0.0, 0.2], atol=1e-4)


def test_deadband_keeps_a_resting_hand_still() -> None:
    mouse, hid = _mouse(deadband=0.1)
    with mouse:
        hid.push_translation(int(0.08 * FULL), -int(0.05 * FULL), 0)
        tw = mouse.read()
    np.testing.assert_array_equal(tw.v_b, 0.0)


@settings(deadline=None, max_examples=40)
@given(st.floats(-1.5, 1.5), st.floats(0.0, 0.9))
def test_deadband_is_continuous_monotone_and_bounded(v: float, d: float) -> None:
    out = apply_deadband(v, d)
    assert -1.0 <= out <= 1.0
    if abs(v) < d:
        assert out == 0.0
    else:
        assert np.sign(out) == np.sign(v) or out == 0.0
    assert abs(apply_deadband(d, d)) < 1e-12  # no jump at the edge
    assert apply_deadband(1.0, d) == pytest.approx(1.0)


def test_twist_from_axes_and_buttons_mask() -> None:
    v, w = twist_from_axes(
        {"x": 1.0, "y": 0.0, "z": 0.3, "roll": 0.0, "pitch": 0.5, "yaw": 0.0},
        parse_axes("z=-z,ry=pitch"),
        deadband=0.0,
        max_speed_mps=0.01,
        max_angular_rad_s=0.1,
    )
    np.testing.assert_allclose(v, [0.0, 0.0, -0.003])
    np.testing.assert_allclose(w, [0.0, 0.05, 0.0])
    assert buttons_mask([1, 0, 1]) == 0b101


@pytest.mark.parametrize(
    ("text", "needle"),
    [("x=q", "SOURCE"), ("w=x", "TARGET"), ("x=x,x=y", "twice"), ("xx", "TARGET=")],
)
def test_bad_axis_maps_are_refused_with_the_valid_names(text: str, needle: str) -> None:
    with pytest.raises(DriverConfigError, match=needle):
        parse_axes(text)


def test_bad_options_are_refused() -> None:
    with pytest.raises(DriverConfigError, match=r"deadband 0\.95"):
        PySpaceMouseConfig(deadband=0.95)
    with pytest.raises(DriverConfigError, match="max speed 500 mm/s"):
        PySpaceMouseConfig(max_speed_mps=0.5)
    mouse = make_spacemouse(PySpaceMouseConfig(device_name="NoSuchMouse"))
    with pytest.raises(DriverConfigError, match="SpaceNavigator"):
        mouse.connect()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_publishes_on_the_bus_and_ends_with_a_still_twist() -> None:
    mouse, hid = _mouse(deadband=0.0, rate_hz=100.0)
    hid.push_translation(FULL, 0, 0)
    hub = f"tcp/127.0.0.1:{_free_port()}"
    got: list[TeleopTwist] = []
    alive: list[tuple[str, bool]] = []
    seen = threading.Event()
    stop = threading.Event()

    def on_twist(msg: TeleopTwist) -> None:
        got.append(msg)
        if len(got) >= 5:
            seen.set()

    with open_session(hub=hub) as s_drv, open_session(hub=hub) as s_cli:
        drv, cli = Bus(s_drv), Bus(s_cli)
        cli.subscribe(keys.TELEOP, on_twist)
        cli.watch_alive(lambda name, up: alive.append((name, up)))
        result: list[int] = []
        th = threading.Thread(target=lambda: result.append(serve(mouse, drv, stop)))
        th.start()
        assert seen.wait(10.0)
        stop.set()
        th.join(10.0)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and np.any(got[-1].v_b != 0.0):
            time.sleep(0.01)
        drv.close()
        cli.close()
    assert result == [0]
    assert ("spacemouse", True) in alive
    np.testing.assert_allclose(got[0].v_b, [0.010, 0.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(got[-1].v_b, 0.0)  # the last word is "stand still"
    seqs = [g.seq for g in got]
    assert seqs == sorted(seqs)


def test_a_lost_device_ends_serve_with_a_failure_and_a_still_twist() -> None:
    mouse, hid = _mouse(deadband=0.0, rate_hz=100.0)
    hid.push_translation(FULL, 0, 0)
    hid.reads_left = 200  # a couple of seconds of twists, then the device is gone
    hub = f"tcp/127.0.0.1:{_free_port()}"
    got: list[TeleopTwist] = []
    with open_session(hub=hub) as s_drv, open_session(hub=hub) as s_cli:
        drv, cli = Bus(s_drv), Bus(s_cli)
        cli.subscribe(keys.TELEOP, got.append)
        assert serve(mouse, drv, threading.Event()) == 1
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (got and np.all(got[-1].v_b == 0.0)):
            time.sleep(0.01)
        drv.close()
        cli.close()
    assert any(g.v_b[0] > 0 for g in got)  # it was publishing the deflection ...
    assert np.all(got[-1].v_b == 0.0)  # ... and its last word is "stand still"
    with pytest.raises(DriverConnectionError, match="not connected"):
        mouse.read()
