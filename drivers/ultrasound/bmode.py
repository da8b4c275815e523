"""Turn a captured scanner picture into a :class:`bus.messages.BmodeFrame`: crop, grayscale, geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np

from bus.messages import BmodeFrame
from drivers.base import DriverConfigError
from drivers.ultrasound.configs import UltrasoundConfig


def default_fan(height: int, width: int) -> tuple[float, float, float, float]:
    """The fan used when none is configured: apex at the top centre of the (cropped) image, reaching
    its bottom corners. Returns (apex_row_px, apex_col_px, half_angle_rad, max_radius_px)."""
    half_w = width / 2.0
    return (0.0, (width - 1) / 2.0, math.atan2(half_w, height), math.hypot(height, half_w))


def crop_gray(image: np.ndarray, crop: tuple[int, int, int, int] | None) -> np.ndarray:
    """(H, W) uint8 grayscale of ``image`` ((H, W) gray, (H, W, 3) BGR or (H, W, 4) BGRA, uint8),
    cut to ``crop`` = (x, y, width, height); the crop must lie inside the picture."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise DriverConfigError(
            f"captured picture has dtype {image.dtype} and shape {image.shape}; expected 8-bit gray or BGR"
        )
    h, w = image.shape[:2]
    if crop is not None:
        x, y, cw, ch = crop
        if x + cw > w or y + ch > h:
            raise DriverConfigError(f"crop {crop!r} (x, y, width, height) exceeds the {w}x{h} picture")
        image = image[y : y + ch, x : x + cw]
    if image.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(image.shape[2])
        if code is None:
            raise DriverConfigError(f"captured picture has {image.shape[2]} channels; expected 1, 3 or 4")
        image = cv2.cvtColor(image, code)
    return np.ascontiguousarray(image)


def to_bmode(image: np.ndarray, config: UltrasoundConfig, *, seq: int, stamp_s: float) -> BmodeFrame:
    """The B-mode frame for one captured picture, with the config's crop, spacing and fan."""
    pixels = crop_gray(image, config.crop)
    fan = config.fan if config.fan is not None else default_fan(*pixels.shape)
    return BmodeFrame(
        seq=seq,
        stamp_s=stamp_s,
        pixels=pixels,
        pixel_spacing_m=np.asarray(config.spacing_m, dtype="<f8"),
        fan=np.asarray(fan, dtype="<f8"),
    )
