"""The backend core on hand-fed inputs: stream bookkeeping, camera pairing, scoring, commands, status,
events, and the supervisor's reactions reaching the workflow and the command."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from backend.core import BackendCore, CoreError, StreamMeter
from bus.messages import Command, decode
from drivers.twin import Twin, load_scenario

DRIVERS = ("robot", "camera-left", "camera-right", "ultrasound")


@pytest.fixture(scope="module")
def twin() -> Twin:
    tw = Twin(load_scenario("flat", ["seed=1"]))
    tw.place_probe(standoff_m=-0.0015)  # pressing a little: in contact from the start
    return tw


@pytest.fixture
def core(tmp_path) -> BackendCore:
    c = BackendCore(presets_dir=tmp_path)
    for name in DRIVERS:
        c.on_liveliness(name, True, 0.0)
    return c


def feed(core: BackendCore, twin: Twin, t: float, *, cameras: bool = True, bmode: bool = False) -> None:
    """Everything the twin's devices would deliver at time t (stamps moved to t)."""
    core.on_robot_state(dataclasses.replace(twin.robot_state(), stamp_s=t), t)
    if cameras:
        for f in twin.camera_frames():
            core.on_rgbd(dataclasses.replace(f, stamp_s=t), t)
    if bmode:
        core.on_bmode(dataclasses.replace(twin.bmode(), stamp_s=t), t)


def cmd(core: BackendCore, name: str, t: float, **args):
    return core.command(Command(name=name, args=args), t)


def test_stream_meter_rate_and_age():
    m = StreamMeter(window_s=1.0)
    assert m.age_s(5.0) == math.inf and m.rate_hz(5.0) == 0.0
    for k in range(31):
        m.add(10.0 + k / 30.0)
    assert m.rate_hz(11.0) == pytest.approx(30.0)
    assert m.age_s(11.5) == pytest.approx(0.5)
    assert m.rate_hz(13.0) == 0.0  # nothing in the window any more
    # a stall then a burst: 10 frames within 0.1 s after a silent second read 10 per second, not 100
    for k in range(10):
        m.add(20.0 + k / 100.0)
    assert m.rate_hz(20.1) == pytest.approx(10.0)
    # a stream that stops reads slower at once (half the window's arrivals are left after half a window)
    for k in range(30):
        m.add(30.0 + k / 30.0)
    assert m.rate_hz(30.0 + 29 / 30.0 + 0.5) == pytest.approx(15.0, abs=1.0)


def test_perceive_pairs_by_stamp_and_once(core, twin):
    frames = twin.camera_frames()
    core.on_robot_state(dataclasses.replace(twin.robot_state(), stamp_s=1.0), 1.0)
    left = next(f for f in frames if f.camera_id == "left")
    right = next(f for f in frames if f.camera_id == "right")
    core.on_rgbd(dataclasses.replace(left, stamp_s=1.0), 1.0)
    core.on_rgbd(dataclasses.replace(right, stamp_s=1.05), 1.05)  # 50 ms apart: not a pair
    assert core.perceive(1.06) is None
    core.on_rgbd(dataclasses.replace(right, stamp_s=1.004), 1.06)
    est = core.perceive(1.07)
    assert est is not None and est.valid, est.reason if est else None
    assert est.stamp_s == pytest.approx(1.004)
    assert np.degrees(np.arccos(est.normal_b @ np.array([0.0, 0.0, 1.0]))) < 1.5
    assert 0 < len(est.cloud_b) <= core.cfg.perception.display_points
    assert decode(est.encode()).normal_b.tolist() == est.normal_b.tolist()  # a valid bus message
    assert core.perceive(1.08) is None  # the same pair is not fitted twice
    assert core.surface_in_use is not None and core.surface_in_use[1] == pytest.approx(1.004)


def test_pair_without_a_robot_pose_near_its_stamp_is_refused(core, twin):
    core.on_robot_state(dataclasses.replace(twin.robot_state(), stamp_s=0.5), 0.5)
    for f in twin.camera_frames():
        core.on_rgbd(dataclasses.replace(f, stamp_s=2.0), 2.0)
    est = core.perceive(2.0)
    assert est is not None and not est.valid
    assert "no robot state within 10 ms" in est.reason
    assert core.surface_in_use is None


def test_unknown_camera_is_an_error(core, twin):
    frame = dataclasses.replace(twin.camera_frames()[0], camera_id="top")
    with pytest.raises(CoreError, match="'top' is not one of"):
        core.on_rgbd(frame, 0.0)


