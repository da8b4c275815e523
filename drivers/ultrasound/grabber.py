"""Ultrasound sources read with OpenCV: a live frame grabber, or a recorded video / image folder.

The grabber runs at the source rate (``read`` returns when the grabber has the next picture). A
replay is paced at its frame rate (the video's own, or the configured one) and can loop.
Stamps are the system clock at capture (``time.time()``).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bus.messages import BmodeFrame
from drivers.base import (
    DeviceTimeoutError,
    DriverConfigError,
    DriverConnectionError,
    EndOfRecording,
)
from drivers.ultrasound.bmode import crop_gray, default_fan, to_bmode
from drivers.ultrasound.configs import GrabberConfig, UltrasoundConfig, UltrasoundReplayConfig
from drivers.ultrasound.ultrasound import Ultrasound

log = logging.getLogger("omnitilt.drivers.ultrasound")


def _geometry(config: UltrasoundConfig, image: np.ndarray) -> str:
    pixels = crop_gray(image, config.crop)
    row, col, half, radius = config.fan if config.fan is not None else default_fan(*pixels.shape)
    crop = (
        "full picture"
        if config.crop is None
        else "crop {}x{}+{}+{}".format(*config.crop[2:], *config.crop[:2])
    )
    return (
        f"{image.shape[1]}x{image.shape[0]} -> {pixels.shape[1]}x{pixels.shape[0]} ({crop}) "
        f"spacing {config.spacing_m[0] * 1000:.3g}x{config.spacing_m[1] * 1000:.3g} mm "
        f"fan apex ({row:.1f}, {col:.1f}) px half-angle {np.degrees(half):.1f} deg radius {radius:.0f} px"
    )


class GrabberUltrasound(Ultrasound):
    """A frame grabber on the scanner's video output, through ``cv2.VideoCapture``."""

    config: GrabberConfig

    def __init__(self, config: UltrasoundConfig) -> None:
        if not isinstance(config, GrabberConfig):
            raise DriverConfigError(f"GrabberUltrasound cannot run a {type(config).__name__}")
        self.config = config
        self._cap: Any = None
        self._seq = 0
        self._details = ""

    def connect(self) -> None:
        if self._cap is not None:
            return
        c = self.config
        cap = cv2.VideoCapture(c.source)
        if not cap.isOpened():
            raise DriverConnectionError(
                f"cannot open the frame grabber {c.device}; check that it is plugged in (`v4l2-ctl --list-devices`) "
                "and that this user may read it (group 'video')"
            )
        if c.capture is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.capture.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.capture.height)
            cap.set(cv2.CAP_PROP_FPS, c.capture.fps)
            got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            if got != (c.capture.width, c.capture.height):
                cap.release()
                raise DriverConfigError(
                    f"the grabber {c.device} delivers {got[0]}x{got[1]}, not the requested {c.capture}"
                )
        self._cap = cap
        first = self._grab()  # checks crop against the picture now; live pictures are not kept
        fps = cap.get(cv2.CAP_PROP_FPS)
        self._details = f"grabber {c.device} @{fps:g} fps {_geometry(c, first)}"

    def disconnect(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()

    def describe(self) -> str:
        return self._details

    def _grab(self) -> np.ndarray:
        deadline = time.monotonic() + self.config.frame_timeout_s
        while True:
            ok, image = self._cap.read()
            if ok:
                return image
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(
                    f"the frame grabber {self.config.device} delivered no picture within "
                    f"{self.config.frame_timeout_s:g} s; check the scanner's video output and cable"
                )
            time.sleep(0.01)

    def read(self) -> BmodeFrame:
        if self._cap is None:
            raise DriverConnectionError("the ultrasound grabber is not connected; call connect() first")
        image = self._grab()
        frame = to_bmode(image, self.config, seq=self._seq, stamp_s=time.time())
        self._seq += 1
        return frame


class ReplayUltrasound(Ultrasound):
    """A recorded scan: a video file read with ``cv2.VideoCapture``, or a folder of images in name
    order, paced at its frame rate."""

    config: UltrasoundReplayConfig

    def __init__(self, config: UltrasoundConfig) -> None:
        if not isinstance(config, UltrasoundReplayConfig):
            raise DriverConfigError(f"ReplayUltrasound cannot run a {type(config).__name__}")
        self.config = config
        self._cap: Any = None
        self._images: list[Path] = []
        self._index = 0
        self._seq = 0
        self._period_s = 0.0
        self._next = 0.0
        self._details = ""
        self._connected = False
        self._pending: np.ndarray | None = None

    def connect(self) -> None:
        if self._connected:
            return
        c = self.config
        if c.file.is_dir():
            self._images = c.images()
            fps = c.fps
            kind = f"folder {c.file.name}/ ({len(self._images)} images)"
        else:
            cap = cv2.VideoCapture(str(c.file))
            if not cap.isOpened():
                raise DriverConfigError(f"OpenCV cannot read the video {str(c.file)!r}")
            self._cap = cap
            own = cap.get(cv2.CAP_PROP_FPS)
            fps = c.fps if c.fps is not None else own
            if not fps or not fps > 0:
                cap.release()
                raise DriverConfigError(f"the video {str(c.file)!r} states no frame rate; pass --fps")
            kind = f"video {c.file.name} ({int(cap.get(cv2.CAP_PROP_FRAME_COUNT))} frames)"
        assert fps is not None
        self._period_s = 1.0 / fps
        self._connected = True
        first = self._picture()
        if first is None:
            self.disconnect()
            raise DriverConfigError(f"replay source {str(c.file)!r} holds no readable picture")
        self._pending = first
        self._details = f"replay {kind} @{fps:g} fps{' loop' if c.loop else ''} {_geometry(c, first)}"

    def disconnect(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()
        self._connected = False

    def describe(self) -> str:
        return self._details

    def _next_raw(self) -> np.ndarray | None:
        """The next picture in the source, or None at its end."""
        if self._cap is not None:
            ok, image = self._cap.read()
            return image if ok else None
        if self._index >= len(self._images):
            return None
        path = self._images[self._index]
        self._index += 1
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DriverConfigError(f"OpenCV cannot read the image {str(path)!r}")
        return image

    def _rewind(self) -> None:
        if self._cap is not None:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
        self._index = 0

    def _picture(self) -> np.ndarray | None:
        image = self._next_raw()
        if image is None and self.config.loop:
            self._rewind()
            image = self._next_raw()
        return image

    def read(self) -> BmodeFrame:
        if not self._connected:
            raise DriverConnectionError("the ultrasound replay is not connected; call connect() first")
        image, self._pending = (self._pending, None) if self._pending is not None else (self._picture(), None)
        if image is None:
            raise EndOfRecording(
                f"ultrasound replay {self.config.file.name}: the recording ended after {self._seq} frames"
            )
        now = time.monotonic()
        if self._seq == 0 or self._next < now - self._period_s:
            self._next = now
        elif self._next > now:
            time.sleep(self._next - now)
        self._next += self._period_s
        frame = to_bmode(image, self.config, seq=self._seq, stamp_s=time.time())
        self._seq += 1
        return frame
