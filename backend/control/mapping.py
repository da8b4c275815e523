"""From a tip twist to joint velocities: damped pseudo-inverse, joint limits and direction-keeping saturation.

Shapes: a twist is (6,) [v; w] with v in m/s and w in rad/s in {b} axes at the probe tip; a Jacobian is
(6, 7); joint vectors are (7,) in rad, rad/s or rad/s².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def adaptive_damping(sigma_min: float, threshold: float, damping_max: float) -> float:
    """Damping λ for the pseudo-inverse: 0 while σ_min ≥ threshold, rising to damping_max as σ_min → 0.

    λ² = damping_max² (1 - (σ_min / threshold)²) below the threshold (continuous at the threshold).
    """
    if sigma_min >= threshold:
        return 0.0
    r = sigma_min / threshold
    return damping_max * math.sqrt(1.0 - r * r)


def _pinv_from_svd(U: np.ndarray, S: np.ndarray, Vt: np.ndarray, damping: float) -> np.ndarray:
    inv = S / (S * S + damping * damping) if damping > 0.0 else 1.0 / S
    return (Vt.T * inv) @ U.T


def damped_pinv(J: np.ndarray, damping: float) -> np.ndarray:
    """Damped least-squares inverse J† = Jᵀ (J Jᵀ + λ² I)⁻¹, (n, m) for J (m, n), λ = ``damping`` ≥ 0.

    With λ > 0 every gain σ/(σ² + λ²) is at most 1/(2λ), so ‖J† ξ‖ ≤ ‖ξ‖ / (2λ) even at a singularity.
    λ = 0 is the Moore–Penrose pseudo-inverse of a full-row-rank J.
    """
    U, S, Vt = np.linalg.svd(np.asarray(J, dtype=np.float64), full_matrices=False)
    return _pinv_from_svd(U, S, Vt, float(damping))


def saturate_twist(twist: np.ndarray, v_max_mps: float, w_max_rad_s: float) -> tuple[np.ndarray, float]:
    """Scale the whole twist (6,) so |v| ≤ v_max_mps and |w| ≤ w_max_rad_s; returns (twist, scale ≤ 1).

    One common scale factor keeps the twist's direction (the ratio of every component).
    """
    t = np.asarray(twist, dtype=np.float64)
    nv = math.sqrt(float(t[:3] @ t[:3]))
    nw = math.sqrt(float(t[3:] @ t[3:]))
    s = min(1.0, v_max_mps / nv if nv > 0.0 else 1.0, w_max_rad_s / nw if nw > 0.0 else 1.0)
    return t * s, s


def saturate_joint_velocity(dq: np.ndarray, dq_max: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale the whole dq (7,) so |dq_i| ≤ dq_max_i for every joint; returns (dq, scale ≤ 1)."""
    a = np.abs(dq)
    over = a > dq_max
    s = float(np.min(dq_max[over] / a[over])) if over.any() else 1.0
    return dq * s, s


