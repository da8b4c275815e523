"""Every supervisor reaction on a synthetic input sequence, with the time from fault to its effect.

The loop is the control core on the kinematic plant: Controller.step → SafetySupervisor.check → the
decision's dq drives the plant. A fault is injected at a known step; the tests count the control
periods until the commanded velocity is zero (or, for excessive force, until it no longer presses).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from backend.control import ControlConfig, Controller, ControlOutput, ControlTarget, RobotModel
from backend.control.plant import KinematicPlant
from backend.safety import SafetyConfig, SafetyConfigError, SafetyDecision, SafetyInputs, SafetySupervisor

DT = 0.001
UP = np.array([0.0, 0.0, 1.0])
CFG = SafetyConfig()
FRESH = {"camera-left": 0.01, "camera-right": 0.01, "robot": 0.001, "ultrasound": 0.02}
ALIVE = dict.fromkeys(CFG.required_alive, True)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


class Rig:
    """Controller + supervisor + plant pressed on a plate, tracking a 10° tilt at 7 N."""

    def __init__(
        self,
        model: RobotModel,
        *,
        k: float = 800.0,
        cfg: SafetyConfig = CFG,
        target: ControlTarget | None = None,
    ) -> None:
        self.model = model
        q0 = model.q_home
        tip = model.fk(q0)[:3, 3]
        self.plant = KinematicPlant(
            model, q0, lag_s=0.015, plane_point_b=tip + UP * 7.0 / k, stiffness_n_per_m=k
        )
        self.ctl = Controller(ControlConfig(), model)
        self.sup = SafetySupervisor(cfg, model)
        self.target = target or ControlTarget("track", tilt_rad=math.radians(10))
        self.i = 0
        self.decisions: list[SafetyDecision] = []
        self.proposals: list[ControlOutput] = []

    def step(
        self,
        *,
        ages: dict | None = None,
        alive: dict | None = None,
        estop: bool = False,
        force: float | None = None,
        tilt_target: float = math.nan,
        finite: bool = True,
        proposal: Callable[[ControlOutput], ControlOutput] | None = None,
        uncertainty: float = 0.0,
    ) -> SafetyDecision:
        t = self.i * DT
        s = self.plant.state()
        out = self.ctl.step(t=t, state=s, normal_b=UP, target=self.target)
        if proposal is not None:
            out = proposal(out)
        inputs = SafetyInputs(
            t=t,
            force_n=float(np.linalg.norm(s.wrench_p[:3])) if force is None else force,
            q=s.q,
            T_b_p=s.T_b_p,
            tilt_target_rad=tilt_target,
            stream_age_s=dict(FRESH if ages is None else ages),
            alive=dict(ALIVE if alive is None else alive),
            estop=estop,
            values_finite=finite,
            force_uncertainty_n=uncertainty,
        )
        d = self.sup.check(inputs, out, self.target)
        self.plant.step(d.dq, DT)
        self.i += 1
        self.decisions.append(d)
        self.proposals.append(out)
        return d

    def run(self, n: int, **kw) -> list[SafetyDecision]:
        return [self.step(**kw) for _ in range(n)]

    def tip_speed_along_axis(self, d: SafetyDecision) -> float:
        """Commanded tip velocity along +probe z (into the body), m/s."""
        q = self.plant.q
        J = self.model.jacobian(q)
        return float((J[:3] @ d.dq) @ self.model.fk(q)[:3, 2])


def steps_to_zero(decisions: list[SafetyDecision], fault_index: int) -> int:
    """Control periods from the fault's step (0 = the same step) to the first all-zero command."""
    for k, d in enumerate(decisions[fault_index:]):
        if not np.any(d.dq):
            return k
    raise AssertionError("the command never became zero")


def test_nominal_passes_the_controller_command(model: RobotModel) -> None:
    rig = Rig(model)
    for d, p in zip(rig.run(300), rig.proposals):
        assert d.action == "none" and not d.reasons and not d.latched
        np.testing.assert_array_equal(d.dq, p.dq)
    assert np.any(rig.decisions[-1].dq)


