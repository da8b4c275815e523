"""The control core: equations 7–10 on the FR3, the twist-to-joint-velocity mapping and its limits.

Deterministic step functions over numpy arrays; no bus, no clock (time is an argument), no I/O except
loading the URDF and the wrist calibration.
"""

from backend.control.config import ControlConfig
from backend.control.controller import MODES, Controller, ControlOutput, ControlTarget, RobotStateLike
from backend.control.errors import ControlConfigError, ControlError, ControlInputError
from backend.control.force import ForceLaw
from backend.control.geometry import desired_axis, direct_axis, relative_rotation, tilt_angles
from backend.control.mapping import (
    TwistMapper,
    adaptive_damping,
    damped_pinv,
    rate_limit,
    saturate_joint_velocity,
    saturate_twist,
)
from backend.control.model import RobotModel
from backend.control.orientation import orientation_law

__all__ = [
    "MODES",
    "ControlConfig",
    "ControlConfigError",
    "ControlError",
    "ControlInputError",
    "ControlOutput",
    "ControlTarget",
    "Controller",
    "ForceLaw",
    "RobotModel",
    "RobotStateLike",
    "TwistMapper",
    "adaptive_damping",
    "damped_pinv",
    "desired_axis",
    "direct_axis",
    "orientation_law",
    "rate_limit",
    "relative_rotation",
    "saturate_joint_velocity",
    "saturate_twist",
    "tilt_angles",
]