def scale_into_bounds(dq: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale the whole dq (7,) into lo ≤ dq ≤ hi, where lo ≤ 0 ≤ hi; returns (dq, scale in [0, 1])."""
    s = 1.0
    up = dq > hi
    if up.any():
        s = min(s, float(np.min(hi[up] / dq[up])))
    down = dq < lo
    if down.any():
        s = min(s, float(np.min(lo[down] / dq[down])))
    return dq * max(0.0, s), max(0.0, s)


def rate_limit(
    dq: np.ndarray, dq_prev: np.ndarray, ddq_max: np.ndarray, dt: float
) -> tuple[np.ndarray, float]:
    """Limit the change from dq_prev to dq to ddq_max·dt per joint by scaling the whole change vector.

    Returns (dq_prev + s (dq - dq_prev), s in [0, 1]).
    """
    step = dq - dq_prev
    a = np.abs(step)
    room = ddq_max * dt
    over = a > room * (1.0 + 1e-9)  # a change already at the limit (up to rounding) passes unchanged
    if not over.any():
        return dq, 1.0
    s = float(np.min(room[over] / a[over]))
    return dq_prev + s * step, s


def position_velocity_bounds(
    q: np.ndarray,
    q_min: np.ndarray,
    q_max: np.ndarray,
    dq_max: np.ndarray,
    ddq_brake: np.ndarray,
    stop_margin: float,
    slow_zone: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint velocity bounds (lo ≤ 0 ≤ hi), rad/s, that slow each joint down before its limits.

    Toward a limit at distance d (rad) the speed is at most
    min(dq_max, dq_max (d - stop_margin) / (slow_zone - stop_margin), √(2 ddq_brake (d - stop_margin))),
    and zero once d ≤ stop_margin. Away from the limit the bound is dq_max.
    """
    ramp = 1.0 / (slow_zone - stop_margin)
    d_up = np.maximum(q_max - q - stop_margin, 0.0)
    d_dn = np.maximum(q - q_min - stop_margin, 0.0)
    up = np.minimum(dq_max * np.minimum(d_up * ramp, 1.0), np.sqrt((2.0 * ddq_brake) * d_up))
    dn = np.minimum(dq_max * np.minimum(d_dn * ramp, 1.0), np.sqrt((2.0 * ddq_brake) * d_dn))
    return -dn, up


@dataclass(frozen=True, eq=False)
class Mapped:
    """The result of :meth:`TwistMapper.solve`.

    dq: (7,) rad/s, within the position bounds and the velocity limits.
    sigma_min: smallest singular value of the full tip Jacobian; damping: the λ used.
    manipulability: √det(J Jᵀ) (the product of the singular values).
    locked: (7,) bool, joints held at their position bound while the others solved the rest.
    scale: the common factor (≤ 1) applied to fit the velocity and position bounds.
    lo, hi: (7,) the joint velocity bounds at q, rad/s (see :func:`position_velocity_bounds`).
    """

    dq: np.ndarray
    sigma_min: float
    damping: float
    manipulability: float
    locked: np.ndarray
    scale: float
    lo: np.ndarray
    hi: np.ndarray


class TwistMapper:
    """dq = J† ξ with adaptive damping, joint-limit avoidance by locking joints, and saturation.

    Joint limits: a joint whose solution would move toward its limit faster than its position bound
    allows is locked at that bound and the twist is re-solved with the remaining joints (the 7-joint arm
    keeps the 6-D task with one joint locked). Whatever remains out of bounds is fixed by scaling the
    whole dq vector, which keeps its direction.

    Args:
        q_min, q_max: (7,) position limits, rad; dq_max: (7,) rad/s; ddq_brake: (7,) rad/s² used for
            the braking bound; stop_margin, slow_zone: rad (see :func:`position_velocity_bounds`);
        sigma_threshold, damping_max: see :func:`adaptive_damping`.
    """

    def __init__(
        self,
        *,
        q_min: np.ndarray,
        q_max: np.ndarray,
        dq_max: np.ndarray,
        ddq_brake: np.ndarray,
        stop_margin: float,
        slow_zone: float,
        sigma_threshold: float,
        damping_max: float,
    ) -> None:
        self.q_min = np.asarray(q_min, dtype=np.float64)
        self.q_max = np.asarray(q_max, dtype=np.float64)
        self.dq_max = np.asarray(dq_max, dtype=np.float64)
        self.ddq_brake = np.asarray(ddq_brake, dtype=np.float64)
        self.stop_margin = float(stop_margin)
        self.slow_zone = float(slow_zone)
        self.sigma_threshold = float(sigma_threshold)
        self.damping_max = float(damping_max)
        # farther than this from both limits, neither the ramp nor the braking bound is below dq_max
        self._free = self.stop_margin + np.maximum(
            self.slow_zone - self.stop_margin, self.dq_max**2 / (2.0 * self.ddq_brake)
        )

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) joint velocity bounds (7,) at q, rad/s."""
        if np.all(q - self.q_min >= self._free) and np.all(self.q_max - q >= self._free):
            return -self.dq_max, self.dq_max.copy()
        return position_velocity_bounds(
            q, self.q_min, self.q_max, self.dq_max, self.ddq_brake, self.stop_margin, self.slow_zone
        )

    def solve(self, q: np.ndarray, J: np.ndarray, twist: np.ndarray) -> Mapped:
        """Joint velocities (7,) rad/s for the tip twist (6,) at joint positions q (7,) with Jacobian J (6, 7)."""
        U, S, Vt = np.linalg.svd(J, full_matrices=False)
        sigma_min = float(S[-1])
        damping = adaptive_damping(sigma_min, self.sigma_threshold, self.damping_max)
        manipulability = math.prod(S.tolist())
        dq = _pinv_from_svd(U, S, Vt, damping) @ twist
        lo, hi = self.bounds(q)
        limited = (hi < self.dq_max) | (lo > -self.dq_max)
        locked = np.zeros(7, dtype=bool)
        fixed = np.zeros(7)
        lam = damping
        for _ in range(6):
            over = np.maximum(dq - hi, lo - dq)
            viol = limited & ~locked & (over > 1e-12)
            if not viol.any():
                break
            i = int(np.argmax(np.where(viol, over, -np.inf)))
            locked[i] = True
            fixed[i] = min(hi[i], max(lo[i], dq[i]))
            free = ~locked
            Jf = J[:, free]
            rest = twist - J[:, locked] @ fixed[locked]
            Uf, Sf, Vtf = np.linalg.svd(Jf, full_matrices=False)
            lam = adaptive_damping(float(Sf[-1]), self.sigma_threshold, self.damping_max)
            dq = fixed.copy()
            dq[free] = _pinv_from_svd(Uf, Sf, Vtf, lam) @ rest
        dq, s_v = saturate_joint_velocity(dq, self.dq_max)
        dq, s_b = scale_into_bounds(dq, lo, hi)
        return Mapped(dq, sigma_min, max(damping, lam), manipulability, locked, s_v * s_b, lo, hi)
