"""Surface fit: ground-truth patches, rotation equivariance, robustness and refusals of hostile input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.perception import (
    DegenerateGeometry,
    InvalidInput,
    NonFiniteInput,
    PerceptionError,
    SurfaceFit,
    TooFewPoints,
    fit_surface,
)
from backend.perception import synthetic as syn

MODELS = ("quadric", "plane", "nearest")
TIP = np.array([0.45, -0.05, 0.12])  # somewhere in front of the robot, metres in {b}


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(np.dot(a, b))))))


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def plane_patch(
    normal: np.ndarray,
    rng: np.random.Generator,
    n: int = 3000,
    noise_m: float = 2e-4,
    outliers: float = 0.05,
    hole_m: float = 0.012,
) -> np.ndarray:
    """Points of the plane through TIP with ``normal``: a disc of 5 cm with the probe's hole, Gaussian
    noise along the normal and a fraction of outliers up to ±2 cm off the plane."""
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    r = np.sqrt(rng.uniform(hole_m**2, 0.05**2, n))
    a = rng.uniform(0, 2 * math.pi, n)
    h = rng.standard_normal(n) * noise_m
    out = rng.random(n) < outliers
    h[out] = rng.uniform(-0.02, 0.02, int(out.sum()))
    return TIP + (r * np.cos(a))[:, None] * e1 + (r * np.sin(a))[:, None] * e2 + h[:, None] * normal


@pytest.mark.parametrize("tilt_deg", [0, 15, 30, 45, 60, 75])
@pytest.mark.parametrize("model", ["quadric", "plane"])
def test_tilted_planes_up_to_75_degrees(tilt_deg: float, model: str) -> None:
    rng = np.random.default_rng(tilt_deg)
    normal = rotation([1.0, 0.4, 0.0], math.radians(tilt_deg)) @ np.array([0.0, 0.0, 1.0])
    P = plane_patch(normal, rng)
    fit = fit_surface(P, TIP, model)  # view_dir None: +z of {b}
    assert angle_deg(fit.normal, normal) < 0.15
    assert abs(np.linalg.norm(fit.normal) - 1.0) < 1e-12
    assert np.linalg.norm(fit.tip_on_surface_b - TIP) < 2e-4
    assert fit.rmse_m < 4e-4  # noise 0.2 mm; the outliers are not inliers
    assert 0.85 * fit.n_points < fit.n_inliers < 0.99 * fit.n_points


def _scene(
    surface: syn.Surface, x_s: float = 0.0, y_s: float = 0.0, tilt: float = 0.0, yaw: float = 0.0
) -> syn.Scene:
    return syn.Scene(surface, syn.probe_on_surface(surface, x_s, y_s, tilt_rad=tilt, yaw_rad=yaw))


BASE = syn.pose(rotation([0.3, 1.0, 0.2], 0.5), (0.5, 0.1, 0.05))
# surface, probe placement, normal error limit (deg), limit on the fitted surface point under the tip (m):
# a quadric cannot follow a 3.5 cm circle over the whole patch, so its height at the tip is off by ~1 mm
CURVED = {
    "sphere r=6 cm": (syn.sphere_surface(0.06, BASE), {"x_s": 0.01, "y_s": -0.01}, 0.6, 5e-4),
    "cylinder r=3.5 cm": (syn.cylinder_surface(0.035, BASE), {"x_s": 0.006, "yaw": math.pi / 2}, 1.0, 1.5e-3),
    "saddle 1/ρ=10 m⁻¹": (syn.saddle_surface(0.1, BASE), {"x_s": 0.01, "y_s": 0.005}, 0.6, 5e-4),
    "abdomen ellipsoid": (
        syn.ellipsoid_surface((0.16, 0.25, 0.12), BASE),
        {"x_s": 0.06, "y_s": 0.04},
        0.5,
        5e-4,
    ),
}


@pytest.mark.parametrize("name", list(CURVED))
@pytest.mark.parametrize("tilt_deg", [-25, 0, 25])
def test_curved_patches_as_the_cameras_see_them(name: str, tilt_deg: float) -> None:
    surface, where, limit_deg, limit_m = CURVED[name]
    scene = _scene(surface, tilt=math.radians(tilt_deg), **where)
    P = syn.sample_patch(scene, 6000, np.random.default_rng(7), syn.SensorModel(outlier_fraction=0.05))
    try:
        fit = fit_surface(P, scene.tip_b, "quadric", -scene.T_b_p[:3, 2])
    except DegenerateGeometry as exc:
        # tilted across the 3.5 cm cylinder one camera sees little of its side: refusing to extrapolate
        # the normal is the documented answer there, and only there
        assert name.startswith("cylinder") and tilt_deg != 0 and "extrapolation" in str(exc)
        return
    assert angle_deg(fit.normal, scene.true_normal_b) < limit_deg
    assert np.linalg.norm(fit.tip_on_surface_b - scene.tip_b) < limit_m
    assert fit.model == "quadric" and fit.n_inliers >= 0.8 * fit.n_points


def test_quadric_beats_plane_on_a_cylinder_and_recovers_its_curvature() -> None:
    surface, where, _, _ = CURVED["cylinder r=3.5 cm"]
    scene = _scene(surface, **where)
    P = syn.sample_patch(scene, 6000, np.random.default_rng(3), syn.SensorModel())
    view = -scene.T_b_p[:3, 2]
    quad = fit_surface(P, scene.tip_b, "quadric", view)
    plane = fit_surface(P, scene.tip_b, "plane", view, max_rmse_m=0.02)
    assert quad.rmse_m < 0.25 * plane.rmse_m
    # mean curvature of a cylinder: trace of the height Hessian = 2 (a3 + a5) = −1/r
    assert -2 * (quad.coeffs[3] + quad.coeffs[5]) == pytest.approx(1 / 0.035, rel=0.25)


def test_sphere_curvature_and_residuals() -> None:
    surface = syn.sphere_surface(0.08, BASE)
    scene = _scene(surface)
    P = syn.sample_patch(scene, 4000, np.random.default_rng(5), syn.SensorModel())
    fit = fit_surface(P, scene.tip_b, "quadric", -scene.T_b_p[:3, 2], robust=False)
    assert fit.coeffs[3] == pytest.approx(-1 / (2 * 0.08), rel=0.15)
    assert fit.coeffs[5] == pytest.approx(-1 / (2 * 0.08), rel=0.15)
    assert abs(fit.coeffs[4]) < 0.1 / 0.08
    res = fit.residuals(P)
    assert res.shape == (len(P),)
    assert np.sqrt(np.mean(res**2)) < 5e-4


def test_robust_fit_ignores_a_housing_cluster_that_bends_plain_least_squares() -> None:
    rng = np.random.default_rng(11)
    normal = np.array([0.0, 0.0, 1.0])
    P = plane_patch(normal, rng, outliers=0.0)
    # a clump of probe-housing points 6–12 mm above the skin on one side of the tip (8 % of the cloud;
    # from about 15 % on, a one-sided clump this close is indistinguishable from a bump in the surface)
    m = int(0.08 * len(P))
    clump = TIP + np.column_stack(
        [rng.uniform(0.012, 0.03, m), rng.uniform(-0.01, 0.01, m), rng.uniform(0.006, 0.012, m)]
    )
    Q = np.vstack([P, clump])
    robust = fit_surface(Q, TIP, "quadric", normal)
    plain = fit_surface(Q, TIP, "quadric", normal, robust=False, max_rmse_m=0.05)
    assert angle_deg(robust.normal, normal) < 0.2
    assert angle_deg(plain.normal, normal) > 3.0
    assert robust.n_inliers < robust.n_points  # the clump is not counted as inliers


def test_normal_points_to_the_view_side() -> None:
    rng = np.random.default_rng(2)
    normal = rotation([0.0, 1.0, 0.0], 0.3) @ np.array([0.0, 0.0, 1.0])
    P = plane_patch(normal, rng, outliers=0.0)
    for model in MODELS:
        up = fit_surface(P, TIP, model, normal + np.array([0.2, 0.0, 0.0]), max_rmse_m=0.02)
        down = fit_surface(P, TIP, model, -normal, max_rmse_m=0.02)
        assert up.normal @ normal > 0.9
        assert down.normal @ normal < -0.9


def test_nearest_baseline_uses_the_k_points_nearest_the_tip() -> None:
    rng = np.random.default_rng(4)
    P = plane_patch(np.array([0.0, 0.0, 1.0]), rng, noise_m=0.0, outliers=0.0, hole_m=0.0)
    fit = fit_surface(P, TIP, "nearest", k_nearest=12)
    assert fit.n_points == fit.n_inliers == 12
    assert angle_deg(fit.normal, [0.0, 0.0, 1.0]) < 1e-6
    d = np.sort(np.linalg.norm(P - TIP, axis=1))
    assert fit.patch_radius_m == pytest.approx(d[11])


# --------------------------------------------------------------------------------------------------
# rotation equivariance


_CYL = syn.cylinder_surface(0.04, syn.pose(np.eye(3), (0.5, 0.0, 0.1)))
_CYL_SCENE = _scene(_CYL, x_s=0.01, yaw=math.pi / 2, tilt=0.3)
_CYL_POINTS = syn.sample_patch(
    _CYL_SCENE, 3000, np.random.default_rng(0), syn.SensorModel(outlier_fraction=0.05)
)


@settings(deadline=None, max_examples=25, derandomize=True)
@given(
    q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: sum(x * x for x in v) > 1e-3),
    shift=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    model=st.sampled_from(MODELS),
)
def test_rotating_the_input_rotates_the_fit(q: list[float], shift: list[float], model: str) -> None:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    t = np.asarray(shift)
    tip, view = _CYL_SCENE.tip_b, -_CYL_SCENE.T_b_p[:3, 2]
    a = fit_surface(_CYL_POINTS, tip, model, view, max_rmse_m=0.02)
    b = fit_surface(_CYL_POINTS @ R.T + t, R @ tip + t, model, R @ view, max_rmse_m=0.02)
    assert np.linalg.norm(b.normal - R @ a.normal) < 1e-9
    assert np.linalg.norm(b.tip_on_surface_b - (R @ a.tip_on_surface_b + t)) < 1e-9
    assert b.rmse_m == pytest.approx(a.rmse_m, rel=1e-6, abs=1e-12)
    assert b.n_inliers == a.n_inliers and b.n_points == a.n_points
    # the fitted surface itself moves with the data: the rotated points sit on it as before
    assert np.allclose(b.residuals(_CYL_POINTS[:200] @ R.T + t), a.residuals(_CYL_POINTS[:200]), atol=1e-9)


# --------------------------------------------------------------------------------------------------
# degenerate and hostile input


GOOD = plane_patch(np.array([0.0, 0.0, 1.0]), np.random.default_rng(9), n=500)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize(
    ("points", "tip", "error"),
    [
        (np.zeros((0, 3)), TIP, TooFewPoints),
        ([], TIP, TooFewPoints),
        (GOOD[:3], TIP, TooFewPoints),
        (np.full((500, 3), np.nan), TIP, NonFiniteInput),
        (np.where(np.arange(500)[:, None] == 77, np.inf, GOOD), TIP, NonFiniteInput),
        (np.where(np.arange(500)[:, None] == 5, -np.inf, GOOD), TIP, NonFiniteInput),
        (GOOD * 1e12, TIP * 1e12, NonFiniteInput),
        (GOOD + 1e200, TIP, NonFiniteInput),
        (np.full((500, 3), 1e308), TIP, NonFiniteInput),
        (GOOD, [np.nan, 0.0, 0.0], NonFiniteInput),
        (GOOD, [1e9, 0.0, 0.0], NonFiniteInput),
        (GOOD[:, :2], TIP, InvalidInput),
        (GOOD.ravel(), TIP, InvalidInput),
        (GOOD, TIP[:2], InvalidInput),
        (GOOD, "tip", InvalidInput),
        ([["a", "b", "c"]] * 40, TIP, InvalidInput),
    ],
    ids=[
        "empty",
        "empty-list",
        "3-points",
        "all-nan",
        "one-inf",
        "one-minus-inf",
        "huge",
        "huge-offset",
        "overflowing",
        "nan-tip",
        "huge-tip",
        "2-columns",
        "flat-array",
        "2d-tip",
        "string-tip",
        "strings",
    ],
)
def test_hostile_input_raises_the_documented_error(
    model: str, points: object, tip: object, error: type
) -> None:
    with pytest.raises(error) as info:
        fit_surface(points, tip, model)
    assert str(info.value)  # every refusal says why


def test_collinear_points_are_degenerate() -> None:
    s = np.linspace(-0.04, 0.04, 400)
    line = TIP + s[:, None] * np.array([1.0, 0.3, 0.0])
    for model in MODELS:
        with pytest.raises(DegenerateGeometry, match=r"line|collinear"):
            fit_surface(line, TIP, model)


def test_points_far_from_the_tip_are_too_few() -> None:
    with pytest.raises(TooFewPoints, match="patch_radius_m"):
        fit_surface(GOOD + np.array([0.0, 0.0, 0.2]), TIP, "quadric")


def test_a_random_blob_is_not_a_surface() -> None:
    blob = TIP + np.random.default_rng(1).normal(0.0, 0.01, (2000, 3))
    with pytest.raises(DegenerateGeometry):
        fit_surface(blob, TIP, "quadric")


def test_a_surface_seen_edge_on_is_refused() -> None:
    with pytest.raises(DegenerateGeometry, match="edge-on"):
        fit_surface(GOOD, TIP, "quadric", [1.0, 0.0, 0.0])


def test_two_tight_clusters_are_degenerate() -> None:
    rng = np.random.default_rng(6)
    a = TIP + np.array([0.02, 0.0, 0.0]) + rng.normal(0, 1e-4, (300, 3))
    b = TIP + np.array([-0.02, 0.0, 0.0]) + rng.normal(0, 1e-4, (300, 3))
    with pytest.raises(DegenerateGeometry):
        fit_surface(np.vstack([a, b]), TIP, "quadric")


def test_bad_model_and_options_are_refused_with_the_valid_choices() -> None:
    with pytest.raises(InvalidInput, match="quadric"):
        fit_surface(GOOD, TIP, "cubic")
    with pytest.raises(InvalidInput, match="patch_radius_m"):
        fit_surface(GOOD, TIP, patch_radius=0.03)
    with pytest.raises(InvalidInput, match="patch_radius_m"):
        fit_surface(GOOD, TIP, patch_radius_m=-1.0)
    with pytest.raises(InvalidInput, match="max_iter"):
        fit_surface(GOOD, TIP, max_iter=1.5)
    with pytest.raises(InvalidInput, match="view_dir"):
        fit_surface(GOOD, TIP, "quadric", [0.0, 0.0, 0.0])
    with pytest.raises(NonFiniteInput, match="view_dir"):
        fit_surface(GOOD, TIP, "quadric", [0.0, np.nan, 1.0])


@settings(deadline=None, max_examples=40, derandomize=True)
@given(
    n=st.integers(0, 60),
    values=st.lists(
        st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-0.05, 0.05)),
        min_size=180,
        max_size=180,
    ),
    model=st.sampled_from(MODELS),
)
def test_arbitrary_input_never_crashes_and_never_returns_a_bad_normal(
    n: int, values: list[float], model: str
) -> None:
    P = TIP + np.asarray(values[: 3 * n]).reshape(n, 3)
    try:
        fit = fit_surface(P, TIP, model, min_points=6)
    except PerceptionError:
        return
    assert isinstance(fit, SurfaceFit)
    assert np.isfinite(fit.normal).all() and abs(np.linalg.norm(fit.normal) - 1.0) < 1e-9
    assert fit.normal[2] > math.cos(math.radians(85.0)) - 1e-12  # on the view side (+z), not edge-on


def test_a_curved_limb_seen_from_one_side_is_refused_not_extrapolated() -> None:
    # the probe tilted 29° across a 3.5 cm forearm: one camera sees almost nothing on its side, and the
    # quadric would carry the normal of the far flank over to the tip (≈ 17° wrong)
    surface, where = syn.named_surface("forearm")
    scene = _scene(surface, tilt=-0.5, **{"x_s": where["x_s"], "yaw": where["yaw_rad"]})
    P = syn.sample_patch(scene, 8000, np.random.default_rng(3), syn.SensorModel(outlier_fraction=0.05))
    with pytest.raises(DegenerateGeometry, match="extrapolation"):
        fit_surface(P, scene.tip_b, "quadric", -scene.T_b_p[:3, 2])
    # a gently curved abdomen seen from one side only is still measured
    surface, where = syn.named_surface("abdomen")
    scene = _scene(surface, where["x_s"], where["y_s"])
    P = syn.sample_patch(scene, 8000, np.random.default_rng(4), syn.SensorModel(outlier_fraction=0.05))
    one_side = P[((P - scene.tip_b) @ scene.T_b_p[:3, 1]) < 0]
    fit = fit_surface(one_side, scene.tip_b, "quadric", -scene.T_b_p[:3, 2])
    assert angle_deg(fit.normal, scene.true_normal_b) < 0.5


def test_checked_options_are_reused_but_never_confused() -> None:
    from backend.perception.fitting import fit_options

    assert fit_options() is fit_options()
    assert fit_options(kernel=True, max_iter=3) is fit_options(max_iter=3, kernel=True)
    with pytest.raises(InvalidInput, match="kernel"):
        fit_options(kernel=1)  # equal to True and hashed alike, still not a bool
    with pytest.raises(InvalidInput, match="max_iter"):
        fit_options(max_iter=3.0)
    with pytest.raises(InvalidInput, match="patch_radius_m"):
        fit_options(patch_radius_m=[0.03])
