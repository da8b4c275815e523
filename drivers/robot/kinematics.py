"""Frame arithmetic of the robot state: the probe pose from the flange, the wrench moved to the probe,
and the joint velocity clamp.

``T_a_b`` maps coordinates in {b} to {a}; {b} base, {f} flange, {p} probe tip, {k} libfranka's
stiffness frame.
"""

from __future__ import annotations

import numpy as np


def wrench_in_probe(F_b_k: np.ndarray, p_b_k: np.ndarray, T_b_p: np.ndarray) -> np.ndarray:
    """Move a wrench to the probe tip and express it in {p}.

    F_b_k: (6,) [f, tau] in N, N·m, expressed in {b} with the torque about the point p_b_k (3,) m
    (libfranka's ``O_F_ext_hat_K`` about the stiffness frame origin). T_b_p: (4, 4) probe pose.
    Returns (6,) [f_p, tau_p]: the same wrench in {p}, torque about the probe tip. The sign is kept:
    libfranka reports the wrench the robot exerts on the environment, as RobotState.wrench_p does.
    """
    f_b = F_b_k[:3]
    tau_b_at_p = F_b_k[3:] + np.cross(p_b_k - T_b_p[:3, 3], f_b)
    R_b_p = T_b_p[:3, :3]
    return np.concatenate([R_b_p.T @ f_b, R_b_p.T @ tau_b_at_p])


def clamp_joint_velocity(dq: np.ndarray, limits: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale ``dq`` (7,) rad/s down as a whole until every |dq_i| <= limits_i; keeps its direction.

    Returns (clamped dq, scale in (0, 1]; 1 when nothing was clamped).
    """
    ratio = float(np.max(np.abs(dq) / limits))
    if ratio <= 1.0:
        return dq, 1.0
    return dq / ratio, 1.0 / ratio
