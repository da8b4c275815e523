"""Ultrasound B-mode sources: a frame grabber on the scanner's video output, or a recorded scan.

``make_ultrasound(config)`` builds the source a config describes.
"""

from drivers.base import make_device
from drivers.ultrasound.configs import (
    CaptureMode,
    GrabberConfig,
    UltrasoundConfig,
    UltrasoundReplayConfig,
    parse_capture,
)
from drivers.ultrasound.ultrasound import Ultrasound


def make_ultrasound(config: UltrasoundConfig) -> Ultrasound:
    """The ultrasound source for ``config``."""
    dev = make_device(config)
    assert isinstance(dev, Ultrasound)
    return dev


__all__ = [
    "CaptureMode",
    "GrabberConfig",
    "Ultrasound",
    "UltrasoundConfig",
    "UltrasoundReplayConfig",
    "make_ultrasound",
    "parse_capture",
]
