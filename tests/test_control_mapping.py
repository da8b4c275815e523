"""The robot model and the twist-to-joint-velocity mapping: Jacobian, damped inverse, limits, saturation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.control import (
    ControlConfig,
    ControlConfigError,
    Controller,
    RobotModel,
    TwistMapper,
    adaptive_damping,
    damped_pinv,
    rate_limit,
    saturate_joint_velocity,
    saturate_twist,
)
from backend.control.mapping import position_velocity_bounds

PROPS = settings(deadline=None, max_examples=25, derandomize=True)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


def test_model_limits_and_tool(model: RobotModel) -> None:
    assert model.q_min.shape == model.q_max.shape == model.dq_max.shape == model.ddq_max.shape == (7,)
    assert np.all(model.q_min < model.q_max)
    np.testing.assert_allclose(model.dq_max, [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
    np.testing.assert_allclose(model.ddq_max, 10.0)
    # at the home posture the probe points down and its tip is 0.2 m (the tool) below the flange
    T = model.fk(model.q_home)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
    assert T[2, 3] == pytest.approx(0.59027 - 0.2, abs=1e-4)


def test_jacobian_matches_finite_differences(model: RobotModel) -> None:
    rng = np.random.default_rng(4)
    q = model.q_home + rng.uniform(-0.3, 0.3, 7)
    T, J = model.kinematics(q)
    np.testing.assert_allclose(J, model.jacobian(q))
    np.testing.assert_allclose(T, model.fk(q))
    eps = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = eps
        Tp, Tm = model.fk(q + dq), model.fk(q - dq)
        v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * eps) @ T[:3, :3].T
        np.testing.assert_allclose(np.r_[v, W[2, 1], W[0, 2], W[1, 0]], J[:, i], atol=1e-6)


def test_model_rejects_bad_inputs(model: RobotModel) -> None:
    with pytest.raises(ControlConfigError, match=r"\(7,\)"):
        model.fk(np.zeros(6))
    with pytest.raises(ControlConfigError, match="does not exist"):
        RobotModel(urdf_path="/nonexistent/fr3.urdf")


def test_config_limits_checked_against_the_fr3(model: RobotModel) -> None:
    with pytest.raises(ControlConfigError, match="exceeds the FR3 velocity limits"):
        Controller(ControlConfig(dq_max_rad_s=(3.0,) * 7), model)
    with pytest.raises(ControlConfigError, match="finite and > 0"):
        ControlConfig(k_orient_per_s=-1.0)


def test_damped_pinv_is_the_pseudo_inverse_away_from_singularities(model: RobotModel) -> None:
    J = model.jacobian(model.q_home)
    np.testing.assert_allclose(damped_pinv(J, 0.0), np.linalg.pinv(J), atol=1e-10)
    np.testing.assert_allclose(J @ damped_pinv(J, 0.0), np.eye(6), atol=1e-10)


def test_damping_grows_as_the_smallest_singular_value_falls() -> None:
    lam = [adaptive_damping(s, 0.04, 0.05) for s in (0.1, 0.04, 0.03, 0.01, 0.0)]
    assert lam[0] == lam[1] == 0.0
    assert lam[1] < lam[2] < lam[3] < lam[4] == pytest.approx(0.05)


def test_pseudo_inverse_stays_bounded_at_a_singularity(model: RobotModel) -> None:
    # the arm stretched straight up (every joint 0) has lost rank: the textbook singular posture
    q_sing = np.zeros(7)
    U, S, _ = np.linalg.svd(model.jacobian(q_sing))
    assert S[-1] < 1e-9
    xi = 0.05 * U[:, -1]  # a twist along the direction the arm cannot move in
    lam = adaptive_damping(float(S[-1]), 0.04, 0.04)
    assert lam == pytest.approx(0.04)
    dq = damped_pinv(model.jacobian(q_sing), lam) @ xi
    assert np.linalg.norm(dq) <= np.linalg.norm(xi) / (2 * lam) + 1e-12
    # approaching it from the home posture: the damped mapping stays bounded, the plain one blows up
    mapper = TwistMapper(
        q_min=np.full(7, -10.0),
        q_max=np.full(7, 10.0),
        dq_max=np.full(7, 100.0),
        ddq_brake=np.full(7, 10.0),
        stop_margin=0.01,
        slow_zone=0.1,
        sigma_threshold=0.04,
        damping_max=0.04,
    )
    worst_damped, worst_plain = 0.0, 0.0
    for s in np.linspace(0.0, 1.0 - 1e-6, 60):
        qq = (1.0 - s) * model.q_home + s * q_sing
        Jq = model.jacobian(qq)
        worst_damped = max(worst_damped, float(np.linalg.norm(mapper.solve(qq, Jq, xi).dq)))
        worst_plain = max(worst_plain, float(np.linalg.norm(np.linalg.pinv(Jq) @ xi)))
    # with λmax = σ0 the gain σ/(σ² + λ²) is σ/σ0² below the threshold σ0 and 1/σ above: never above 1/σ0
    assert worst_damped <= np.linalg.norm(xi) / 0.04 + 1e-9
    assert worst_plain > 50 * worst_damped


@PROPS
@given(st.lists(st.floats(-2, 2), min_size=6, max_size=6), st.floats(0.01, 0.2), st.floats(0.1, 2.0))
def test_saturate_twist_keeps_direction(tw: list[float], v_max: float, w_max: float) -> None:
    t = np.array(tw)
    out, s = saturate_twist(t, v_max, w_max)
    assert 0.0 < s <= 1.0
    assert np.linalg.norm(out[:3]) <= v_max + 1e-12
    assert np.linalg.norm(out[3:]) <= w_max + 1e-12
    np.testing.assert_allclose(out, s * t)


@PROPS
@given(st.lists(st.floats(-5, 5), min_size=7, max_size=7))
def test_joint_saturation_keeps_direction(v: list[float]) -> None:
    dq = np.array(v)
    dq_max = np.array([1.0, 1.0, 1.0, 1.0, 1.5, 1.5, 1.5])
    out, s = saturate_joint_velocity(dq, dq_max)
    assert np.all(np.abs(out) <= dq_max + 1e-12)
    np.testing.assert_allclose(out, s * dq)


def test_rate_limit_scales_the_change() -> None:
    prev = np.zeros(7)
    want = np.array([1.0, -0.5, 0, 0, 0, 0, 0.2])
    out, s = rate_limit(want, prev, np.full(7, 5.0), 0.001)
    assert np.max(np.abs(out - prev)) == pytest.approx(0.005)
    np.testing.assert_allclose(out, s * want)


def test_position_bounds_slow_down_and_block_at_the_limit() -> None:
    q_min, q_max = np.full(7, -1.0), np.full(7, 1.0)
    dq_max, brake = np.full(7, 1.0), np.full(7, 5.0)
    q = np.array([0.0, 0.9, 0.96, 1.0, -0.9, -0.96, 1.2])
    lo, hi = position_velocity_bounds(q, q_min, q_max, dq_max, brake, 0.05, 0.25)
    assert hi[0] == 1.0 and lo[0] == -1.0
    assert 0.0 < hi[1] < 1.0 and lo[1] == -1.0
    assert (
        hi[2] == 0.0 and hi[3] == 0.0 and hi[6] == 0.0
    )  # inside the stop margin or beyond: no motion toward
    assert lo[6] == -1.0  # moving away from the limit stays allowed
    assert -1.0 < lo[4] < 0.0 and lo[5] == 0.0
    assert np.all(lo <= 0.0) and np.all(hi >= 0.0)


def test_mapper_locks_a_joint_at_its_limit_and_keeps_the_task(model: RobotModel) -> None:
    cfg = ControlConfig()
    mapper = Controller(cfg, model).mapper
    q = model.q_home.copy()
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(20):
        xi = np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.2, 3)]
        J = model.jacobian(q)
        free = mapper.solve(q, J, xi).dq
        i = int(np.argmax(np.abs(free)))
        qq = q.copy()
        # put joint i just inside its stop margin on the side it wants to move toward
        qq[i] = (model.q_max[i] - 0.04) if free[i] > 0 else (model.q_min[i] + 0.04)
        Jq = model.jacobian(qq)
        out = mapper.solve(qq, Jq, xi)
        assert out.locked[i]
        assert out.dq[i] * np.sign(free[i]) <= 1e-12  # never toward the limit
        # the six remaining joints still realise the twist where they are well conditioned
        s6 = np.linalg.svd(np.delete(Jq, i, axis=1), compute_uv=False)[-1]
        if out.scale == 1.0 and s6 > cfg.sigma_damping_threshold:
            np.testing.assert_allclose(Jq @ out.dq, xi, atol=1e-9)
            checked += 1
    assert checked >= 5


def test_mapper_bounds_agree_with_the_bound_formula(model: RobotModel) -> None:
    mapper = Controller(ControlConfig(), model).mapper
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = rng.uniform(model.q_min - 0.05, model.q_max + 0.05)
        lo, hi = mapper.bounds(q)
        lo2, hi2 = position_velocity_bounds(
            q,
            model.q_min,
            model.q_max,
            mapper.dq_max,
            mapper.ddq_brake,
            mapper.stop_margin,
            mapper.slow_zone,
        )
        np.testing.assert_allclose(lo, lo2)
        np.testing.assert_allclose(hi, hi2)