def test_estop_stops_in_the_same_step_and_latches_until_reset(model: RobotModel) -> None:
    rig = Rig(model)
    rig.run(300)
    assert np.any(rig.decisions[-1].dq)
    fault = len(rig.decisions)
    rig.run(5, estop=True)
    assert steps_to_zero(rig.decisions, fault) == 0  # ≤ 2 control periods required
    d = rig.decisions[fault]
    assert d.action == "stop" and d.latched and d.reasons[0].code == "estop"
    # released but not reset: still stopped with the reason shown, and the probe that still presses
    # is reported (an e-stop is never overridden by a lift-off)
    d = rig.step()
    assert d.action == "stop" and d.latched and not np.any(d.dq)
    assert [r.code for r in d.reasons] == ["estop", "pressing"]
    # reset while still pressed latches again
    rig.sup.reset()
    assert rig.step(estop=True).latched
    rig.sup.reset()
    d = rig.step()
    assert d.action == "none" and not d.latched
    # resuming starts from rest within the acceleration limit
    assert np.max(np.abs(d.dq)) <= max(CFG.ddq_max_rad_s2) * CFG.period_s + 1e-12


def test_force_above_the_hard_limit_retracts_then_stops(model: RobotModel) -> None:
    rig = Rig(model, k=5000.0)
    rig.run(300)
    assert rig.tip_speed_along_axis(rig.decisions[-1]) >= -1e-4
    # the patient moves 5 mm into the probe: the force jumps above 25 N
    rig.plant.plane_point_b = rig.plant.plane_point_b + UP * 0.005
    fault = len(rig.decisions)
    start = rig.model.fk(rig.plant.q)[:3, 3]
    a0 = rig.model.fk(rig.plant.q)[:3, 2]
    d = rig.step()
    assert d.action == "retract" and d.reasons[0].code == "force_limit"
    # the very step the fault is seen already moves out of the body (≤ 2 control periods required)
    assert rig.tip_speed_along_axis(d) < 0.0
    rig.run(1300)
    actions = [x.action for x in rig.decisions[fault:]]
    first_stop = actions.index("stop")
    assert set(actions[:first_stop]) == {"retract"}
    assert set(actions[first_stop:]) == {"stop"}
    assert rig.decisions[-1].latched
    assert {r.code for r in rig.decisions[-1].reasons} >= {"force_limit", "retract_done"}
    # lifted back along -a by the retract distance, and the force is gone
    moved = float((start - rig.model.fk(rig.plant.q)[:3, 3]) @ a0)
    assert moved >= CFG.retract_distance_m
    assert rig.plant.true_force_n(rig.model.fk(rig.plant.q)) == 0.0
    # retract takes about distance / speed; then zero velocity at once
    t_stop = first_stop * DT
    assert (
        CFG.retract_distance_m / CFG.retract_speed_mps
        <= t_stop
        < CFG.retract_distance_m / CFG.retract_speed_mps + 0.2
    )
    assert steps_to_zero(rig.decisions, fault + first_stop) == 0


