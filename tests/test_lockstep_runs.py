"""The lockstep shell: bit-for-bit repeatable for a seed, device rates honoured, and the e-stop and a lost
driver reaching a zero command within their budgets (2 control periods, 100 ms)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.core import BackendCore
from backend.lockstep import CHANNELS, Lockstep, LockstepConfig, LockstepError
from drivers.twin import Twin, load_scenario


def rig(tmp_path, scene: str = "flat", seed: int = 0) -> Lockstep:
    twin = Twin(load_scenario(scene, [f"seed={seed}"]))
    twin.place_probe(standoff_m=0.003)
    return Lockstep(twin, BackendCore(presets_dir=tmp_path), LockstepConfig(record_period_s=0.002))


def in_contact(ls: Lockstep) -> None:
    ls.run(0.1)
    assert ls.command("enable").accepted
    assert ls.command("approach").accepted
    ls.wait_state("contact", 3.0)


def scripted(ls: Lockstep) -> None:
    in_contact(ls)
    assert ls.command("set_target_tilt", degrees=12.0).accepted
    ls.run(0.6)


def test_repeatable_for_a_seed(tmp_path):
    a, b, c = rig(tmp_path / "a", seed=4), rig(tmp_path / "b", seed=4), rig(tmp_path / "c", seed=5)
    for ls in (a, b, c):
        scripted(ls)
    ra, rb, rc = a.recording(), b.recording(), c.recording()
    for name in CHANNELS:
        np.testing.assert_array_equal(ra[name], rb[name], err_msg=name)
    np.testing.assert_array_equal(ra.scores, rb.scores)
    np.testing.assert_array_equal(
        ra.surfaces[:, :4], rb.surfaces[:, :4]
    )  # compute times differ, results do not
    assert [e.text for e in ra.events] == [e.text for e in rb.events]
    assert not np.array_equal(ra["force"], rc["force"])  # another seed, another noise


def test_rates_and_recording(tmp_path):
    ls = rig(tmp_path)
    ls.run(0.5)
    rec = ls.recording()
    assert ls.steps == 500 and ls.t == pytest.approx(0.5)
    assert len(rec["t"]) == 250 and rec["truth_normal"].shape == (250, 3)
    timing = ls.twin.scenario.timing
    delivery = timing.exposure_lag_s + timing.camera_latency_s
    pairs = sum(1 for k in range(16) if k / 30.0 + delivery <= 0.499 + 1e-9)
    assert len(rec.surfaces) == pairs, f"30 Hz cameras delivered {delivery * 1e3:.0f} ms after capture"
    assert len(rec.scores) == 12  # 25 Hz B-mode from t = 0, each scored 20 ms later (0.48 s: due at 0.50 s)
    assert np.all(rec.surfaces[:, 1] == 1.0)  # every pair fitted
    assert rec.state_names()[-1] == "idle"
    assert rec.window(0.1, 0.2).sum() == 50
    assert set(ls.timings) >= {"control_step", "camera_render", "bmode_render", "twin_step"}
    path = tmp_path / "run.npz"
    rec.save(str(path))
    assert np.load(path)["t"].shape == (250,)


def test_estop_zeroes_the_command_within_two_periods(tmp_path):
    ls = rig(tmp_path)
    scripted(ls)
    assert np.abs(ls.last_command.dq).max() > 0.0
    assert ls.command("estop").accepted
    ls.step()
    assert ls.last_command.dq.tolist() == [0.0] * 7
    ls.run(0.05)
    assert ls.core.workflow.state == "estop" and ls.recording()["dq_norm"][-1] == 0.0


def test_lost_driver_lifts_the_probe_off_and_stops(tmp_path):
    """A lost scanner in contact: the fault within 100 ms, the probe lifted off the skin (the arm's own
    state is fresh), then zero velocity, and nothing moves after it."""
    ls = rig(tmp_path)
    scripted(ls)
    t_fault = ls.t
    assert ls.twin.truth().force_n > 2.0, "in contact when the driver is lost"
    ls.core.on_liveliness("ultrasound", False, t_fault)
    ls.run_until(lambda: ls.core.workflow.state == "fault", 0.1)
    assert ls.t - t_fault <= 0.1
    ls.run_until(lambda: not np.abs(ls.last_command.dq).any(), ls.core.cfg.safety.retract_max_s + 0.1)
    assert ls.twin.truth().force_n < 1.0, "the probe is off the skin when the arm stops"
    ls.run(0.2)
    assert not np.abs(ls.last_command.dq).any(), "nothing moves after the stop until a reset"


def test_wait_that_times_out_says_why(tmp_path):
    ls = rig(tmp_path)
    with pytest.raises(LockstepError, match="state 'idle'"):
        ls.wait_state("track", 0.05)
    with pytest.raises(LockstepError, match="not one of"):
        ls.wait_state("flying", 0.05)
    with pytest.raises(LockstepError, match="control_period_s"):
        LockstepConfig(control_period_s=0.5)
    assert math.isfinite(ls.t)
