"""From a tip twist to joint velocities: damped pseudo-inverse, joint limits and direction-keeping saturation.

Shapes: a twist is (6,) [v; w] with v in m/s and w in rad/s in {b} axes at the probe tip; a Jacobian is
(6, 7); joint vectors are (7,) in rad, rad/s or rad/s².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import eigenpy  # Eigen's decompositions; installed with pinocchio, whose bindings it is
import numpy as np

from backend.control.kernels import (
    LIM_DDQ_BRAKE,
    LIM_DQ_MAX,
    LIM_Q_FREE_HI,
    LIM_Q_FREE_LO,
    LIM_Q_MAX,
    LIM_Q_MIN,
    OUT_DQ,
    OUT_HI,
    OUT_LO,
    OUT_SIGMA_MIN,
    OUT_SIZE,
    SC_DAMPING_MAX,
    SC_SIGMA_THRESHOLD,
    SC_SLOW_ZONE,
    SC_STOP_MARGIN,
    damped_solve_into,
    rate_limit_into,
    solve_into,
)
from backend.control.kernels import adaptive_damping as adaptive_damping  # the damping law, public here
from backend.control.vectors import all_set, any_set


def damped_solve(
    J: np.ndarray, x: np.ndarray, threshold: float, damping_max: float
) -> tuple[np.ndarray, float, float, float]:
    """J† x with the adaptive damping at J's smallest singular value, for J (m, n) and x (m,).

    Returns (J† x (n,), σ_min, λ, manipulability Πσ) with λ = ``adaptive_damping(σ_min, threshold,
    damping_max)`` and J† = Jᵀ (J Jᵀ + λ² I)⁻¹ = (Jᵀ J + λ² I)⁻¹ Jᵀ, from one symmetric eigen-decomposition
    of the smaller Gram matrix (J Jᵀ for the 6 × 7 arm; its eigenvalues are the σ², its eigenvectors the
    left singular vectors). That is several times cheaper than an SVD and gives the same J† x to
    rounding; σ_min = √(max(λ_min(J Jᵀ), 0)) is exact to about √ε·σ_max ≈ 1e-8 (so it reads ~1e-8 rather
    than ~1e-16 at an exact singularity, where the damping is at its maximum either way).
    One compiled call (:func:`backend.control.kernels.damped_solve_into`); J and x are used as float64
    C-contiguous arrays (converted if they are not).
    """
    y = np.empty(J.shape[1])
    try:
        sigma_min, lam, manip = damped_solve_into(J, x, threshold, damping_max, y)
    except TypeError:  # not float64 C-contiguous (or not arrays): the kernel takes exactly that
        sigma_min, lam, manip = damped_solve_into(_f64(J), _f64(x), float(threshold), float(damping_max), y)
    return y, sigma_min, lam, manip


def damped_pinv(J: np.ndarray, damping: float) -> np.ndarray:
    """Damped least-squares inverse J† = Jᵀ (J Jᵀ + λ² I)⁻¹, (n, m) for J (m, n), λ = ``damping`` ≥ 0.

    With λ > 0 every gain σ/(σ² + λ²) is at most 1/(2λ), so ‖J† ξ‖ ≤ ‖ξ‖ / (2λ) even at a singularity.
    λ = 0 is the Moore–Penrose pseudo-inverse of a full-rank J.
    """
    JJ = np.asarray(J, dtype=np.float64)
    wide = JJ.shape[1] >= JJ.shape[0]
    es = eigenpy.SelfAdjointEigenSolver(JJ @ JJ.T if wide else JJ.T @ JJ)
    V = es.eigenvectors()
    G = (V / (es.eigenvalues() + float(damping) ** 2)) @ V.T
    return JJ.T @ G if wide else G @ JJ.T


def saturate_twist(twist: np.ndarray, v_max_mps: float, w_max_rad_s: float) -> tuple[np.ndarray, float]:
    """Scale the whole twist (6,) so |v| ≤ v_max_mps and |w| ≤ w_max_rad_s; returns (twist, scale ≤ 1).

    One common scale factor keeps the twist's direction (the ratio of every component).
    """
    t = np.asarray(twist, dtype=np.float64)
    v0, v1, v2, w0, w1, w2 = t.tolist()
    nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    nw = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    s = min(1.0, v_max_mps / nv if nv > 0.0 else 1.0, w_max_rad_s / nw if nw > 0.0 else 1.0)
    return (t * s if s < 1.0 else t), s


def saturate_joint_velocity(dq: np.ndarray, dq_max: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale the whole dq (7,) so |dq_i| ≤ dq_max_i for every joint; returns (dq, scale ≤ 1)."""
    a = np.abs(dq)
    over = a > dq_max
    if not any_set(over):
        return dq, 1.0
    s = float(np.min(dq_max[over] / a[over]))
    return dq * s, s