def test_stale_camera_holds_orientation_then_stops(model: RobotModel) -> None:
    cfg = replace(CFG, hold_then_stop_s=0.8)
    rig = Rig(model, cfg=cfg, target=ControlTarget("track", tilt_rad=math.radians(30)))
    rig.run(200)
    ages = dict(FRESH)
    fault = len(rig.decisions)
    qs = []
    for k in range(int(1.3 / DT)):
        ages["camera-left"] = 0.01 + k * DT
        qs.append(rig.plant.q.copy())
        rig.step(ages=ages)
    actions = [d.action for d in rig.decisions[fault:]]
    first_hold = actions.index("hold")
    assert first_hold * DT == pytest.approx(CFG.stale_limit_s("camera") - 0.01, abs=2 * DT)
    held = rig.decisions[fault + first_hold + 300]
    assert held.reasons[0].code == "stale_camera" and "camera view" in held.reasons[0].text
    # while holding, the tip's angular velocity command is zero (after a short deceleration)
    J = model.jacobian(qs[first_hold + 300])
    assert np.linalg.norm(J[3:] @ held.dq) < 1e-5
    # the stop lifts the pressing probe off first (the arm's own state is fresh), then halts
    first_lift = actions.index("retract")
    assert (first_lift - first_hold) * DT == pytest.approx(cfg.hold_then_stop_s, abs=2 * DT)
    lift = rig.decisions[fault + first_lift]
    assert lift.latched and lift.reasons[0].code == "stale_timeout"
    assert "lifted off first" in lift.reasons[-1].text and rig.tip_speed_along_axis(lift) < 0.0
    rig.run(round(1.5 * CFG.retract_distance_m / CFG.retract_speed_mps / DT), ages=ages)
    actions = [d.action for d in rig.decisions[fault:]]
    first_stop = actions.index("stop")
    assert set(actions[first_lift:first_stop]) == {"retract"} and set(actions[first_stop:]) == {"stop"}
    assert rig.decisions[-1].latched and rig.decisions[-1].reasons[0].code == "stale_timeout"
    assert steps_to_zero(rig.decisions, fault + first_stop) == 0
    assert rig.plant.true_force_n(rig.model.fk(rig.plant.q)) == 0.0, "the probe is off the skin"


def test_stale_stream_that_recovers_resumes_without_a_jump(model: RobotModel) -> None:
    rig = Rig(model, target=ControlTarget("track", tilt_rad=math.radians(30)))
    rig.run(100)
    rig.run(500, ages={**FRESH, "ultrasound": 0.6})
    assert rig.decisions[-1].action == "hold" and rig.decisions[-1].reasons[0].code == "stale_bmode"
    # fresh again: the hold lasts stale_recover_s more (hysteresis), then control resumes smoothly
    recover_steps = round(CFG.stale_recover_s / DT)
    held = rig.run(recover_steps)
    assert {d.action for d in held} == {"hold"}, "the hold ends only after stale_recover_s"
    assert "not yet steady" in held[-1].reasons[0].text
    d_prev = rig.decisions[-1].dq
    d = rig.step()
    assert d.action == "none"
    assert np.max(np.abs(d.dq - d_prev)) <= max(CFG.ddq_max_rad_s2) * DT + 1e-12


def test_a_stream_at_the_edge_of_its_threshold_does_not_flap(model: RobotModel) -> None:
    cfg = replace(CFG, hold_then_stop_s=10.0)  # count the hold/clear changes only
    rig = Rig(model, cfg=cfg, target=ControlTarget("track", tilt_rad=math.radians(10)))
    rig.run(100)
    limit = CFG.stale_limit_s("camera")
    gaps = itertools.cycle([limit - 0.01, limit + 0.01])  # frames just in time, then just too late
    ages = dict(FRESH)
    actions, last, next_frame = [], 0.0, next(gaps)
    for k in range(3000):
        t = k * DT
        if t >= last + next_frame:
            last, next_frame = t, next(gaps)
        ages["camera-left"] = t - last
        actions.append(rig.step(ages=ages).action)
    changes = sum(a != b for a, b in itertools.pairwise(actions))
    assert "hold" in actions, "the late frames never made the camera stale"
    assert changes == 1, f"{changes} hold/clear changes in 3 s (one expected: into the hold)"


def test_stale_robot_state_holds_without_force_motion(model: RobotModel) -> None:
    rig = Rig(model)
    rig.run(200)
    rig.run(400, ages={**FRESH, "robot": 0.2})
    d = rig.decisions[-1]
    assert d.action == "hold" and d.reasons[0].code == "stale_robot"
    assert not np.any(d.dq)  # no force regulation on a stale force: decelerated to rest


def test_missing_stream_counts_as_stale(model: RobotModel) -> None:
    rig = Rig(model)
    ages = {k: v for k, v in FRESH.items() if k != "camera-right"}
    assert rig.step(ages=ages).action == "hold"


