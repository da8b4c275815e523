"""The contact campaign's figures from what its monitor saw: stretches above a force, pressing after a
stop, and the verdict against the safety targets."""

from __future__ import annotations

import math

from omnitilt.bench.contacts import pressing_after, summarise, verdict
from omnitilt.bench.faults import longest_above


def _series(forces: list[float], dt: float = 0.01) -> list[tuple[float, float]]:
    return [(k * dt, f) for k, f in enumerate(forces)]


def test_the_longest_stretch_above_a_level_is_measured_between_samples() -> None:
    truth = _series([7.0] * 10 + [15.0] * 31 + [7.0] * 5 + [15.0] * 11 + [7.0])
    assert math.isclose(longest_above(truth, 14.0), 0.30)
    assert longest_above(truth, 20.0) == 0.0
    assert longest_above([], 1.0) == 0.0


def test_pressing_after_a_stop_counts_until_the_force_is_below_one_newton() -> None:
    truth = _series([7.0] * 50 + [0.5] * 10)
    assert math.isnan(pressing_after(truth, None))
    assert math.isclose(pressing_after(truth, 0.2), 0.30)
    # never released: the whole rest of the record counts
    assert math.isclose(pressing_after(_series([7.0] * 50), 0.1), 0.39)


def test_a_contact_is_summarised_from_its_events_and_modes_and_the_verdict_names_each_target() -> None:
    truth = _series([7.0] * 100 + [30.0] * 3 + [0.0] * 10)
    events = [
        (0.5, "safety", "hold: The camera view has not updated"),
        (1.0, "safety", "stop: The camera view did not recover; retract: lifted off first"),
        (1.2, "transition", "track -> fault"),
    ]
    quiet = summarise(_series([7.0] * 100), [], [(0.0, "ok")], 7.0)
    loud = summarise(truth, events, [(0.0, "ok"), (1.01, "reflex: retract")], 7.0)
    assert loud["peak_n"] == 30.0 and loud["reflex"] and len(loud["reactions"]) == 2
    assert math.isclose(loud["pressing_after_stop_s"], 0.03)
    assert not quiet["reactions"] and not quiet["reflex"] and math.isnan(quiet["pressing_after_stop_s"])
    for r in (quiet, loud):
        r.update(tracked=True, tracked_s=60.0)
    v = verdict([quiet, loud], 7.0)
    assert v["contacts"] == 2 and v["tracked"] == 2
    assert not v["hard_limit_met"] and v["peak_n"] == 30.0
    assert v["contacts_with_reactions"] == 1 and not v["no_reaction_met"]
    assert v["twice_setpoint_met"] and v["reflex_contacts"] == 1
    assert verdict([quiet], 7.0)["hard_limit_met"] and verdict([quiet], 7.0)["no_reaction_met"]
