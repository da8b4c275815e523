"""Optional temporal filter of the surface normal, with a known lag.

A first-order low-pass on the unit sphere: ``n_f ← normalise(n_f + α (n − n_f))`` with
``α = 1 − exp(−Δt / τ)``, so irregular frame intervals are handled exactly. Its lag is that of a
first-order system with time constant τ, sampled every Δt (with a = exp(−Δt/τ)):

- a normal turning at a steady rate ω trails by Δt·a / (1 − a) seconds (→ τ as Δt → 0; an angle of ω
  times that);
- a sinusoidal motion of frequency f (respiration: 0.2–0.3 Hz) is delayed by
  atan(a sin ωΔt / (1 − a cos ωΔt)) / ω with ω = 2πf (→ atan(ωτ)/ω ≤ τ as Δt → 0), its amplitude
  scaled by about 1 / sqrt(1 + (ωτ)²).

``omnitilt bench perception`` measures the lag on a respiration-like motion next to these formulas.
τ = 0 passes every normal through unchanged. The quadric's frame-to-frame normal noise is already a
fraction of a degree, so the pipeline does not filter by default: respiration tracking should not pay a
lag for smoothness it does not need.
"""

from __future__ import annotations

import math

import numpy as np

from backend.perception.errors import InvalidInput, NonFiniteInput


class NormalFilter:
    """First-order low-pass of a unit normal (see the module docstring for its lag).

    Args:
        tau_s: time constant (s), >= 0; 0 disables filtering.
        reset_after_s: after a gap longer than this (s) between updates the filter restarts at the new
            normal instead of blending with a stale one.
        reset_angle_rad: a new normal farther than this (rad) from the filtered one restarts the filter
            (the probe moved to another place; blending would report a normal that is nowhere).
    """

    def __init__(
        self, tau_s: float, *, reset_after_s: float = 0.5, reset_angle_rad: float = math.radians(20.0)
    ) -> None:
        for name, v in (
            ("tau_s", tau_s),
            ("reset_after_s", reset_after_s),
            ("reset_angle_rad", reset_angle_rad),
        ):
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise InvalidInput(f"NormalFilter {name} must be a finite number >= 0, got {v!r}")
        self.tau_s = float(tau_s)
        self.reset_after_s = float(reset_after_s)
        self._cos_reset = math.cos(reset_angle_rad)
        self._n: np.ndarray | None = None
        self._t = -math.inf

    def reset(self) -> None:
        """Forget the state: the next update returns its input."""
        self._n, self._t = None, -math.inf

    def phase_lag_s(self, freq_hz: float, dt_s: float | None = None) -> float:
        """Delay (s) of a sinusoidal normal motion of ``freq_hz`` through this filter, updated every
        ``dt_s`` seconds (None: continuously)."""
        w = 2 * math.pi * freq_hz
        if self.tau_s == 0:
            return 0.0
        if dt_s is None:
            return math.atan(w * self.tau_s) / w if w > 0 else self.tau_s
        a = math.exp(-dt_s / self.tau_s)
        if w == 0:
            return dt_s * a / (1 - a)
        return math.atan2(a * math.sin(w * dt_s), 1 - a * math.cos(w * dt_s)) / w

    def update(self, normal: np.ndarray, t_s: float) -> np.ndarray:
        """Feed the normal (3,) measured at time ``t_s`` (s, increasing); return the filtered unit normal."""
        n = np.asarray(normal, dtype=np.float64)
        if n.shape != (3,):
            raise InvalidInput(f"normal must have shape (3,), got {n.shape}")
        if not (np.isfinite(n).all() and math.isfinite(t_s)):
            raise NonFiniteInput(f"normal {n.tolist()} at t = {t_s!r} s is not finite")
        norm = float(np.linalg.norm(n))
        if not norm > 1e-12:
            raise InvalidInput(f"normal {n.tolist()} has no direction")
        n = n / norm
        if t_s <= self._t:
            raise InvalidInput(f"time must increase: got t = {t_s} s after {self._t} s")
        dt, self._t = t_s - self._t, t_s
        if (
            self._n is None
            or self.tau_s == 0
            or dt > self.reset_after_s
            or float(n @ self._n) < self._cos_reset
        ):
            self._n = n
            return n.copy()
        f = self._n + (1.0 - math.exp(-dt / self.tau_s)) * (n - self._n)
        self._n = f / np.linalg.norm(f)
        return self._n.copy()
