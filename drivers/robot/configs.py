"""Robot configs: one frozen dataclass per backend, registered by type name.

``franka`` drives a Franka Research 3 through franky (libfranka), or franky-sim, which speaks the
same protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.base import DeviceConfig, DriverConfigError

#: Joint velocity limits (rad/s) the driver enforces by default, far below the FR3's own
#: (2.62 rad/s joints 1–4, 4.18–5.26 rad/s joints 5–7): probe motions need a small fraction of them.
DEFAULT_MAX_JOINT_VELOCITY = (1.0,) * 7
REALTIME_CHOICES = ("enforce", "ignore")


@dataclass(frozen=True, kw_only=True)
class RobotConfig(DeviceConfig):
    """Common to every robot backend.

    calibration: the wrist calibration (name in ``static/calibration`` or a path) giving T_f_p.
    state_rate_hz: how often the state is published (and the command loop runs).
    watchdog_s: no command for longer than this stops the arm.
    max_joint_velocity_rad_s: (7,) limits; a command beyond them is scaled down as a whole (its
        direction kept) until every joint is within its limit.
    stale_state_s: a robot state that stops advancing for this long is an error.
    """

    KIND = "robot"
    calibration: str = "default"
    state_rate_hz: float = 250.0
    watchdog_s: float = 0.1
    max_joint_velocity_rad_s: tuple[float, ...] = DEFAULT_MAX_JOINT_VELOCITY
    stale_state_s: float = 0.2

    def __post_init__(self) -> None:
        if not (math.isfinite(self.state_rate_hz) and 10.0 <= self.state_rate_hz <= 1000.0):
            raise DriverConfigError(f"state rate {self.state_rate_hz!r} Hz must be in [10, 1000] Hz")
        if not (math.isfinite(self.watchdog_s) and 0.0 < self.watchdog_s <= 1.0):
            raise DriverConfigError(f"watchdog {self.watchdog_s!r} s must be in (0, 1] s")
        v = self.max_joint_velocity_rad_s
        if len(v) != 7 or not all(math.isfinite(x) and 0.0 < x <= 2.6 for x in v):
            raise DriverConfigError(
                f"max joint velocity {v!r} rad/s must be 7 values in (0, 2.6] rad/s (one per joint)"
            )
        if not (math.isfinite(self.stale_state_s) and self.stale_state_s > 0.0):
            raise DriverConfigError(f"stale-state time {self.stale_state_s!r} s must be > 0")


@RobotConfig.register("franka", "drivers.robot.franka:FrankaRobot")
@dataclass(frozen=True, kw_only=True)
class FrankaConfig(RobotConfig):
    """An FR3 through franky.

    host: the robot's FCI address (e.g. 172.16.0.2; a franky-sim server's loopback address).
    realtime: ``enforce`` (libfranka's default: needs a real-time kernel) or ``ignore``.
    command_period_s: the latest command is re-issued as a JointVelocityMotion this often ...
    motion_duration_s: ... each lasting this long, so the arm stops by itself if the driver stalls.
    """

    host: str
    realtime: str = "enforce"
    command_period_s: float = 0.02
    motion_duration_s: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.host.strip():
            raise DriverConfigError("robot host '' is empty; pass the FR3's FCI address, e.g. 172.16.0.2")
        if self.realtime not in REALTIME_CHOICES:
            raise DriverConfigError(
                f"realtime {self.realtime!r} is not one of: {', '.join(REALTIME_CHOICES)}"
            )
        if not 0.001 <= self.command_period_s < self.motion_duration_s:
            raise DriverConfigError(
                f"command period {self.command_period_s!r} s must be >= 0.001 s and shorter than the motion "
                f"duration {self.motion_duration_s!r} s"
            )
        if self.motion_duration_s > 0.5:
            raise DriverConfigError(f"motion duration {self.motion_duration_s!r} s must be <= 0.5 s")
        if self.watchdog_s < self.command_period_s:
            raise DriverConfigError(
                f"watchdog {self.watchdog_s!r} s must be >= the command period {self.command_period_s!r} s"
            )
