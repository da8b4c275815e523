"""The simulated B-mode scanner: frame geometry, speckle fixed in the tissue, contact loss, rib shadows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.scoring import fan_roi_mask
from bus import messages as m
from drivers.twin.anatomy import AnatomyError, Tissue, make_anatomy
from drivers.twin.ultrasound import DEFAULT_CONFIG, BmodeSimulator, UltrasoundError

PRESSED = np.array([0.0, 0.0, -0.003])  # the tip 3 mm below the skin at the window


def probe_pose(tilt_rad: float, tip_body: np.ndarray) -> np.ndarray:
    """T_body_p with the array along x_body and z_p = -z_body rotated by ``tilt_rad`` about probe x."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = tip_body
    return T


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float64) - a.mean()
    b = b.astype(np.float64) - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


@pytest.fixture(scope="module")
def flat() -> BmodeSimulator:
    return BmodeSimulator("flat", seed=3)


def test_frame_is_a_valid_bmode_message_with_the_fan_geometry(flat: BmodeSimulator) -> None:
    frame = flat.render(probe_pose(0.0, PRESSED), 7.0, 1.25)
    assert frame.pixels.shape == (DEFAULT_CONFIG["rows"], DEFAULT_CONFIG["cols"])
    assert frame.pixels.dtype == np.uint8
    assert frame.stamp_s == 1.25
    decoded = m.decode(frame.encode(), m.BmodeFrame)
    assert np.array_equal(decoded.pixels, frame.pixels)

    apex_row, apex_col, half, max_r = frame.fan
    spacing = frame.pixel_spacing_m[0]
    assert frame.pixel_spacing_m[0] == frame.pixel_spacing_m[1]
    assert half == pytest.approx(math.radians(DEFAULT_CONFIG["fan_angle_deg"] / 2))
    rc, depth = DEFAULT_CONFIG["radius_of_curvature_m"], DEFAULT_CONFIG["depth_m"]
    assert apex_row < 0  # the apex of a convex array lies behind its face, above the image
    assert max_r * spacing == pytest.approx(rc + depth)
    assert (-apex_row) * spacing == pytest.approx(rc * math.cos(half))  # top row at the fan's edge
    # The face centre (radius rc below the apex) is where the image starts on the centre line.
    face_row = apex_row + rc / spacing
    assert frame.pixels[int(face_row) + 8, int(apex_col)] > 0
    # Nothing is drawn outside the fan; tissue fills it.
    inside = fan_roi_mask(
        frame.pixels.shape, frame.fan, r_min_frac=rc / (rc + depth), r_max_frac=1.0, half_angle_frac=1.0
    )
    outside = ~fan_roi_mask(
        frame.pixels.shape, frame.fan, r_min_frac=0.0, r_max_frac=1.0, half_angle_frac=1.0
    )
    assert frame.pixels[outside].max() == 0
    assert (frame.pixels[inside] > 0).mean() > 0.95
    assert flat.render(probe_pose(0.0, PRESSED), 7.0, 1.3).seq == frame.seq + 1


def test_same_seed_repeats_exactly_and_the_same_pose_differs_only_by_noise() -> None:
    T = probe_pose(0.1, PRESSED)
    a, b = BmodeSimulator("abdomen", seed=5), BmodeSimulator("abdomen", seed=5)
    fa = [a.render(T, 7.0, 0.0).pixels for _ in range(2)]
    fb = [b.render(T, 7.0, 0.0).pixels for _ in range(2)]
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb))
    # Two frames of one pose: the same speckle, receiver noise only.
    diff = np.abs(fa[0].astype(int) - fa[1].astype(int))
    assert diff.max() > 0
    assert diff.mean() < 0.5
    assert _ncc(fa[0], fa[1]) > 0.999


def test_speckle_moves_with_the_tissue(flat: BmodeSimulator) -> None:
    """A lateral slide of the probe shifts the speckle pattern by the slide; it is not re-randomised."""
    spacing = flat.pixel_spacing_m[1]
    k = 8  # pixels
    T0 = probe_pose(0.0, PRESSED)
    T1 = T0.copy()
    T1[0, 3] += k * spacing  # probe x = body x
    a = flat.render(T0, 7.0, 0.0).pixels
    b = flat.render(T1, 7.0, 0.0).pixels
    c = BmodeSimulator("flat", seed=4).render(T0, 7.0, 0.0).pixels
    col = int(flat.fan[1])
    rows = slice(60, 130)  # 3–8 cm deep, where the beams are nearly parallel
    patch_b = b[rows, col - 40 : col + 40]
    ncc = {s: _ncc(a[rows, col - 40 + s : col + 40 + s], patch_b) for s in range(-2 * k, 2 * k + 1)}
    best = max(ncc, key=ncc.get)
    assert abs(best - k) <= 1  # tissue at body x appears k pixels further left once the probe moved right
    assert ncc[best] > 0.6
    assert abs(ncc[0]) < 0.3
    assert (
        abs(_ncc(a[rows, col - 40 : col + 40], c[rows, col - 40 : col + 40])) < 0.2
    )  # another seed: other speckle


