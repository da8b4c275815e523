"""The Intel RealSense D405 depth modes and their minimum depth (min-Z).

A mode is ``WIDTHxHEIGHT@FPS`` of the depth stream; the colour stream uses the same mode (on the D405
colour comes from the depth imager, already registered to depth). Below min-Z the stereo matcher has
no valid disparity, so depth closer than that is not a measurement. The ideal range is 7–50 cm.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from drivers.base import DriverConfigError

#: min-Z in metres per depth resolution (width, height).
MIN_Z_M: dict[tuple[int, int], float] = {
    (1280, 720): 0.100,
    (848, 480): 0.070,
    (640, 360): 0.055,
    (480, 270): 0.045,
    (424, 240): 0.040,
}
#: Frame rates the D405 offers; not every rate exists at every resolution (the SDK has the last word).
FPS: tuple[int, ...] = (5, 15, 30, 60, 90)

_MODE_RE = re.compile(r"^(\d+)x(\d+)@(\d+)$")


def _resolutions() -> str:
    return ", ".join(f"{w}x{h}" for w, h in MIN_Z_M)


def min_z_m(width: int, height: int) -> float:
    """min-Z (m) of a D405 depth resolution; the error lists the D405 resolutions."""
    try:
        return MIN_Z_M[(width, height)]
    except KeyError:
        raise DriverConfigError(
            f"{width}x{height} is not a D405 depth resolution; valid: {_resolutions()}"
        ) from None


@dataclass(frozen=True)
class D405Mode:
    """A depth (and colour) stream mode: width, height in pixels, fps in frames per second."""

    width: int
    height: int
    fps: int

    def __post_init__(self) -> None:
        min_z_m(self.width, self.height)
        if self.fps not in FPS:
            raise DriverConfigError(
                f"{self.fps} fps is not a D405 frame rate; valid: {', '.join(map(str, FPS))}"
            )

    @property
    def min_z_m(self) -> float:
        return min_z_m(self.width, self.height)

    def __str__(self) -> str:
        return f"{self.width}x{self.height}@{self.fps}"


def parse_mode(text: str) -> D405Mode:
    """Parse ``"848x480@30"``; the error shows the expected form and the valid resolutions and rates."""
    m = _MODE_RE.match(text.strip())
    if m is None:
        raise DriverConfigError(
            f"mode {text!r} is not WIDTHxHEIGHT@FPS (e.g. 848x480@30); resolutions: {_resolutions()}; "
            f"fps: {', '.join(map(str, FPS))}"
        )
    return D405Mode(int(m.group(1)), int(m.group(2)), int(m.group(3)))
