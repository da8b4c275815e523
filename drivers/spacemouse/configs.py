"""SpaceMouse configs: one frozen dataclass per backend, registered by type name.

``pyspacemouse`` reads a 3Dconnexion SpaceMouse over HID. (The runner's ``--backend none`` runs no
device at all: teleoperation then comes from the console's jog buttons.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import DeviceConfig, DriverConfigError
from drivers.spacemouse.mapping import DEFAULT_AXES, AxisMap, parse_axes


@dataclass(frozen=True, kw_only=True)
class SpaceMouseConfig(DeviceConfig):
    """Common to every SpaceMouse backend.

    axes: the axis map (see :mod:`drivers.spacemouse.mapping`); default lateral x/y only.
    deadband: fraction of full deflection that counts as zero, in [0, 0.9].
    max_speed_mps: linear speed at full deflection (default 10 mm/s).
    max_angular_rad_s: angular speed at full deflection, for mapped rx/ry/rz.
    rate_hz: how often the twist is published.
    """

    KIND = "spacemouse"
    axes: AxisMap = parse_axes(DEFAULT_AXES)
    deadband: float = 0.1
    max_speed_mps: float = 0.010
    max_angular_rad_s: float = 0.1
    rate_hz: float = 50.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.deadband <= 0.9:
            raise DriverConfigError(
                f"deadband {self.deadband!r} must be in [0, 0.9] (fraction of full deflection)"
            )
        if not (math.isfinite(self.max_speed_mps) and 0.0 < self.max_speed_mps <= 0.1):
            raise DriverConfigError(f"max speed {self.max_speed_mps * 1000:g} mm/s must be in (0, 100] mm/s")
        if not (math.isfinite(self.max_angular_rad_s) and 0.0 < self.max_angular_rad_s <= 1.0):
            raise DriverConfigError(
                f"max angular speed {self.max_angular_rad_s!r} rad/s must be in (0, 1] rad/s"
            )
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 1000.0):
            raise DriverConfigError(f"rate {self.rate_hz!r} Hz must be in [1, 1000] Hz")


@SpaceMouseConfig.register("pyspacemouse", "drivers.spacemouse.hid:HidSpaceMouse")
@dataclass(frozen=True, kw_only=True)
class PySpaceMouseConfig(SpaceMouseConfig):
    """A 3Dconnexion SpaceMouse via pyspacemouse. device_name: a pyspacemouse device name
    (e.g. ``SpaceMouseWireless``); None opens the first supported device found."""

    device_name: str | None = None
