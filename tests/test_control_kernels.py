"""The compiled mapping kernels compute what the plain numpy formulation computes: the Jacobi
eigen-decomposition against LAPACK's, the whole twist-to-joint-velocity mapping (bounds, joint locking,
saturations) against a numpy transcription of its algorithm, the rate limit, and their argument handling."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.control import ControlConfig, Controller, RobotModel, TwistMapper, kernels, rate_limit
from backend.control.mapping import (
    adaptive_damping,
    damped_solve,
    position_velocity_bounds,
    saturate_joint_velocity,
    scale_into_bounds,
)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel()


def numpy_solve(mp: TwistMapper, q: np.ndarray, J: np.ndarray, twist: np.ndarray) -> tuple:
    """The mapping's algorithm in plain numpy (SVD pseudo-inverse), step for step as the docstrings say."""

    def dsolve(A: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        U, S, Vt = np.linalg.svd(A, full_matrices=False)
        lam = adaptive_damping(float(S[-1]), mp.sigma_threshold, mp.damping_max)
        return (Vt.T * (S / (S * S + lam * lam))) @ (U.T @ x), float(S[-1]), lam, float(np.prod(S))

    dq, sigma, damping, manip = dsolve(J, twist)
    lo, hi = position_velocity_bounds(
        q, mp.q_min, mp.q_max, mp.dq_max, mp.ddq_brake, mp.stop_margin, mp.slow_zone
    )
    locked = np.zeros(7, dtype=bool)
    fixed = np.zeros(7)
    lam = damping
    limited = (hi < mp.dq_max) | (lo > -mp.dq_max)
    for _ in range(6):
        over = np.maximum(dq - hi, lo - dq)
        viol = limited & ~locked & (over > 1e-12)
        if not viol.any():
            break
        i = int(np.argmax(np.where(viol, over, -np.inf)))
        locked[i] = True
        fixed[i] = np.clip(dq[i], lo[i], hi[i])
        dq = fixed.copy()
        dq[~locked], _, lam, _ = dsolve(J[:, ~locked], twist - J[:, locked] @ fixed[locked])
    dq, s_v = saturate_joint_velocity(dq, mp.dq_max)
    dq, s_b = scale_into_bounds(dq, lo, hi)
    return dq, sigma, max(damping, lam), manip, locked, s_v * s_b, lo, hi


def test_jacobi_eigen_decomposition_matches_lapack() -> None:
    rng = np.random.default_rng(11)
    for k in range(60):
        n = 1 + k % 7
        A = rng.normal(size=(n, n + int(rng.integers(0, 3))))
        if k % 3 == 0 and n > 1:  # rank-deficient: one column a combination of the others
            A[-1] = A[: n - 1].T @ rng.normal(size=n - 1)
        G = A @ A.T
        w, V = np.empty(n), np.empty((n, n))
        kernels._jacobi_eigh(G.copy(), w, V)
        w_ref = np.linalg.eigvalsh(G)
        scale = float(np.abs(w_ref).max())
        np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-14 * scale)
        np.testing.assert_allclose(V.T @ V, np.eye(n), atol=1e-13)
        np.testing.assert_allclose((V * w) @ V.T, G, atol=1e-13 * scale)
        assert np.all(np.diff(w) >= 0.0)


def test_mapping_matches_the_numpy_formulation(model: RobotModel) -> None:
    mappers = [
        Controller(ControlConfig(), model).mapper,
        TwistMapper(
            q_min=model.q_min,
            q_max=model.q_max,
            dq_max=np.full(7, 0.5),
            ddq_brake=np.full(7, 3.0),
            stop_margin=0.02,
            slow_zone=0.3,
            sigma_threshold=0.05,
            damping_max=0.03,
        ),
    ]
    rng = np.random.default_rng(8)
    seen = {"free": 0, "locked": 0, "scaled": 0, "damped": 0}
    for k in range(300):
        mp = mappers[k % 2]
        q = rng.uniform(model.q_min, model.q_max)
        if k % 3 == 1:  # a few joints near or past their limits
            for i in rng.choice(7, size=int(rng.integers(1, 4)), replace=False):
                q[i] = (model.q_max[i] if rng.uniform() < 0.5 else model.q_min[i]) + rng.uniform(-0.4, 0.03)
        elif k % 3 == 2:  # toward the stretched singularity (every joint 0)
            q = 10.0 ** rng.uniform(-6, -0.5) * model.q_home
        J = model.jacobian(q)
        xi = np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3)] * 10.0 ** rng.uniform(-2, 1)
        out = mp.solve(q, J, xi)
        dq, sigma, damping, manip, locked, scale, lo, hi = numpy_solve(mp, q, J, xi)
        np.testing.assert_array_equal(out.locked, locked)
        np.testing.assert_allclose(out.dq, dq, rtol=0, atol=1e-11 * (1.0 + np.abs(dq).max()))
        assert out.sigma_min == pytest.approx(sigma, rel=1e-9, abs=1e-7)
        assert out.damping == pytest.approx(damping, rel=1e-9, abs=1e-12)
        assert out.manipulability == pytest.approx(manip, rel=1e-8, abs=1e-7)
        assert out.scale == pytest.approx(scale, rel=1e-10)
        np.testing.assert_array_equal(out.lo, lo)
        np.testing.assert_array_equal(out.hi, hi)
        assert all(type(v) is float for v in (out.sigma_min, out.damping, out.manipulability, out.scale))
        seen["free"] += out.lo is mp.bounds(model.q_home)[0]
        seen["locked"] += bool(locked.any())
        seen["scaled"] += scale < 1.0
        seen["damped"] += damping > 0.0
    assert min(seen.values()) >= 10, seen  # every branch of the mapping was exercised


