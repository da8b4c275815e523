"""``omnitilt analyze``: exact metrics on a recording whose answers are known by construction, and the
whole path on the twin: a lockstep run published onto a loopback bus, recorded by the real Recorder,
analysed with the twin's truth."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from backend.core import BackendCore
from backend.lockstep import Lockstep, LockstepConfig
from backend.recorder import McapRecording, Recorder
from bus import keys
from bus import messages as m
from bus.session import Bus, open_session
from drivers.twin import Twin, load_scenario
from omnitilt.analyze import analyze, main
from tests.conftest import poll_until

T0 = 100.0
STEP = math.radians(1.0)  # the estimated normal turns 1° per surface frame
OFFSET = math.radians(2.0)  # the true normal is 2° further on
TILT_ERR = 0.01  # rad: measured tilt − target in track


def _normal(angle: float) -> np.ndarray:
    return np.array([0.0, math.sin(angle), math.cos(angle)])


def known_messages() -> list[tuple[str, m.Message]]:
    """Two seconds: approach (0.5 s), contact (0.5 s), track (1 s) with a 0.2 rad target, a force 0.5 N
    above its 5 N setpoint, a normal turning 1° per 0.1 s frame, truth 2° beyond it, one sweep."""
    T = np.eye(4)
    out: list[tuple[str, m.Message]] = []
    for i in range(40):  # status, 20 Hz
        t = T0 + i * 0.05
        state = "approach" if i < 10 else "contact" if i < 20 else "track"
        target = 0.2 if i >= 20 else math.nan
        out.append(
            (
                "backend/status",
                m.ControlStatus(
                    seq=i,
                    stamp_s=t,
                    state=state,
                    enabled=True,
                    force_n=5.5,
                    force_setpoint_n=5.0,
                    tilt_rad=target + TILT_ERR if i >= 20 else 0.0,
                    tilt_target_rad=target,
                    inplane_rad=0.0,
                    a_cur=np.full(3, math.nan),
                    a_des=np.full(3, math.nan),
                    normal_b=np.full(3, math.nan),
                    surface_age_s=0.0,
                ),
            )
        )
    for i in range(200):  # robot state and truth, 100 Hz
        t = T0 + i * 0.01
        wrench = np.array([0.0, 0.0, 5.5, 0.0, 0.0, 0.0])
        out.append(
            (
                "robot/state",
                m.RobotState(seq=i, stamp_s=t, q=np.zeros(7), dq=np.zeros(7), T_b_p=T, wrench_p=wrench),
            )
        )
        out.append(
            (
                "sim/truth",
                m.Truth(
                    seq=i,
                    stamp_s=t,
                    normal_b=_normal(STEP * i / 10 + OFFSET),
                    contact_b=np.zeros(3),
                    tilt_rad=0.2 if t >= T0 + 1.0 - 1e-9 else 0.0,
                    inplane_rad=0.0,
                    force_n=5.0,
                    in_contact=True,
                    scene="known",
                ),
            )
        )
    for i in range(20):  # valid surfaces, 10 Hz
        out.append(
            (
                "backend/surface",
                m.SurfaceEstimate(
                    seq=i,
                    stamp_s=T0 + i * 0.1,
                    valid=True,
                    cloud_b=np.zeros((0, 3), np.float32),
                    cloud_rgb=np.zeros((0, 3), np.uint8),
                    T_b_l=T,
                    coeffs=np.zeros(6),
                    normal_b=_normal(STEP * i),
                    tip_b=np.zeros(3),
                ),
            )
        )
    for i, (score, tilt) in enumerate(zip((0.1, 0.5, 0.9, 0.4, 0.2), (0.0, 0.05, 0.1, 0.15, 0.2))):
        t = T0 + 1.0 + i * 0.04
        out.append(
            (
                "backend/score",
                m.ImageScore(
                    seq=i,
                    stamp_s=t + 0.02,
                    frame_stamp_s=t,
                    tilt_rad=tilt,
                    inplane_rad=0.0,
                    score=score,
                    intensity=1.0,
                    sweep_id=1,
                ),
            )
        )
    for t, a, b in (
        (T0, "idle", "approach"),
        (T0 + 0.5, "approach", "contact"),
        (T0 + 1.0, "contact", "track"),
    ):
        data = {"from_state": a, "to_state": b, "reason": "test"}
        out.append(
            ("backend/event", m.Event(seq=0, stamp_s=t, kind="transition", text=f"{a} → {b}", data=data))
        )
    out.sort(key=lambda kv: kv[1].stamp_s)
    return out


def test_metrics_of_a_recording_with_known_answers(tmp_path, capsys):
    path = tmp_path / "known.mcap"
    with open(path, "wb") as f:
        rec = McapRecording(f, prefix="omnitilt")
        for i, (key, msg) in enumerate(known_messages()):
            rec.write(f"omnitilt/{key}", msg.encode(), 1_000 + i)
        rec.finish()
    out_json = tmp_path / "metrics.json"
    assert main([str(path), "--json", str(out_json), "--plots", str(tmp_path / "plots")]) == 0
    printed = capsys.readouterr().out
    metrics = json.loads(out_json.read_text())
    assert metrics["truth"] and metrics["finished"]

    tilt = metrics["tilt"]
    assert tilt["measured_minus_target_deg"]["n"] == 20
    assert tilt["measured_minus_target_deg"]["mean"] == pytest.approx(math.degrees(TILT_ERR))
    assert tilt["measured_minus_target_track_deg"]["n"] == 20
    assert tilt["true_minus_target_deg"]["n"] == 100 and tilt["true_minus_target_deg"][
        "max_abs"
    ] == pytest.approx(0.0)
    # measured − true: 0.01 rad in track, 0 before it; track begins at sample 20 of 40
    assert tilt["measured_minus_true_deg"]["mean"] == pytest.approx(math.degrees(TILT_ERR) / 2)

    normal = metrics["normal"]
    assert normal["frames"] == 20 and normal["change_per_frame_deg"]["n"] == 19
    assert normal["change_per_frame_deg"]["mean"] == pytest.approx(1.0)
    assert normal["change_rate_deg_s"]["mean"] == pytest.approx(10.0)
    assert normal["error_to_truth_deg"]["mean"] == pytest.approx(2.0)
    assert normal["true_change_per_frame_deg"]["mean"] == pytest.approx(1.0)

    force = metrics["force"]
    assert force["measured_minus_setpoint_n"]["n"] == 150  # t >= 0.5 s: contact and track
    assert force["measured_minus_setpoint_n"]["mean"] == pytest.approx(0.5)
    assert force["true_minus_setpoint_n"]["mean"] == pytest.approx(0.0)

    (sweep,) = metrics["scores"]["sweeps"]
    assert sweep["best_score"] == 0.9 and sweep["best_tilt_deg"] == pytest.approx(math.degrees(0.1))
    assert sweep["best_true_tilt_deg"] == pytest.approx(math.degrees(0.2))

    visits = metrics["phases"]["visits"]
    assert [(v["state"], round(v["start_s"], 6), round(v["duration_s"], 6)) for v in visits] == [
        ("approach", 0.0, 0.5),
        ("contact", 0.5, 0.5),
        ("track", 1.0, 0.99),
    ]
    assert "tilt against target" in printed and "track" in printed
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "force.png",
        "normal.png",
        "scores.png",
        "tilt.png",
    ]


class LockstepPublisher:
    """Publishes what a lockstep run's devices and core produce onto a bus, as the live processes do:
    robot states (and every 10th on state_low), commands, camera frames, B-mode frames, surfaces,
    scores, events as they happen, truth at 100 Hz and the status at 20 Hz."""

    def __init__(self, bus: Bus, ls: Lockstep) -> None:
        self.bus, self.ls = bus, ls
        self.sent: dict[object, int] = {}
        self._last: dict[str, object] = {}
        ls.on_event = lambda ev: bus.publish(keys.EVENT, ev)

    def _changed(self, name: str, value: object) -> bool:
        if value is None or self._last.get(name) is value:
            return False
        self._last[name] = value
        return True

    def step(self) -> None:
        ls, bus, core = self.ls, self.bus, self.ls.core
        ls.step()
        state = core.robot_state
        if self._changed("state", state):
            bus.publish(keys.ROBOT_STATE, state)
            if state.seq % 10 == 0:
                bus.publish(keys.ROBOT_STATE_LOW, state)
        if ls.last_command is not None:
            bus.publish(keys.ROBOT_COMMAND, ls.last_command)
        if self._changed("bmode", core.bmode_frame):
            bus.publish(keys.BMODE, core.bmode_frame)
        if self._changed("surface", ls.last_surface):
            bus.publish(keys.SURFACE, ls.last_surface)
        if self._changed("score", ls.last_score):
            bus.publish(keys.SCORE, ls.last_score)
        if ls.steps % 10 == 0:
            bus.publish(keys.TRUTH, ls.twin.truth())
        if ls.steps % 50 == 0:
            bus.publish(keys.STATUS, core.status(ls.t))

    def run(self, seconds: float) -> None:
        for _ in range(round(seconds / self.ls.dt)):
            self.step()

    def run_until(self, state: str, timeout_s: float) -> None:
        for _ in range(round(timeout_s / self.ls.dt)):
            if self.ls.core.workflow.state == state:
                return
            self.step()
        raise AssertionError(f"no {state!r} within {timeout_s} s (state {self.ls.core.workflow.state!r})")


def test_twin_recording_analysed_with_truth(tmp_path, bus_endpoint):
    twin = Twin(load_scenario("flat", ["seed=1"], profile="bench"))
    twin.place_probe(standoff_m=0.01)
    ls = Lockstep(twin, BackendCore(presets_dir=tmp_path), LockstepConfig())
    with open_session(bus_endpoint) as rec_session, open_session(bus_endpoint) as pub_session:
        bus = Bus(pub_session)
        rec = Recorder(rec_session, keys.PREFIX, tmp_path, rgbd_every=1, calibration=ls.core.calibration)
        path = rec.start("twin", scenario={"name": "flat", "profile": "bench"})["path"]
        time.sleep(0.5)  # the recorder's subscriber reaches the publisher
        pub = LockstepPublisher(bus, ls)
        wall = time.perf_counter()
        pub.run(0.1)
        assert ls.command("enable").accepted and ls.command("approach").accepted
        pub.run_until("contact", 3.0)
        assert ls.command("set_target_tilt", degrees=10.0).accepted
        pub.run(1.0)
        wall = time.perf_counter() - wall
        pub.step()  # the last events and status
        bus.publish(keys.STATUS, ls.core.status(ls.t))
        assert poll_until(lambda: rec.info()["queued"] == 0, 5.0)
        time.sleep(0.3)
        info = rec.stop()
        bus.close()
    assert info["dropped"] == 0 and info["skipped"] == 0, info
    metrics, _ = analyze(path)
    print(f"\nlockstep {ls.t:.2f} s simulated in {wall:.1f} s wall, recorded {info['messages']} bus messages")
    assert metrics["truth"] and metrics["scenario"]["scene"] == "flat"
    states = [v["state"] for v in metrics["phases"]["visits"]]
    assert states[:2] == ["approach", "contact"] and states[-1] == "track", states
    tilt = metrics["tilt"]
    # the probe is turned to 10° against the estimated normal: the truth follows within a few degrees
    assert tilt["measured_minus_target_deg"]["n"] >= 10
    late = tilt["true_minus_target_deg"]
    assert late["n"] > 50 and abs(late["mean"]) < 10.0
    assert metrics["normal"]["frames"] >= 30 and metrics["normal"]["error_to_truth_deg"]["mean"] < 5.0
    force = metrics["force"]["measured_minus_setpoint_n"]
    assert force["n"] > 500 and abs(force["mean"]) < 3.0
    assert metrics["scores"]["frames"] >= 25
