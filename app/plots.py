"""The plots: force and its setpoint, normal-relative tilt and its target, the surface normal in {b}
over time (all from the backend's status stream), and the last sweep's score against tilt.

Time runs in seconds relative to the newest sample (−window … 0). The plots are shared by every
browser (display only: no widget a browser could change).
"""

from __future__ import annotations

import math

import numpy as np
import viser
from viser import uplot

from app.live import Snapshot

_X = uplot.Series(label="t (s)")
_NO_TIME = {"x": uplot.Scale(time=False, auto=True)}


def y_range(
    ys: tuple[np.ndarray, ...], *, min_span: float, current: tuple[float, float] | None = None
) -> tuple[float, float] | None:
    """A y range over the finite values of ``ys`` (None when there is none), at least ``min_span`` tall.

    uPlot computes nothing when a series holds a NaN (gaps in our data: no target, no normal), so the
    console gives it the range itself. The range changes only when the data leave ``current`` or fill
    less than a third of it (a new range redraws the whole chart): it is then padded by a quarter of
    the data's span and rounded outward to a tenth of ``min_span``.
    """
    finite = [y[np.isfinite(y)] for y in ys]
    finite = [f for f in finite if f.size]
    if not finite:
        return current
    lo = min(float(f.min()) for f in finite)
    hi = max(float(f.max()) for f in finite)
    if current is not None:
        inside = current[0] <= lo and hi <= current[1]
        if inside and (current[1] - current[0]) <= 3.0 * max(hi - lo, min_span):
            return current
    pad = max(0.25 * (hi - lo), 0.5 * max(0.0, min_span - (hi - lo)))
    q = min_span / 10.0
    return math.floor((lo - pad) / q) * q, math.ceil((hi + pad) / q) * q


def set_data(
    plot: viser.GuiUplotHandle, x: np.ndarray, ys: tuple[np.ndarray, ...], *, min_span: float
) -> None:
    """Show ``ys`` against ``x`` with the y range set explicitly (see :func:`y_range`)."""
    y_scale = plot.scales.get("y") if plot.scales else None
    current = tuple(y_scale["range"]) if y_scale and "range" in y_scale else None
    rng = y_range(ys, min_span=min_span, current=current)  # type: ignore[arg-type]
    if rng is not None and rng != current:
        plot.scales = {"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=False, range=rng)}
    plot.data = (x, *ys)


def _plot(
    gui: viser.GuiApi, title: str, series: tuple[uplot.Series, ...], *, y_label: str
) -> viser.GuiUplotHandle:
    empty = tuple(np.zeros(1) for _ in range(len(series)))
    return gui.add_uplot(
        data=empty,
        series=series,
        title=title,
        scales=_NO_TIME,
        axes=(uplot.Axis(label=series[0].get("label", "")), uplot.Axis(label=y_label)),
        legend=uplot.Legend(show=True),
        aspect=2.2,
    )


class PlotsView:
    def __init__(self, gui: viser.GuiApi) -> None:
        self.force = _plot(
            gui,
            "Contact force",
            (
                _X,
                uplot.Series(label="force", stroke="#4dabf7", width=2),
                uplot.Series(label="setpoint", stroke="#fcc419", dash=(6.0, 4.0)),
            ),
            y_label="N",
        )
        self.tilt = _plot(
            gui,
            "Tilt relative to the surface normal",
            (
                _X,
                uplot.Series(label="tilt", stroke="#4dabf7", width=2),
                uplot.Series(label="target", stroke="#ff922b", dash=(6.0, 4.0)),
            ),
            y_label="deg",
        )
        self.normal = _plot(
            gui,
            "Surface normal in the robot base frame",
            (
                _X,
                uplot.Series(label="x", stroke="#ff6b6b"),
                uplot.Series(label="y", stroke="#51cf66"),
                uplot.Series(label="z", stroke="#4dabf7"),
            ),
            y_label="",
        )
        self.sweep = _plot(
            gui,
            "Sweep: image score against tilt (click a marker in the 3D view to choose)",
            (
                uplot.Series(label="tilt (deg)"),
                uplot.Series(label="score", stroke="#4dabf7", points=uplot.Series_Points(show=True, size=5)),
                uplot.Series(
                    label="best",
                    stroke="#ff922b",
                    width=0,
                    points=uplot.Series_Points(show=True, size=11, fill="#ff922b"),
                ),
            ),
            y_label="score",
        )
        self._sweep_key: tuple[int, int, bool] | None = None

    def update(self, snap: Snapshot) -> None:
        h = snap.history
        if len(h) >= 2:
            t = h[:, 0] - h[-1, 0]
            d = 180.0 / math.pi
            set_data(self.force, t, (h[:, 1], h[:, 2]), min_span=2.0)
            set_data(self.tilt, t, (h[:, 3] * d, h[:, 4] * d), min_span=5.0)
            set_data(self.normal, t, (h[:, 5], h[:, 6], h[:, 7]), min_span=0.2)
        sweep = snap.sweep
        if sweep is None:
            return
        key = (sweep.sweep_id, len(sweep.tilt_rad), sweep.result is not None)
        if key == self._sweep_key:
            return
        self._sweep_key = key
        if sweep.result is not None and sweep.result.get("tilts_deg"):
            tilts = np.asarray(sweep.result["tilts_deg"], float)
            scores = np.asarray(sweep.result["scores"], float)
        else:
            tilts, scores = np.degrees(sweep.tilt_rad), sweep.score
        if len(tilts) == 0:
            return
        order = np.argsort(tilts)
        tilts, scores = tilts[order], scores[order]
        best = np.full_like(scores, np.nan)
        best[int(np.nanargmax(scores))] = np.nanmax(scores)
        set_data(self.sweep, tilts, (scores, best), min_span=0.1)
