"""The live control loop's pacing helpers and statistics (no zenoh, no wall-clock thresholds)."""

from __future__ import annotations

import itertools

import pytest

from backend import service
from backend.service import LoopStats


def test_sleep_until_never_returns_before_the_deadline() -> None:
    ticks = itertools.count()
    clock = lambda: next(ticks) * 1e-5  # noqa: E731 - a fake clock that advances 10 µs per reading
    deadline = 0.5 * service.SPIN_MARGIN_S  # inside the spin margin: no sleep, spin only
    service._sleep_until(deadline, clock)
    assert clock() >= deadline
    before = next(ticks)
    service._sleep_until(0.0, clock)  # already late: one reading to see it, one to stop spinning
    assert next(ticks) - before == 3


def test_realtime_priority_outside_the_range_is_refused() -> None:
    for bad in (0, 100, -1):
        with pytest.raises(ValueError, match="outside 1–99"):
            service._realtime(bad)


def test_loop_stats_report_rate_jitter_work_latency_and_priority() -> None:
    stats = LoopStats(0.001, window=100)
    stats.rt_priority = 50
    for k in range(100):
        late = 0.004 if k % 25 == 0 else 0.0
        stats.add(0.001 + late, 0.0003, 0.05 if k % 2 else None)
    s = stats.summary()
    assert s["rate_hz"] == pytest.approx(1.0 / (0.001 + 0.004 * 4 / 100))
    assert s["period_p50_s"] == pytest.approx(0.001)
    assert s["period_max_s"] == pytest.approx(0.005)
    assert s["work_p50_s"] == pytest.approx(0.0003)
    assert s["latency_s"] == pytest.approx(0.05)
    assert s["overruns"] == 4.0 and s["rt_priority"] == 50.0