def test_control_step_without_robot_state_is_zero(core):
    out = core.control_step(0.1)
    assert out.dq.tolist() == [0.0] * 7 and out.source_stamp_s == 0.0


def test_status_replies_are_numbered_apart_from_the_status_stream(core):
    published = [core.status(1.0).seq]
    replies = [core.status(1.0 + k * 0.01, reply=True).seq for k in range(3)]
    published.append(core.status(1.1).seq)
    assert published[1] == published[0] + 1, "a reply took a number of the published stream"
    assert replies == [replies[0], replies[0] + 1, replies[0] + 2]


def test_status_reports_streams_state_and_loop(core, twin):
    for k in range(20):
        feed(core, twin, 1.0 + k * 0.01, cameras=k % 3 == 0)
        core.control_step(1.0 + k * 0.01)
    core.set_loop_stats({"rate_hz": 999.0, "latency_s": float("nan")})
    st = core.status(1.2)
    assert st.state == "idle" and st.enabled is False
    assert st.streams["robot"]["rate_hz"] == pytest.approx(100.0)
    assert st.streams["robot"]["alive"] is True and st.streams["teleop"]["alive"] is False
    assert st.streams["camera-left"]["age_s"] == pytest.approx(1.2 - 1.18)
    assert st.loop == {"rate_hz": 999.0, "latency_s": None}
    decode(st.encode())  # valid on the bus


def test_score_carries_the_tilt_of_its_frame(core, twin):
    t = 1.0
    feed(core, twin, t, bmode=True)
    core.perceive(t)
    assert core.score(t) is not None  # no control history yet: tilt unknown
    for k in range(1, 40):
        feed(core, twin, t + k * 0.001, cameras=False)
        core.control_step(t + k * 0.001)
    core.on_bmode(dataclasses.replace(twin.bmode(), stamp_s=t + 0.02), t + 0.039)
    sc = core.score(t + 0.04)
    assert sc is not None and sc.frame_stamp_s == pytest.approx(t + 0.02)
    assert abs(math.degrees(sc.tilt_rad)) < 1.5 and 0.0 <= sc.score <= 1.0 and sc.sweep_id == 0
    assert core.score(t + 0.05) is None  # nothing new


def test_shell_commands_are_refused_by_the_core(core):
    for name in ("record_start", "record_stop", "status"):
        reply = cmd(core, name, 0.0)
        assert not reply.accepted and "live backend service" in reply.reason


def test_estop_zeroes_the_next_command_and_reset_clears(core, twin):
    t = 1.0
    feed(core, twin, t)
    core.perceive(t)
    assert cmd(core, "enable", t).accepted
    assert cmd(core, "approach", t).accepted  # already pressing: straight to contact
    for k in range(1, 60):
        feed(core, twin, t + k * 0.001, cameras=False)
        out = core.control_step(t + k * 0.001)
    assert core.workflow.state == "contact"
    assert np.abs(out.dq).max() > 0.0
    assert cmd(core, "estop", 1.06).accepted
    feed(core, twin, 1.061, cameras=False)
    assert core.control_step(1.061).dq.tolist() == [0.0] * 7
    st = core.status(1.061)
    # the e-stop holds the arm, and the probe that still presses is reported (never "nothing active")
    assert st.state == "estop" and [r["code"] for r in st.safety] == ["estop", "pressing"]
    assert not cmd(core, "enable", 1.062).accepted
    assert cmd(core, "reset", 1.063).accepted
    feed(core, twin, 1.064, cameras=False)
    out = core.control_step(1.064)
    # reset to idle with the probe still pressing: it is lifted off at once
    assert [(r["code"], r["action"]) for r in core.status(1.064).safety] == [("pressing", "retract")]
    assert np.abs(out.dq).max() > 0.0
    events = core.drain_events()
    kinds = [e.kind for e in events]
    assert "safety" in kinds
    assert [e.seq for e in events] == sorted(e.seq for e in events)
    assert core.drain_events() == []


