"""From SpaceMouse deflection to a twist in the robot base frame ``{b}``: axis mapping, deadband, scaling.

Device axes follow pyspacemouse's right-handed z-up convention (``AxisConvention.HID_Z_UP``): x to the
operator's right, y away from the operator, z up; roll, pitch, yaw about x, y, z. Each is a
deflection in [-1, 1].

An axis map says which device axis drives which base-frame component, with a sign: ``"x=x,y=y"``
(the default: lateral x/y only, as in the paper) or ``"x=-y,y=x,rz=yaw"``. Targets are ``x, y, z``
(linear, scaled to ``max_speed_mps``) and ``rx, ry, rz`` (angular, scaled to ``max_angular_rad_s``).
A deflection below the deadband counts as zero; above it the output ramps linearly from 0 to full
scale, so there is no jump at the deadband's edge.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from drivers.base import DriverConfigError

SOURCES = ("x", "y", "z", "roll", "pitch", "yaw")
LINEAR_TARGETS = ("x", "y", "z")
ANGULAR_TARGETS = ("rx", "ry", "rz")
TARGETS = LINEAR_TARGETS + ANGULAR_TARGETS
DEFAULT_AXES = "x=x,y=y"

AxisMap = tuple[tuple[str, str, int], ...]


def parse_axes(text: str) -> AxisMap:
    """Parse ``"x=x,y=-y"`` into ((target, source, sign), ...); each target at most once."""
    out: list[tuple[str, str, int]] = []
    for item in (p.strip() for p in text.split(",")):
        target, eq, source = (s.strip() for s in item.partition("="))
        sign = 1
        if source.startswith("-"):
            sign, source = -1, source[1:]
        elif source.startswith("+"):
            source = source[1:]
        if not eq or target not in TARGETS or source not in SOURCES:
            raise DriverConfigError(
                f"axis mapping {item!r} in {text!r} is not TARGET=[-]SOURCE with TARGET in {', '.join(TARGETS)} "
                f"and SOURCE in {', '.join(SOURCES)} (e.g. {DEFAULT_AXES!r})"
            )
        if any(t == target for t, _, _ in out):
            raise DriverConfigError(f"axis mapping {text!r} sets {target!r} twice")
        out.append((target, source, sign))
    return tuple(out)


def apply_deadband(value: float, deadband: float) -> float:
    """``value`` in [-1, 1] with |value| < deadband set to 0 and the rest rescaled to reach ±1."""
    v = float(np.clip(value, -1.0, 1.0))
    if abs(v) < deadband:
        return 0.0
    return float(np.sign(v)) * (abs(v) - deadband) / (1.0 - deadband)


def twist_from_axes(
    deflection: dict[str, float],
    axes: AxisMap,
    *,
    deadband: float,
    max_speed_mps: float,
    max_angular_rad_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(v_b (3,) m/s, w_b (3,) rad/s) for device deflections {source axis: value in [-1, 1]}."""
    v = np.zeros(3)
    w = np.zeros(3)
    for target, source, sign in axes:
        d = sign * apply_deadband(deflection[source], deadband)
        if target in LINEAR_TARGETS:
            v[LINEAR_TARGETS.index(target)] = d * max_speed_mps
        else:
            w[ANGULAR_TARGETS.index(target)] = d * max_angular_rad_s
    return v, w


def buttons_mask(buttons: Sequence[int]) -> int:
    """Bitmask of pressed buttons: bit i is the device's button i (pyspacemouse's order)."""
    return sum(1 << i for i, b in enumerate(buttons) if b)
