"""Per-camera foreground mask: depth truncation and a colour test that keeps skin (paper section II.C).

The colour test is a box in HSV: a hue window on the colour wheel (warm skin tones, wrapping through
red), a saturation window that drops neutral greys and whites (the probe housing) and a value window
that drops dark pixels (the background). Depth truncation keeps ``z_min_m ≤ z ≤ z_max_m`` and drops
pixels without depth (0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from backend.perception.errors import InvalidInput


@dataclass(frozen=True)
class MaskConfig:
    """Thresholds of :func:`mask_frame`.

    z_min_m, z_max_m: depth window (m); the D405 works from 0.07 m to 0.50 m.
    use_color: apply the colour test (False: depth truncation only).
    hue_min_deg, hue_max_deg: hue window in degrees of the colour wheel (the usual unit of hue, not a
        geometric angle); when hue_min_deg > hue_max_deg the window wraps through red (0°).
    sat_min, sat_max: saturation window in [0, 1] (0 = grey/white, 1 = pure colour).
    val_min, val_max: value (brightness) window in [0, 1].
    """

    z_min_m: float = 0.07
    z_max_m: float = 0.50
    use_color: bool = True
    hue_min_deg: float = 340.0
    hue_max_deg: float = 45.0
    sat_min: float = 0.15
    sat_max: float = 0.85
    val_min: float = 0.20
    val_max: float = 1.00

    def __post_init__(self) -> None:
        if not (
            math.isfinite(self.z_min_m) and math.isfinite(self.z_max_m) and 0 <= self.z_min_m < self.z_max_m
        ):
            raise InvalidInput(
                f"mask depth window must satisfy 0 <= z_min_m < z_max_m, got [{self.z_min_m}, {self.z_max_m}] m"
            )
        for name in ("hue_min_deg", "hue_max_deg"):
            v = getattr(self, name)
            if not 0.0 <= v <= 360.0:
                raise InvalidInput(f"mask {name} must be in [0, 360] degrees, got {v!r}")
        for lo, hi in (("sat_min", "sat_max"), ("val_min", "val_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if not 0.0 <= a <= b <= 1.0:
                raise InvalidInput(f"mask {lo}/{hi} must satisfy 0 <= {lo} <= {hi} <= 1, got {a!r}, {b!r}")

    def depth_units(self, depth_scale_m: float) -> tuple[int, int]:
        """The depth window in depth units [lo, hi] (inclusive; never 0, which means no data)."""
        lo = max(1, math.ceil(self.z_min_m / depth_scale_m - 1e-9))
        hi = min(65535, math.floor(self.z_max_m / depth_scale_m + 1e-9))
        return lo, hi

    def hsv_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The colour test as one or two (lower, upper) uint8 boxes in OpenCV's full-range HSV
        (hue 0–255 for 0–360°, saturation and value 0–255)."""
        s = (round(self.sat_min * 255), round(self.sat_max * 255))
        v = (round(self.val_min * 255), round(self.val_max * 255))
        h_lo = min(255, round(self.hue_min_deg * 256 / 360))
        h_hi = min(255, round(self.hue_max_deg * 256 / 360))

        def box(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
            return np.array([a, s[0], v[0]], np.uint8), np.array([b, s[1], v[1]], np.uint8)

        if h_lo <= h_hi:
            return [box(h_lo, h_hi)]
        return [box(h_lo, 255), box(0, h_hi)]


def mask_frame(
    depth: np.ndarray, color: np.ndarray, depth_scale_m: float, cfg: MaskConfig, *, stride: int = 1
) -> np.ndarray:
    """Foreground mask of one RGB-D frame: valid depth inside the window and (optionally) skin colour.

    Args:
        depth: (H, W) uint16 depth units (0 = no data); metres = value · depth_scale_m.
        color: (H, W, 3) uint8 RGB registered to depth.
        depth_scale_m: metres per depth unit.
        cfg: thresholds.
        stride: classify only every stride-th pixel in each direction; each stride × stride block of the
            returned mask takes the value of its top-left pixel (the pixel :func:`deproject` uses with
            the same stride).

    Returns:
        (H, W) bool, True where the pixel is kept.
    """
    return expand_grid(mask_grid(depth, color, depth_scale_m, cfg, stride=stride), stride, depth.shape)


def mask_grid(
    depth: np.ndarray, color: np.ndarray, depth_scale_m: float, cfg: MaskConfig, *, stride: int = 1
) -> np.ndarray:
    """The mask of :func:`mask_frame` on the stride grid only: (ceil(H/stride), ceil(W/stride)) bool,
    element (i, j) for pixel (i·stride, j·stride)."""
    if not (isinstance(depth, np.ndarray) and depth.ndim == 2 and depth.dtype == np.uint16):
        raise InvalidInput(
            f"depth must be an (H, W) uint16 array, got {getattr(depth, 'shape', None)} "
            f"{getattr(depth, 'dtype', type(depth).__name__)}"
        )
    if not (isinstance(color, np.ndarray) and color.shape == (*depth.shape, 3) and color.dtype == np.uint8):
        raise InvalidInput(
            f"color must be an {(*depth.shape, 3)} uint8 array, got {getattr(color, 'shape', None)} "
            f"{getattr(color, 'dtype', type(color).__name__)}"
        )
    if not (math.isfinite(depth_scale_m) and depth_scale_m > 0):
        raise InvalidInput(f"depth_scale_m must be a finite number > 0, got {depth_scale_m!r}")
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise InvalidInput(f"stride must be an integer >= 1, got {stride!r}")
    lo, hi = cfg.depth_units(depth_scale_m)
    keep = cv2.inRange(_grid(depth, stride), lo, hi)
    if cfg.use_color:
        hsv = cv2.cvtColor(_grid(color, stride), cv2.COLOR_RGB2HSV_FULL)
        boxes = cfg.hsv_boxes()
        skin = cv2.inRange(hsv, *boxes[0])
        if len(boxes) > 1:
            skin = cv2.bitwise_or(skin, cv2.inRange(hsv, *boxes[1]))
        keep = cv2.bitwise_and(keep, skin)
    np.right_shift(keep, 7, out=keep)  # 255 → 1
    return keep.view(np.bool_)


def _grid(image: np.ndarray, stride: int) -> np.ndarray:
    """Every stride-th pixel of ``image`` in each direction from (0, 0), contiguous."""
    if stride == 1:
        return image
    H, W = image.shape[:2]
    if H % stride == 0 and W % stride == 0:
        # nearest-neighbour downscaling by an integer factor picks exactly pixels (i·s, j·s), and is
        # several times faster than numpy's strided copy of a colour image
        return cv2.resize(image, (W // stride, H // stride), interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(image[::stride, ::stride])


def expand_grid(grid: np.ndarray, stride: int, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool mask whose stride × stride blocks take the value of ``grid`` (a stride-grid mask)."""
    if stride == 1:
        return grid
    H, W = shape
    hs, ws = grid.shape
    full = cv2.resize(grid.view(np.uint8), (ws * stride, hs * stride), interpolation=cv2.INTER_NEAREST)
    if full.shape != (H, W):
        full = np.ascontiguousarray(full[:H, :W])
    return full.view(np.bool_)