def test_lost_driver_stops_and_faults(core, twin):
    t = 1.0
    feed(core, twin, t)
    core.perceive(t)
    cmd(core, "enable", t)
    cmd(core, "approach", t)
    core.control_step(t)
    core.on_liveliness("camera-right", False, t + 0.001)
    feed(core, twin, t + 0.002, cameras=False)
    out = core.control_step(t + 0.002)
    assert core.workflow.state == "fault"
    st = core.status(t + 0.002)
    texts = " ".join(e.text for e in core.drain_events())
    assert "driver camera-right lost" in texts and "Lost connection to camera-right" in texts
    # the probe presses in a contact task and the arm's own state is fresh: lifted off, then stopped
    assert [(r["code"], r["action"]) for r in st.safety] == [
        ("liveliness_lost", "stop"),
        ("pressing", "retract"),
    ]
    a = twin.robot_state().T_b_p[:3, 2]
    J = core.model.jacobian(twin.robot_state().q)
    assert float((J[:3] @ np.asarray(out.dq)) @ a) < 0.0, "the lift moves out of the body"
    stopped = None
    for k in range(1, 3500):  # the twin does not move here: the lift ends on its time bound
        tk = t + 0.002 + 0.001 * k
        feed(core, twin, tk, cameras=False)
        if not np.any(core.control_step(tk).dq):
            stopped = tk
            break
    assert stopped is not None and stopped - t <= core.cfg.safety.retract_max_s + 0.01
    for k in range(1, 50):  # and nothing moves after the stop until a reset
        feed(core, twin, stopped + 0.001 * k, cameras=False)
        assert core.control_step(stopped + 0.001 * k).dq.tolist() == [0.0] * 7


def test_commands_say_contact_only_for_a_force_beyond_an_untared_arms_rest_reading(core, twin):
    """Before any tare the force reading carries the arm's rest bias (≈ 2 N on an FR3): the commands'
    contact flag (on which the robot's reflex lifts the probe when commands stop) needs the
    threshold plus UNTARED_FORCE_BIAS_N; in a contact state of the workflow it is always set."""
    from backend.core import UNTARED_FORCE_BIAS_N

    threshold = core.cfg.control.contact_threshold_n
    flags = {}
    for k, force in enumerate((threshold + 0.5, threshold + UNTARED_FORCE_BIAS_N + 0.5)):
        t = 1.0 + 0.001 * k
        wrench = np.array([0.0, 0.0, force, 0.0, 0.0, 0.0])
        core.on_robot_state(dataclasses.replace(twin.robot_state(), stamp_s=t, wrench_p=wrench), t)
        flags[force] = core.control_step(t).contact
    assert flags == {threshold + 0.5: False, threshold + UNTARED_FORCE_BIAS_N + 0.5: True}
    feed(core, twin, 2.0)
    core.perceive(2.0)
    assert cmd(core, "enable", 2.0).accepted and cmd(core, "approach", 2.0).accepted
    feed(core, twin, 2.001, cameras=False)
    assert core.control_step(2.001).contact, "pressing in contact: the commands say so"


def test_a_restarted_robot_driver_clears_the_force_tare(core):
    twin = Twin(load_scenario("flat", ["seed=1"]))
    twin.place_probe(standoff_m=0.02)  # in the air, where an approach tares
    t = 1.0
    for k in range(60):  # enough robot states for a tare
        core.on_robot_state(dataclasses.replace(twin.robot_state(), stamp_s=t + 0.001 * k), t + 0.001 * k)
    t += 0.06
    core._tare_now(t)  # what an approach from the air does
    assert core.tare_wrench_p.any()
    core.on_liveliness("robot", False, t + 0.01)
    assert core.tare_wrench_p.any(), "a lost driver alone keeps the tare"
    core.on_liveliness("robot", True, t + 0.02)
    assert not core.tare_wrench_p.any()
    assert "force tare cleared: the robot driver restarted" in " ".join(e.text for e in core.drain_events())


def _in_the_air(core: BackendCore, standoff_m: float, wrench_z_n: float | None = None) -> float:
    """Feed the core 60 robot states and a camera pair of the flat scene's probe ``standoff_m`` above
    the skin (its own force reading, or ``wrench_z_n`` along the probe axis), fit the surface and
    enable; returns the time reached."""
    twin = Twin(load_scenario("flat", ["seed=1"]))
    twin.place_probe(standoff_m=standoff_m)
    t = 1.0
    for k in range(60):
        state = dataclasses.replace(twin.robot_state(), stamp_s=t + 0.001 * k)
        if wrench_z_n is not None:
            state = dataclasses.replace(state, wrench_p=np.array([0.0, 0.0, wrench_z_n, 0, 0, 0]))
        core.on_robot_state(state, t + 0.001 * k)
    t += 0.06
    for f in twin.camera_frames():
        core.on_rgbd(dataclasses.replace(f, stamp_s=t - 0.001), t)
    est = core.perceive(t)
    assert est is not None and est.valid, est.reason if est else None
    assert cmd(core, "enable", t).accepted
    return t


