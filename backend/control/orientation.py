"""Equation 9: the angular velocity that turns the probe toward a_des while holding its axial angle."""

from __future__ import annotations

import numpy as np

from backend.control.geometry import Vec3, cross3, dot3


def orientation_law(
    a_cur: np.ndarray,
    a_des: np.ndarray,
    x_cur: np.ndarray,
    x_des: np.ndarray,
    k1: float,
    k2: float,
) -> np.ndarray:
    """ω_b = K_p1 (a_cur × a_des) + K_p2 (e_ax · a_cur) a_cur with e_ax = x_cur × x_des (equation 9).

    Args:
        a_cur, a_des: (3,) unit approach vectors (probe z) in {b}, current and desired.
        x_cur, x_des: (3,) unit probe x axes in {b}; x_des is the held axial direction projected
            orthogonal to a_des (so the contact constraint, no in-plane error from the axial term, holds).
        k1: K_p1, 1/s, gain of the primary task (aligning the approach vector).
        k2: K_p2, 1/s, gain of the secondary task (holding the axial angle θ_ax).

    Returns:
        ω_b (3,), rad/s, the probe angular velocity in {b} axes. Near alignment it is ≈ k1 · error angle
        about a_cur × a_des plus ≈ k2 · axial error angle about a_cur.
    """
    return np.array(orientation_law3(a_cur.tolist(), a_des.tolist(), x_cur.tolist(), x_des.tolist(), k1, k2))


def orientation_law3(
    a_cur: Vec3, a_des: Vec3, x_cur: Vec3, x_des: Vec3, k1: float, k2: float
) -> tuple[float, float, float]:
    """:func:`orientation_law` for 3-vectors of Python floats (the control step's form)."""
    e_ax = cross3(x_cur, x_des)
    c = cross3(a_cur, a_des)
    g = k2 * dot3(e_ax, a_cur)
    return (k1 * c[0] + g * a_cur[0], k1 * c[1] + g * a_cur[1], k1 * c[2] + g * a_cur[2])