def test_far_from_limits_the_bounds_and_locks_are_shared_and_read_only(model: RobotModel) -> None:
    mp = Controller(ControlConfig(), model).mapper
    J = model.jacobian(model.q_home)
    a = mp.solve(model.q_home, J, np.r_[0.01, 0, 0, 0, 0.1, 0])
    b = mp.solve(model.q_home, J, np.r_[0, 0.01, 0, 0.1, 0, 0])
    assert a.lo is b.lo and a.hi is b.hi and a.locked is b.locked
    assert not (a.lo.flags.writeable or a.hi.flags.writeable or a.locked.flags.writeable)
    assert a.dq is not b.dq and a.dq.flags.writeable
    assert a.locked.dtype == np.bool_ and not a.locked.any()


def test_non_finite_inputs_propagate_as_in_numpy(model: RobotModel) -> None:
    mp = Controller(ControlConfig(), model).mapper
    q = model.q_home.copy()
    J = model.jacobian(q)
    q[2] = math.nan
    xi = np.r_[0.01, 0, 0, 0, 0.1, 0]
    out = mp.solve(q, J, xi)
    dq, *_, lo, hi = numpy_solve(mp, q, J, xi)
    assert math.isnan(out.lo[2]) and math.isnan(out.hi[2])  # no bound at an unknown joint position
    np.testing.assert_array_equal(out.lo, lo)
    np.testing.assert_array_equal(out.hi, hi)
    np.testing.assert_allclose(out.dq, dq, atol=1e-12)
    J_bad = J.copy()
    J_bad[0, 0] = math.nan
    assert not np.isfinite(mp.solve(model.q_home, J_bad, xi).dq).all()  # the supervisor stops on it
    dq, s = rate_limit(np.full(7, math.nan), np.zeros(7), np.full(7, 10.0), 1e-3)
    assert s == 1.0 and np.isnan(dq).all()  # NaN passes unchanged, as numpy's max gives NaN


def test_other_array_types_are_converted_and_compile_nothing_new(model: RobotModel) -> None:
    mp = Controller(ControlConfig(), model).mapper
    q = model.q_home + 0.05
    J = model.jacobian(q)
    xi = np.r_[0.01, 0.0, -0.01, 0.1, 0.0, 0.05]
    ref = mp.solve(q, J, xi)
    wide = np.zeros((7, 2))
    wide[:, 0] = q
    out = mp.solve(wide[:, 0], np.asfortranarray(J), xi.tolist())  # strided q, Fortran J, a list
    np.testing.assert_array_equal(out.dq, ref.dq)
    y_ref = damped_solve(J, xi, 0.04, 0.04)
    y = damped_solve(np.asfortranarray(J), xi.tolist(), 0.04, 0.04)
    np.testing.assert_array_equal(y[0], y_ref[0])
    r = rate_limit(np.arange(7), np.zeros(7), np.full(7, 10.0), 1e-3)  # integer dq
    np.testing.assert_allclose(r[0], np.arange(7) * (0.01 / 6.0))
    for kernel in (kernels.damped_solve_into, kernels.solve_into, kernels.rate_limit_into):
        assert len(kernel.signatures) == 1  # one compilation serves every call
    with pytest.raises(TypeError):
        kernels.rate_limit_into(np.zeros(7, dtype=np.int64), np.zeros(7), np.ones(7), 1e-3, np.empty(7))
