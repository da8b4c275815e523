"""The live twin process on a real loopback bus: every stream of the served devices arrives on its
key with its message type and on its schedule, the liveliness tokens appear, a joint velocity
command moves the arm, SIGTERM ends it cleanly with a stats line."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest

from bus import keys
from bus import messages as m
from bus.lifecycle import COMPUTE_RT_PRIORITY
from bus.session import Bus, open_session
from tests.conftest import poll_until

HAVE_BMODE = importlib.util.find_spec("drivers.twin.ultrasound") is not None
pytestmark = pytest.mark.timeout(90)


def thread_policies(pid: int) -> dict[int, int]:
    """Scheduling policy of each thread of process ``pid`` (thread id -> os.SCHED_*)."""
    policies = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            policies[int(tid)] = os.sched_getscheduler(int(tid))
        except OSError:  # the thread ended meanwhile
            pass
    return policies


def test_live_process_serves_every_stream(bus_endpoint: str) -> None:
    devices = "camera,robot,ultrasound" if HAVE_BMODE else "camera,robot"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "drivers.twin.live",
            "--scenario",
            "abdomen",
            "--bus",
            bus_endpoint,
            "--devices",
            devices,
            "--duration",
            "60",
            "--set",
            "seed=2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("ready: twin scenario=abdomen"), line + proc.stderr.read()
        received: dict[str, list] = defaultdict(list)
        alive: dict[str, bool] = {}
        lock = threading.Lock()

        def keep(name):
            def cb(msg):
                with lock:
                    received[name].append(msg)

            return cb

        with open_session(bus_endpoint) as session:
            bus = Bus(session)
            bus.subscribe(keys.ROBOT_STATE, keep("robot"))
            bus.subscribe(keys.TRUTH, keep("truth"))
            bus.subscribe(keys.BMODE, keep("ultrasound"))
            for cam in ("left", "right"):
                bus.subscribe(keys.CAMERA_RGBD, keep(f"camera-{cam}"), camera_id=cam)
            bus.watch_alive(lambda name, up: alive.__setitem__(name, up))
            wanted = ["robot", "truth", "camera-left", "camera-right"] + (
                ["ultrasound"] if HAVE_BMODE else []
            )
            assert poll_until(lambda: all(len(received[k]) >= 5 for k in wanted), 30.0), {
                k: len(v) for k, v in received.items()
            }
            time.sleep(1.5)
            # a joint velocity command moves joint 1; the twin follows it like the FR3 driver would
            seq = 0

            def moving() -> bool:
                nonlocal seq
                seq += 1
                bus.publish(
                    keys.ROBOT_COMMAND,
                    m.JointVelocityCommand(
                        seq=seq, stamp_s=time.time(), dq=np.array([0.1, 0, 0, 0, 0, 0, 0.0])
                    ),
                )
                with lock:
                    return received["robot"][-1].dq[0] > 0.05

            assert poll_until(moving, 10.0)
            with lock:
                got = {k: list(v) for k, v in received.items()}
            bus.close()
        for name in ("camera-left", "camera-right", "robot") + (("ultrasound",) if HAVE_BMODE else ()):
            assert alive.get(name) is True, alive
        assert all(isinstance(s, m.RobotState) for s in got["robot"])
        assert all(isinstance(f, m.RgbdFrame) and f.camera_id == "left" for f in got["camera-left"])
        assert all(isinstance(t, m.Truth) and t.scene == "abdomen" for t in got["truth"])
        # on schedule: robot states 1 ms apart in stamps, in order and each seq once (the bus may drop a
        # sample under congestion, as it would drop one from the real robot: gaps are allowed, but rare);
        # frames on their frame clock (a frame not drawn in time is dropped, as a real camera drops it):
        # never faster than their rate
        robot_stamps = np.array([s.stamp_s for s in got["robot"]])
        assert np.median(np.diff(robot_stamps)) == pytest.approx(0.001, rel=0.05)
        seq_steps = np.diff([s.seq for s in got["robot"]])
        assert np.all(seq_steps >= 1), "robot states out of order or repeated"
        assert np.mean(seq_steps == 1) > 0.95, np.unique(seq_steps, return_counts=True)
        assert abs(robot_stamps[-1] - time.time()) < 30.0  # stamps are wall time
        rates = {"camera-left": 30.0, "camera-right": 30.0, "ultrasound": 25.0}
        for name, hz in rates.items():
            if name in got:
                gaps = np.diff([f.stamp_s for f in got[name]]) * hz
                assert np.all(gaps > 0) and len(gaps) / gaps.sum() < 1.02, (name, gaps)
        truth_gap = np.median(np.diff([t.stamp_s for t in got["truth"]]))
        assert truth_gap == pytest.approx(0.01, rel=0.05)
        span = {k: v[-1].stamp_s - v[0].stamp_s for k, v in got.items() if len(v) > 1}
        print("received rates (Hz):", {k: round((len(got[k]) - 1) / s, 1) for k, s in span.items()})
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1].removeprefix("stats: "))
    assert stats["published"]["robot"] > 100 and stats["published"]["camera-left"] > 2


def test_live_refuses_bad_options(bus_endpoint: str) -> None:
    from drivers.twin.live import main

    assert main(["--devices", "camera,lidar", "--bus", bus_endpoint]) == 2
    assert main(["--set", "respiration.rate=3", "--bus", bus_endpoint]) == 2


def test_devices_split_over_processes_share_one_world(bus_endpoint: str) -> None:
    """A camera-only twin process follows the arm that a robot-only process publishes."""
    common = [
        sys.executable,
        "-m",
        "drivers.twin.live",
        "--scenario",
        "flat",
        "--bus",
        bus_endpoint,
        "--duration",
        "60",
    ]
    robot = subprocess.Popen(
        [*common, "--devices", "robot"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    camera = None
    try:
        assert robot.stdout.readline().startswith("ready: twin scenario=flat devices=robot")
        # started at the scenario's start pose, it sees the plate from afar until it follows the arm
        camera = subprocess.Popen(
            [*common, "--devices", "camera-left", "--no-place"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert camera.stdout.readline().startswith("ready: twin scenario=flat devices=camera-left")
        # the devices stand for their own silicon: the robot at its real-time priority, a camera-only
        # process's bus threads at the lowest one (where this machine grants real-time scheduling at
        # all) and its rendering thread at normal scheduling, so no compute runs real-time
        frames: list[m.RgbdFrame] = []
        with open_session(bus_endpoint) as session:
            bus = Bus(session)
            bus.subscribe(keys.CAMERA_RGBD, frames.append, camera_id="*")
            assert poll_until(lambda: len(frames) >= 10, 30.0)
            bus.close()
        policies = thread_policies(camera.pid)  # the rendering thread has run by now
        if os.sched_getscheduler(robot.pid) == os.SCHED_FIFO:
            assert os.sched_getscheduler(camera.pid) == os.SCHED_FIFO
            assert os.sched_getparam(camera.pid).sched_priority == COMPUTE_RT_PRIORITY
            assert os.SCHED_OTHER in policies.values(), policies
        else:
            assert set(policies.values()) == {os.SCHED_OTHER}, policies
        assert {f.camera_id for f in frames} == {"left"}
        d = frames[-1].depth
        # the robot process placed the probe 2 cm above the plate: the camera sits about 15 cm from it
        assert np.median(d[d > 0]) * 1e-4 < 0.25
    finally:
        for proc in (p for p in (camera, robot) if p is not None):
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=30)
            assert proc.returncode == 0
