"""Simulated D405s: depth matches the analytic skin within the noise model, min-Z, holes, flying
pixels, colours that separate skin from table and housing, unknown mounting errors."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from bus.calibration import load_calibration
from drivers.twin import Twin, load_scenario
from drivers.twin.camera import D405_HFOV_DEG, D405_MODES, LABEL_HOUSING, LABEL_NONE, LABEL_SKIN, LABEL_TABLE
from drivers.twin.geometry import inv, rotation_angle

CLEAN = ["cameras.depth_noise_m=0.0", "cameras.hole_fraction=0.0", "cameras.flying_pixel_fraction=0.0"]


def _twin(scene: str, *extra: str, standoff: float = 0.005) -> Twin:
    tw = Twin(load_scenario(scene, [*extra, "seed=11"]))
    tw.place_probe(standoff_m=standoff)
    return tw


def _deproject_body(tw: Twin, cam_id: str, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame points (M, 3) of the valid pixels and their flat pixel indices."""
    W = depth.shape[1]
    idx = np.flatnonzero(depth.ravel())
    v, u = np.divmod(idx, W)
    z = depth.ravel()[idx] * 1e-4
    P_c = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)])
    T_body_c = tw.T_body_p() @ tw.T_p_c_true[cam_id]
    return (T_body_c @ P_c)[:3].T, idx


@pytest.mark.parametrize("scene", ["flat", "abdomen", "forearm"])
def test_noise_free_depth_lies_on_the_analytic_skin(scene: str) -> None:
    tw = _twin(scene, *CLEAN)
    for frame in tw.camera_frames():
        cam = tw.cameras[frame.camera_id]
        _, label, _, _ = cam.ray_depth(tw.T_body_p(), tw.patient.scene(tw.T_b_body()))
        P, idx = _deproject_body(tw, frame.camera_id, frame.depth, frame.K)
        skin = label[idx] == LABEL_SKIN
        assert skin.sum() > 0.05 * frame.depth.size
        _, _, d = tw.patient.skin_body.foot(P[skin], iterations=4)
        # quantisation to 0.1 mm along the ray is the only error left
        assert np.abs(d).max() < 1e-4, f"{frame.camera_id}: {np.abs(d).max() * 1e3:.3f} mm off the skin"
        assert np.abs(d).mean() < 3e-5


def test_depth_noise_follows_the_d405_model() -> None:
    clean = _twin("abdomen", *CLEAN, "respiration.enabled=false")
    noisy = _twin(
        "abdomen",
        "cameras.hole_fraction=0.0",
        "cameras.flying_pixel_fraction=0.0",
        "respiration.enabled=false",
    )
    sigma0 = noisy.scenario.cameras.depth_noise_m
    z_all, r_all = [], []
    for fc, fn in zip(clean.camera_frames(), noisy.camera_frames()):
        ok = (fc.depth > 0) & (fn.depth > 0)
        z = fc.depth[ok] * 1e-4
        r = (fn.depth[ok].astype(float) - fc.depth[ok]) * 1e-4
        z_all.append(z)
        r_all.append(r)
    z, r = np.concatenate(z_all), np.concatenate(r_all)
    expected = np.sqrt((sigma0 * (z / 0.1) ** 2) ** 2 + 1e-8 / 6.0)  # noise + two quantisations
    ratio = r / expected
    assert abs(ratio.mean()) < 0.02
    assert 0.95 < ratio.std() < 1.05
    far = z > np.quantile(z, 0.9)
    near = z < np.quantile(z, 0.1)
    assert r[far].std() > 1.5 * r[near].std()  # noise grows with distance


def test_min_z_of_the_mode_blanks_the_near_housing() -> None:
    for mode in ("424x240", "848x480"):
        tw = _twin("flat", *CLEAN, f"cameras.mode={mode}")
        frame = tw.camera_frames()[0]
        H, W = frame.depth.shape
        assert (W, H) == (D405_MODES[mode].width, D405_MODES[mode].height)
        t, label, _, _ = tw.cameras["left"].ray_depth(tw.T_body_p(), tw.patient.scene(tw.T_b_body()))
        t = t.reshape(H, W)
        min_z = D405_MODES[mode].min_z_m
        assert np.all(frame.depth[t < min_z] == 0)
        assert np.all(frame.depth[(t > min_z + 0.001) & (t < 0.5)] > 0)
        assert (label == LABEL_HOUSING).mean() > 0.05
    # the housing comes closer than 70 mm: 848x480 loses part of it, 424x240 (40 mm) keeps it
    assert np.any((t < 0.07) & (t > 0.041))


