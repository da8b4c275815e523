"""Ultrasound configs: one frozen dataclass per backend, registered by type name.

``grabber`` reads a frame grabber (a V4L2 device path such as ``/dev/video0`` or an index);
``replay`` reads a video file or a folder of images. Both crop the scanner's picture to the image
area, convert it to grayscale and attach the pixel spacing and fan geometry.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from drivers.base import DeviceConfig, DriverConfigError

IMAGE_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg", ".pgm")
_CAPTURE_RE = re.compile(r"^(\d+)x(\d+)@(\d+(?:\.\d+)?)$")


@dataclass(frozen=True)
class CaptureMode:
    """A frame-grabber mode: width, height (pixels), fps."""

    width: int
    height: int
    fps: float

    def __str__(self) -> str:
        return f"{self.width}x{self.height}@{self.fps:g}"


def parse_capture(text: str) -> CaptureMode:
    """Parse ``"1920x1080@30"``."""
    m = _CAPTURE_RE.match(text.strip())
    if m is None or int(m.group(1)) <= 0 or int(m.group(2)) <= 0 or float(m.group(3)) <= 0:
        raise DriverConfigError(
            f"capture mode {text!r} is not WIDTHxHEIGHT@FPS with positive numbers, e.g. 1920x1080@30"
        )
    return CaptureMode(int(m.group(1)), int(m.group(2)), float(m.group(3)))


@dataclass(frozen=True, kw_only=True)
class UltrasoundConfig(DeviceConfig):
    """Common to every ultrasound backend.

    spacing_m: (2,) metres per pixel along rows (depth) and columns (lateral), both > 0.
    crop: (x, y, width, height) in source pixels of the image area, or None for the whole picture.
    fan: (apex_row_px, apex_col_px, half_angle_rad, max_radius_px) in cropped-image pixels, or None
        for a sector from the top centre that reaches the bottom corners of the cropped image.
    frame_timeout_s: how long a live source may deliver nothing before :meth:`read` raises.
    """

    KIND = "ultrasound"
    spacing_m: tuple[float, float]
    crop: tuple[int, int, int, int] | None = None
    fan: tuple[float, float, float, float] | None = None
    frame_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if len(self.spacing_m) != 2 or not all(math.isfinite(s) and 0 < s < 0.01 for s in self.spacing_m):
            raise DriverConfigError(
                f"pixel spacing {self.spacing_m!r} m must be two numbers in (0, 0.01) m (rows, columns), e.g. 0.3 mm"
            )
        if self.crop is not None:
            x, y, w, h = self.crop
            if x < 0 or y < 0 or w <= 0 or h <= 0:
                raise DriverConfigError(
                    f"crop {self.crop!r} must be x >= 0, y >= 0, width > 0, height > 0 pixels"
                )
        if self.fan is not None:
            _row, _col, half, radius = self.fan
            if not all(math.isfinite(v) for v in self.fan) or not 0 < half < math.pi / 2 or radius <= 0:
                raise DriverConfigError(
                    f"fan {self.fan!r} must be finite apex row, apex column, a half angle in (0, 90) degrees "
                    "and a radius > 0 pixels"
                )
        if not self.frame_timeout_s > 0:
            raise DriverConfigError(f"frame timeout {self.frame_timeout_s!r} s must be > 0")


@UltrasoundConfig.register("grabber", "drivers.ultrasound.grabber:GrabberUltrasound")
@dataclass(frozen=True, kw_only=True)
class GrabberConfig(UltrasoundConfig):
    """A live frame grabber. device: ``/dev/videoN`` or an index ``N``; capture: mode to request."""

    device: str
    capture: CaptureMode | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.device.isdigit() and not self.device.startswith("/dev/"):
            raise DriverConfigError(f"grabber device {self.device!r} is not a /dev/videoN path or an index N")

    @property
    def source(self) -> str | int:
        """What cv2.VideoCapture opens: an index or a device path."""
        return int(self.device) if self.device.isdigit() else self.device


@UltrasoundConfig.register("replay", "drivers.ultrasound.grabber:ReplayUltrasound")
@dataclass(frozen=True, kw_only=True)
class UltrasoundReplayConfig(UltrasoundConfig):
    """A recorded scan. file: a video file (any format OpenCV reads) or a folder of images, played in
    name order. fps: playback rate; None uses the video's own rate (required for a folder).
    loop: start again at the end instead of finishing."""

    file: Path
    fps: float | None = None
    loop: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.file.exists():
            raise DriverConfigError(
                f"replay source {str(self.file)!r} does not exist (a video file or a folder of images)"
            )
        if self.fps is not None and not (math.isfinite(self.fps) and self.fps > 0):
            raise DriverConfigError(f"fps {self.fps!r} must be > 0")
        if self.file.is_dir():
            if self.fps is None:
                raise DriverConfigError(
                    f"replaying the folder {str(self.file)!r} needs --fps (a folder has no frame rate)"
                )
            if not self.images():
                raise DriverConfigError(
                    f"folder {str(self.file)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})"
                )

    def images(self) -> list[Path]:
        """The folder's image files in name order (empty for a video file)."""
        if not self.file.is_dir():
            return []
        return sorted(p for p in self.file.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
