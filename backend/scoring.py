"""B-mode image scores over a fan-shaped region of interest: equations 6 and 11 of the method.

Pure functions on (H, W) uint8 images; no state, no clock.

- :func:`fan_roi_mask`: the ROI, an annular sector of the imaging fan described by ``BmodeFrame.fan``.
- :func:`score_intensity`: equation 6, the mean ROI intensity, divided by 255 so it lies in [0, 1].
- :func:`score_s4c`: equation 11, ``alpha · S_contrast + (1 - alpha) · S_boundary`` with
  ``S_contrast = otsu / 255`` (Otsu's threshold of the ROI pixels, :func:`otsu_threshold`) and ``S_boundary`` the mean Sobel
  gradient magnitude on the boundary of the dark region (ROI pixels below 80 % of the Otsu threshold),
  divided by :data:`SOBEL_FULL_STEP` and clipped to 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

#: Sobel (3 × 3, ksize=3) gradient magnitude of an ideal 0 → 255 step edge: 4 · 255. S_boundary = 1 there.
SOBEL_FULL_STEP = 4.0 * 255.0
#: The dark region is the ROI below this fraction of the Otsu threshold (the method's 80 %).
DARK_FRACTION_OF_OTSU = 0.8


class ScoringError(ValueError):
    """An image, fan or ROI that cannot be scored (wrong dtype, shape, values or an empty ROI)."""


@dataclass(frozen=True)
class ScoreResult:
    """Equation 11 and its parts.

    score: alpha · contrast + (1 - alpha) · boundary, in [0, 1].
    contrast: S_contrast = otsu / 255.
    boundary: S_boundary = mean Sobel magnitude on the dark region's boundary / SOBEL_FULL_STEP, in [0, 1]
        (0 when the dark region has no boundary inside the ROI).
    otsu: Otsu's threshold of the ROI pixels (grey levels, 0–255).
    dark_fraction: share of the ROI pixels in the dark region, in [0, 1].
    """

    score: float
    contrast: float
    boundary: float
    otsu: float
    dark_fraction: float


def _check_image(img: np.ndarray) -> np.ndarray:
    if not isinstance(img, np.ndarray):
        raise ScoringError(f"img must be a numpy array, got {type(img).__name__}")
    if img.dtype != np.uint8:
        raise ScoringError(f"img must be uint8 (log-compressed B-mode), got dtype {img.dtype}")
    if img.ndim != 2 or min(img.shape) < 3:
        raise ScoringError(f"img must be a (H, W) image with H, W >= 3, got shape {img.shape}")
    return img


def _check_roi(roi: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if not isinstance(roi, np.ndarray) or roi.dtype != np.bool_:
        got = roi.dtype if isinstance(roi, np.ndarray) else type(roi).__name__
        raise ScoringError(f"roi must be a bool array, got {got}")
    if roi.shape != shape:
        raise ScoringError(f"roi shape {roi.shape} differs from the image shape {shape}")
    if not roi.any():
        raise ScoringError("the ROI is empty: no pixel to score (check the fan and the ROI fractions)")
    return roi


def otsu_threshold(values: np.ndarray) -> float:
    """Otsu's threshold (grey levels) of uint8 ``values`` (any shape): the level t maximising the
    between-class variance of {v <= t} and {v > t}.

    When a range of levels maximises it equally (two classes separated by empty grey levels) the middle
    of that range is returned, not its lower end, so the threshold sits between the classes. 0 for a
    constant image.
    """
    hist = np.bincount(np.asarray(values, dtype=np.uint8).ravel(), minlength=256).astype(np.float64)
    total = hist.sum()
    levels = np.arange(256, dtype=np.float64)
    w0 = np.cumsum(hist)
    m0 = np.cumsum(hist * levels)
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (m0[-1] * w0 - total * m0) ** 2 / (w0 * w1)
    between[(w0 == 0) | (w1 == 0)] = 0.0
    best = between.max()
    if best <= 0.0:
        return 0.0
    ties = np.flatnonzero(between >= best * (1.0 - 1e-12))
    return 0.5 * float(ties[0] + ties[-1])


def fan_roi_mask(
    shape: tuple[int, int],
    fan: np.ndarray,
    *,
    r_min_frac: float = 0.5,
    r_max_frac: float = 0.9,
    half_angle_frac: float = 0.6,
) -> np.ndarray:
    """The fan-shaped region of interest.

    Args:
        shape: (H, W) of the image.
        fan: (4,) [apex_row_px, apex_col_px, half_angle_rad, max_radius_px] as in ``BmodeFrame.fan``.
        r_min_frac, r_max_frac: the ROI's radial band, as fractions of ``max_radius_px`` measured from the
            apex (0 <= r_min_frac < r_max_frac <= 1). The defaults frame the depths of a subcostal heart
            on a curvilinear probe.
        half_angle_frac: the ROI's half-angle as a fraction of the fan's, in (0, 1].
    Returns:
        (H, W) bool, True inside the ROI.
    """
    if len(shape) != 2 or any(int(n) != n or n < 1 for n in shape):
        raise ScoringError(f"shape must be (H, W) positive integers, got {shape!r}")
    fan = np.asarray(fan, dtype=np.float64)
    if fan.shape != (4,) or not np.isfinite(fan).all():
        raise ScoringError(
            f"fan must be 4 finite numbers [apex_row, apex_col, half_angle, max_radius], got {fan}"
        )
    apex_row, apex_col, half_angle, max_radius = fan.tolist()
    if not 0.0 < half_angle < math.pi / 2 or max_radius <= 0.0:
        raise ScoringError(f"fan needs 0 < half_angle_rad < pi/2 and max_radius_px > 0, got {fan.tolist()}")
    if not 0.0 <= r_min_frac < r_max_frac <= 1.0:
        raise ScoringError(f"need 0 <= r_min_frac < r_max_frac <= 1, got {r_min_frac!r} and {r_max_frac!r}")
    if not 0.0 < half_angle_frac <= 1.0:
        raise ScoringError(f"half_angle_frac must be in (0, 1], got {half_angle_frac!r}")
    rows = np.arange(shape[0], dtype=np.float64)[:, None] - apex_row
    cols = np.arange(shape[1], dtype=np.float64)[None, :] - apex_col
    r = np.hypot(rows, cols)
    angle = np.abs(np.arctan2(cols, rows))
    return (
        (r >= r_min_frac * max_radius)
        & (r <= r_max_frac * max_radius)
        & (angle <= half_angle_frac * half_angle)
    )


def score_intensity(img: np.ndarray, roi: np.ndarray) -> float:
    """Equation 6: the mean intensity of the ROI pixels of ``img`` (H, W) uint8, divided by 255 (in [0, 1])."""
    img = _check_image(img)
    roi = _check_roi(roi, img.shape)
    return float(img[roi].mean()) / 255.0


def score_s4c(img: np.ndarray, roi: np.ndarray, alpha: float = 0.5) -> ScoreResult:
    """Equation 11: the subcostal four-chamber view score of ``img`` (H, W) uint8 over ``roi`` (H, W) bool.

    The dark region is the ROI pixels below ``0.8 · otsu``; its boundary is the dark pixels with a
    4-neighbour in the ROI that is not dark (the edge of the ROI itself is not a boundary). The Sobel
    magnitude is that of ``cv2.Sobel`` (3 × 3) on the whole image.

    Args:
        alpha: weight of the contrast term, in [0, 1].
    """
    img = _check_image(img)
    roi = _check_roi(roi, img.shape)
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0.0 <= alpha <= 1.0:
        raise ScoringError(f"alpha must be a number in [0, 1], got {alpha!r}")
    values = img[roi]
    otsu = otsu_threshold(values)
    dark = roi & (img < DARK_FRACTION_OF_OTSU * otsu)
    dark_fraction = float(dark.sum()) / float(values.size)
    bright = (roi & ~dark).astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    boundary = dark & cv2.dilate(bright, cross, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    if boundary.any():
        gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
        # the gradients are whole numbers; the magnitude in float64 on the boundary pixels only is
        # exact to rounding and does not depend on how a library vectorises over its buffer
        bx, by = gx[boundary].astype(np.float64), gy[boundary].astype(np.float64)
        s_boundary = min(1.0, float(np.sqrt(bx * bx + by * by).mean()) / SOBEL_FULL_STEP)
    else:
        s_boundary = 0.0
    contrast = otsu / 255.0
    return ScoreResult(
        score=alpha * contrast + (1.0 - alpha) * s_boundary,
        contrast=contrast,
        boundary=s_boundary,
        otsu=otsu,
        dark_fraction=dark_fraction,
    )
