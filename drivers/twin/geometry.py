"""Small rigid-body helpers: rotations and 4×4 homogeneous transforms (``T_a_b`` maps {b} to {a})."""

from __future__ import annotations

import math

import numpy as np


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` rad about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` rad about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` rad about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) ``Rz(yaw) · Ry(pitch) · Rx(roll)``, angles in rad."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` rad about the unit vector ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def frame_from_z_x(z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed frame with unit z along ``z`` and x along ``x_hint`` projected off z."""
    z = np.asarray(z, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, dtype=float)
    x = x - (x @ z) * z
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError(f"x hint {np.asarray(x_hint).tolist()} is parallel to z {z.tolist()}")
    x = x / n
    return np.column_stack([x, np.cross(z, x), z])


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a (3, 3) rotation."""
    return math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
