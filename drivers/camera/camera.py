"""The camera device kind: a wrist RGB-D camera that yields registered :class:`bus.messages.RgbdFrame`."""

from __future__ import annotations

from abc import abstractmethod

from bus.messages import RgbdFrame
from drivers.base import Device


class Camera(Device):
    """An RGB-D camera on the probe holder (left or right).

    :meth:`read` blocks until the next frame: depth (H, W) uint16 in depth units, colour (H, W, 3)
    uint8 RGB registered to depth, K (3, 3) depth intrinsics in pixels, all in the camera's optical
    frame ``{cl}``/``{cr}`` (x right, y down, z forward).
    """

    camera_id: str

    @abstractmethod
    def read(self) -> RgbdFrame:
        """The next frame; raises DeviceTimeoutError when none comes in time, EndOfRecording at the
        end of a replay that does not loop."""
