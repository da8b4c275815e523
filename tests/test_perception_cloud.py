"""Masking, deprojection and fusion (eq. 2)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from backend.perception import InvalidInput, MaskConfig, NonFiniteInput, deproject, fuse, mask_frame
from backend.perception import synthetic as syn
from backend.perception.deprojection import select_pixels
from bus.calibration import Calibration, load_calibration

SCALE = 1e-4


def solid(
    rgb: tuple[int, int, int], depth_m: float, shape: tuple[int, int] = (8, 10)
) -> tuple[np.ndarray, np.ndarray]:
    depth = np.full(shape, round(depth_m / SCALE), np.uint16)
    color = np.empty((*shape, 3), np.uint8)
    color[:] = rgb
    return depth, color


SKIN_TONES = {"light": (241, 194, 167), "warm": (214, 160, 128), "tan": (198, 134, 66), "dark": (141, 85, 36),
              "shaded": (120, 90, 72)}  # fmt: skip
NOT_SKIN = {"twin background": (56, 66, 84), "housing white": (235, 236, 238), "housing grey": (190, 192, 196),
            "black": (10, 10, 10), "blue drape": (40, 90, 160), "green": (60, 160, 70)}  # fmt: skip


@pytest.mark.parametrize("name", list(SKIN_TONES))
def test_skin_tones_are_kept(name: str) -> None:
    depth, color = solid(SKIN_TONES[name], 0.15)
    assert mask_frame(depth, color, SCALE, MaskConfig()).all()


@pytest.mark.parametrize("name", list(NOT_SKIN))
def test_background_and_housing_colours_are_dropped(name: str) -> None:
    depth, color = solid(NOT_SKIN[name], 0.15)
    assert not mask_frame(depth, color, SCALE, MaskConfig()).any()


@pytest.mark.parametrize(
    ("z_m", "kept"), [(0.0, False), (0.069, False), (0.07, True), (0.3, True), (0.5, True), (0.51, False)]
)
def test_depth_truncation(z_m: float, kept: bool) -> None:
    depth, color = solid(SKIN_TONES["warm"], z_m)
    assert mask_frame(depth, color, SCALE, MaskConfig()).all() == kept
    assert mask_frame(depth, color, SCALE, MaskConfig(use_color=False)).all() == kept


def test_depth_only_mask_keeps_any_colour() -> None:
    depth, color = solid(NOT_SKIN["housing white"], 0.15)
    assert mask_frame(depth, color, SCALE, MaskConfig(use_color=False)).all()


def test_hue_window_wraps_through_red() -> None:
    cfg = MaskConfig(hue_min_deg=300.0, hue_max_deg=30.0, sat_min=0.3, sat_max=1.0, val_min=0.2)
    for hue, kept in ((350.0, True), (10.0, True), (60.0, False), (200.0, False)):
        rgb = cv2.cvtColor(np.array([[[hue / 2, 200, 200]]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
        depth, color = solid(tuple(int(c) for c in rgb), 0.2)
        assert mask_frame(depth, color, SCALE, cfg).all() == kept, hue


def test_mask_on_a_rendered_frame_keeps_skin_and_drops_housing_and_background() -> None:
    surface, where = syn.named_surface("abdomen")
    scene = syn.Scene(surface, syn.probe_on_surface(surface, **where))
    view = syn.render_view(scene, "left", 212, 120)
    frame = syn.sensor_frame(
        view, np.random.default_rng(0), syn.SensorModel(hole_fraction=0.0, flying_fraction=0.0)
    )
    mask = mask_frame(frame.depth, frame.color, frame.depth_scale_m, MaskConfig())
    skin, housing, background = (view.material == m for m in (syn.SKIN, syn.HOUSING, syn.BACKGROUND))
    in_range = (view.depth_m >= 0.07) & (view.depth_m <= 0.5)
    assert housing.sum() > 500 and background.sum() > 500 and skin.sum() > 5000
    assert mask[skin & in_range].mean() > 0.99
    assert not mask[housing].any()
    assert not mask[background].any()


def test_strided_mask_is_the_block_expansion_of_its_top_left_pixels() -> None:
    rng = np.random.default_rng(1)
    depth = rng.integers(0, 6000, (37, 53)).astype(np.uint16)
    color = rng.integers(0, 256, (37, 53, 3)).astype(np.uint8)
    full = mask_frame(depth, color, SCALE, MaskConfig())
    for s in (2, 3, 4):
        m = mask_frame(depth, color, SCALE, MaskConfig(), stride=s)
        v, u = np.mgrid[0:37, 0:53]
        assert m.shape == (37, 53) and m.dtype == np.bool_
        assert np.array_equal(m, full[(v // s) * s, (u // s) * s])
    assert 0.05 < full.mean() < 0.95  # the random image has both kinds of pixel


def test_mask_refuses_bad_input() -> None:
    depth, color = solid(SKIN_TONES["warm"], 0.2)
    with pytest.raises(InvalidInput):
        mask_frame(depth.astype(np.float32), color, SCALE, MaskConfig())
    with pytest.raises(InvalidInput):
        mask_frame(depth, color[:, :-1], SCALE, MaskConfig())
    with pytest.raises(InvalidInput):
        mask_frame(depth, color, 0.0, MaskConfig())
    with pytest.raises(InvalidInput):
        mask_frame(depth, color, SCALE, MaskConfig(), stride=0)
    with pytest.raises(InvalidInput, match="z_min_m"):
        MaskConfig(z_min_m=0.6)
    with pytest.raises(InvalidInput, match="sat_min"):
        MaskConfig(sat_min=0.9, sat_max=0.5)


# --------------------------------------------------------------------------------------------------
# deprojection

K = np.array([[400.0, 0.0, 320.0], [0.0, 410.0, 240.0], [0.0, 0.0, 1.0]])


def test_deprojection_matches_a_hand_computed_pixel() -> None:
    depth = np.zeros((480, 640), np.uint16)
    depth[100, 500] = 2500  # 0.25 m at row 100, column 500
    P = deproject(depth, K, SCALE)
    assert P.shape == (1, 3)
    # x = (500 − 320) · 0.25 / 400 = 0.1125; y = (100 − 240) · 0.25 / 410 = −0.0853659
    assert P[0] == pytest.approx([0.1125, -0.25 * 140 / 410, 0.25], abs=1e-7)


def test_deprojection_uses_the_mask_stride_and_budget() -> None:
    rng = np.random.default_rng(2)
    depth = rng.integers(0, 3000, (60, 80)).astype(np.uint16)
    depth[rng.random((60, 80)) < 0.3] = 0
    mask = rng.random((60, 80)) < 0.6
    rows, cols = select_pixels(depth, mask, stride=3)
    want = [(v, u) for v in range(0, 60, 3) for u in range(0, 80, 3) if depth[v, u] > 0 and mask[v, u]]
    assert list(zip(rows.tolist(), cols.tolist())) == want
    P = deproject(depth, K, SCALE, mask, stride=3, max_points=100)
    assert 50 <= len(P) <= 100
    step = -(-len(want) // 100)
    expected = [want[i] for i in range(0, len(want), step)]
    z = np.array([depth[v, u] * SCALE for v, u in expected])
    assert np.allclose(P[:, 2], z, atol=1e-7)
    assert np.array_equal(deproject(depth, K, SCALE).shape, (int((depth > 0).sum()), 3))


def test_deprojected_clean_render_lies_on_the_surface() -> None:
    surface, where = syn.named_surface("forearm")
    scene = syn.Scene(surface, syn.probe_on_surface(surface, **where))
    view = syn.render_view(scene, "right", 212, 120)
    depth = np.rint(view.depth_m / SCALE).astype(np.uint16)
    skin = view.material == syn.SKIN
    P_c = deproject(depth, view.K, SCALE, skin).astype(np.float64)
    T = scene.T_b_c("right")
    P_b = P_c @ T[:3, :3].T + T[:3, 3]
    assert np.abs(surface.distance(P_b)).max() < 1e-4  # the quantisation step is 0.1 mm


def test_deprojection_refuses_bad_intrinsics() -> None:
    depth = np.ones((4, 4), np.uint16)
    with pytest.raises(InvalidInput):
        deproject(depth, np.eye(2), SCALE)
    with pytest.raises(InvalidInput):
        deproject(depth, np.zeros((3, 3)), SCALE)
    with pytest.raises(InvalidInput):
        deproject(depth, K, SCALE, np.ones((3, 4), bool))


# --------------------------------------------------------------------------------------------------
# fusion


def _T(R: np.ndarray, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _Rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_fusion_by_hand() -> None:
    # left camera 0.1 m behind the tip, axes aligned; right camera 0.2 m along x of the left one and
    # turned 180° about its z; the probe 0.5 m along x of the base and turned 90° about z
    cal = Calibration(
        T_f_p=np.eye(4),
        T_p_cl=_T(np.eye(3), (0.0, 0.0, -0.1)),
        T_cl_cr=_T(_Rz(math.pi), (0.2, 0.0, 0.0)),
        flange_link="fr3_link8",
    )
    T_b_p = _T(_Rz(math.pi / 2), (0.5, 0.0, 0.0))
    cl = np.array([[0.01, 0.0, 0.1]])  # on the probe axis plane, 0.1 m in front of the left camera
    cr = np.array([[0.01, 0.0, 0.1]])
    P = fuse(cl, cr, T_b_p, cal)
    # left: {p} (0.01, 0, 0) → {b} (0.5, 0.01, 0); right: {cl} (0.19, 0, 0.1) → {p} (0.19, 0, 0) → {b} (0.5, 0.19, 0)
    assert P == pytest.approx(np.array([[0.5, 0.01, 0.0], [0.5, 0.19, 0.0]]), abs=1e-12)


def test_fusion_matches_eq2_with_the_default_calibration() -> None:
    cal = load_calibration()
    rng = np.random.default_rng(3)
    a = rng.normal(size=3)
    T_b_p = _T(
        syn.axis_rotation("x", a[0]) @ syn.axis_rotation("y", a[1]) @ syn.axis_rotation("z", a[2]),
        (0.4, 0.1, 0.3),
    )
    cl = rng.uniform(-0.1, 0.1, (50, 3)) + np.array([0.0, 0.0, 0.2])
    cr = rng.uniform(-0.1, 0.1, (40, 3)) + np.array([0.0, 0.0, 0.2])
    hom = lambda P: np.vstack([P.T, np.ones(len(P))])  # noqa: E731
    # eq. 2: P_b = T_b_p · T_p_cl · (P_cl ∪ T_cl_cr · P_cr)
    union = np.hstack([hom(cl), cal.T_cl_cr @ hom(cr)])
    want = (T_b_p @ cal.T_p_cl @ union)[:3].T
    got = fuse(cl, cr, T_b_p, cal)
    assert got.shape == (90, 3) and got.dtype == np.float64
    assert np.allclose(got, want, atol=1e-12)
    got32 = fuse(cl.astype(np.float32), cr.astype(np.float32), T_b_p, cal)
    assert got32.dtype == np.float32 and np.allclose(got32, want, atol=1e-6)
    only_left = fuse(cl, np.zeros((0, 3)), T_b_p, cal)
    assert np.allclose(only_left, want[:50], atol=1e-12)


def test_fusion_refuses_a_bad_pose() -> None:
    cal = load_calibration()
    P = np.zeros((3, 3))
    with pytest.raises(InvalidInput, match="rigid"):
        fuse(P, P, np.diag([2.0, 1.0, 1.0, 1.0]), cal)
    with pytest.raises(NonFiniteInput):
        fuse(P, P, np.full((4, 4), np.nan), cal)
    with pytest.raises(InvalidInput):
        fuse(P, P, np.eye(3), cal)
    with pytest.raises(InvalidInput):
        fuse(np.zeros((3, 2)), P, np.eye(4), cal)
