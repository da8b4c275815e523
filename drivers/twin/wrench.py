"""The FR3-like external wrench estimate in {p}: what the robot reports, not what the tissue feels.

The FR3 estimates the external wrench from joint torques, so the reading lags, is noisy and carries
a bias: a constant offset and the weight of payload the robot's model does not know about (so the
offset changes with the probe orientation). Sign as ``RobotState.wrench_p``: the wrench the probe
exerts on the environment (pressing gives fz > 0).
"""

from __future__ import annotations

import math

import numpy as np

from drivers.twin import kernels
from drivers.twin.scenario import Wrench

GRAVITY_M_S2 = 9.81
_BLOCK = 1024
_ZERO6 = np.zeros(6)


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


class WrenchEstimator:
    """Low-pass of the true wrench plus bias and per-physics-step white noise (seeded)."""

    def __init__(self, cfg: Wrench, seed: int) -> None:
        self.cfg = cfg
        rng = np.random.default_rng(np.random.SeedSequence([seed, 202]))
        self.bias_p = np.concatenate(
            [cfg.bias_force_n * _random_direction(rng), cfg.bias_torque_nm * _random_direction(rng)]
        )
        self._seed = seed
        self._sigma = np.array([cfg.noise_force_n] * 3 + [cfg.noise_torque_nm] * 3)
        self._noise = np.zeros((_BLOCK, 6))
        self._noise_block = -1
        self._com = np.array([float(c) for c in cfg.payload_com_p_m])  # (3,) m in {p}
        self._mg = cfg.payload_error_kg * GRAVITY_M_S2  # N
        self.filtered = np.zeros(6)
        self._beta_dt = -1.0  # the physics step the filter factor _beta belongs to
        self._beta = 0.0

    def reset(self, true_wrench_p: np.ndarray) -> None:
        """Settle the filter on ``true_wrench_p`` (6,) (after the probe was placed)."""
        w = np.array(true_wrench_p, dtype=np.float64)
        if w.shape != (6,):
            raise ValueError(f"true_wrench_p must be a (6,) wrench [f; τ], got shape {w.shape}")
        self.filtered = w

    def update(self, true_wrench_p: np.ndarray, dt_s: float) -> None:
        """Advance the lag by one physics step of ``dt_s`` with the true wrench (6,)."""
        if dt_s != self._beta_dt:
            self._beta_dt = dt_s
            self._beta = 1.0 - math.exp(-dt_s / self.cfg.lag_s)
        u = np.ascontiguousarray(true_wrench_p, dtype=np.float64)
        if u.shape != (6,):
            raise ValueError(f"true_wrench_p must be a (6,) wrench [f; τ], got shape {u.shape}")
        kernels.low_pass(self.filtered, u, self._beta)

    def payload_wrench_p(self, R_b_p: np.ndarray) -> np.ndarray:
        """(6,) the reading an unmodelled payload causes at orientation R_b_p (3, 3): the robot holds
        up ``payload_error_kg`` more than it knows, at ``payload_com_p_m`` (the reading's kernel with
        the other terms zero)."""
        out = np.empty(6)
        kernels.wrench_reading(_ZERO6, _ZERO6, self._rotation(R_b_p), self._mg, self._com, _ZERO6, out)
        return out

    @staticmethod
    def _rotation(R_b_p: np.ndarray) -> np.ndarray:
        R = np.asarray(R_b_p, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"R_b_p must be a (3, 3) rotation, got shape {R.shape}")
        return R

    def noise(self, step: int) -> np.ndarray:
        """(6,) the noise sample of physics step ``step`` (the same step always gives the same sample)."""
        block, i = divmod(step, _BLOCK)
        if block != self._noise_block:
            rng = np.random.default_rng(np.random.SeedSequence([self._seed, 203, block]))
            self._noise = rng.standard_normal((_BLOCK, 6)) * self._sigma
            self._noise_block = block
        return self._noise[i]

    def estimate(self, R_b_p: np.ndarray, step: int) -> np.ndarray:
        """(6,) the reported wrench at physics step ``step`` with the probe at orientation R_b_p."""
        noise = self.noise(step)
        out = np.empty(6)
        kernels.wrench_reading(
            self.filtered, self.bias_p, self._rotation(R_b_p), self._mg, self._com, noise, out
        )
        return out
