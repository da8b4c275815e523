"""What the console asks the backend for, besides the streams: the bounds it enforces on targets
(so sliders are bounded as the backend bounds them) and the B-mode scoring ROI (so the outline shows
what is really scored). Both come from the ``status`` command's reply data, polled every few seconds.

Expected reply data entries (absent entries are reported on screen, never guessed)::

    "limits": {"force_setpoint_n": {"min": 1.0, "max": 15.0, "value": 7.0},
               "target_tilt_deg": {"min": -60.0, "max": 60.0},
               "sweep_range_deg": {"min": -120.0, "max": 120.0, "value": 30.0},
               "sweep_step_deg":  {"min": 0.2, "max": 10.0, "value": 1.0}}
    "roi": {"apex_row_px": ..., "apex_col_px": ..., "r_min_px": ..., "r_max_px": ..., "half_angle_rad": ...}
    "roi_error": "why the newest B-mode frame's fan describes no ROI"   (instead of "roi")

:func:`calibration_text` is the line about the wrist calibration (procedure, age, camera serials).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from app.bmode import FanRoi, RoiError

log = logging.getLogger("omnitilt.console")


@dataclass(frozen=True)
class Bounds:
    """A bounded numeric control: min, max, step and initial value (display units)."""

    lo: float
    hi: float
    step: float
    initial: float


STEPS = {"force_setpoint_n": 0.1, "target_tilt_deg": 0.5, "sweep_range_deg": 1.0, "sweep_step_deg": 0.1}


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def parse_bounds(name: str, data: Any) -> Bounds | None:
    """One ``limits`` entry as :class:`Bounds`, or None (logged) when it is malformed."""
    if not isinstance(data, dict):
        log.warning("backend limit %s is not an object: %r", name, data)
        return None
    lo, hi = _finite(data.get("min")), _finite(data.get("max"))
    if lo is None or hi is None or not lo < hi:
        log.warning("backend limit %s needs finite min < max, got %r", name, data)
        return None
    value = _finite(data.get("value"))
    if value is None:
        value = 0.0 if lo <= 0.0 <= hi else lo
    return Bounds(lo, hi, STEPS.get(name, (hi - lo) / 100.0), value)


class BackendInfo:
    """The newest limits and ROI reported by the backend. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._limits: dict[str, Bounds] = {}
        self._roi: FanRoi | None = None
        self._roi_problem = "the backend has not reported its scoring ROI"
        self.version = 0

    def bounds(self, name: str) -> Bounds | None:
        with self._lock:
            return self._limits.get(name)

    @property
    def roi(self) -> FanRoi | None:
        with self._lock:
            return self._roi

    @property
    def roi_problem(self) -> str:
        """Why no ROI is drawn ("" when one is)."""
        with self._lock:
            return self._roi_problem

    def update(self, data: dict[str, Any]) -> bool:
        """Take a status reply's data; returns True when the limits changed (widgets need rebuilding)."""
        limits: dict[str, Bounds] = {}
        raw = data.get("limits")
        if isinstance(raw, dict):
            for name, entry in raw.items():
                b = parse_bounds(str(name), entry)
                if b is not None:
                    limits[str(name)] = b
        roi, problem = None, "the backend has not reported its scoring ROI"
        if "roi" in data:
            try:
                roi, problem = FanRoi.from_json(data["roi"]), ""
            except RoiError as exc:
                problem = f"the backend's ROI cannot be drawn: {exc}"
        elif "roi_error" in data:
            problem = f"the backend cannot place its scoring ROI: {data['roi_error']}"
        with self._lock:
            changed = limits != self._limits
            self._limits = limits
            self._roi, self._roi_problem = roi, problem
            if changed:
                self.version += 1
        return changed


def calibration_text(
    provenance: dict[str, Any],
    source: str,
    now_utc: datetime,
    connected_serials: dict[str, str] | None,
) -> tuple[str, str]:
    """(the line about the wrist calibration, a warning or "") for the console.

    provenance: the calibration file's ``provenance`` section (``created_utc``, ISO 8601 UTC;
    ``procedure``; ``camera_serials``: camera id → serial); empty for the typed-in ``default.json``.
    source: the file's path. now_utc: an aware UTC datetime. connected_serials: camera id → serial of
    the connected cameras, or None when they are not known (nothing on the bus reports them).
    The warning names each camera whose connected serial differs from the file's.
    """
    name = Path(source).name or "(none)"
    created = provenance.get("created_utc")
    procedure = provenance.get("procedure")
    if not isinstance(created, str) or not isinstance(procedure, str):
        return f"Calibration {name}: typed in (no procedure, no date)", ""
    try:
        stamp = datetime.fromisoformat(created)
    except ValueError:
        return f"Calibration {name}: {procedure}, date unreadable ({created!r})", ""
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=UTC)
    line = f"Calibration {name}: {procedure}, {_age(now_utc - stamp)} old"
    if connected_serials is None:
        return line, ""
    expected = provenance.get("camera_serials")
    expected = expected if isinstance(expected, dict) else {}
    differ = [
        f"{cid} is {serial}, the file has {expected.get(cid)}"
        for cid, serial in sorted(connected_serials.items())
        if expected.get(cid) != serial
    ]
    if not differ:
        return line, ""
    return line, "Cameras differ from the calibration (recalibrate): " + "; ".join(differ)


def _age(delta: timedelta) -> str:
    """'42 s', '5 min', '3 h' or '12 d' (a negative age, a clock skew, reads as 0 s)."""
    s = max(0.0, delta.total_seconds())
    for unit, size in (("d", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if s >= size:
            return f"{int(s // size)} {unit}"
    return f"{int(s)} s"
