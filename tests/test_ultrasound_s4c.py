"""The phantom's subcostal four-chamber view: equation 11 over an out-of-plane sweep peaks at the true tilt."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.scoring import fan_roi_mask, score_s4c
from drivers.twin.anatomy import make_anatomy
from drivers.twin.ultrasound import BmodeSimulator

SWEEP_DEG = np.arange(-5.0, 35.5, 1.0)
FORCE_N = 7.2  # the paper's phantom contact force


def probe_pose(tilt_rad: float, tip_body: np.ndarray) -> np.ndarray:
    """T_body_p with the array along x_body and z_p = -z_body rotated by ``tilt_rad`` about probe x."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = tip_body
    return T


def _sweep(s4c_tilt_deg: float, seed: int, window_xy: tuple[float, float]) -> np.ndarray:
    """Equation-11 score of each frame of a sweep over SWEEP_DEG at the phantom's window."""
    anatomy = make_anatomy("phantom", {"s4c_tilt_deg": s4c_tilt_deg, "window_xy_m": list(window_xy)})
    sim = BmodeSimulator(anatomy, seed=seed)
    roi = fan_roi_mask(sim.shape, sim.fan)
    # The probe pivots about its tip, pressed to the phantom's pivot depth at the window.
    tip = anatomy.window_body - np.array([0.0, 0.0, anatomy.params["pivot_depth_m"]])
    scores = []
    for i, tilt in enumerate(SWEEP_DEG):
        frame = sim.render(probe_pose(math.radians(tilt), tip), FORCE_N, 0.5 * i)
        scores.append(score_s4c(frame.pixels, roi).score)
    return np.asarray(scores)


@pytest.mark.parametrize(
    ("s4c_tilt_deg", "seed", "window_xy"),
    [(20.0, 0, (0.0, 0.0)), (20.0, 7, (0.02, -0.01)), (12.0, 1, (0.0, 0.0)), (27.0, 2, (0.0, 0.0))],
)
def test_s4c_score_peaks_within_one_degree_of_the_true_tilt(
    s4c_tilt_deg: float, seed: int, window_xy: tuple[float, float]
) -> None:
    scores = _sweep(s4c_tilt_deg, seed, window_xy)
    best = SWEEP_DEG[int(np.argmax(scores))]
    assert abs(best - s4c_tilt_deg) <= 1.0, f"peak at {best}°, scores {np.round(scores, 3).tolist()}"
    # The view degrades within a few degrees either side: 4° away the score has clearly dropped.
    far = np.abs(SWEEP_DEG - s4c_tilt_deg) >= 4.0
    assert scores.max() - scores[far].max() > 0.01