def test_holes_and_flying_pixels() -> None:
    tw = _twin(
        "abdomen",
        "cameras.depth_noise_m=0.0",
        "cameras.flying_pixel_fraction=0.0",
        "cameras.hole_fraction=0.03",
    )
    scene = tw.patient.scene(tw.T_b_body())
    frame = tw.camera_frames()[0]
    t, _, _, _ = tw.cameras["left"].ray_depth(tw.T_body_p(), scene)
    t = t.reshape(frame.depth.shape)
    measurable = (t > 0.045) & (t < 0.55)
    lost = (frame.depth == 0) & measurable
    assert 0.015 < lost.sum() / measurable.sum() < 0.05
    n_blobs, _ = cv2.connectedComponents(lost.astype(np.uint8))
    assert n_blobs < 0.5 * lost.sum()  # holes come in blobs, not single pixels

    tw = _twin(
        "abdomen",
        "cameras.depth_noise_m=0.0",
        "cameras.hole_fraction=0.0",
        "cameras.flying_pixel_fraction=1.0",
    )
    frame = tw.camera_frames()[0]
    t, _, _, _ = tw.cameras["left"].ray_depth(tw.T_body_p(), scene)
    t = np.minimum(t.reshape(frame.depth.shape), 1.2)
    z = frame.depth * 1e-4
    moved = (frame.depth > 0) & (np.abs(z - t) > 0.003)
    assert moved.sum() > 50
    jump = np.zeros_like(moved)
    dh = np.abs(np.diff(t, axis=1)) > tw.scenario.cameras.edge_jump_m
    dv = np.abs(np.diff(t, axis=0)) > tw.scenario.cameras.edge_jump_m
    jump[:, 1:] |= dh
    jump[:, :-1] |= dh
    jump[1:, :] |= dv
    jump[:-1, :] |= dv
    assert np.all(jump[moved])  # only beside depth edges
    vi, ui = np.nonzero(moved)
    lo = np.minimum.reduce(
        [
            t[vi, ui],
            t[vi, np.maximum(ui - 1, 0)],
            t[vi, np.minimum(ui + 1, t.shape[1] - 1)],
            t[np.maximum(vi - 1, 0), ui],
            t[np.minimum(vi + 1, t.shape[0] - 1), ui],
        ]
    )
    assert np.all(z[vi, ui] >= lo - 1e-4)  # in between the two sides, never in front


def test_colours_separate_skin_table_and_housing() -> None:
    tw = _twin("abdomen", *CLEAN)
    frame = tw.camera_frames()[0]
    _, label, _, _ = tw.cameras["left"].ray_depth(tw.T_body_p(), tw.patient.scene(tw.T_b_body()))
    hsv = cv2.cvtColor(frame.color, cv2.COLOR_RGB2HSV).reshape(-1, 3).astype(float)
    h, s, v = hsv[:, 0] * 2.0, hsv[:, 1] / 255.0, hsv[:, 2] / 255.0
    skin, table, housing = label == LABEL_SKIN, label == LABEL_TABLE, label == LABEL_HOUSING
    assert skin.any() and table.any() and housing.any()
    assert np.quantile(h[skin], 0.02) >= 5 and np.quantile(h[skin], 0.98) <= 40  # warm orange hues
    assert np.quantile(s[skin], 0.02) > 0.2 and np.median(v[skin]) > 0.6
    assert np.quantile(s[housing], 0.98) < 0.1 and np.median(v[housing]) > 0.7
    assert np.quantile(v[table | (label == LABEL_NONE)], 0.98) < 0.35
    assert tw.cameras["left"].texture.image.std() > 0.02  # (its look-up: test_twin_kernels)


def test_intrinsics_and_unknown_mounting_errors() -> None:
    tw = Twin(
        load_scenario(
            "flat", ["cameras.calib_translation_error_m=0.0005", "cameras.calib_rotation_error_deg=0.2"]
        )
    )
    cal = load_calibration()
    for cam_id in ("left", "right"):
        delta = inv(cal.T_p_c(cam_id)) @ tw.T_p_c_true[cam_id]
        assert np.linalg.norm(delta[:3, 3]) == pytest.approx(0.0005, rel=1e-9)
        assert math.degrees(rotation_angle(delta[:3, :3])) == pytest.approx(0.2, rel=1e-4)
        K = tw.cameras[cam_id].K
        W = tw.cameras[cam_id].mode.width
        assert 2 * math.degrees(math.atan(W / 2 / K[0, 0])) == pytest.approx(D405_HFOV_DEG)
        assert K[0, 0] == K[1, 1] and abs(K[0, 2] - (W - 1) / 2) <= 0.01 * W
    left, right = tw.camera_frames()
    assert left.camera_id == "left" and right.camera_id == "right"
    assert left.depth_scale_m == 1e-4 and left.validate() is left
