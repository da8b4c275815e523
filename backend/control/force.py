"""Equation 10: contact force regulation along the probe axis by a velocity PD law."""

from __future__ import annotations

import math

from backend.control.config import ControlConfig
from backend.control.errors import ControlInputError


class ForceLaw:
    """v_f = K_p e_f + K_d ė_f with e_f = F_des - F_z, the derivative filtered (first order).

    The derivative is taken of the measured force (ė_f = -Ḟ_z while the setpoint is constant), so a
    setpoint step gives no derivative kick. On a velocity-controlled arm pressing on a surface of
    stiffness k, Ḟ_z = k v, so the loop rate is k K_p / (1 + k K_d): the derivative term makes the
    response nearly independent of stiffness on stiff surfaces (rate → K_p / K_d).

    Args:
        cfg: gains ``force_kp_mps_per_n``, ``force_kd_m_per_n``, ``force_derivative_filter_hz``, the
            setpoint bounds and ``v_force_max_mps``.
    """

    def __init__(self, cfg: ControlConfig) -> None:
        self._kp = cfg.force_kp_mps_per_n
        self._kd = cfg.force_kd_m_per_n
        self._tau = 1.0 / (2.0 * math.pi * cfg.force_derivative_filter_hz)
        self._f_lo = cfg.force_setpoint_min_n
        self._f_hi = cfg.force_setpoint_max_n
        self._v_max = cfg.v_force_max_mps
        self.setpoint_n = math.nan
        self.reset()

    def reset(self) -> None:
        """Forget the previous measurement and the filtered derivative."""
        self._f_prev: float | None = None
        self._df = 0.0

    def clamp_setpoint(self, f_des_n: float) -> float:
        """The setpoint ``f_des_n`` (N) clamped into [force_setpoint_min_n, force_setpoint_max_n]."""
        return min(self._f_hi, max(self._f_lo, float(f_des_n)))

    def step(self, f_meas_n: float, f_des_n: float, dt: float) -> float:
        """One step: v_f (m/s) along +probe z (positive presses into the body), |v_f| ≤ v_force_max_mps.

        Args:
            f_meas_n: measured force along +probe z, N (pressing gives > 0).
            f_des_n: setpoint, N (clamped to the configured bounds; see ``setpoint_n``).
            dt: time since the previous step, s (> 0).
        """
        if not dt > 0.0:
            raise ControlInputError(f"force law dt must be > 0 s, got {dt}")
        f = float(f_meas_n)
        self.setpoint_n = self.clamp_setpoint(f_des_n)
        if self._f_prev is not None:
            raw = -(f - self._f_prev) / dt
            self._df += (dt / (dt + self._tau)) * (raw - self._df)
        self._f_prev = f
        v = self._kp * (self.setpoint_n - f) + self._kd * self._df
        return min(self._v_max, max(-self._v_max, v))
