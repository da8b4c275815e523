"""Surface fit with per-source height offsets: two cameras whose calibrations disagree see two sheets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.perception import InvalidInput, fit_surface
from backend.perception import synthetic as syn
from backend.perception.fitting import MAX_GROUP

TIP = np.array([0.45, -0.05, 0.12])


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(np.dot(a, b))))))


def two_sheets(
    normal: np.ndarray, offset_m: float, rng: np.random.Generator, n: int = 4000, curvature: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """A disc of 4 cm radius around TIP on the surface ``h = curvature/2 · (x² + y²)`` with ``normal`` at
    the tip, seen by two cameras: group 0 mostly at y < 0, group 1 mostly at y > 0 (a 1 cm overlap),
    group 1 lifted by ``offset_m`` along the normal; 0.1 mm noise and 3 % outliers."""
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    r = np.sqrt(rng.uniform(0.008**2, 0.04**2, n))
    a = rng.uniform(0, 2 * math.pi, n)
    x, y = r * np.cos(a), r * np.sin(a)
    groups = (y + rng.uniform(-0.005, 0.005, n) > 0).astype(np.int64)
    h = 0.5 * curvature * (x * x + y * y) + rng.standard_normal(n) * 1e-4 + offset_m * groups
    out = rng.random(n) < 0.03
    h[out] += rng.uniform(-0.01, 0.01, int(out.sum()))
    P = TIP + x[:, None] * e1 + y[:, None] * e2 + h[:, None] * normal
    return P, groups


NORMAL = np.array([0.0, math.sin(0.4), math.cos(0.4)])


@pytest.mark.parametrize("model", ["quadric", "plane"])
@pytest.mark.parametrize("offset_m", [5e-4, -1e-3])
def test_two_offset_sheets_give_the_true_normal_only_with_groups(model: str, offset_m: float) -> None:
    P, g = two_sheets(NORMAL, offset_m, np.random.default_rng(1))
    one = fit_surface(P, TIP, model)
    two = fit_surface(P, TIP, model, groups=g)
    assert angle_deg(one.normal, NORMAL) > 0.4  # one sheet through both is tilted by ≈ offset / baseline
    assert angle_deg(two.normal, NORMAL) < 0.05
    assert set(two.group_offsets_m) == {0, 1}
    assert two.group_offsets_m[1] - two.group_offsets_m[0] == pytest.approx(offset_m, abs=6e-5)
    # the reported surface is the weighted mean sheet: the tip lies between the two sheets
    lift = float((two.tip_on_surface_b - TIP) @ NORMAL)
    assert min(0.0, offset_m) < lift < max(0.0, offset_m)
    assert abs(lift - offset_m / 2) < 0.15 * abs(offset_m)  # the two groups are about equally weighted
    # measured from their own sheets, the inliers are noise
    res = np.abs(two.residuals(P, g))
    assert np.median(res) < 1.2e-4
    assert two.rmse_m < 0.8 * one.rmse_m


def test_offsets_on_a_curved_patch() -> None:
    P, g = two_sheets(NORMAL, 6e-4, np.random.default_rng(2), curvature=8.0)
    fit = fit_surface(P, TIP, "quadric", NORMAL, groups=g)
    assert angle_deg(fit.normal, NORMAL) < 0.1
    assert fit.group_offsets_m[1] - fit.group_offsets_m[0] == pytest.approx(6e-4, abs=6e-5)
    assert fit.coeffs[3] + fit.coeffs[5] == pytest.approx(8.0, rel=0.05)  # mean curvature kept


@pytest.mark.parametrize("model", ["quadric", "plane"])
def test_without_groups_or_with_one_group_the_fit_is_unchanged(model: str) -> None:
    P, _ = two_sheets(NORMAL, 5e-4, np.random.default_rng(3))
    a = fit_surface(P, TIP, model)
    b = fit_surface(P, TIP, model, groups=np.full(len(P), 7, np.uint8))
    assert a.group_offsets_m == {} and b.group_offsets_m == {7: 0.0}
    for name in ("normal", "coeffs", "T_b_l", "tip_on_surface_b"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.rmse_m, a.n_inliers, a.n_points, a.condition, a.iterations) == (
        b.rmse_m,
        b.n_inliers,
        b.n_points,
        b.condition,
        b.iterations,
    )


def test_a_group_too_small_for_its_own_offset_joins_the_reference() -> None:
    P, g = two_sheets(NORMAL, 0.0, np.random.default_rng(4))
    g = np.zeros_like(g)
    g[:3] = 1  # 3 stray points of a second camera, far off the sheet
    g[3:6] = 2  # and 3 more, coincident: with columns of their own these would barely be determined
    P[3:6] = P[3]
    P[:3] += 0.002 * NORMAL
    fit = fit_surface(P, TIP, "quadric", groups=g, max_points=len(P))
    assert angle_deg(fit.normal, NORMAL) < 0.05
    assert fit.condition < 1e3
    assert fit.group_offsets_m == {0: 0.0, 1: 0.0, 2: 0.0}
    # a group at 2 % of the patch (under the 5 % threshold) shares the reference's offset; at 20 % it
    # gets its own
    for share, own in ((0.02, False), (0.2, True)):
        rng = np.random.default_rng(5)
        P, _ = two_sheets(NORMAL, 0.0, rng)
        g = (rng.random(len(P)) < share).astype(np.int64)
        P = P + (4e-4 * g)[:, None] * NORMAL
        fit = fit_surface(P, TIP, "plane", groups=g)
        d = fit.group_offsets_m[1] - fit.group_offsets_m[0]
        assert (d == pytest.approx(4e-4, abs=6e-5)) if own else d == 0.0


def test_groups_are_thinned_with_the_points() -> None:
    P, g = two_sheets(NORMAL, 5e-4, np.random.default_rng(6), n=20000)
    fit = fit_surface(P, TIP, "quadric", groups=g, max_points=1000)  # every 20th point
    assert fit.n_points <= 1000
    assert angle_deg(fit.normal, NORMAL) < 0.1
    assert fit.group_offsets_m[1] - fit.group_offsets_m[0] == pytest.approx(5e-4, abs=6e-5)


_BODY = syn.sphere_surface(0.25, syn.pose(np.eye(3), (0.5, 0.0, 0.1)))  # gently curved: offsets apply
_SCENE = syn.Scene(_BODY, syn.probe_on_surface(_BODY, 0.03, 0.01, 0.3, 1.5))
_POINTS = syn.sample_patch(_SCENE, 3000, np.random.default_rng(0), syn.SensorModel(outlier_fraction=0.05))
_SIDE = ((_POINTS - _SCENE.tip_b) @ _SCENE.T_b_p[:3, 1] > 0).astype(np.int64)
_POINTS = _POINTS + (3e-4 * _SIDE)[:, None] * _SCENE.true_normal_b


@settings(deadline=None, max_examples=20, derandomize=True)
@given(
    q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: sum(x * x for x in v) > 1e-3),
    shift=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    model=st.sampled_from(["quadric", "plane"]),
)
def test_rotating_the_input_rotates_the_fit_with_groups(
    q: list[float], shift: list[float], model: str
) -> None:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
    t = np.asarray(shift)
    tip, view = _SCENE.tip_b, -_SCENE.T_b_p[:3, 2]
    a = fit_surface(_POINTS, tip, model, view, groups=_SIDE, max_rmse_m=0.02)
    b = fit_surface(_POINTS @ R.T + t, R @ tip + t, model, R @ view, groups=_SIDE, max_rmse_m=0.02)
    assert np.linalg.norm(b.normal - R @ a.normal) < 1e-9
    assert np.linalg.norm(b.tip_on_surface_b - (R @ a.tip_on_surface_b + t)) < 1e-9
    assert set(a.group_offsets_m) == set(b.group_offsets_m) == {0, 1}
    for label, offset in a.group_offsets_m.items():
        assert b.group_offsets_m[label] == pytest.approx(offset, abs=1e-12)
    assert b.n_inliers == a.n_inliers and b.n_points == a.n_points


P_GOOD, G_GOOD = two_sheets(NORMAL, 5e-4, np.random.default_rng(8), n=500)


@pytest.mark.parametrize(
    ("groups", "match"),
    [
        (G_GOOD[:-1], "shape"),
        (G_GOOD.reshape(-1, 1), "shape"),
        (np.where(np.arange(500) == 9, -1, G_GOOD), "0..255"),
        (np.where(np.arange(500) == 9, MAX_GROUP + 1, G_GOOD), "0..255"),
        (G_GOOD + 0.5, "integer"),
        (G_GOOD.astype(np.float64), "integer"),
        (np.where(np.arange(500) == 9, np.nan, G_GOOD), "NaN"),
        (G_GOOD.astype(bool), "integer"),
        (["a"] * 500, "integer"),
        ("left", "shape"),
    ],
    ids=["short", "2-d", "negative", "too-large", "halves", "floats", "nan", "bools", "strings", "string"],
)
def test_bad_groups_are_refused(groups: object, match: str) -> None:
    for model in ("quadric", "plane"):
        with pytest.raises(InvalidInput, match=match):
            fit_surface(P_GOOD, TIP, model, groups=groups)


def test_groups_with_the_nearest_baseline_are_refused() -> None:
    with pytest.raises(InvalidInput, match="nearest"):
        fit_surface(P_GOOD, TIP, "nearest", groups=G_GOOD)


def test_residuals_refuse_labels_the_fit_did_not_see() -> None:
    fit = fit_surface(P_GOOD, TIP, "quadric", groups=G_GOOD)
    with pytest.raises(InvalidInput, match="not among"):
        fit.residuals(P_GOOD[:5], np.array([0, 1, 2, 0, 1]))


def test_a_limb_too_curved_for_offsets_is_fitted_as_one_sheet() -> None:
    # a 3.5 cm forearm across the probe, each camera on its own flank and seeing more of one than the
    # other (the probe tilted): the quadric's misfit differs between the flanks, and offsets would
    # carry it into the slope
    r, rng = 0.035, np.random.default_rng(9)
    s = rng.uniform(-0.03, 0.02, 4000)  # arc length across the limb
    s = s[np.abs(s) > 0.011]  # the housing's shadow
    side = (s > 0).astype(np.int64)
    x = rng.uniform(-0.035, 0.035, len(s))
    height = r * (np.cos(s / r) - 1) + 1e-4 * rng.standard_normal(len(s))
    P = TIP + np.column_stack([x, r * np.sin(s / r), height])
    up = np.array([0.0, 0.0, 1.0])  # the true normal at the tip
    one = fit_surface(P, TIP, "quadric")
    fit = fit_surface(P, TIP, "quadric", groups=side)
    assert fit.group_offsets_m == {}
    assert np.array_equal(fit.normal, one.normal)
    assert angle_deg(fit.normal, up) < 0.3
    forced = fit_surface(P, TIP, "quadric", groups=side, max_offset_misfit_m=1.0)
    assert set(forced.group_offsets_m) == {0, 1}
    assert angle_deg(forced.normal, up) > angle_deg(fit.normal, up) + 1.0
