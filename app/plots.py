"""The plots: force and its setpoint, normal-relative tilt and its target, the surface normal in {b}
over time (all from the backend's status stream), and the last sweep's score against tilt.

Time runs in seconds relative to the newest sample (−window … 0). The plots are shared by every
browser (display only: no widget a browser could change).

uPlot draws nothing when a series holds a NaN (our gaps: no target yet, no normal) unless the y range
is given, and viser's chart loses its x window when its scales change afterwards; so each chart is
created with a fixed y range, and replaced by a new chart when the data leave that range.
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np
import viser
from viser import uplot

from app.live import Snapshot

_X = uplot.Series(label="t (s)")


def y_range(
    ys: tuple[np.ndarray, ...], *, min_span: float, current: tuple[float, float] | None = None
) -> tuple[float, float] | None:
    """A y range over the finite values of ``ys`` (``current`` when there is none), at least
    ``min_span`` tall. It stays ``current`` while the data lie inside it and fill at least a fifth of
    it; a new one is padded by a quarter of the data's span and rounded outward to a tenth of
    ``min_span``.
    """
    finite = [y[np.isfinite(y)] for y in ys]
    finite = [f for f in finite if f.size]
    if not finite:
        return current
    lo = min(float(f.min()) for f in finite)
    hi = max(float(f.max()) for f in finite)
    if current is not None:
        inside = current[0] <= lo and hi <= current[1]
        if inside and (current[1] - current[0]) <= 5.0 * max(hi - lo, min_span):
            return current
    pad = max(0.25 * (hi - lo), 0.5 * max(0.0, min_span - (hi - lo)))
    q = min_span / 10.0
    return math.floor((lo - pad) / q) * q, math.ceil((hi + pad) / q) * q


@dataclass
class Chart:
    """One uPlot chart that replaces itself when its y range must change."""

    gui: viser.GuiApi
    container: AbstractContextManager
    order: float
    title: str
    series: tuple[uplot.Series, ...]
    x_label: str
    y_label: str
    min_span: float
    handle: viser.GuiUplotHandle | None = None
    y: tuple[float, float] | None = None
    replaced: int = 0

    def show(self, x: np.ndarray, ys: tuple[np.ndarray, ...]) -> None:
        rng = y_range(ys, min_span=self.min_span, current=self.y)
        if rng is None:
            rng = (0.0, self.min_span)
        data = (np.asarray(x, np.float64), *(np.asarray(y, np.float64) for y in ys))
        if self.handle is not None and rng == self.y:
            self.handle.data = data
            return
        if self.handle is not None:
            self.handle.remove()
            self.replaced += 1
        self.y = rng
        with self.container:
            self.handle = self.gui.add_uplot(
                data=data,
                series=self.series,
                title=self.title,
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=False, range=rng)},
                axes=(uplot.Axis(label=self.x_label), uplot.Axis(label=self.y_label)),
                legend=uplot.Legend(show=True),
                aspect=2.2,
                order=self.order,
            )


class PlotsView:
    """The four charts, created inside ``container`` (a GUI tab or folder) from ``order`` on."""

    def __init__(self, gui: viser.GuiApi, container: AbstractContextManager, *, order: float) -> None:
        def chart(k: int, title: str, series: tuple[uplot.Series, ...], x: str, y: str, span: float) -> Chart:
            c = Chart(gui, container, order + k, title, series, x, y, span)
            c.show(np.zeros(2), tuple(np.full(2, np.nan) for _ in series[1:]))
            return c

        self.force = chart(
            0,
            "Contact force",
            (
                _X,
                uplot.Series(label="force", stroke="#4dabf7", width=2),
                uplot.Series(label="setpoint", stroke="#fcc419", dash=(6.0, 4.0)),
            ),
            "t (s)",
            "N",
            4.0,
        )
        self.tilt = chart(
            1,
            "Tilt relative to the surface normal",
            (
                _X,
                uplot.Series(label="tilt", stroke="#4dabf7", width=2),
                uplot.Series(label="target", stroke="#ff922b", dash=(6.0, 4.0)),
            ),
            "t (s)",
            "deg",
            5.0,
        )
        self.normal = chart(
            2,
            "Surface normal in the robot base frame",
            (
                _X,
                uplot.Series(label="x", stroke="#ff6b6b"),
                uplot.Series(label="y", stroke="#51cf66"),
                uplot.Series(label="z", stroke="#4dabf7"),
            ),
            "t (s)",
            "",
            0.4,
        )
        self.sweep = chart(
            3,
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
            "tilt (deg)",
            "score",
            0.1,
        )
        self._sweep_key: tuple[int, int, bool] | None = None

    def update(self, snap: Snapshot) -> None:
        h = snap.history
        if len(h) >= 2:
            t = h[:, 0] - h[-1, 0]
            d = 180.0 / math.pi
            self.force.show(t, (h[:, 1], h[:, 2]))
            self.tilt.show(t, (h[:, 3] * d, h[:, 4] * d))
            self.normal.show(t, (h[:, 5], h[:, 6], h[:, 7]))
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
        self.sweep.show(tilts, (scores, best))
