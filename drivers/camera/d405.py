"""D405 stream modes ``WIDTHxHEIGHT@FPS`` as the driver accepts them, checked against the datasheet
table in :mod:`bus.d405` (resolutions, their min-Z and frame rates). The colour stream uses the same
mode (on the D405 colour comes from the depth imager, already registered to depth).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from bus import d405
from drivers.base import DriverConfigError

#: Frame rates the D405 offers at some resolution (each resolution's own are in bus.d405).
FPS: tuple[int, ...] = tuple(sorted({f for r in d405.RESOLUTIONS.values() for f in r.fps}))

_MODE_RE = re.compile(r"^(\d+)x(\d+)@(\d+)$")


def _resolutions() -> str:
    return ", ".join(d405.RESOLUTIONS)


def min_z_m(width: int, height: int) -> float:
    """min-Z (m) of a D405 depth resolution; the error lists the D405 resolutions."""
    try:
        return d405.resolution(width, height).min_z_m
    except ValueError as exc:
        raise DriverConfigError(str(exc)) from None


@dataclass(frozen=True)
class D405Mode:
    """A depth (and colour) stream mode: width, height in pixels, fps in frames per second."""

    width: int
    height: int
    fps: int

    def __post_init__(self) -> None:
        min_z_m(self.width, self.height)
        rates = d405.resolution(self.width, self.height).fps
        if self.fps not in rates:
            raise DriverConfigError(
                f"{self.fps} fps is not a D405 frame rate at {self.width}x{self.height}; valid: "
                f"{', '.join(map(str, rates))}"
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