def test_liveliness_lost_stops_in_the_same_step(model: RobotModel) -> None:
    rig = Rig(model)
    rig.run(300)
    fault = len(rig.decisions)
    rig.run(3, alive={**ALIVE, "robot": False})
    assert steps_to_zero(rig.decisions, fault) * DT <= 0.1  # the issue asks ≤ 100 ms; it is 0 periods
    assert steps_to_zero(rig.decisions, fault) == 0
    d = rig.decisions[fault]
    assert d.latched and d.reasons[0].code == "liveliness_lost" and "robot" in d.reasons[0].text
    # after the stop nothing moves until a reset, and the force that still presses is shown
    after = rig.run(100, alive={**ALIVE, "camera-left": False})
    assert all(not np.any(d.dq) for d in after), "no motion after a stop until a reset"
    assert {"liveliness_lost", "pressing"} <= {r.code for r in after[-1].reasons}
    # an optional driver that reports itself gone also stops (lifting the probe that presses off
    # first, the arm's own state being fresh); one never declared does not matter
    rig.sup.reset()
    d = rig.step(alive={**ALIVE, "spacemouse": False})
    assert d.action == "retract" and d.latched and rig.tip_speed_along_axis(d) < 0.0
    rig.sup.reset()
    assert rig.step(alive={**ALIVE}).action == "none"


@pytest.mark.parametrize("where", ["proposal", "inputs", "flag"])
def test_non_finite_values_stop_in_the_same_step(model: RobotModel, where: str) -> None:
    rig = Rig(model)
    rig.run(200)
    fault = len(rig.decisions)
    if where == "proposal":
        rig.step(proposal=lambda o: replace(o, dq=np.full(7, math.nan)))
    elif where == "inputs":
        rig.step(force=math.inf)
    else:
        rig.step(finite=False)
    assert steps_to_zero(rig.decisions, fault) == 0
    assert rig.decisions[fault].reasons[0].code == "non_finite" and rig.decisions[fault].latched


def test_joint_limit_slows_then_stops_before_the_margin(model: RobotModel) -> None:
    rig = Rig(model, target=ControlTarget("hold"))
    rig.plant.q[6] = model.q_max[6] - 0.1
    push = np.array(
        [0, 0, 0, 0, 0, 0, 0.5]
    )  # a faulty proposal turning joint 7 (the probe axis) into its limit
    rig.run(600, proposal=lambda o: replace(o, dq=push))
    codes = [[r.code for r in d.reasons] for d in rig.decisions]
    first_slow = next(i for i, c in enumerate(codes) if "joint_limit_near" in c)
    first_stop = next(i for i, c in enumerate(codes) if "joint_limit" in c)
    assert first_slow < first_stop
    slowed = [float(d.dq[6]) for d in rig.decisions[first_slow:first_stop]]
    assert all(a >= b - 1e-12 for a, b in itertools.pairwise(slowed))  # monotonically slower
    assert slowed[-1] >= CFG.slow_min_fraction * 0.5 - 1e-12  # creeps on to the margin, then stops
    assert rig.decisions[first_stop].latched and not np.any(rig.decisions[first_stop].dq)
    after = rig.decisions[first_stop:]
    assert all(d.latched and not np.any(d.dq) for d in after), "no motion after a stop until a reset"
    # stopped at the margin; the arm's velocity lag carries it on by a fraction of the margin only
    assert (
        model.q_max[6] - CFG.joint_margin_rad - 1e-3
        < rig.plant.q[6]
        < model.q_max[6] - CFG.joint_margin_rad / 2
    )


