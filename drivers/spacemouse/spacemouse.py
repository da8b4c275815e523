"""The spacemouse device kind: a 6-DoF joystick whose deflection becomes a :class:`bus.messages.TeleopTwist`."""

from __future__ import annotations

from abc import abstractmethod

from bus.messages import TeleopTwist
from drivers.base import Device
from drivers.spacemouse.configs import SpaceMouseConfig


class SpaceMouse(Device):
    """An operator's teleoperation joystick.

    :meth:`read` does not block: it takes in every report the device sent since the last call and
    returns the current twist in the robot base frame ``{b}`` (m/s, rad/s) with the button bitmask.
    """

    name = "spacemouse"
    config: SpaceMouseConfig

    @abstractmethod
    def read(self) -> TeleopTwist:
        """The current teleoperation twist; raises DriverConnectionError when the device is lost."""
