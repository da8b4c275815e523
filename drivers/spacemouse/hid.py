"""A 3Dconnexion SpaceMouse read over HID with pyspacemouse.

The device is opened non-blocking in pyspacemouse's ``HID_Z_UP`` axis convention. Every
:meth:`HidSpaceMouse.read` drains the reports queued since the last call (the device reports each
axis group and the buttons separately), so the twist never lags behind the hand.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from bus.messages import TeleopTwist
from drivers.base import DriverConfigError, DriverConnectionError, import_sdk
from drivers.spacemouse.configs import PySpaceMouseConfig, SpaceMouseConfig
from drivers.spacemouse.mapping import SOURCES, buttons_mask, twist_from_axes
from drivers.spacemouse.spacemouse import SpaceMouse

log = logging.getLogger("omnitilt.drivers.spacemouse")

#: At most this many queued reports are taken in per read (a device sends a few hundred per second).
MAX_REPORTS_PER_READ = 256


class HidSpaceMouse(SpaceMouse):
    """A SpaceMouse via pyspacemouse.

    device: an already constructed ``pyspacemouse.SpaceMouseDevice`` (not yet opened) to use instead of
    discovering one, e.g. one built on a recorded or scripted HID stream.
    """

    config: PySpaceMouseConfig

    def __init__(self, config: SpaceMouseConfig, device: Any = None) -> None:
        if not isinstance(config, PySpaceMouseConfig):
            raise DriverConfigError(f"HidSpaceMouse cannot run a {type(config).__name__}")
        self.config = config
        self.psm = import_sdk("pyspacemouse", "spacemouse")
        self._hid_error = import_sdk("easyhid", "spacemouse").HIDException
        self._given = device
        self._dev: Any = None
        self._seq = 0
        self._details = ""

    def connect(self) -> None:
        if self._dev is not None:
            return
        psm = self.psm
        c = self.config
        if c.device_name is not None and c.device_name not in psm.get_device_specs():
            raise DriverConfigError(
                f"SpaceMouse model {c.device_name!r} is unknown; known: {', '.join(sorted(psm.get_device_specs()))}"
            )
        try:
            if self._given is not None:
                self._given.open()
                dev = self._given
            else:
                dev = psm.open(
                    device=c.device_name, nonblocking=True, axis_convention=psm.AxisConvention.HID_Z_UP
                )
        except (RuntimeError, OSError) as exc:
            raise DriverConnectionError(
                f"cannot open a SpaceMouse: {str(exc).rstrip('.')}; plug it in, install Debian's libhidapi-hidraw0, and give this "
                "user access to /dev/hidraw* (a udev rule), or run with --backend none"
            ) from exc
        self._dev = dev
        axes = ", ".join(f"{t}={'-' if s < 0 else ''}{src}" for t, src, s in c.axes)
        self._details = (
            f"{dev.name} axes {axes} deadband {c.deadband:g} max {c.max_speed_mps * 1000:g} mm/s "
            f"{c.max_angular_rad_s:g} rad/s @{c.rate_hz:g} Hz"
        )

    def disconnect(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:
            dev.close()

    def describe(self) -> str:
        return self._details

    def _drain(self) -> Any:
        state = self._dev.read()
        for _ in range(MAX_REPORTS_PER_READ):
            before = state.t
            state = self._dev.read()
            if state.t == before:
                break
        return state

    def read(self) -> TeleopTwist:
        if self._dev is None:
            raise DriverConnectionError("the SpaceMouse is not connected; call connect() first")
        try:
            state = self._drain()
        except (self._hid_error, OSError) as exc:
            raise DriverConnectionError(f"lost the SpaceMouse: {exc}") from exc
        c = self.config
        v_b, w_b = twist_from_axes(
            {a: float(getattr(state, a)) for a in SOURCES},
            c.axes,
            deadband=c.deadband,
            max_speed_mps=c.max_speed_mps,
            max_angular_rad_s=c.max_angular_rad_s,
        )
        twist = TeleopTwist(
            seq=self._seq,
            stamp_s=time.time(),
            source=self.name,
            v_b=v_b,
            w_b=w_b,
            buttons=buttons_mask(state.buttons),
        )
        self._seq += 1
        return twist
