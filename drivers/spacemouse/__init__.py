"""The operator's SpaceMouse: deflection → lateral teleoperation twist in the robot base frame.

``make_spacemouse(config)`` builds the device a config describes; pyspacemouse is imported only then.
"""

from drivers.base import make_device
from drivers.spacemouse.configs import PySpaceMouseConfig, SpaceMouseConfig
from drivers.spacemouse.mapping import DEFAULT_AXES, parse_axes
from drivers.spacemouse.spacemouse import SpaceMouse


def make_spacemouse(config: SpaceMouseConfig) -> SpaceMouse:
    """The SpaceMouse for ``config`` (MissingSDKError names the extra to install)."""
    dev = make_device(config)
    assert isinstance(dev, SpaceMouse)
    return dev


__all__ = [
    "DEFAULT_AXES",
    "PySpaceMouseConfig",
    "SpaceMouse",
    "SpaceMouseConfig",
    "make_spacemouse",
    "parse_axes",
]