@pytest.mark.parametrize("standoff_m", [0.02, 0.004])
def test_an_approach_from_the_air_tares_before_it_judges_contact(core, standoff_m: float):
    """The untared reading of this arm in the air is above the 1 N contact threshold: with the cameras
    seeing the tip above the skin the approach tares first and descends, instead of taking the offset
    for contact (and regulating the force on it)."""
    threshold = core.cfg.control.contact_threshold_n
    t = _in_the_air(core, standoff_m, wrench_z_n=threshold + 0.2)
    reply = cmd(core, "approach", t)
    assert reply.accepted and reply.state == "approach", reply
    assert core.tare_wrench_p[2] == pytest.approx(threshold + 0.2)
    out = core.control_step(t + 0.0005)
    assert not out.contact and core.workflow.state == "approach"
    assert any(e.kind == "tare" for e in core.drain_events())


def test_a_force_far_beyond_the_rest_offset_with_the_tip_in_the_air_refuses_the_approach(core):
    from backend.core import UNTARED_FORCE_BIAS_N

    threshold = core.cfg.control.contact_threshold_n
    t = _in_the_air(core, 0.02, wrench_z_n=threshold + UNTARED_FORCE_BIAS_N + 2.0)
    reply = cmd(core, "approach", t)
    assert not reply.accepted and reply.state == "idle"
    seen = re.search(r"the cameras see the probe tip (\d+) mm above the skin", reply.reason)
    assert seen and 17 <= int(seen[1]) <= 23, reply.reason  # 20 mm, within the bench's mounting error
    assert not core.tare_wrench_p.any(), "nothing absorbed into the tare"


def test_a_light_touch_seen_by_the_cameras_is_not_tared_away(core):
    """The tip on the skin (1.5 mm pressed in) with 2 N: contact, no tare before it."""
    threshold = core.cfg.control.contact_threshold_n
    t = _in_the_air(core, -0.0015, wrench_z_n=threshold + 1.0)
    reply = cmd(core, "approach", t)
    assert reply.accepted and reply.state == "contact", reply
    assert not core.tare_wrench_p.any()


@pytest.mark.parametrize(("standoff_m", "lifts"), [(0.004, False), (-0.0015, True)])
def test_an_untared_rest_reading_in_the_air_is_no_press_but_a_touch_the_cameras_see_is(
    core, standoff_m: float, lifts: bool
):
    """Idle, untared, 2.5 N: 4 mm above the skin that is the arm's rest offset (no lift-off, no
    reaction); on the skin it is a probe that presses (lifted off)."""
    t = _in_the_air(core, standoff_m, wrench_z_n=core.cfg.safety.force_release_n + 0.5)
    core.on_robot_state(dataclasses.replace(core._robot, stamp_s=t + 0.001), t + 0.001)
    out = core.control_step(t + 0.001)
    assert core.workflow.state == "idle"
    assert bool(np.abs(out.dq).max() > 0.0) == lifts
    assert [r["code"] for r in core.status(t + 0.001).safety] == (["pressing"] if lifts else [])


@pytest.mark.parametrize(
    ("above_threshold_n", "state"), [(0.5, "idle"), (-0.8, "approach"), (5.0, "contact")]
)
def test_an_approach_without_a_view_of_the_skin_refuses_a_reading_the_rest_offset_explains(
    core, above_threshold_n: float, state: str
):
    """No fitted surface: 0.5 N above the contact threshold could be a light touch or the arm's rest
    offset, so the approach asks to be sent again once the cameras see; below it is free space
    (descend), beyond the rest offset it is contact."""
    from backend.core import APPROACH_AGAIN

    twin = Twin(load_scenario("flat", ["seed=1"]))
    force = core.cfg.control.contact_threshold_n + above_threshold_n
    for k in range(5):
        t = 1.0 + 0.001 * k
        wrench = np.array([0.0, 0.0, force, 0.0, 0.0, 0.0])
        core.on_robot_state(dataclasses.replace(twin.robot_state(), stamp_s=t, wrench_p=wrench), t)
    assert cmd(core, "enable", t).accepted
    reply = cmd(core, "approach", t)
    assert reply.state == state, reply
    assert (APPROACH_AGAIN in reply.reason) == (state == "idle"), reply.reason
