"""The Intel RealSense D405 as its datasheet states it: one table for the real driver (which modes it
accepts), the twin (what it renders) and perception's synthetic scenes.

Depth resolutions with the minimum depth each measures (min-Z: closer than that the stereo matcher has
no valid disparity) and the frame rates each offers; the horizontal field of view of the depth imager
(87°, square pixels), the stereo baseline (18 mm) and the depth unit (0.1 mm). Colour comes from the
depth imager, registered to depth, in the same mode. The ideal range is 7–50 cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HFOV_DEG = 87.0  # horizontal field of view of the depth (and colour) stream
BASELINE_M = 0.018  # stereo baseline B
DEPTH_SCALE_M = 1e-4  # metres per depth unit (the SDK's get_depth_scale() on a D405)


@dataclass(frozen=True)
class Resolution:
    """A depth resolution: width and height in pixels, its min-Z in metres, its frame rates (fps)."""

    width: int
    height: int
    min_z_m: float
    fps: tuple[int, ...]

    @property
    def name(self) -> str:
        return f"{self.width}x{self.height}"


_FAST = (5, 15, 30, 60, 90)
RESOLUTIONS: dict[str, Resolution] = {
    r.name: r
    for r in (
        Resolution(1280, 720, 0.100, (5, 15, 30)),
        Resolution(848, 480, 0.070, _FAST),
        Resolution(640, 360, 0.055, _FAST),
        Resolution(480, 270, 0.045, _FAST),
        Resolution(424, 240, 0.040, _FAST),
    )
}


def resolution(width: int, height: int) -> Resolution:
    """The D405 resolution ``width`` × ``height``; ValueError naming the valid ones otherwise."""
    found = RESOLUTIONS.get(f"{width}x{height}")
    if found is None:
        raise ValueError(f"{width}x{height} is not a D405 depth resolution; valid: {', '.join(RESOLUTIONS)}")
    return found


def intrinsics(width: int, height: int, principal_offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """(3, 3) pinhole K of a ``width`` × ``height`` depth stream (pixels): square pixels, HFOV_DEG
    horizontal field of view, the principal point at the image centre moved by ``principal_offset_px``."""
    f = (width / 2.0) / math.tan(math.radians(HFOV_DEG) / 2.0)
    cx = (width - 1) / 2.0 + principal_offset_px[0]
    cy = (height - 1) / 2.0 + principal_offset_px[1]
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
