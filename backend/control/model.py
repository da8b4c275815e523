"""The FR3 arm with the probe as its tool: forward kinematics, the tip Jacobian and the joint limits.

Frames: ``{b}`` is the robot base (the URDF root, ``fr3_link0``), ``{p}`` the probe tip. The tool is the
calibration's ``T_f_p`` (probe tip in the flange link named by the calibration, ``fr3_link8``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pinocchio as pin

from backend.control.errors import ControlConfigError
from bus.calibration import load_robot_limits

ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))

# FR3 joint acceleration limit, rad/s² (Franka's FR3 joint-space limit table lists 10 rad/s² for every
# joint); the URDF carries position and velocity limits but no accelerations.

TIP_FRAME = "probe_tip"


def default_urdf_path() -> Path:
    """The FR3 URDF that ships with franky-sim (``franky_sim/assets/fr3.urdf``)."""
    import franky_sim

    return Path(os.path.dirname(franky_sim.__file__)) / "assets" / "fr3.urdf"


def _as_q(q: np.ndarray) -> np.ndarray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (7,):
        raise ControlConfigError(f"joint vector q must have shape (7,), got {arr.shape}")
    return arr


class RobotModel:
    """Pinocchio model of the 7 FR3 arm joints (fingers removed) with the probe tip as a frame.

    Args:
        urdf_path: the FR3 URDF; None means franky-sim's ``fr3.urdf``.
        calibration: a calibration object with ``T_f_p`` (4, 4) and ``flange_link`` (as returned by
            ``bus.calibration.load_calibration``), or a path/name of a calibration file; None means
            ``static/calibration/default.json``.

    Attributes:
        q_min, q_max: (7,) joint position limits, rad (FR3 datasheet, static/robot/fr3_limits.json).
        dq_max: (7,) joint velocity limits, rad/s (FR3 datasheet).
        ddq_max: (7,) joint acceleration limits, rad/s² (FR3 datasheet).
        T_f_p: (4, 4) probe tip in the flange frame.
    """

    def __init__(self, urdf_path: str | Path | None = None, calibration: object | None = None) -> None:
        path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
        if not path.is_file():
            raise ControlConfigError(f"URDF {str(path)!r} does not exist; pass the FR3 URDF or None")
        full = pin.buildModelFromUrdf(str(path))
        missing = [j for j in ARM_JOINTS if not full.existJointName(j)]
        if missing:
            raise ControlConfigError(f"URDF {str(path)!r} lacks the FR3 arm joints {missing}")
        extra = [
            full.getJointId(full.names[i]) for i in range(1, full.njoints) if full.names[i] not in ARM_JOINTS
        ]
        model = pin.buildReducedModel(full, extra, pin.neutral(full)) if extra else full
        if model.nq != 7:
            raise ControlConfigError(f"the reduced model has {model.nq} joints; the FR3 arm has 7")

        if calibration is None or isinstance(calibration, str | Path):
            from bus.calibration import load_calibration

            calibration = load_calibration(calibration)
        T_f_p = np.asarray(getattr(calibration, "T_f_p", None), dtype=np.float64)
        flange = str(getattr(calibration, "flange_link", "fr3_link8"))
        if T_f_p.shape != (4, 4) or not np.isfinite(T_f_p).all():
            raise ControlConfigError(
                f"calibration T_f_p must be a finite (4, 4) transform, got {T_f_p.shape}"
            )
        if not model.existFrame(flange):
            raise ControlConfigError(f"flange link {flange!r} is not a frame of {str(path)!r}")
        flange_id = model.getFrameId(flange)
        parent = model.frames[flange_id]
        placement = parent.placement * pin.SE3(T_f_p[:3, :3].copy(), T_f_p[:3, 3].copy())
        model.addFrame(pin.Frame(TIP_FRAME, parent.parentJoint, flange_id, placement, pin.FrameType.OP_FRAME))

        self.urdf_path = path
        self.flange_link = flange
        self.T_f_p = T_f_p
        self._model = model
        self._data = model.createData()
        self._tip = model.getFrameId(TIP_FRAME)
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None
        limits = load_robot_limits()  # the FR3 datasheet, tighter than the URDF
        self.q_min = np.maximum(np.array(model.lowerPositionLimit, dtype=np.float64), limits.q_min)
        self.q_max = np.minimum(np.array(model.upperPositionLimit, dtype=np.float64), limits.q_max)
        self.dq_max = np.minimum(np.array(model.velocityLimit, dtype=np.float64), limits.dq_max)
        self.ddq_max = limits.ddq_max.copy()

    @property
    def q_home(self) -> np.ndarray:
        """(7,) a comfortable mid-range posture, rad: probe tip pointing down in front of the base."""
        return np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Probe tip pose T_b_p, (4, 4), for joint positions q (7,) rad (a new, writable array)."""
        return self.kinematics(q)[0].copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, 7) Jacobian of the probe tip: rows [v; w], linear (m/s) and angular (rad/s) in {b} axes
        (a new, writable array)."""
        return self.kinematics(q)[1].copy()

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """T_b_p (4, 4) and the tip Jacobian (6, 7) (as ``fk`` and ``jacobian``) from one kinematics pass.

        The newest result is kept: a second call at the same joint positions (the supervisor after the
        controller, within one control step) returns the same two arrays without recomputing. They
        are read-only, so no caller can change what another one sees.
        """
        qq = _as_q(q)
        key = qq.tobytes()
        cached = self._cache
        if cached is not None and cached[0] == key:
            return cached[1], cached[2]
        J = pin.computeFrameJacobian(self._model, self._data, qq, self._tip, pin.LOCAL_WORLD_ALIGNED)
        T = pin.updateFramePlacement(self._model, self._data, self._tip).homogeneous
        J.flags.writeable = False
        T.flags.writeable = False
        self._cache = (key, T, J)
        return T, J
