"""Compiled surface-fit kernels: against straightforward numpy references of the same maths, and every
refusal path with the error class and message the fit raises for it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.perception import DegenerateGeometry, NonFiniteInput, TooFewPoints, fit_surface, kernels
from backend.perception import synthetic as syn
from backend.perception.fitting import OWN_OFFSET_FRACTION, fit_options

TIP = np.array([0.45, -0.05, 0.12])


def opt_vector(**options: object) -> np.ndarray:
    o = fit_options(**options)
    return kernels.options_vector(
        **{
            f: getattr(o, f)
            for f in (
                "patch_radius_m",
                "slab_m",
                "robust",
                "max_iter",
                "tukey_c",
                "min_scale_m",
                "kernel",
                "refine_angle_rad",
                "min_points",
                "min_spread_m",
                "max_condition",
                "max_rmse_m",
                "min_inlier_fraction",
                "max_view_angle_rad",
                "max_tip_outside",
                "max_extrapolated_turn_rad",
                "max_abs_m",
                "max_offset_misfit_m",
            )
        },
        own_offset_fraction=OWN_OFFSET_FRACTION,
    )


def run_kernel(
    P: np.ndarray, view: np.ndarray, quadric: bool = True, **options: object
) -> tuple[int, np.ndarray]:
    """The kernel on all of P (N, 3) (no stride), tip TIP."""
    D = np.array(P.T, dtype=np.float64, order="C")
    no_groups = np.zeros(0, np.int64)
    return kernels.fit_height_field(
        D, TIP.copy(), np.asarray(view, np.float64), no_groups, quadric, False, opt_vector(**options)
    )


# --------------------------------------------------------------------------------------------------
# the pieces


@settings(deadline=None, max_examples=30, derandomize=True)
@given(values=st.lists(st.integers(-5, 5) | st.floats(-1.0, 1.0), min_size=1, max_size=60), data=st.data())
def test_kth_smallest_is_the_order_statistic_np_partition_gives(
    values: list[float], data: st.DataObject
) -> None:
    a = np.asarray(values, dtype=np.float64)
    k = data.draw(st.integers(0, len(a) - 1))
    assert kernels.kth_smallest(a.copy(), k) == np.partition(a, k)[k]
    assert kernels.kth_smallest(a.copy(), len(a) // 2) == np.sort(a)[len(a) // 2]  # the upper median


@settings(deadline=None, max_examples=20, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 80), floor=st.sampled_from([1e-9, 0.05, 10.0]))
def test_tukey_weights_match_the_biweight_of_the_mad_scale(seed: int, m: int, floor: float) -> None:
    r = np.random.default_rng(seed).standard_normal(m)
    out, scratch = np.empty(m), np.empty(m)
    kernels.tukey_weights(r, 4.685, floor, out, scratch)
    scale = max(1.4826 * np.sort(np.abs(r))[m // 2], floor)
    expected = np.maximum(1.0 - (r / (4.685 * scale)) ** 2, 0.0) ** 2
    np.testing.assert_allclose(out, expected, rtol=1e-13, atol=1e-15)
    assert ((out > 0) == (np.abs(r) < 4.685 * scale)).all()


@settings(deadline=None, max_examples=20, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), quadric=st.booleans(), n_own=st.integers(0, 2))
def test_normal_equations_are_the_weighted_product_of_the_rows(seed: int, quadric: bool, n_own: int) -> None:
    rng = np.random.default_rng(seed)
    m, k = 50, 6 if quadric else 3
    u, v, w, wts = rng.uniform(-1, 1, m), rng.uniform(-1, 1, m), rng.normal(0, 0.1, m), rng.uniform(0, 1, m)
    col = (
        np.where(rng.random(m) < 0.5, -1, k + rng.integers(0, max(n_own, 1), m)) if n_own else np.full(m, -1)
    )
    col = col.astype(np.int64)
    basis = [np.ones(m), u, v, u * u, u * v, v * v][:k]
    X = np.column_stack([*basis, *[(col == k + j).astype(float) for j in range(n_own)], w])
    G = np.full((k + n_own + 1, k + n_own + 1), np.nan)
    kernels.normal_equations(u, v, w, wts, col, k, G)
    expected = X.T @ (wts[:, None] * X)
    lower = np.tril_indices(k + n_own + 1)
    expected[-1, -1] = 0.0  # Σ wt·w², used by no solve, is not computed
    np.testing.assert_allclose(G[lower], expected[lower], rtol=1e-12, atol=1e-13)


@settings(deadline=None, max_examples=20, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8))
def test_lu_solve_matches_numpy_and_reports_a_singular_matrix(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(n, n))
    A = B @ B.T + 0.1 * np.eye(n)
    b = rng.normal(size=n)
    x = np.empty(n)
    assert kernels.solve_lu(A.copy(), b.copy(), x)
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    S = A.copy()
    S[:, -1] = 0.0  # an exactly zero column
    assert not kernels.solve_lu(S, b.copy(), x)


@settings(deadline=None, max_examples=30, derandomize=True)
@given(values=st.lists(st.integers(-5, 5) | st.floats(-1.0, 1.0), min_size=1, max_size=60))
def test_median_is_the_one_np_median_gives(values: list[float]) -> None:
    a = np.asarray(values, dtype=np.float64)
    assert kernels.median(np.concatenate([a, [99.0]]), len(a)) == np.median(a)  # the first m values only


def _reweight_numpy(A: np.ndarray, z: np.ndarray, solves: int, c: float, floor: float) -> np.ndarray:
    """The indentation refit's reweighting as numpy statements (kernels.reweight's docstring)."""
    w = np.ones(len(z))
    for _ in range(solves):
        Aw = A * w[:, None]
        M = Aw.T @ A
        d = np.sqrt(np.diag(M))
        coef = np.linalg.solve(M / np.outer(d, d), (Aw.T @ z) / d) / d
        r = z - A @ coef
        live = r[w > 0]
        scale = max(1.4826 * float(np.median(np.abs(live - np.median(live)))), floor)
        u = r / (c * scale)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
    return w


@settings(deadline=None, max_examples=25, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(20, 400), k=st.integers(1, 14), solves=st.integers(1, 6))
def test_reweight_matches_its_numpy_statement(seed: int, n: int, k: int, solves: int) -> None:
    rng = np.random.default_rng(seed)
    A = np.column_stack([np.ones(n), rng.uniform(-1, 1, (n, k - 1))])
    z = A @ rng.normal(size=k) + rng.normal(0, 0.01, n)
    outliers = rng.random(n) < 0.15
    z[outliers] += rng.normal(0, 0.5, int(outliers.sum()))
    w = np.ones(n)
    assert kernels.reweight(A, z, solves, 4.685, 1e-4, w) == kernels.REWEIGHT_OK
    np.testing.assert_allclose(w, _reweight_numpy(A, z, solves, 4.685, 1e-4), rtol=1e-9, atol=1e-9)
    if n >= 100:  # gross outliers are cut
        assert (w[outliers] < 0.5).mean() > 0.5


def test_reweight_reports_an_unconstrained_and_a_singular_solve() -> None:
    rng = np.random.default_rng(3)
    A = np.column_stack([np.ones(50), rng.uniform(-1, 1, 50), np.zeros(50)])
    w = np.ones(50)
    assert kernels.reweight(A, rng.normal(size=50), 2, 4.685, 1e-4, w) == kernels.REWEIGHT_UNCONSTRAINED
    assert (w == 1.0).all()
    twin = np.column_stack([np.ones(50), np.ones(50)])  # two equal columns: exactly singular
    assert kernels.reweight(twin, rng.normal(size=50), 2, 4.685, 1e-4, w) == kernels.REWEIGHT_SINGULAR


# --------------------------------------------------------------------------------------------------
# the whole fit against a plain numpy version of the documented algorithm (defaults, one sheet)


def numpy_fit(P: np.ndarray, tip: np.ndarray, view: np.ndarray, quadric: bool) -> dict:
    """The fit of fitting.py's module docstring with the default options, written plainly in numpy."""
    o = fit_options()
    R, c = o.patch_radius_m, o.tukey_c
    D = P[:: -(-len(P) // o.max_points)] - tip
    near = D[np.einsum("ij,ij->i", D, D) <= R**2 + o.slab_m**2]
    _, evecs = np.linalg.eigh(np.cov(near.T, bias=True))
    z = evecs[:, 0] if evecs[:, 0] @ view > 0 else -evecs[:, 0]

    def frame(x: np.ndarray, z: np.ndarray) -> np.ndarray:
        return np.column_stack([x, np.cross(z, x), z])

    def biweight(r: np.ndarray, cc: float) -> np.ndarray:
        scale = max(1.4826 * np.sort(np.abs(r))[len(r) // 2], o.min_scale_m / R)
        return np.maximum(1 - (r / (cc * scale)) ** 2, 0.0) ** 2

    def solve(R_bl: np.ndarray, start: np.ndarray | None, solves: int) -> tuple:
        L = D @ R_bl / R
        sel = (L[:, 0] ** 2 + L[:, 1] ** 2 <= 1.0) & (np.abs(L[:, 2]) <= o.slab_m / R)
        u, v, w = L[sel].T
        X = np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v][: 6 if quadric else 3])
        base = (1 - u * u - v * v) ** 2
        t = biweight(w - np.sort(w)[len(w) // 2], 3 * c) if start is None else start[sel]
        for _ in range(solves):
            M = X.T @ ((base * t)[:, None] * X)
            beta = np.linalg.solve(M, X.T @ (base * t * w))
            r = w - X @ beta
            t = biweight(r, c)
        return sel, beta, M, r, t

    R_bl = frame(evecs[:, 2], z)
    solves = 1 + o.max_iter
    sel, beta, M, r, t = solve(R_bl, None, solves)
    n = R_bl @ np.array([-beta[1], -beta[2], 1.0]) / math.sqrt(1 + beta[1] ** 2 + beta[2] ** 2)
    if n @ R_bl[:, 2] < math.cos(o.refine_angle_rad):
        x = R_bl[:, 0] - (R_bl[:, 0] @ n) * n
        R_bl = frame(x / np.linalg.norm(x), n)
        carried = np.zeros(len(D))
        carried[sel] = t
        solves = 2
        sel, beta, M, r, t = solve(R_bl, carried, solves)
        n = R_bl @ np.array([-beta[1], -beta[2], 1.0]) / math.sqrt(1 + beta[1] ** 2 + beta[2] ** 2)
    inl = t > 0
    ev = np.linalg.eigvalsh(M)
    return {
        "normal": n,
        "rmse_m": math.sqrt(np.mean(r[inl] ** 2)) * R,
        "n_inliers": int(inl.sum()),
        "n_points": len(r),
        "condition": ev[-1] / ev[0],
        "a0_m": beta[0] * R,
        "iterations": solves,
    }


@settings(deadline=None, max_examples=12, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    curvature=st.tuples(st.floats(-12.0, 12.0), st.floats(-12.0, 12.0)),
    tilt=st.floats(0.0, 1.2),
    quadric=st.booleans(),
    n=st.sampled_from([400, 3000]),
)
def test_the_kernel_fit_matches_a_plain_numpy_fit(
    seed: int, curvature: tuple[float, float], tilt: float, quadric: bool, n: int
) -> None:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.045, 0.045, (n, 2)) + rng.uniform(-0.015, 0.015, 2)  # off-centre: most refine
    h = 0.5 * (curvature[0] * xy[:, 0] ** 2 + curvature[1] * xy[:, 1] ** 2) + 3e-4 * rng.standard_normal(n)
    out = rng.random(n) < 0.05
    h[out] += rng.uniform(-0.02, 0.02, int(out.sum()))
    axis = np.array([math.cos(seed), math.sin(seed), 0.0])
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rot = np.eye(3) + math.sin(tilt) * K + (1 - math.cos(tilt)) * K @ K
    P = TIP + np.column_stack([xy, h]) @ Rot.T
    view = Rot[:, 2]
    ref = numpy_fit(P, TIP, view, quadric)
    fit = fit_surface(P, TIP, "quadric" if quadric else "plane", view, max_rmse_m=0.05)
    assert math.atan2(np.linalg.norm(np.cross(fit.normal, ref["normal"])), fit.normal @ ref["normal"]) < 1e-9
    assert fit.rmse_m == pytest.approx(ref["rmse_m"], rel=1e-9)
    assert fit.condition == pytest.approx(ref["condition"], rel=1e-8)
    assert (fit.n_inliers, fit.n_points, fit.iterations) == (
        ref["n_inliers"],
        ref["n_points"],
        ref["iterations"],
    )
    assert fit.coeffs[0] == pytest.approx(ref["a0_m"], rel=1e-9, abs=1e-15)


# --------------------------------------------------------------------------------------------------
# refusals: the kernel's status and the error the fit raises for it


def plane(n: int = 2000, seed: int = 0, outliers: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.04, 0.04, (n, 2))
    h = 2e-4 * rng.standard_normal(n)
    out = rng.random(n) < outliers
    h[out] += rng.uniform(-0.02, 0.02, int(out.sum()))
    return TIP + np.column_stack([xy, h])


UP = np.array([0.0, 0.0, 1.0])


def cross_on_axes() -> np.ndarray:
    """Points on the x and y axes through the tip: the uv column of the quadric is exactly zero."""
    s = np.linspace(-0.03, 0.03, 61)
    s = s[s != 0]
    return TIP + np.vstack([np.column_stack([s, 0 * s, 0 * s]), np.column_stack([0 * s, s, 0 * s])])


def one_sided_bowl() -> np.ndarray:
    """A bowl z = 5 (x² + y²) seen only at x > 5 mm: its principal-axes normal leans toward −x, the
    fitted normal at the tip is +z."""
    rng = np.random.default_rng(3)
    xy = np.column_stack([rng.uniform(0.005, 0.035, 3000), rng.uniform(-0.03, 0.03, 3000)])
    return TIP + np.column_stack([xy, 5.0 * (xy**2).sum(axis=1)])


def toward_minus_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([-math.sin(a), 0.0, math.cos(a)])


def forearm_from_one_side() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    surface, where = syn.named_surface("forearm")
    scene = syn.Scene(surface, syn.probe_on_surface(surface, where["x_s"], 0.0, -0.5, where["yaw_rad"]))
    P = syn.sample_patch(scene, 8000, np.random.default_rng(3), syn.SensorModel(outlier_fraction=0.05))
    return P, scene.tip_b, -scene.T_b_p[:3, 2]


def nan_point() -> np.ndarray:
    P = plane()
    P[8, 1] = np.nan  # a point the fit's stride of 2 reads
    return P


@pytest.mark.parametrize(
    ("make", "view", "options", "status", "error", "match"),
    [
        (nan_point, UP, {}, kernels.NON_FINITE, NonFiniteInput, r"1 of the 1000 points read \(of 2000\)"),
        (lambda: plane() + 1e4, UP, {}, kernels.TOO_LARGE, NonFiniteInput, "exceeds max_abs_m"),
        (lambda: plane() + 0.2, UP, {}, kernels.FEW_NEAR_TIP, TooFewPoints, "0 points lie within"),
        (
            lambda: TIP + np.linspace(-0.04, 0.04, 400)[:, None] * [1.0, 0.3, 0.0],
            UP,
            {},
            kernels.ON_A_LINE,
            DegenerateGeometry,
            "line",
        ),
        (plane, [1.0, 0.0, 0.0], {}, kernels.PATCH_EDGE_ON, DegenerateGeometry, "the patch is seen edge-on"),
        (plane, UP, {"patch_radius_m": 1e-4}, kernels.FEW_IN_PATCH, TooFewPoints, "tangent plane"),
        (cross_on_axes, UP, {}, kernels.SINGULAR, DegenerateGeometry, "singular normal equations"),
        (plane, UP, {"max_condition": 2.0}, kernels.ILL_CONDITIONED, DegenerateGeometry, "condition number"),
        (plane, UP, {"min_points": 1000, "max_points": 2000}, kernels.FEW_INLIERS, TooFewPoints, "inliers"),
        (
            plane,
            UP,
            {"min_inlier_fraction": 1.0},
            kernels.LOW_INLIER_FRACTION,
            DegenerateGeometry,
            "fewer than",
        ),
        (plane, UP, {"max_rmse_m": 1e-5}, kernels.HIGH_RMSE, DegenerateGeometry, "inlier rmse"),
        (
            one_sided_bowl,
            toward_minus_x(40.0),
            {"max_view_angle_rad": math.radians(35.0)},
            kernels.FIT_EDGE_ON,
            DegenerateGeometry,
            "the fitted surface is seen edge-on",
        ),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_each_refusal_has_its_status_and_error(
    make, view: object, options: dict, status: int, error: type, match: str
) -> None:
    P = make()
    if status == kernels.FEW_INLIERS:  # every patch point must count for min_points, not every inlier
        options = {**options, "min_points": fit_surface(P, TIP, "quadric", view, max_points=2000).n_points}
    got, _ = run_kernel(P, np.asarray(view, np.float64) / np.linalg.norm(view), **options)
    assert got == status
    with pytest.raises(error, match=match):
        fit_surface(P, TIP, "quadric", view, **options)


def test_a_tip_beyond_a_one_sided_limb_is_refused_as_an_extrapolation() -> None:
    P, tip, view = forearm_from_one_side()
    D = np.array(P[:: -(-len(P) // 1024)].T, dtype=np.float64, order="C")
    status, out = kernels.fit_height_field(
        D, tip.copy(), view.copy(), np.zeros(0, np.int64), True, False, opt_vector()
    )
    assert status == kernels.EXTRAPOLATION
    assert out[kernels.OUT_VALUE] > 2.5 and out[kernels.OUT_VALUE2] > 0.3  # Mahalanobis distance, turn (rad)
    with pytest.raises(DegenerateGeometry, match="extrapolation"):
        fit_surface(P, tip, "quadric", view)


def test_one_compiled_version_serves_every_call() -> None:
    fit_surface(plane(), TIP, "quadric", UP)
    fit_surface(plane().astype(np.float32), TIP, "plane", UP, groups=np.zeros(2000, np.uint8))
    assert len(kernels.fit_height_field.signatures) == 1
    with pytest.raises(TypeError):  # a wrongly typed argument is refused, not compiled anew
        kernels.fit_height_field(
            np.zeros((3, 40), np.float32), TIP, UP, np.zeros(0, np.int64), True, False, opt_vector()
        )


def test_the_caller_s_points_are_read_in_place_and_never_written() -> None:
    P = plane()
    before = P.copy()
    fit = fit_surface(P, TIP, "quadric", UP)
    assert np.array_equal(P, before)
    P.setflags(write=False)  # a read-only cloud is copied for the kernel, with the same result
    again = fit_surface(P, TIP, "quadric", UP)
    assert np.array_equal(again.normal, fit.normal) and again.n_inliers == fit.n_inliers
