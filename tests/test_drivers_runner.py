"""``omnitilt driver``: option checking, twin delegation, missing SDKs, and real processes that stop
cleanly on SIGTERM / Ctrl-C."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from bus import keys
from bus.messages import BmodeFrame, RgbdFrame
from bus.session import Bus, open_session
from drivers.runner import main
from tests.test_drivers_camera import _frames, _intrinsics, record

PROCESS_WAIT_S = 60.0  # start-up includes importing numpy, zenoh and the SDKs on a possibly busy machine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (
            ["camera", "--backend", "real", "--file", "x.db3"],
            "option --file does not apply to camera --backend real",
        ),
        (["camera", "--backend", "replay", "--camera-id", "left"], "needs --file"),
        (
            ["camera", "--backend", "real", "--camera-id", "middle"],
            "camera id 'middle' is not one of: left, right",
        ),
        (["camera", "--backend", "real", "--camera-id", "left", "--mode", "640x480@30"], "valid: 1280x720"),
        (["camera", "--backend", "sim", "--camera-id", "left"], "options are: --scenario, --set"),
        (["robot", "--backend", "real"], "needs --host"),
        (["robot", "--backend", "real", "--host", "h", "--realtime", "soft"], "not one of: enforce, ignore"),
        (
            ["robot", "--backend", "real", "--host", "h", "--max-joint-velocity", "1,2"],
            "1 or 7 comma-separated",
        ),
        (["ultrasound", "--backend", "real", "--device", "/dev/video0"], "needs --spacing-mm"),
        (
            ["ultrasound", "--backend", "real", "--device", "0", "--spacing-mm", "0.3", "--crop", "1,2,3"],
            "4 comma",
        ),
        (
            ["ultrasound", "--backend", "replay", "--file", "/nonexistent.avi", "--spacing-mm", "0.3"],
            "does not exist",
        ),
        (["spacemouse", "--backend", "real", "--axes", "x=q"], "SOURCE in x, y, z, roll, pitch, yaw"),
        (["spacemouse", "--backend", "none", "--axes", "x=x"], "its options are: --allow-remote"),
        (["spacemouse", "--backend", "none", "--bus", "tcp/10.1.2.3:7447"], "is not on loopback"),
        (["twin", "--allow-remote"], "does not apply to twin"),
    ],
)
def test_wrong_options_are_refused_naming_the_valid_ones(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_argparse_choices_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["camera", "--backend", "fake"]) == 2
    assert "invalid choice: 'fake' (choose from 'real', 'sim', 'replay')" in capsys.readouterr().err
    assert main([]) == 2
    assert "choose a device kind: camera, robot, ultrasound, spacemouse, twin" in capsys.readouterr().err
    assert main(["--help"]) == 0
    assert "camera,robot,ultrasound,spacemouse,twin" in capsys.readouterr().out


def test_missing_sdk_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "franky", None)
    assert main(["robot", "--backend", "real", "--host", "172.16.0.2"]) == 2
    assert "pip install 'omnitilt[franka]'" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "pyspacemouse", None)
    assert main(["spacemouse", "--backend", "real"]) == 2
    assert "pip install 'omnitilt[spacemouse]'" in capsys.readouterr().err


def test_sim_backends_delegate_to_the_twin_live_process(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[str]] = []
    fake = types.ModuleType("drivers.twin.live")
    fake.main = lambda argv: calls.append(argv) or 7  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "drivers.twin.live", fake)
    hub = "tcp/127.0.0.1:17447"
    assert (
        main(
            ["robot", "--backend", "sim", "--bus", hub, "--scenario", "flat", "--set", "a=1", "--set", "b=2"]
        )
        == 7
    )
    assert main(["twin", "--bus", hub]) == 7
    assert main(["camera", "--backend", "sim", "--bus", hub]) == 7
    assert calls == [
        ["--devices", "robot", "--bus", hub, "--scenario", "flat", "--set", "a=1", "--set", "b=2"],
        ["--devices", "camera,robot,ultrasound", "--bus", hub],
        ["--devices", "camera", "--bus", hub],
    ]


def test_sim_without_the_twin_is_refused(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "drivers.twin.live", None)
    assert main(["ultrasound", "--backend", "sim"]) == 2
    assert (
        "live process (drivers.twin.live) is not in this build; use --backend real or replay"
        in capsys.readouterr().err
    )


def test_a_replay_that_ends_exits_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "left.db3"
    record(path, _frames(seed=2)[:3], depth_intr=_intrinsics(300.0, 300.0, 212.0, 120.0))
    hub = f"tcp/127.0.0.1:{_free_port()}"
    assert (
        main(["camera", "--backend", "replay", "--camera-id", "left", "--file", str(path), "--bus", hub]) == 0
    )
    assert "ready: camera-left replay left.db3" in capsys.readouterr().out


class Driver:
    """``omnitilt driver ...`` as a child process whose stdout is read line by line."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "omnitilt.cli", "driver", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=Path(__file__).resolve().parent.parent,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith("ready: "):
                self._ready.set()

    def wait_ready(self) -> str:
        deadline = time.monotonic() + PROCESS_WAIT_S
        while not self._ready.wait(0.05) and self.proc.poll() is None and time.monotonic() < deadline:
            pass
        if not self._ready.is_set():
            self.kill()
            pytest.fail(
                f"no readiness line; stdout {self.lines}, stderr {self.proc.stderr.read() if self.proc.stderr else ''}"
            )
        return next(line for line in self.lines if line.startswith("ready: "))

    def signal_and_wait(self, sig: int) -> tuple[int, str]:
        self.proc.send_signal(sig)
        try:
            _, err = self.proc.communicate(timeout=PROCESS_WAIT_S)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail("the driver did not exit after the signal")
        return self.proc.returncode, err

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def test_camera_replay_process_publishes_and_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    path = tmp_path / "right.db3"
    record(path, _frames(seed=4), depth_intr=_intrinsics(300.0, 300.0, 212.0, 120.0))
    hub = f"tcp/127.0.0.1:{_free_port()}"
    got: list[RgbdFrame] = []
    alive: list[tuple[str, bool]] = []
    with open_session(hub=hub) as session:
        bus = Bus(session)
        bus.subscribe(keys.CAMERA_RGBD, got.append, camera_id="right")
        bus.watch_alive(lambda name, up: alive.append((name, up)))
        drv = Driver(
            "camera",
            "--backend",
            "replay",
            "--camera-id",
            "right",
            "--file",
            str(path),
            "--loop",
            "--bus",
            hub,
        )
        try:
            ready = drv.wait_ready()
            deadline = time.monotonic() + PROCESS_WAIT_S
            while len(got) < 10 and time.monotonic() < deadline:
                time.sleep(0.02)
            code, err = drv.signal_and_wait(signal.SIGTERM)
        finally:
            drv.kill()
        deadline = time.monotonic() + 10.0
        while ("camera-right", False) not in alive and time.monotonic() < deadline:
            time.sleep(0.02)
        bus.close()
    assert ready.startswith("ready: camera-right replay right.db3 (424x240@30, loop)")
    assert len(got) >= 10  # more than the recording's 6 frames: it loops
    assert code == 0, err
    assert "SIGTERM received" in err
    assert ("camera-right", True) in alive and ("camera-right", False) in alive  # the token went with it


