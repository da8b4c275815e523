"""Equation 6 and equation 11 on synthetic images with known answers; the fan ROI; refusal of bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.scoring import (
    SOBEL_FULL_STEP,
    ScoringError,
    fan_roi_mask,
    score_intensity,
    score_s4c,
)

H, W = 240, 320
# A fan like the scanner's: apex above the image, 35° half-angle.
FAN = np.array([-60.0, (W - 1) / 2.0, math.radians(35.0), 290.0])


def _tissue(rng: np.random.Generator, level: float = 150.0, noise: float = 12.0) -> np.ndarray:
    return np.clip(rng.normal(level, noise, (H, W)), 0, 255)


def _chamber_image(rng: np.random.Generator) -> np.ndarray:
    """Bright tissue with one dark, sharp-edged elliptical chamber in the middle of the ROI."""
    img = _tissue(rng)
    rr, cc = np.mgrid[0:H, 0:W]
    chamber = ((rr - 150) / 30.0) ** 2 + ((cc - W / 2) / 45.0) ** 2 < 1.0
    img[chamber] = np.clip(rng.normal(8.0, 3.0, chamber.sum()), 0, 255)
    return img.astype(np.uint8)


def test_score_intensity_is_the_mean_roi_intensity_over_255() -> None:
    img = np.zeros((H, W), np.uint8)
    img[:, : W // 2] = 51
    img[:, W // 2 :] = 204
    roi = np.zeros((H, W), bool)
    roi[10:20, W // 2 - 5 : W // 2 + 5] = True  # half at 51, half at 204
    assert score_intensity(img, roi) == pytest.approx((51 + 204) / 2 / 255)
    assert score_intensity(np.full((H, W), 255, np.uint8), roi) == pytest.approx(1.0)


def test_dark_chamber_on_bright_tissue_scores_higher_than_noise_and_blank() -> None:
    rng = np.random.default_rng(0)
    roi = fan_roi_mask((H, W), FAN, r_min_frac=0.3, r_max_frac=0.95, half_angle_frac=0.9)
    chamber = score_s4c(_chamber_image(rng), roi)
    # receiver noise only, what the scanner shows without acoustic contact
    noise = score_s4c(np.clip(rng.normal(20.0, 10.0, (H, W)), 0, 255).astype(np.uint8), roi)
    blank = score_s4c(np.zeros((H, W), np.uint8), roi)

    # Otsu splits the chamber (≈8) from the tissue (≈150); the dark region is the chamber, whose sharp
    # 8 → 150 edge gives a Sobel magnitude of about 4 · 142 on its boundary.
    assert 40 < chamber.otsu < 120
    assert chamber.boundary == pytest.approx(4 * 142 / SOBEL_FULL_STEP, rel=0.25)
    chamber_area = math.pi * 30 * 45 / roi.sum()
    assert chamber.dark_fraction == pytest.approx(chamber_area, rel=0.1)
    assert chamber.score > noise.score + 0.15
    assert blank.score == pytest.approx(0.0, abs=1e-9)
    assert blank.dark_fraction == 0.0 and blank.boundary == 0.0
    for r in (chamber, noise, blank):
        assert 0.0 <= r.score <= 1.0
        assert r.contrast == pytest.approx(r.otsu / 255.0)


def test_boundary_term_rewards_chamber_edges_over_structureless_tissue() -> None:
    """The same tissue texture without the chamber: its dark region is scattered texture holes whose edges
    are far softer than the chamber's (the contrast term, Otsu / 255, is higher there: it rewards brightness)."""
    rng = np.random.default_rng(3)
    roi = fan_roi_mask((H, W), FAN, r_min_frac=0.3, r_max_frac=0.95, half_angle_frac=0.9)
    chamber = score_s4c(_chamber_image(rng), roi)
    plain = score_s4c(_tissue(rng).astype(np.uint8), roi)
    assert chamber.boundary > 2.0 * plain.boundary
    assert plain.contrast > chamber.contrast


def test_equation_11_weights_contrast_and_boundary_by_alpha() -> None:
    rng = np.random.default_rng(1)
    img = _chamber_image(rng)
    roi = fan_roi_mask((H, W), FAN)
    for alpha in (0.0, 0.25, 0.5, 1.0):
        r = score_s4c(img, roi, alpha)
        assert r.score == pytest.approx(alpha * r.contrast + (1 - alpha) * r.boundary)


