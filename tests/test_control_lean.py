"""The lean control step computes what the plain formulation computes: the eigen-decomposition form of
the damped pseudo-inverse against the SVD form, one kinematics pass per step shared with the supervisor,
and the cheap reductions against numpy's."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import backend.control.model as model_module
from backend.control import ControlConfig, Controller, ControlTarget, RobotModel, damped_pinv, rate_limit
from backend.control.mapping import adaptive_damping, damped_solve
from backend.control.plant import KinematicPlant
from backend.control.vectors import all_finite, all_set, any_set
from backend.safety import SafetyConfig, SafetyInputs, SafetySupervisor

PROPS = settings(deadline=None, max_examples=30, derandomize=True)
THRESHOLD, DAMPING_MAX = 0.04, 0.04


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


def svd_solve(J: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """The textbook form: thin SVD, λ from the smallest singular value, J† = V S/(S² + λ²) Uᵀ."""
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    lam = adaptive_damping(float(S[-1]), THRESHOLD, DAMPING_MAX)
    return (Vt.T * (S / (S * S + lam * lam))) @ (U.T @ x), float(S[-1]), lam, float(np.prod(S))


def jacobians(model: RobotModel) -> list[np.ndarray]:
    """Arm Jacobians at random postures, near and at the stretched singularity, and with joints removed."""
    rng = np.random.default_rng(3)
    out = []
    for _ in range(40):
        out.append(model.jacobian(rng.uniform(model.q_min, model.q_max)))
    for s in (0.9, 0.99, 0.999, 1.0):  # toward every joint at 0: the arm stretched straight up
        out.append(model.jacobian((1.0 - s) * model.q_home))
    J = model.jacobian(model.q_home)
    out += [J[:, [0, 1, 2, 3, 4, 6]], J[:, [0, 1, 3, 5, 6]], J[:, [1, 3, 5]]]  # locked joints: 6, 5, 3 left
    return out


def test_damped_solve_matches_the_svd_form(model: RobotModel) -> None:
    rng = np.random.default_rng(5)
    damped = 0
    for J in jacobians(model):
        x = np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.3, 3)]
        dq, sigma, lam, manip = damped_solve(J, x, THRESHOLD, DAMPING_MAX)
        dq_ref, sigma_ref, lam_ref, manip_ref = svd_solve(J, x)
        assert dq.shape == (J.shape[1],)
        np.testing.assert_allclose(dq, dq_ref, rtol=1e-9, atol=1e-12 * (1.0 + np.abs(dq_ref).max()))
        # σ_min from the eigenvalues of J Jᵀ is exact to ~√ε·σ_max: it reads ~1e-8 at an exact singularity
        assert sigma == pytest.approx(sigma_ref, rel=1e-9, abs=1e-7)
        assert lam == pytest.approx(lam_ref, rel=1e-9, abs=1e-12)
        assert manip == pytest.approx(manip_ref, rel=1e-8, abs=1e-7)
        damped += lam > 0.0
    assert damped >= 3  # the singular postures were reached


def test_damped_pinv_matches_the_svd_form_at_a_singularity(model: RobotModel) -> None:
    J = model.jacobian(np.zeros(7))
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    assert S[-1] < 1e-9
    for lam in (0.04, 0.01):
        np.testing.assert_allclose(damped_pinv(J, lam), (Vt.T * (S / (S * S + lam * lam))) @ U.T, atol=1e-10)


def test_kinematics_pass_is_kept_for_the_same_joint_positions(model: RobotModel) -> None:
    q = model.q_home + 0.05
    T, J = model.kinematics(q)
    T2, J2 = model.kinematics(q.copy())
    assert T2 is T and J2 is J  # same joint values: no second pass
    assert not T.flags.writeable and not J.flags.writeable
    T3, J3 = model.kinematics(q + 1e-9)
    assert T3 is not T and not np.array_equal(J3, J)
    Tc, Jc = model.fk(q), model.jacobian(q)  # copies the caller may change
    assert Tc.flags.writeable and Jc.flags.writeable
    np.testing.assert_array_equal(Tc, T)
    np.testing.assert_array_equal(Jc, J)
    Tc[0, 0] = 5.0
    assert model.kinematics(q)[0][0, 0] != 5.0


def test_one_kinematics_pass_per_step_for_controller_and_supervisor(
    model: RobotModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    plant = KinematicPlant(
        RobotModel(), model.q_home, plane_point_b=model.fk(model.q_home)[:3, 3] + [0, 0, 0.01]
    )
    ctl, sup = Controller(ControlConfig(), model), SafetySupervisor(SafetyConfig(), model)
    alive = dict.fromkeys(SafetyConfig().required_alive, True)
    ages = {"camera-left": 0.01, "camera-right": 0.01, "robot": 0.001, "ultrasound": 0.02}
    passes = [0]  # kinematics passes on the shared model (the plant has a model of its own)
    real = model_module.pin.computeFrameJacobian

    def counting(pin_model, data, *rest):  # type: ignore[no-untyped-def]
        passes[0] += data is model._data
        return real(pin_model, data, *rest)

    monkeypatch.setattr(model_module.pin, "computeFrameJacobian", counting)
    total = 0
    for i in range(50):
        s = plant.state()
        target = ControlTarget("track", tilt_rad=0.2)
        out = ctl.step(t=i * 1e-3, state=s, normal_b=np.array([0.0, 0.0, 1.0]), target=target)
        inputs = SafetyInputs(
            t=i * 1e-3,
            force_n=float(np.linalg.norm(s.wrench_p[:3])),
            q=s.q,
            T_b_p=s.T_b_p,
            stream_age_s=ages,
            alive=alive,
        )
        d = sup.check(inputs, out, target)
        assert d.action == "none"
        assert passes[0] <= 1  # the controller's pass; the supervisor reused it
        total += passes[0]
        passes[0] = 0
        plant.step(d.dq, 1e-3)
    assert total >= 45  # the arm moves: nearly every step needs its pass (none at the start posture)


@PROPS
@given(
    st.lists(st.floats(-3, 3), min_size=7, max_size=7),
    st.lists(st.floats(-3, 3), min_size=7, max_size=7),
    st.floats(1e-4, 5e-3),
)
def test_rate_limit_keeps_the_direction_of_the_change(
    want: list[float], prev: list[float], dt: float
) -> None:
    dq, dq_prev, ddq = np.array(want), np.array(prev), np.full(7, 5.0)
    out, s = rate_limit(dq, dq_prev, ddq, dt)
    assert 0.0 <= s <= 1.0
    assert np.all(np.abs(out - dq_prev) <= ddq * dt * (1.0 + 1e-9) + 1e-15)
    np.testing.assert_allclose(out - dq_prev, s * (dq - dq_prev), atol=1e-15)
    if np.all(np.abs(dq - dq_prev) <= ddq * dt):
        assert s == 1.0 and out is dq


def test_reductions_agree_with_numpy() -> None:
    rng = np.random.default_rng(2)
    for _ in range(200):
        x = rng.normal(size=int(rng.integers(0, 17)))
        if x.size and rng.uniform() < 0.5:
            x[rng.integers(x.size)] = rng.choice([math.nan, math.inf, -math.inf])
        m = x > 0.3
        assert all_finite(x) == bool(np.isfinite(x).all())
        assert any_set(m) == bool(m.any())
        assert all_set(m) == bool(m.all())