def test_workspace_limit_slows_then_stops(model: RobotModel) -> None:
    cfg = replace(CFG, workspace_max_b_m=(0.85, 0.6, 0.43))
    rig = Rig(model, cfg=cfg, target=ControlTarget("hold"))
    J = model.jacobian(rig.plant.q)
    up = np.linalg.pinv(J) @ np.array([0, 0, 0.05, 0, 0, 0])  # 5 cm/s straight up, toward z = 0.43 m
    rig.run(2000, proposal=lambda o: replace(o, dq=up))
    codes = [{r.code for r in d.reasons} for d in rig.decisions]
    first_slow = next(i for i, c in enumerate(codes) if "workspace_near" in c)
    first_stop = next(i for i, c in enumerate(codes) if "workspace_limit" in c)
    assert first_slow < first_stop
    z = model.fk(rig.plant.q)[2, 3]
    assert 0.43 - cfg.workspace_margin_m - 1e-3 < z < 0.43 - cfg.workspace_margin_m / 2
    assert rig.decisions[-1].latched


def test_tilt_target_beyond_the_maximum_is_refused(model: RobotModel) -> None:
    sup = SafetySupervisor(CFG, model)
    assert sup.check_target(ControlTarget("track", tilt_rad=math.radians(45))) is None
    r = sup.check_target(ControlTarget("track", tilt_rad=math.radians(50), inplane_rad=math.radians(40)))
    assert r is not None and r.action == "refuse" and "refused" in r.text
    assert sup.check_target(ControlTarget("hold"), tilt_target_rad=math.radians(70)) is not None
    rig = Rig(model, target=ControlTarget("track", tilt_rad=math.radians(65)))
    rig.run(400)
    d = rig.decisions[-1]
    assert d.action == "hold" and d.reasons[0].code == "tilt_limit" and not d.latched
    # the probe is not turned toward the refused target
    a = model.fk(rig.plant.q)[:3, 2]
    assert math.degrees(math.acos(min(1.0, -a @ UP))) < 1.0


def test_the_supervisor_always_wins(model: RobotModel) -> None:
    rig = Rig(model)
    rig.run(50)
    huge = np.full(7, 100.0)
    d = rig.step(estop=True, proposal=lambda o: replace(o, dq=huge))
    assert not np.any(d.dq)
    rig.sup.reset()
    # even without a fault, nothing leaves faster than the acceleration limit allows from the last command
    d_prev = rig.step().dq
    d = rig.step(proposal=lambda o: replace(o, dq=huge))
    assert np.max(np.abs(d.dq - d_prev)) <= max(CFG.ddq_max_rad_s2) * DT + 1e-12


def test_unknown_stream_and_bad_config_raise(model: RobotModel) -> None:
    rig = Rig(model)
    with pytest.raises(SafetyConfigError, match=r"not in SafetyConfig\.stream_kinds"):
        rig.step(ages={**FRESH, "lidar": 0.0})
    with pytest.raises(SafetyConfigError, match="finite and > 0"):
        SafetyConfig(force_limit_n=-1.0)
    with pytest.raises(SafetyConfigError, match="not among"):
        SafetyConfig(stream_kinds={"x": "radar"})


def test_an_over_force_retract_goes_on_open_loop_when_the_robot_state_is_late(model: RobotModel) -> None:
    rig = Rig(model, k=5000.0)
    rig.run(300)
    rig.plant.plane_point_b = rig.plant.plane_point_b + UP * 0.005  # the force jumps above the limit
    d = rig.step()
    assert d.action == "retract"
    first = d.dq.copy()
    late = {**FRESH, "robot": 0.2}  # from now on the state is late: the supervisor cannot see the tip
    half = 0.5 * CFG.retract_distance_m / CFG.retract_speed_mps  # half the open-loop retract's time (s)
    steps = rig.run(round(half / DT), ages=late)
    assert {x.action for x in steps} == {"retract"}, "a late state never aborts the retract"
    assert "lifting on the last command" in steps[-1].reasons[0].text
    np.testing.assert_allclose(steps[-1].dq, first, err_msg="open loop: the newest command repeats")
    rest = rig.run(round(CFG.retract_distance_m / CFG.retract_speed_mps / DT), ages=late)
    stop = next(i for i, x in enumerate(rest) if x.action == "stop")
    assert rest[stop].latched and not np.any(rest[stop].dq)
    assert any("(commanded)" in r.text for r in rest[stop].reasons)
    assert rig.plant.true_force_n(rig.model.fk(rig.plant.q)) == 0.0, "the probe is off the surface"


