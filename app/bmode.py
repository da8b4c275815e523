"""The B-mode picture the console shows: the scanner's frame with the imaging fan, the scoring ROI
(orange, as in the paper's figures), the current score and a depth scale.

Pixel coordinates are (row, col) of the B-mode image; the fan of :class:`bus.messages.BmodeFrame`
is ``[apex_row_px, apex_col_px, half_angle_rad, max_radius_px]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from app.errors import ConsoleError

ROI_COLOUR = (255, 140, 0)
FAN_COLOUR = (90, 90, 90)
TEXT_COLOUR = (235, 235, 235)


class RoiError(ConsoleError, ValueError):
    """A scoring-ROI description the console cannot draw (names the field and what is expected)."""


@dataclass(frozen=True)
class FanRoi:
    """An annular sector of the fan: radii (px from the apex) and a half angle about the fan's axis.

    Parsed from the backend's description ``{"apex_row_px", "apex_col_px", "r_min_px", "r_max_px",
    "half_angle_rad"}`` (the ``roi`` entry of the status reply).
    """

    apex_row_px: float
    apex_col_px: float
    r_min_px: float
    r_max_px: float
    half_angle_rad: float

    @classmethod
    def from_json(cls, data: Any) -> FanRoi:
        if not isinstance(data, dict):
            raise RoiError(f"the ROI must be a JSON object, got {type(data).__name__}")
        values: dict[str, float] = {}
        for name in ("apex_row_px", "apex_col_px", "r_min_px", "r_max_px", "half_angle_rad"):
            v = data.get(name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise RoiError(f"ROI field {name!r} must be a finite number, got {v!r}")
            values[name] = float(v)
        if not 0 <= values["r_min_px"] < values["r_max_px"]:
            raise RoiError(f"ROI radii must satisfy 0 <= r_min_px < r_max_px, got {values}")
        if not 0 < values["half_angle_rad"] < math.pi / 2:
            raise RoiError(f"ROI half_angle_rad must lie in (0, π/2), got {values['half_angle_rad']}")
        return cls(**values)


def _sector(apex_rc: tuple[float, float], r0: float, r1: float, half: float, n: int = 48) -> np.ndarray:
    """Closed outline of an annular sector pointing down the image, as (M, 2) int32 (x=col, y=row)."""
    angles = np.linspace(-half, half, n)
    outer = np.stack([apex_rc[1] + r1 * np.sin(angles), apex_rc[0] + r1 * np.cos(angles)], axis=1)
    inner = np.stack([apex_rc[1] + r0 * np.sin(angles[::-1]), apex_rc[0] + r0 * np.cos(angles[::-1])], axis=1)
    return np.round(np.concatenate([outer, inner])).astype(np.int32)


def render_bmode(
    pixels: np.ndarray,
    fan: np.ndarray,
    pixel_spacing_m: np.ndarray,
    *,
    roi: FanRoi | None,
    caption: str,
    max_width_px: int = 640,
) -> np.ndarray:
    """The frame as an (H', W', 3) uint8 RGB picture, at most ``max_width_px`` wide.

    pixels: (H, W) uint8. The fan outline is grey, the ROI orange; ``caption`` (one line) goes on a
    strip above the image; a centimetre depth scale runs down the left edge.
    """
    h, w = pixels.shape
    scale = min(1.0, max_width_px / w)
    img = (
        pixels
        if scale == 1.0
        else cv2.resize(pixels, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    )
    rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    apex = (float(fan[0]) * scale, float(fan[1]) * scale)
    cv2.polylines(
        rgb, [_sector(apex, 0.0, float(fan[3]) * scale, float(fan[2]))], True, FAN_COLOUR, 1, cv2.LINE_AA
    )
    if roi is not None:
        outline = _sector(
            (roi.apex_row_px * scale, roi.apex_col_px * scale),
            roi.r_min_px * scale,
            roi.r_max_px * scale,
            roi.half_angle_rad,
        )
        cv2.polylines(rgb, [outline], True, ROI_COLOUR, 2, cv2.LINE_AA)
    row_m = float(pixel_spacing_m[0]) / scale
    if row_m > 0:
        step_px = 0.01 / row_m  # one centimetre
        k = 0
        while k * step_px < rgb.shape[0]:
            y = round(k * step_px)
            length = 10 if k % 5 == 0 else 5
            cv2.line(rgb, (0, y), (length, y), TEXT_COLOUR, 1)
            if k % 5 == 0 and k > 0:
                cv2.putText(
                    rgb, f"{k} cm", (12, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, TEXT_COLOUR, 1, cv2.LINE_AA
                )
            k += 1
    strip = np.full((22, rgb.shape[1], 3), 24, np.uint8)
    cv2.putText(strip, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT_COLOUR, 1, cv2.LINE_AA)
    return np.concatenate([strip, rgb], axis=0)
