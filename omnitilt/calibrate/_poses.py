"""Where the calibration procedures put the probe: pure geometry, every pose a (4, 4) T_b_p of the
probe tip in {b}, the probe pointing down (probe z along −z_b) and then turned.

- :func:`board_poses`: the probe axis through the board's centre, the tip ``height`` above it, turned
  about its own axis (yaw) and tilted about its x and y: views from many directions, so that the
  relative rotations between poses turn about every axis (what hand-eye conditioning needs).
- :func:`pivot_poses`: the tip on the divot, the probe tilted away from vertical about a horizontal
  axis that goes round the divot, and turned about its own axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class BoardPoseRanges:
    """Ranges of :func:`board_poses`: height of the tip above the board (m), tilt about probe x and
    y (± deg), yaw about probe z (± deg) around ``x_axis_b`` (probe x of the untilted pose, in {b})."""

    height_m: tuple[float, float] = (0.03, 0.07)
    tilt_deg: float = 20.0
    yaw_deg: float = 60.0
    x_axis_b: tuple[float, float, float] = (1.0, 0.0, 0.0)


@dataclass(frozen=True)
class PivotRanges:
    """Ranges of :func:`pivot_poses`: tilt from vertical (deg), yaw about probe z (± deg)."""

    tilt_deg: tuple[float, float] = (10.0, 30.0)
    yaw_deg: float = 45.0
    x_axis_b: tuple[float, float, float] = (1.0, 0.0, 0.0)


def _rotvec(axis: Sequence[float] | np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle_rad)[0]


def down(x_axis_b: tuple[float, float, float]) -> np.ndarray:
    """(3, 3) the probe pointing down (z = −z_b) with x along ``x_axis_b`` (projected off vertical)."""
    x = np.array(x_axis_b, dtype=float)
    x[2] = 0.0
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def board_poses(
    centre_b: np.ndarray, n: int, rng: np.random.Generator, ranges: BoardPoseRanges
) -> list[np.ndarray]:
    """``n`` probe poses (4, 4) looking at the board centre ``centre_b`` (3,) m, drawn from ``rng``
    with stratified yaw (evenly spread, then shuffled) and uniform tilts and heights."""
    R0 = down(ranges.x_axis_b)
    yaws = np.linspace(-ranges.yaw_deg, ranges.yaw_deg, n) if n > 1 else np.zeros(1)
    yaws = rng.permutation(yaws)
    out = []
    for yaw in yaws:
        a, b = rng.uniform(-ranges.tilt_deg, ranges.tilt_deg, 2)
        h = rng.uniform(*ranges.height_m)
        R = (
            R0
            @ _rotvec([0, 0, 1], math.radians(yaw))
            @ _rotvec([1, 0, 0], math.radians(a))
            @ _rotvec([0, 1, 0], math.radians(b))
        )
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.asarray(centre_b, dtype=float) - h * R[:, 2]
        out.append(T)
    return out


def pivot_poses(
    divot_b: np.ndarray, n: int, rng: np.random.Generator, ranges: PivotRanges
) -> list[np.ndarray]:
    """``n`` probe poses (4, 4) with the tip on ``divot_b`` (3,) m: tilted by an angle in
    ``ranges.tilt_deg`` about a horizontal axis at azimuth i·360°/n (plus a random part), yawed."""
    R0 = down(ranges.x_axis_b)
    out = []
    for i in range(n):
        azimuth = 2.0 * math.pi * (i + rng.uniform(-0.25, 0.25)) / n
        axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        tilt = math.radians(rng.uniform(*ranges.tilt_deg))
        yaw = math.radians(rng.uniform(-ranges.yaw_deg, ranges.yaw_deg))
        T = np.eye(4)
        T[:3, :3] = _rotvec(axis, tilt) @ R0 @ _rotvec([0, 0, 1], yaw)
        T[:3, 3] = divot_b
        out.append(T)
    return out
