"""Simulated D405s: depth matches the analytic skin, min-Z, holes, flying pixels, colours that separate
skin from table and housing, intrinsics; the depth noise of the stereo relation per mode and its
spatial correlation, the depth-scale error, holes and false depth in the gel, the dimple the probe
presses in as the cameras see it."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from bus.d405 import BASELINE_M as D405_BASELINE_M
from bus.d405 import HFOV_DEG as D405_HFOV_DEG
from bus.d405 import RESOLUTIONS as D405_MODES
from drivers.twin import Twin, load_scenario
from drivers.twin.camera import (
    LABEL_HOUSING,
    LABEL_NONE,
    LABEL_SKIN,
    LABEL_TABLE,
)

CLEAN = [
    "cameras.subpixel_noise_px=0.0",
    "cameras.hole_fraction=0.0",
    "cameras.flying_pixel_fraction=0.0",
    "cameras.gel_hole_fraction=0.0",
    "cameras.gel_false_depth_fraction=0.0",
    "cameras.depth_scale_error_fraction=0.0",
]
QUANTUM_M = 1e-4  # the depth unit
NOISE_TOLERANCE = 0.15  # measured σz against the stereo relation (relative)
CORRELATION_TOLERANCE = 0.06  # measured correlation at the stated length against 1/e (absolute)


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


def _plate_twin(mode: str, standoff_m: float, *extra: str) -> Twin:
    """The probe held level ``standoff_m`` over the flat plate (nothing touches)."""
    tw = Twin(load_scenario("flat", [f"cameras.mode={mode}", "seed=11", *extra]))
    tw.place_probe(standoff_m=standoff_m)
    return tw


def _depth_residuals(mode: str, standoff_m: float, frames: int, *extra: str) -> tuple[np.ndarray, np.ndarray]:
    """(z (M,) true depth m, r (M,) measured minus true depth m) of the skin pixels of ``frames``
    frames of the left camera over the plate."""
    clean = _plate_twin(mode, standoff_m, *CLEAN)
    noisy = _plate_twin(mode, standoff_m, *CLEAN[1:], *extra)
    t, label, _, _ = clean.cameras["left"].ray_depth(clean.T_body_p(), clean.patient.scene(clean.T_b_body()))
    skin = (label == LABEL_SKIN).reshape(-1)
    z_all, r_all = [], []
    for _ in range(frames):
        depth = noisy.camera_frames()[0].depth.reshape(-1)
        ok = skin & (depth > 0)
        z_all.append(t[ok])
        r_all.append(depth[ok] * QUANTUM_M - t[ok])
    return np.concatenate(z_all), np.concatenate(r_all)


@pytest.mark.parametrize("mode", ["424x240", "848x480"])
def test_depth_noise_follows_the_stereo_relation_per_mode(mode: str) -> None:
    sigma_d = 0.08
    f = (D405_MODES[mode].width / 2) / math.tan(math.radians(D405_HFOV_DEG) / 2)
    measured_at = {}
    for height in (0.01, 0.12):  # the probe tip's height over the plate: two depth ranges
        z, r = _depth_residuals(mode, height, 4, f"cameras.subpixel_noise_px={sigma_d}")
        lo, hi = np.quantile(z, [0.45, 0.55])  # a narrow band of depths
        band = (z >= lo) & (z < hi)
        sigma = z[band] ** 2 * sigma_d / (f * D405_BASELINE_M)
        expected = math.sqrt(float(np.mean(sigma**2)) + QUANTUM_M**2 / 12)  # noise and the depth unit
        measured = float(np.std(r[band]))
        assert measured == pytest.approx(expected, rel=NOISE_TOLERANCE), (
            f"{mode} at {np.mean(z[band]) * 1e3:.0f} mm: σz {measured * 1e3:.3f} mm, the stereo relation "
            f"says {expected * 1e3:.3f} mm"
        )
        assert abs(float(np.mean(r[band]))) < 0.2 * measured, "the noise is unbiased"
        measured_at[height] = (float(np.mean(z[band])), measured)
    (z1, s1), (z2, s2) = measured_at.values()
    assert z2 > 1.3 * z1 and s2 > 1.3 * s1, f"noise grows with depth: {measured_at}"


def test_depth_noise_is_correlated_over_the_stated_length() -> None:
    length = 3.0
    tw = _plate_twin(
        "424x240",
        0.12,
        *CLEAN[1:],
        "cameras.subpixel_noise_px=0.08",
        f"cameras.noise_correlation_px={length}",
    )
    clean = _plate_twin("424x240", 0.12, *CLEAN)
    t = clean.camera_frames()[0].depth.astype(float)
    lags = {1: [], round(length): [], 4 * round(length): []}
    for _ in range(4):
        d = tw.camera_frames()[0].depth.astype(float)
        ok = (d > 0) & (t > 0)
        r = np.where(ok, d - t, np.nan)
        r = r - np.nanmean(r)
        for lag in lags:
            a, b = r[:, :-lag], r[:, lag:]
            both = np.isfinite(a) & np.isfinite(b)
            lags[lag].append(np.corrcoef(a[both], b[both])[0, 1])
    rho = {lag: float(np.mean(v)) for lag, v in lags.items()}
    # the quantisation (0.1 mm, white) is a small part of σz ≈ 0.5 mm here: scale it out
    z = t[t > 0].mean() * QUANTUM_M
    sigma = z**2 * 0.08 / (tw.cameras["left"].K[0, 0] * D405_BASELINE_M)
    white = QUANTUM_M**2 / 12 / (sigma**2 + QUANTUM_M**2 / 12) * 2  # two roundings (measured and clean)
    corrected = rho[round(length)] / (1 - white)
    assert corrected == pytest.approx(math.exp(-1.0), abs=CORRELATION_TOLERANCE), (
        f"correlation {corrected:.3f} at {length:g} px, stated 1/e"
    )
    assert rho[1] > 0.8 and abs(rho[4 * round(length)]) < 0.05, f"correlation by lag {rho}"
    white_tw = _plate_twin(
        "424x240", 0.12, *CLEAN[1:], "cameras.subpixel_noise_px=0.08", "cameras.noise_correlation_px=0"
    )
    d = white_tw.camera_frames()[0].depth.astype(float)
    ok = (d[:, :-3] > 0) & (d[:, 3:] > 0) & (t[:, :-3] > 0) & (t[:, 3:] > 0)
    r = d - t
    assert abs(np.corrcoef(r[:, :-3][ok], r[:, 3:][ok])[0, 1]) < 0.05, "correlation length 0: white"


def test_depth_scale_error_is_a_per_camera_factor_within_the_stated_fraction() -> None:
    fraction = 0.02
    scales = []
    for seed in range(6):
        tw = Twin(
            load_scenario("flat", [*CLEAN, f"cameras.depth_scale_error_fraction={fraction}", f"seed={seed}"])
        )
        tw.place_probe(standoff_m=0.02)
        clean = Twin(load_scenario("flat", [*CLEAN, f"seed={seed}"]))
        clean.place_probe(standoff_m=0.02)
        for a, b in zip(tw.camera_frames(), clean.camera_frames()):
            ok = (a.depth > 0) & (b.depth > 0)
            measured = float(np.median(a.depth[ok] / b.depth[ok]))
            assert measured == pytest.approx(float(tw.cameras[a.camera_id].depth_scale), abs=2e-4), (
                f"seed {seed} {a.camera_id}: depth reads ×{measured:.4f}, the camera's factor is "
                f"{tw.cameras[a.camera_id].depth_scale:.4f}"
            )
            scales.append(measured - 1.0)
    assert max(abs(e) for e in scales) <= fraction + 2e-4, f"scale errors {scales} beyond ±{fraction}"
    assert len({round(e, 4) for e in scales}) == len(scales), "each camera and seed draws its own"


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
    tw = _twin("abdomen", *CLEAN, "cameras.hole_fraction=0.03")
    scene = tw.patient.scene(tw.T_b_body())
    frame = tw.camera_frames()[0]
    t, _, _, _ = tw.cameras["left"].ray_depth(tw.T_body_p(), scene)
    t = t.reshape(frame.depth.shape)
    measurable = (t > 0.045) & (t < 0.55)
    lost = (frame.depth == 0) & measurable
    assert 0.015 < lost.sum() / measurable.sum() < 0.05
    n_blobs, _ = cv2.connectedComponents(lost.astype(np.uint8))
    assert n_blobs < 0.5 * lost.sum()  # holes come in blobs, not single pixels

    tw = _twin("abdomen", *CLEAN, "cameras.flying_pixel_fraction=1.0")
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


def test_intrinsics() -> None:
    tw = Twin(load_scenario("flat"))
    for cam_id in ("left", "right"):
        K = tw.cameras[cam_id].K
        W = tw.cameras[cam_id].mode.width
        assert 2 * math.degrees(math.atan(W / 2 / K[0, 0])) == pytest.approx(D405_HFOV_DEG)
        assert K[0, 0] == K[1, 1] and abs(K[0, 2] - (W - 1) / 2) <= 0.01 * W
    left, right = tw.camera_frames()
    assert left.camera_id == "left" and right.camera_id == "right"
    assert left.depth_scale_m == 1e-4 and left.validate() is left


GEL_RADIUS_M = 0.035
GEL_TOLERANCE = 0.06  # measured fractions against the stated ones (absolute)


def test_gel_next_to_the_probe_has_more_holes_and_false_depth() -> None:
    gel = [
        f"cameras.gel_radius_m={GEL_RADIUS_M}",
        "cameras.gel_hole_fraction=0.3",
        "cameras.gel_false_depth_fraction=0.1",
        "cameras.gel_false_depth_m=0.004",
        "cameras.hole_fraction=0.02",
    ]
    tw = _twin("flat", *CLEAN, *gel, standoff=0.01)
    clean = _twin("flat", *CLEAN, standoff=0.01)
    lost_in, lost_out, false_in, false_out = [], [], [], []
    for _ in range(6):
        for a, b in zip(tw.camera_frames(), clean.camera_frames()):
            cam = tw.cameras[a.camera_id]
            _, label, x, y = cam.ray_depth(tw.T_body_p(), tw.patient.scene(tw.T_b_body()))
            tip = (tw.patient.T_pt_body @ tw.T_body_p())[:2, 3]
            r = np.hypot(x - tip[0], y - tip[1]).reshape(a.depth.shape)
            skin = (label == LABEL_SKIN).reshape(a.depth.shape) & (b.depth > 0)
            inside, outside = skin & (r < GEL_RADIUS_M - 0.002), skin & (r > GEL_RADIUS_M + 0.002)
            lost = a.depth == 0
            off = (a.depth.astype(float) - b.depth) * QUANTUM_M
            false = ~lost & (off > 0.0015)  # 0.5–1.5 × 4 mm too far
            lost_in.append(lost[inside].mean())
            lost_out.append(lost[outside].mean())
            false_in.append(false[inside].mean())
            false_out.append(false[outside].mean())
            assert np.all(off[false & inside] <= 0.006 + QUANTUM_M), "false depth within 1.5 × 4 mm"
    assert np.mean(lost_in) == pytest.approx(0.3, abs=GEL_TOLERANCE), (
        f"holes in the gel {np.mean(lost_in):.3f}"
    )
    assert np.mean(lost_out) == pytest.approx(0.02, abs=0.015), f"holes outside {np.mean(lost_out):.3f}"
    assert np.mean(false_in) == pytest.approx(0.1, abs=GEL_TOLERANCE), (
        f"false depth in the gel {np.mean(false_in):.3f}"
    )
    assert np.mean(false_out) == 0.0, f"false depth outside the gel {np.mean(false_out):.4f}"


DIMPLE_DECAY_M = 0.01
DIMPLE_TOLERANCE_M = 3e-4  # the measured height profile against the model (0.1 mm depth unit, grazing views)


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0])
def test_cameras_see_the_dimple_the_contact_model_presses_in(tilt_deg: float) -> None:
    """On the plate, the height of the skin the cameras measure across the dimple against the model:
    the contact model's indentation at the face edge spreading as the rigid-punch deflection."""
    tw = Twin(load_scenario("flat", [*CLEAN, f"tissue.dimple_decay_m={DIMPLE_DECAY_M}", "seed=11"]))
    tw.place_probe(standoff_m=-0.004, tilt_rad=math.radians(tilt_deg))
    T_pt_p = tw.patient.T_pt_body @ tw.T_body_p()
    points = tw.contact.points_p
    depth = tw.imprint.indentation(tw.patient, T_pt_p, 1.0)
    assert depth.max() == pytest.approx(tw.contact_state().max_indentation_m, rel=1e-9), "the contact's depth"
    xs = np.unique(points[:, 0])
    # the plate in {p}: the plane through the touching face points lowered by their indentation
    n_p = tw.T_body_p()[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    touching = depth > 0
    plane = np.linalg.lstsq(
        np.column_stack([np.ones(touching.sum()), points[touching, :2]]),
        points[touching, 2] - depth[touching] / -n_p[2],
        rcond=None,
    )[0]
    sides, deepest = {}, 0.0
    for frame in tw.camera_frames():
        P, idx = _deproject_body(tw, frame.camera_id, frame.depth, frame.K)
        _, label, _, _ = tw.cameras[frame.camera_id].ray_depth(tw.T_body_p(), tw.patient.scene(tw.T_b_body()))
        P = P[label[idx] == LABEL_SKIN]
        height = P[:, 2]  # on the plate {body} z is the height above the undeformed skin
        P_p = (np.linalg.inv(tw.T_body_p()) @ np.column_stack([P, np.ones(len(P))]).T)[:3].T
        xc = np.clip(P_p[:, 0], xs[0], xs[-1])
        yc = np.clip(P_p[:, 1], -0.009, 0.009)
        face_z = np.sqrt(0.05**2 - xc**2) - 0.05
        E = P_p - np.column_stack([xc, yc, face_z])
        s = np.sqrt(np.maximum((E * E).sum(axis=1) - (E @ n_p) ** 2, 0.0))
        delta = np.maximum((face_z - (plane[0] + plane[1] * xc + plane[2] * yc)) * -n_p[2], 0.0)
        model = -delta * 2 / np.pi * np.arcsin(1 / (1 + s / DIMPLE_DECAY_M))  # the rigid-punch deflection
        near = (s > 0.002) & (s < 0.03) & (np.abs(P_p[:, 0]) < 0.02)
        assert near.sum() > 200, f"{frame.camera_id}: {near.sum()} pixels next to the face"
        err = height[near] - model[near]
        assert np.median(np.abs(err)) < DIMPLE_TOLERANCE_M, (
            f"{frame.camera_id}: measured height off the model by {np.median(np.abs(err)) * 1e3:.3f} mm"
        )
        deepest = min(deepest, float(height[near].min()))
        for side in (-1, 1):
            band = near & (np.sign(P_p[:, 1]) == side) & (s < 0.008)
            if band.sum() > 50:
                sides[side] = float(np.median(height[band]))
    assert deepest < -1e-3, f"the cameras see a dimple deeper than 1 mm (deepest {deepest * 1e3:.2f} mm)"
    assert tw.truth().normal_b @ tw.T_b_body()[:3, 2] == pytest.approx(1.0, abs=1e-12), (
        "truth: undimpled skin"
    )
    if tilt_deg == 0.0:
        assert len(sides) == 2 and abs(sides[1] - sides[-1]) < 4e-4, (
            f"level probe: a symmetric dimple {sides}"
        )
    else:
        assert len(sides) == 2 and abs(sides[1] - sides[-1]) > 1e-3, f"tilted probe: one side deeper {sides}"
