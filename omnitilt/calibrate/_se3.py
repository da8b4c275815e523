"""Rigid transforms for the calibration maths: (4, 4) homogeneous matrices, ``T_a_b`` maps {b} to {a};
a 6-vector ``x = [r, t]`` is a rotation vector r (rad, axis × angle) and a translation t (m)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np


def from_vector(x: np.ndarray) -> np.ndarray:
    """(4, 4) from a 6-vector [r (rad), t (m)]."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(x[:3], dtype=np.float64))[0]
    T[:3, 3] = x[3:6]
    return T


def to_vector(T: np.ndarray) -> np.ndarray:
    """(6,) [r (rad), t (m)] of a rigid (4, 4)."""
    r = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3], dtype=np.float64))[0].ravel()
    return np.concatenate([r, T[:3, 3]])


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4)."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a (3, 3) rotation, degrees."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


def difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) of ``A⁻¹ · B`` for two (4, 4) estimates of one transform."""
    E = inv(A) @ B
    return float(np.linalg.norm(A[:3, :3] @ E[:3, 3]) * 1e3), angle_deg(E[:3, :3])


def mean_transform(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """(4, 4) the chordal mean of rigid transforms: the rotation nearest the mean rotation matrix
    (SVD projection), the mean translation."""
    Rs = np.array([T[:3, :3] for T in Ts])
    U, _, Vt = np.linalg.svd(Rs.mean(axis=0))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    return out


def project(K: np.ndarray, T_c_x: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(n, 2) pixel coordinates of points X (n, 3) in {x} seen by a pinhole camera K (3, 3), no
    distortion, at T_c_x (4, 4)."""
    P = X @ T_c_x[:3, :3].T + T_c_x[:3, 3]
    uv = P[:, :2] / P[:, 2:3]
    return uv @ K[:2, :2].T + K[:2, 2]