def test_a_probe_that_presses_while_idle_is_lifted_off(model: RobotModel) -> None:
    rig = Rig(model, target=ControlTarget("stop"))
    d = rig.step()
    assert d.action == "retract" and d.reasons[0].code == "pressing"
    assert rig.tip_speed_along_axis(d) < 0.0
    rest = rig.run(round(1.5 * CFG.retract_distance_m / CFG.retract_speed_mps / DT))
    assert rest[-1].action == "none" and not rest[-1].reasons and not rest[-1].latched
    assert rig.plant.true_force_n(rig.model.fk(rig.plant.q)) == 0.0


def test_an_untared_rest_reading_is_not_taken_for_pressing_while_idle(model: RobotModel) -> None:
    """Before a tare an FR3 in the air reads about 2 N: no lift on that (a reaction to no fault), but
    a reading beyond the release threshold plus the rest offset is still a probe that presses."""
    from backend.safety import UNTARED_FORCE_BIAS_N

    rig = Rig(model, target=ControlTarget("stop"))
    quiet = rig.step(force=CFG.force_release_n + 0.5, uncertainty=UNTARED_FORCE_BIAS_N)
    assert quiet.action == "none" and not quiet.reasons
    assert rig.step(force=CFG.force_release_n + 0.5).action == "retract", "the same reading once tared"
    rig = Rig(model, target=ControlTarget("stop"))
    d = rig.step(force=CFG.force_release_n + UNTARED_FORCE_BIAS_N + 0.5, uncertainty=UNTARED_FORCE_BIAS_N)
    assert d.action == "retract" and d.reasons[0].code == "pressing"


def test_a_force_reading_that_does_not_fall_while_lifting_stops_the_arm(model: RobotModel) -> None:
    rig = Rig(model, target=ControlTarget("stop"))
    decisions = rig.run(round(1.5 * CFG.retract_distance_m / CFG.retract_speed_mps / DT), force=5.0)
    stop = next(d for d in decisions if d.action == "stop")
    assert stop.latched and "force_unexplained" in {r.code for r in stop.reasons}
    assert not np.any(decisions[-1].dq), "no lift-off after lift-off: the arm does not climb"


def test_the_robot_drivers_own_reaction_stops_the_backend_with_its_words(model: RobotModel) -> None:
    rig = Rig(model)
    rig.run(100)
    sup_inputs = dict(
        t=rig.i * DT,
        force_n=7.0,
        q=rig.plant.q,
        T_b_p=model.fk(rig.plant.q),
        stream_age_s=dict(FRESH),
        alive=dict(ALIVE),
        robot_mode="reflex retract: force 23.0 N above 22 N",
    )
    out = rig.ctl.step(t=rig.i * DT, state=rig.plant.state(), normal_b=UP, target=rig.target)
    d = rig.sup.check(SafetyInputs(**sup_inputs), out, rig.target)
    assert d.action == "stop" and d.latched and not np.any(d.dq)
    assert "reflex retract: force 23.0 N" in d.reasons[0].text


def test_one_reason_per_code_when_the_lost_drivers_change(model: RobotModel) -> None:
    rig = Rig(model)
    rig.run(50)
    rig.step(alive={**ALIVE, "robot": False})
    d = rig.step(alive={**ALIVE, "robot": False, "camera-left": False})
    codes = [r.code for r in d.reasons]
    assert codes.count("liveliness_lost") == 1, codes
    assert "camera-left" in next(r.text for r in d.reasons if r.code == "liveliness_lost")


def test_a_required_driver_not_seen_yet_stops_without_latching(model: RobotModel) -> None:
    rig = Rig(model)
    starting = {k: v for k, v in ALIVE.items() if k != "camera-left"}
    d = rig.step(alive=starting)
    assert d.action == "stop" and not d.latched and not np.any(d.dq)
    assert d.reasons[0].code == "not_connected" and "camera-left" in d.reasons[0].text
    assert rig.step().action == "none", "once every driver is up the arm may move (no reset needed)"