def test_full_scale_step_edge_has_boundary_score_near_one() -> None:
    rng = np.random.default_rng(2)
    img = np.where(np.arange(W)[None, :] < W // 2, 2.0, 253.0) + rng.normal(0, 1.0, (H, W))
    img = np.clip(img, 0, 255).astype(np.uint8)
    roi = np.ones((H, W), bool)
    r = score_s4c(img, roi)
    # dark region = the left half; its boundary is the column next to the edge, Sobel ≈ 4 · 251
    assert r.boundary == pytest.approx(4 * 251 / SOBEL_FULL_STEP, rel=0.03)
    assert r.dark_fraction == pytest.approx(0.5, abs=0.01)


def test_roi_edge_is_not_a_boundary() -> None:
    """A dark ROI inside a bright frame: the ROI's own border must not count as the dark region's boundary."""
    img = np.full((H, W), 200, np.uint8)
    img[50:150, 50:150] = 5
    img[90:110, 90:110] = 120  # a bright island gives the dark region a real boundary
    roi = np.zeros((H, W), bool)
    roi[60:140, 60:140] = True
    r = score_s4c(img, roi)
    # Only the island's edge is a boundary: a 5 → 120 step, Sobel ≈ 4 · 115 (the ROI border would be 4 · 195)
    assert r.boundary == pytest.approx(4 * 115 / SOBEL_FULL_STEP, rel=0.15)


def test_fan_roi_mask_matches_the_fan_geometry() -> None:
    roi = fan_roi_mask((H, W), FAN, r_min_frac=0.4, r_max_frac=0.9, half_angle_frac=0.5)
    rows, cols = np.nonzero(roi)
    r = np.hypot(rows - FAN[0], cols - FAN[1])
    ang = np.abs(np.arctan2(cols - FAN[1], rows - FAN[0]))
    assert r.min() >= 0.4 * FAN[3] and r.max() <= 0.9 * FAN[3]
    assert ang.max() <= 0.5 * FAN[2]
    # and nothing outside that annular sector is left out: compare areas with the analytic sector
    r_top = FAN[0] + 0.9 * FAN[3]  # the sector fits inside the image for this fan
    assert r_top < H
    sector = 0.5 * (0.9**2 - 0.4**2) * FAN[3] ** 2 * (2 * 0.5 * FAN[2])
    assert roi.sum() == pytest.approx(sector, rel=0.02)
    full = fan_roi_mask((H, W), FAN, r_min_frac=0.0, r_max_frac=1.0, half_angle_frac=1.0)
    assert full.sum() > roi.sum() and not (roi & ~full).any()


@pytest.mark.parametrize(
    ("img", "roi", "needle"),
    [
        (np.zeros((H, W), np.float32), np.ones((H, W), bool), "uint8"),
        (np.zeros((H, W, 3), np.uint8), np.ones((H, W), bool), "(H, W)"),
        (np.zeros((H, W), np.uint8), np.ones((H, W - 1), bool), "differs"),
        (np.zeros((H, W), np.uint8), np.zeros((H, W), bool), "empty"),
        (np.zeros((H, W), np.uint8), np.ones((H, W), np.uint8), "bool"),
    ],
)
def test_bad_images_and_rois_are_refused(img: np.ndarray, roi: np.ndarray, needle: str) -> None:
    for fn in (score_intensity, score_s4c):
        with pytest.raises(ScoringError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            fn(img, roi)
    assert issubclass(ScoringError, ValueError)


def test_bad_fans_fractions_and_alpha_are_refused() -> None:
    with pytest.raises(ScoringError, match="r_min_frac"):
        fan_roi_mask((H, W), FAN, r_min_frac=0.9, r_max_frac=0.5, half_angle_frac=0.5)
    with pytest.raises(ScoringError, match="half_angle_frac"):
        fan_roi_mask((H, W), FAN, r_min_frac=0.1, r_max_frac=0.5, half_angle_frac=0.0)
    with pytest.raises(ScoringError, match="fan"):
        fan_roi_mask((H, W), np.array([0.0, 0.0, 2.0, 100.0]))
    with pytest.raises(ScoringError, match="fan"):
        fan_roi_mask((H, W), np.array([0.0, np.nan, 0.5, 100.0]))
    with pytest.raises(ScoringError, match="alpha"):
        score_s4c(np.zeros((H, W), np.uint8), np.ones((H, W), bool), alpha=1.5)


@settings(deadline=None, max_examples=25)
@given(
    seed=st.integers(0, 2**32 - 1),
    level=st.integers(0, 255),
    spread=st.integers(0, 120),
    alpha=st.floats(0.0, 1.0),
)
def test_scores_stay_in_range_for_any_image(seed: int, level: int, spread: int, alpha: float) -> None:
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal(level, spread + 1e-9, (64, 80)), 0, 255).astype(np.uint8)
    roi = fan_roi_mask(img.shape, np.array([-20.0, 39.5, 0.6, 90.0]))
    r = score_s4c(img, roi, alpha)
    assert 0.0 <= r.score <= 1.0 and 0.0 <= r.boundary <= 1.0 and 0.0 <= r.dark_fraction <= 1.0
    assert r.contrast == pytest.approx(r.otsu / 255.0)
    assert 0.0 <= score_intensity(img, roi) <= 1.0
