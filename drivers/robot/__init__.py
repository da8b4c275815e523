"""The arm: a Franka Research 3 through franky, joint-velocity streamed with a watchdog.

``make_robot(config)`` builds the robot a config describes; franky is imported only then.
"""

from drivers.base import make_device
from drivers.robot.configs import DEFAULT_MAX_JOINT_VELOCITY, FrankaConfig, RobotConfig
from drivers.robot.kinematics import clamp_joint_velocity, wrench_in_probe
from drivers.robot.robot import Robot


def make_robot(config: RobotConfig) -> Robot:
    """The robot for ``config`` (MissingSDKError names the extra to install)."""
    dev = make_device(config)
    assert isinstance(dev, Robot)
    return dev


__all__ = [
    "DEFAULT_MAX_JOINT_VELOCITY",
    "FrankaConfig",
    "Robot",
    "RobotConfig",
    "clamp_joint_velocity",
    "make_robot",
    "wrench_in_probe",
]
