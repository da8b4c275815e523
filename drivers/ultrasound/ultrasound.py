"""The ultrasound device kind: a scanner's video output that yields :class:`bus.messages.BmodeFrame`."""

from __future__ import annotations

from abc import abstractmethod

from bus.messages import BmodeFrame
from drivers.base import Device


class Ultrasound(Device):
    """A source of B-mode images (a frame grabber on the scanner's video output, or a replay).

    :meth:`read` blocks until the next image: pixels (H, W) uint8 after crop and grayscale, with the
    configured pixel spacing (m per pixel along rows and columns) and imaging fan.
    """

    name = "ultrasound"

    @abstractmethod
    def read(self) -> BmodeFrame:
        """The next frame; raises DeviceTimeoutError / DriverConnectionError when the source fails and
        EndOfRecording at the end of a replay that does not loop."""
