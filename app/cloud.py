"""Point-cloud display: decimation to a bandwidth budget and the colourings the operator can choose.

viser sends point positions as float16 (3 × 2 bytes) and colours as uint8 (3 bytes): 9 bytes per
point per update, to every connected browser.
"""

from __future__ import annotations

import cv2
import numpy as np

from app.quadric import height_in_fit_frame, to_fit_frame

BYTES_PER_POINT = 9
COLOURINGS = ("texture", "height", "fit residual")


def point_budget(bytes_per_s: float, rate_hz: float, *, max_points: int) -> int:
    """Points per update that keep one browser's cloud stream within ``bytes_per_s`` at ``rate_hz``,
    capped at ``max_points``."""
    if bytes_per_s <= 0 or rate_hz <= 0 or max_points < 1:
        raise ValueError(
            f"budget {bytes_per_s} B/s, rate {rate_hz} Hz and max_points {max_points} must all be positive"
        )
    return int(min(max_points, bytes_per_s / (BYTES_PER_POINT * rate_hz)))


def decimate(points: np.ndarray, colors: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``max_points`` of ``points`` (N, 3) and ``colors`` (N, 3), taken at a uniform stride so
    the subset covers the whole cloud and stays the same from frame to frame for a steady cloud."""
    n = len(points)
    if n <= max_points:
        return points, colors
    idx = np.linspace(0, n - 1, max_points).astype(np.int64)
    return points[idx], colors[idx]


def colormap(values: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] → (N, 3) uint8 RGB, turbo colour map (blue low, red high)."""
    v = np.clip(values, 0.0, 1.0)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[(v * 255).astype(np.uint8)]


def height_colors(points_b: np.ndarray) -> np.ndarray:
    """Colour by height along {b} z, stretched over the 2nd–98th percentile of the cloud."""
    if len(points_b) == 0:
        return np.zeros((0, 3), np.uint8)
    z = points_b[:, 2].astype(np.float64)
    lo, hi = np.percentile(z, [2.0, 98.0])
    return colormap((z - lo) / max(hi - lo, 1e-6))


def residual_colors(
    points_b: np.ndarray, T_b_l: np.ndarray, coeffs: np.ndarray, *, scale_m: float
) -> np.ndarray:
    """Colour by the distance of each point from the fitted surface along the fit frame's z,
    0 (blue) to ``scale_m`` and beyond (red)."""
    if len(points_b) == 0:
        return np.zeros((0, 3), np.uint8)
    p_l = to_fit_frame(points_b.astype(np.float64), T_b_l)
    residual = np.abs(p_l[:, 2] - height_in_fit_frame(coeffs, p_l[:, 0], p_l[:, 1]))
    return colormap(residual / scale_m)