def test_low_contact_force_darkens_the_image(flat: BmodeSimulator) -> None:
    T = probe_pose(0.0, PRESSED)
    fan = fan_roi_mask(flat.shape, flat.fan, r_min_frac=0.3, r_max_frac=0.9, half_angle_frac=0.9)
    mean = {f: float(flat.render(T, f, 0.0).pixels[fan].mean()) for f in (0.0, 1.0, 1.5, 2.5, 7.0)}
    assert mean[0.0] < 5.0  # no coupling: receiver noise only
    assert mean[1.0] < 0.5 * mean[7.0]
    assert mean[0.0] < mean[1.0] < mean[1.5] < mean[2.5] < mean[7.0]
    assert mean[7.0] > 80.0


def test_rib_casts_an_acoustic_shadow() -> None:
    sim = BmodeSimulator("abdomen", seed=1)
    anatomy = sim.anatomy
    p = anatomy.params
    T = probe_pose(0.0, PRESSED)
    frame = sim.render(T, 7.0, 0.0)
    rc, spacing = sim.config["radius_of_curvature_m"], sim.pixel_spacing_m[0]
    # The image is formed from the tip moved back to the skin; the apex is rc above it (z_p = -z_body).
    apex = np.array([0.0, 0.0, rc])
    rib = np.array([p["rib_offsets_x_m"][0], 0.0, -p["rib_depth_m"]])
    assert anatomy.labels(rib[None])[0] == Tissue.BONE
    rib_angle = math.atan2(rib[0] - apex[0], apex[2] - rib[2])  # beam angle through the rib centre
    rib_r = np.linalg.norm(rib - apex)

    rows, cols = np.mgrid[0 : frame.pixels.shape[0], 0 : frame.pixels.shape[1]]
    r = np.hypot(rows - frame.fan[0], cols - frame.fan[1]) * spacing
    ang = np.arctan2(cols - frame.fan[1], rows - frame.fan[0])
    band = (r > rib_r + 0.015) & (r < rib_r + 0.06)
    shadow = frame.pixels[band & (np.abs(ang - rib_angle) < math.radians(2.0))].mean()
    beside = frame.pixels[band & (np.abs(ang) < math.radians(2.0))].mean()  # midline: no rib above
    assert shadow < 0.2 * beside


def test_bad_render_input_and_config_are_refused(flat: BmodeSimulator) -> None:
    T = probe_pose(0.0, PRESSED)
    bad = T.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(UltrasoundError, match="rotation"):
        flat.render(bad, 7.0, 0.0)
    with pytest.raises(UltrasoundError, match="4, 4"):
        flat.render(np.eye(3), 7.0, 0.0)
    with pytest.raises(UltrasoundError, match="force_n"):
        flat.render(T, math.nan, 0.0)
    with pytest.raises(UltrasoundError, match="t must"):
        flat.render(T, 7.0, -1.0)
    with pytest.raises(UltrasoundError, match="valid keys"):
        BmodeSimulator("flat", {"depht_m": 0.2})
    with pytest.raises(UltrasoundError, match="n_beams"):
        BmodeSimulator("flat", {"n_beams": 3.5})
    with pytest.raises(AnatomyError, match="choose one of"):
        BmodeSimulator("liver")
    assert issubclass(UltrasoundError, ValueError)


def test_image_size_and_depth_are_configurable() -> None:
    sim = BmodeSimulator(make_anatomy("flat"), {"rows": 256, "cols": 256, "depth_m": 0.16}, seed=0)
    frame = sim.render(probe_pose(0.0, PRESSED), 7.0, 0.0)
    assert frame.pixels.shape == (256, 256)
    assert frame.fan[3] * frame.pixel_spacing_m[0] == pytest.approx(0.05 + 0.16)