def scale_into_bounds(dq: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale the whole dq (7,) into lo ≤ dq ≤ hi, where lo ≤ 0 ≤ hi; returns (dq, scale in [0, 1])."""
    up = dq > hi
    down = dq < lo
    if not any_set(up | down):
        return dq, 1.0
    s = 1.0
    if any_set(up):
        s = min(s, float(np.min(hi[up] / dq[up])))
    if any_set(down):
        s = min(s, float(np.min(lo[down] / dq[down])))
    return dq * max(0.0, s), max(0.0, s)


def rate_limit(
    dq: np.ndarray, dq_prev: np.ndarray, ddq_max: np.ndarray, dt: float
) -> tuple[np.ndarray, float]:
    """Limit the change from dq_prev to dq to ddq_max·dt per joint by scaling the whole change vector.

    Returns (dq_prev + s (dq - dq_prev), s in [0, 1]); a change within the limit (up to a relative 1e-9
    of rounding) returns ``dq`` itself and s = 1. One compiled call
    (:func:`backend.control.kernels.rate_limit_into`) on float64 C-contiguous arrays (converted if they
    are not).
    """
    out = np.empty(len(dq))
    try:
        s = rate_limit_into(dq, dq_prev, ddq_max, dt, out)
    except TypeError:  # not float64 C-contiguous (or not arrays): the kernel takes exactly that
        s = rate_limit_into(_f64(dq), _f64(dq_prev), _f64(ddq_max), float(dt), out)
    if s == 1.0:
        return dq, 1.0
    return out, s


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


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a float64 C-contiguous array (the kernels' argument type); ``a`` itself when it is one."""
    return np.ascontiguousarray(a, dtype=np.float64)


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
        free = self.stop_margin + np.maximum(
            self.slow_zone - self.stop_margin, self.dq_max**2 / (2.0 * self.ddq_brake)
        )
        self._q_free_lo = self.q_min + free
        self._q_free_hi = self.q_max - free
        self._lo_free = _frozen(-self.dq_max)
        self._hi_free = _frozen(self.dq_max.copy())
        self._no_lock = _frozen(np.zeros(7, dtype=bool))
        limits = np.empty((6, 7))
        limits[LIM_Q_MIN], limits[LIM_Q_MAX], limits[LIM_DQ_MAX] = self.q_min, self.q_max, self.dq_max
        limits[LIM_DDQ_BRAKE], limits[LIM_Q_FREE_LO], limits[LIM_Q_FREE_HI] = (
            self.ddq_brake,
            self._q_free_lo,
            self._q_free_hi,
        )
        self._limits = _frozen(limits)
        scalars = np.empty(4)
        scalars[SC_STOP_MARGIN], scalars[SC_SLOW_ZONE] = self.stop_margin, self.slow_zone
        scalars[SC_SIGMA_THRESHOLD], scalars[SC_DAMPING_MAX] = self.sigma_threshold, self.damping_max
        self._scalars = _frozen(scalars)

    def bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) joint velocity bounds (7,) at q, rad/s (read-only arrays)."""
        if all_set((q >= self._q_free_lo) & (q <= self._q_free_hi)):
            return self._lo_free, self._hi_free
        return position_velocity_bounds(
            q, self.q_min, self.q_max, self.dq_max, self.ddq_brake, self.stop_margin, self.slow_zone
        )

    def solve(self, q: np.ndarray, J: np.ndarray, twist: np.ndarray) -> Mapped:
        """Joint velocities (7,) rad/s for the tip twist (6,) at joint positions q (7,) with Jacobian J (6, 7).

        One compiled call (:func:`backend.control.kernels.solve_into`) on float64 C-contiguous arrays
        (converted if they are not). Far from every limit ``lo``, ``hi`` and ``locked`` are shared
        read-only arrays; otherwise they are new arrays of this result.
        """
        out = np.empty(OUT_SIZE)
        locked = np.empty(7, dtype=np.bool_)
        try:
            solve_into(q, J, twist, self._limits, self._scalars, out, locked)
        except TypeError:  # not float64 C-contiguous (or not arrays): the kernel takes exactly that
            solve_into(_f64(q), _f64(J), _f64(twist), self._limits, self._scalars, out, locked)
        sigma_min, damping, manipulability, scale, free = out[OUT_SIGMA_MIN:].tolist()
        if free:
            return Mapped(
                out[OUT_DQ],
                sigma_min,
                damping,
                manipulability,
                self._no_lock,
                scale,
                self._lo_free,
                self._hi_free,
            )
        return Mapped(
            out[OUT_DQ], sigma_min, damping, manipulability, locked, scale, out[OUT_LO], out[OUT_HI]
        )