def test_ultrasound_replay_process_stops_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    path = tmp_path / "scan.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (64, 48))
    for i in range(4):
        writer.write(np.full((48, 64, 3), 50 * i, np.uint8))
    writer.release()
    hub = f"tcp/127.0.0.1:{_free_port()}"
    got: list[BmodeFrame] = []
    with open_session(hub=hub) as session:
        bus = Bus(session)
        bus.subscribe(keys.BMODE, got.append)
        drv = Driver(
            "ultrasound", "--backend", "replay", "--file", str(path), "--loop", "--spacing-mm", "0.3,0.2",
            "--fan=-10,31.5,30,60", "--bus", hub,
        )  # fmt: skip
        try:
            ready = drv.wait_ready()
            deadline = time.monotonic() + PROCESS_WAIT_S
            while len(got) < 6 and time.monotonic() < deadline:
                time.sleep(0.02)
            code, err = drv.signal_and_wait(signal.SIGINT)
        finally:
            drv.kill()
        bus.close()
    assert "ready: ultrasound replay video scan.avi (4 frames) @30 fps loop" in ready
    assert "fan apex (-10.0, 31.5) px half-angle 30.0 deg radius 60 px" in ready
    assert len(got) >= 6
    np.testing.assert_allclose(got[0].pixel_spacing_m, [0.3e-3, 0.2e-3])
    assert code == 0, err
    assert "SIGINT received" in err


def test_spacemouse_none_publishes_nothing_and_stops_on_sigterm() -> None:
    drv = Driver("spacemouse", "--backend", "none")
    try:
        ready = drv.wait_ready()
        code, err = drv.signal_and_wait(signal.SIGTERM)
    finally:
        drv.kill()
    assert ready == "ready: spacemouse none (publishes nothing; teleoperation comes from the console's jog)"
    assert code == 0, err
