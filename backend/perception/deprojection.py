"""Depth pixels to 3-D points in the camera optical frame (x right, y down, z forward), vectorised.

A pixel (row v, column u) with depth value d maps to ``z = d · depth_scale_m``,
``x = (u − cx) · z / fx``, ``y = (v − cy) · z / fy`` (pixel centres at integer coordinates; the D405
depth stream has no distortion). Points come back as an (N, 3) array in Fortran order — each coordinate
contiguous — which is what :func:`~backend.perception.fusion.fuse` and the fit read fastest.
"""

from __future__ import annotations

import math

import numpy as np

from backend.perception.errors import InvalidInput


def select_pixels(
    depth: np.ndarray, mask: np.ndarray | None = None, *, stride: int = 1, max_points: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (each (N,) int64) of the pixels to deproject.

    Every stride-th pixel in each direction starting at (0, 0) that has depth (> 0) and, when given,
    ``mask`` (H, W) bool True; when more than ``max_points`` remain, every k-th of them (in row-major
    order) with the smallest k that meets the budget.
    """
    if not (isinstance(depth, np.ndarray) and depth.ndim == 2):
        raise InvalidInput(f"depth must be an (H, W) array, got {getattr(depth, 'shape', None)}")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InvalidInput(f"stride must be an integer >= 1, got {stride!r}")
    if max_points is not None and (
        isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 1
    ):
        raise InvalidInput(f"max_points must be None or an integer >= 1, got {max_points!r}")
    keep = depth[::stride, ::stride] > 0
    if mask is not None:
        if not (isinstance(mask, np.ndarray) and mask.shape == depth.shape and mask.dtype == np.bool_):
            raise InvalidInput(
                f"mask must be a {depth.shape} bool array, got {getattr(mask, 'shape', None)} "
                f"{getattr(mask, 'dtype', type(mask).__name__)}"
            )
        keep &= mask[::stride, ::stride]
    return grid_pixels(keep, stride, max_points)


def grid_pixels(grid: np.ndarray, stride: int, max_points: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (each (N,) int64, full-image pixels) of the True elements of a stride-grid mask
    (element (i, j) is pixel (i·stride, j·stride)), thinned to ``max_points`` as :func:`select_pixels`."""
    idx = np.flatnonzero(grid)
    if max_points is not None and len(idx) > max_points:
        idx = idx[:: -(-len(idx) // max_points)]
    rows, cols = np.divmod(idx, grid.shape[1])
    if stride > 1:
        rows *= stride
        cols *= stride
    return rows, cols


def deproject_pixels(
    depth: np.ndarray, K: np.ndarray, depth_scale_m: float, rows: np.ndarray, cols: np.ndarray
) -> np.ndarray:
    """(N, 3) float32 points (m, camera optical frame, Fortran order) of the pixels ``rows``, ``cols``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InvalidInput(f"K must be a finite (3, 3) pinhole matrix with fx, fy > 0, got {K.tolist()}")
    if not (math.isfinite(depth_scale_m) and depth_scale_m > 0):
        raise InvalidInput(f"depth_scale_m must be a finite number > 0, got {depth_scale_m!r}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    out = np.empty((3, len(rows)), np.float32)
    z = out[2]
    np.multiply(depth[rows, cols], np.float32(depth_scale_m), out=z, casting="unsafe")
    np.subtract(cols, cx, out=out[0], casting="unsafe")
    out[0] *= np.float32(1.0 / fx)
    out[0] *= z
    np.subtract(rows, cy, out=out[1], casting="unsafe")
    out[1] *= np.float32(1.0 / fy)
    out[1] *= z
    return out.T


def deproject(
    depth: np.ndarray,
    K: np.ndarray,
    depth_scale_m: float,
    mask: np.ndarray | None = None,
    *,
    stride: int = 1,
    max_points: int | None = None,
) -> np.ndarray:
    """Deproject the valid (and masked) pixels of a depth image.

    Args:
        depth: (H, W) uint16 depth units, 0 = no data.
        K: (3, 3) pinhole intrinsics in pixels.
        depth_scale_m: metres per depth unit.
        mask: optional (H, W) bool; only True pixels are used.
        stride: use every stride-th pixel in each direction (from pixel (0, 0)).
        max_points: point budget; beyond it every k-th selected pixel is kept (see :func:`select_pixels`).

    Returns:
        (N, 3) float32 points in the camera optical frame, metres, in row-major pixel order (Fortran order).
    """
    rows, cols = select_pixels(depth, mask, stride=stride, max_points=max_points)
    return deproject_pixels(depth, K, depth_scale_m, rows, cols)
