"""Wrist calibration files (``static/calibration/*.json``): the one reader every side uses.

A calibration holds, in metres, with ``T_a_b`` mapping coordinates in ``{b}`` to ``{a}``:

- ``T_f_p``: probe tip ``{p}`` in the robot flange frame (the link named ``robot_flange_link``);
- ``T_p_cl``: left camera optical frame ``{cl}`` in ``{p}``;
- ``T_cl_cr``: right camera optical frame ``{cr}`` in ``{cl}``;
- per-camera stream settings (model, serial, width, height, fps);
- optionally ``R_p_normal_correction``: a rotation (3, 3) applied to the fitted surface normal in
  ``{p}``, the correction of a flat-plate tilt self-check (the common camera-pair mounting rotation
  biases the normal in the probe frame); identity when the file has none.

Fusion (eq. 2): ``P_b = T_b_p · T_p_cl · (P_cl ∪ T_cl_cr · P_cr)``.

Versions: ``default.json`` is the nominal (typed-in) calibration; the calibration procedures
(``omnitilt calibrate``) write versioned files ``calibration-<UTC time>-<procedure>.json`` beside it,
each with a ``provenance`` section (date, procedure, board, camera serials, residuals, views used).
:func:`newest_calibration_path` is the newest versioned file, else ``default.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
CALIBRATION_DIR = STATIC_DIR / "calibration"
DEFAULT_CALIBRATION = CALIBRATION_DIR / "default.json"
VERSIONED_PREFIX = "calibration-"  # versioned files: calibration-YYYYMMDDTHHMMSS_ffffffZ-<procedure>.json


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file, the field and the problem."""


@dataclass(frozen=True)
class Calibration:
    T_f_p: np.ndarray
    T_p_cl: np.ndarray
    T_cl_cr: np.ndarray
    flange_link: str
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)
    probe: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    R_p_normal_correction: np.ndarray = field(default_factory=lambda: np.eye(3))
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def T_p_cr(self) -> np.ndarray:
        """Right camera optical frame in {p}, (4, 4)."""
        return self.T_p_cl @ self.T_cl_cr

    def T_p_c(self, camera_id: str) -> np.ndarray:
        """Camera ``left`` or ``right`` optical frame in {p}, (4, 4)."""
        if camera_id == "left":
            return self.T_p_cl
        if camera_id == "right":
            return self.T_p_cr
        raise CalibrationError(f"camera id {camera_id!r} is not 'left' or 'right'")


def _rigid(path: str, name: str, value: Any) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {name} is not a 4×4 numeric matrix") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise CalibrationError(f"{path}: {name} must be a finite 4×4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise CalibrationError(f"{path}: {name} rotation is not orthonormal with det +1")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{path}: {name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if np.abs(T[:3, 3]).max() > 2.0:
        raise CalibrationError(
            f"{path}: {name} translation {T[:3, 3].tolist()} m is implausibly large (> 2 m)"
        )
    return T


def _rotation(path: str, name: str, value: Any) -> np.ndarray:
    """``value`` as a (3, 3) rotation (orthonormal, det +1), or CalibrationError naming the field."""
    try:
        R = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {name} is not a 3×3 numeric matrix") from None
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise CalibrationError(f"{path}: {name} must be a finite 3×3 matrix, got shape {R.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise CalibrationError(f"{path}: {name} is not a rotation (orthonormal with det +1)")
    return R


def load_calibration(path: str | Path | None = None) -> Calibration:
    """Read and check a calibration file (default ``static/calibration/default.json``).

    A bare name such as ``"default"`` is looked up in ``static/calibration/``.
    """
    p = Path(path) if path is not None else DEFAULT_CALIBRATION
    if path is not None and not p.suffix and not p.exists():
        p = CALIBRATION_DIR / f"{p.name}.json"
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        known = sorted(x.stem for x in CALIBRATION_DIR.glob("*.json"))
        raise CalibrationError(f"calibration file {str(p)!r} does not exist; known: {known}") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("schema") != 1:
        raise CalibrationError(f'{p}: expected a JSON object with "schema": 1')
    missing = [k for k in ("T_f_p", "T_p_cl", "T_cl_cr") if k not in data]
    if missing:
        raise CalibrationError(f"{p}: missing {missing}")
    correction = np.eye(3)
    if "R_p_normal_correction" in data:
        correction = _rotation(str(p), "R_p_normal_correction", data["R_p_normal_correction"])
    return Calibration(
        T_f_p=_rigid(str(p), "T_f_p", data["T_f_p"]),
        T_p_cl=_rigid(str(p), "T_p_cl", data["T_p_cl"]),
        T_cl_cr=_rigid(str(p), "T_cl_cr", data["T_cl_cr"]),
        flange_link=str(data.get("robot_flange_link", "fr3_link8")),
        cameras=dict(data.get("cameras", {})),
        probe=dict(data.get("probe", {})),
        source=str(p),
        R_p_normal_correction=correction,
        provenance=dict(data.get("provenance", {})),
    )


def versioned_name(stamp_utc: datetime, procedure: str) -> str:
    """The file name of a calibration written at ``stamp_utc`` (an aware UTC datetime) by ``procedure``;
    names sort in time order."""
    if stamp_utc.utcoffset() != timedelta(0):
        raise CalibrationError(f"versioned calibration stamps are UTC, got {stamp_utc.isoformat()}")
    if not procedure.replace("-", "").isalnum():
        raise CalibrationError(f"procedure name {procedure!r} must be letters, digits and '-'")
    return f"{VERSIONED_PREFIX}{stamp_utc:%Y%m%dT%H%M%S_%f}Z-{procedure}.json"


def newest_calibration_path(directory: str | Path | None = None) -> Path:
    """The newest versioned calibration file in ``directory`` (default ``static/calibration/``), or
    ``default.json`` there when it holds none."""
    d = Path(directory) if directory is not None else CALIBRATION_DIR
    versioned = sorted(d.glob(f"{VERSIONED_PREFIX}*.json"))
    return versioned[-1] if versioned else d / DEFAULT_CALIBRATION.name


def load_newest_calibration(directory: str | Path | None = None) -> Calibration:
    """:func:`load_calibration` of :func:`newest_calibration_path`."""
    return load_calibration(newest_calibration_path(directory))


ROBOT_LIMITS = STATIC_DIR / "robot" / "fr3_limits.json"


@dataclass(frozen=True)
class RobotLimits:
    """FR3 joint limits, (7,) each: positions (rad), velocities (rad/s), accelerations (rad/s²)."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    ddq_max: np.ndarray


def load_robot_limits(path: str | Path | None = None) -> RobotLimits:
    """Read the FR3 datasheet limits (default ``static/robot/fr3_limits.json``)."""
    p = Path(path) if path is not None else ROBOT_LIMITS
    try:
        data = json.loads(p.read_text())
    except (FileNotFoundError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"robot limits file {str(p)!r} cannot be read: {exc}") from None
    out = {}
    for key in ("q_min_rad", "q_max_rad", "dq_max_rad_s", "ddq_max_rad_s2"):
        v = np.asarray(data.get(key), dtype=np.float64)
        if v.shape != (7,) or not np.isfinite(v).all():
            raise CalibrationError(f"{p}: {key} must be 7 finite numbers, got {data.get(key)!r}")
        out[key] = v
    if not (out["q_min_rad"] < out["q_max_rad"]).all() or (out["dq_max_rad_s"] <= 0).any():
        raise CalibrationError(f"{p}: need q_min < q_max and positive velocity limits")
    return RobotLimits(out["q_min_rad"], out["q_max_rad"], out["dq_max_rad_s"], out["ddq_max_rad_s2"])
