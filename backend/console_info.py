"""What the backend tells the console besides its streams: the bounds it enforces on what an operator
can set, and the B-mode scoring ROI in pixels of the newest frame. The ``status`` command merges
:func:`console_entries` into its reply data, so the console bounds its sliders as the backend bounds
the commands and outlines the region that is really scored.

Where each bound is enforced (the values are read from the configuration, never restated):

- ``force_setpoint_n``: ``set_force`` and ``load_preset`` accept ``[control.force_setpoint_min_n,
  control.force_setpoint_max_n]`` (inclusive); the initial value is ``workflow.force_setpoint_n``.
- ``target_tilt_deg``: every commanded out-of-plane angle (``set_target_tilt``, ``lock_at``, the ends
  of a sweep) passes the safety supervisor's check, ``|tilt| <= safety.tilt_max_rad`` (at zero in-plane
  angle, which is what the console sends).
- ``sweep_range_deg``: the out-of-plane sweep starts at 0° and ends at ± range, so the same
  ``safety.tilt_max_rad`` bounds the range in either direction (its sign sets the direction; 0 is
  refused); the initial value is ``workflow.sweep_range_deg``.
- ``sweep_step_deg``: ``start_sweep`` refuses a step below ``workflow.sweep_min_step_deg``; a sweep
  has at least one step, whose end (the step itself) the supervisor bounds by ``safety.tilt_max_rad``.
  The initial value is ``workflow.sweep_step_deg``. Range and step together are further bounded by
  ``workflow.sweep_max_steps`` (the backend's refusal names it); one slider each cannot show that.

The ROI is :func:`backend.scoring.fan_roi_mask`'s region with the workflow's fractions applied to a
frame's fan ``[apex_row_px, apex_col_px, half_angle_rad, max_radius_px]``: the annular sector of radii
``r_min_frac · max_radius_px`` … ``r_max_frac · max_radius_px`` from the apex and half angle
``half_angle_frac · half_angle_rad`` about the fan's axis (straight down the image).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from backend.config import BackendConfig
from backend.workflow import WorkflowConfig


class ConsoleInfoError(ValueError):
    """A B-mode fan from which no scoring ROI can be described (names the value and what is right)."""


def limits(cfg: BackendConfig) -> dict[str, dict[str, float]]:
    """The ``limits`` entry: ``{name: {"min", "max"[, "value"]}}`` in display units (N, degrees).

    Names: force_setpoint_n, target_tilt_deg, sweep_range_deg, sweep_step_deg (see the module docstring
    for where the backend enforces each).
    """
    tilt_max_deg = math.degrees(cfg.safety.tilt_max_rad)
    w = cfg.workflow
    return {
        "force_setpoint_n": {
            "min": float(cfg.control.force_setpoint_min_n),
            "max": float(cfg.control.force_setpoint_max_n),
            "value": float(w.force_setpoint_n),
        },
        "target_tilt_deg": {"min": -tilt_max_deg, "max": tilt_max_deg},
        "sweep_range_deg": {"min": -tilt_max_deg, "max": tilt_max_deg, "value": float(w.sweep_range_deg)},
        "sweep_step_deg": {
            "min": float(w.sweep_min_step_deg),
            "max": tilt_max_deg,
            "value": float(w.sweep_step_deg),
        },
    }


def scoring_roi(cfg: WorkflowConfig, fan: np.ndarray) -> dict[str, float]:
    """The ``roi`` entry for a frame's ``fan`` (4,): apex_row_px, apex_col_px, r_min_px, r_max_px (px
    from the apex) and half_angle_rad (about the fan's axis), as ``fan_roi_mask`` scores it.

    Raises ConsoleInfoError for a fan ``fan_roi_mask`` would refuse.
    """
    f = np.asarray(fan, dtype=np.float64)
    if f.shape != (4,) or not np.isfinite(f).all():
        raise ConsoleInfoError(
            f"fan must be 4 finite numbers [apex_row, apex_col, half_angle, max_radius], got {f.tolist()}"
        )
    apex_row, apex_col, half_angle, max_radius = f.tolist()
    if not 0.0 < half_angle < math.pi / 2 or max_radius <= 0.0:
        raise ConsoleInfoError(f"fan needs 0 < half_angle_rad < pi/2 and max_radius_px > 0, got {f.tolist()}")
    return {
        "apex_row_px": apex_row,
        "apex_col_px": apex_col,
        "r_min_px": cfg.roi_r_min_frac * max_radius,
        "r_max_px": cfg.roi_r_max_frac * max_radius,
        "half_angle_rad": cfg.roi_half_angle_frac * half_angle,
    }


def console_entries(cfg: BackendConfig, fan: np.ndarray | None) -> dict[str, Any]:
    """What the status reply adds for the console: ``limits`` always; ``roi`` for the newest B-mode
    frame's ``fan`` (None before the first frame: no ``roi``); ``roi_error`` (the reason) instead of
    ``roi`` when that fan describes no ROI."""
    out: dict[str, Any] = {"limits": limits(cfg)}
    if fan is not None:
        try:
            out["roi"] = scoring_roi(cfg.workflow, fan)
        except ConsoleInfoError as exc:
            out["roi_error"] = str(exc)
    return out
