"""What the backend reports to the console: its bounds equal what its workflow and safety supervisor
enforce (probed on a real :class:`BackendCore` with commands at and just past each bound), the ROI
equals ``fan_roi_mask``'s region, and the ``status`` reply carries both (the ROI once a frame arrived).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from app.bmode import FanRoi
from backend.config import load_config
from backend.console_info import ConsoleInfoError, console_entries, limits, scoring_roi
from backend.core import BackendCore
from backend.scoring import fan_roi_mask
from backend.service import BackendService
from backend.workflow import Observation
from bus.messages import BmodeFrame, Command
from bus.session import Bus, open_session

# a configuration whose bounds differ from every default, so a bound taken from the wrong field shows
SETS = [
    "control.force_setpoint_min_n=2.5",
    "control.force_setpoint_max_n=11.0",
    "workflow.force_setpoint_n=6.0",
    "safety.tilt_max_rad=0.7",
    "workflow.sweep_min_step_deg=0.4",
    "workflow.sweep_range_deg=20.0",
    "workflow.sweep_step_deg=2.0",
    "workflow.roi_r_min_frac=0.3",
    "workflow.roi_r_max_frac=0.85",
    "workflow.roi_half_angle_frac=0.7",
]
EPS = 0.01


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, SETS)


class InContact:
    """A BackendCore's workflow driven to ``contact`` with a probe normal to a flat surface (normal +z)."""

    def __init__(self, cfg) -> None:
        self.core = BackendCore(cfg)
        self.wf = self.core.workflow
        self.t = 0.0
        self.command("enable")
        self.command("approach")
        for _ in range(100):
            self.t += 0.01
            self.wf.step(self.obs())
            if self.wf.state == "contact":
                return
        raise AssertionError(f"no contact; state {self.wf.state!r}")

    def obs(self) -> Observation:
        return Observation(
            t_s=self.t,
            force_n=self.wf.force_setpoint_n,
            tip_b=np.array([0.5, 0.0, 0.2]),
            a_b=np.array([0.0, 0.0, -1.0]),
            x_b=np.array([1.0, 0.0, 0.0]),
            normal_b=np.array([0.0, 0.0, 1.0]),
            tilt_rad=0.0,
            inplane_rad=0.0,
            surface_age_s=0.02,
        )

    def command(self, name: str, **args) -> dict:
        return self.wf.command(name, args, self.obs())

    def accepts(self, name: str, **args) -> bool:
        from backend.workflow.errors import Refused

        try:
            self.command(name, **args)
        except Refused:
            return False
        return True


def test_limits_are_the_bounds_the_backend_enforces(cfg) -> None:
    lim = limits(cfg)
    assert set(lim) == {"force_setpoint_n", "target_tilt_deg", "sweep_range_deg", "sweep_step_deg"}
    force, tilt, rng, step = (
        lim[k] for k in ("force_setpoint_n", "target_tilt_deg", "sweep_range_deg", "sweep_step_deg")
    )
    assert (force["min"], force["max"], force["value"]) == (2.5, 11.0, 6.0)
    assert tilt["max"] == pytest.approx(math.degrees(0.7)) and tilt["min"] == -tilt["max"]
    assert (rng["value"], step["value"], step["min"]) == (20.0, 2.0, 0.4)

    p = InContact(cfg)
    for f, ok in ((force["min"], True), (force["max"], True), (force["min"] - EPS, False)):
        assert p.accepts("set_force", newtons=f) is ok, f
    assert not p.accepts("set_force", newtons=force["max"] + EPS)
    for t, ok in ((tilt["max"] + EPS, False), (tilt["min"] - EPS, False), (tilt["max"], True)):
        assert p.accepts("set_target_tilt", degrees=t) is ok, t
    assert p.accepts("set_target_tilt", degrees=tilt["min"]), "recover accepts a new target too"

    # each accepted sweep leaves contact: one fresh core per accepted probe
    assert InContact(cfg).accepts("start_sweep", range_deg=rng["max"], step_deg=1.0)
    assert InContact(cfg).accepts("start_sweep", range_deg=rng["min"], step_deg=1.0)
    assert InContact(cfg).accepts("start_sweep", range_deg=10.0, step_deg=step["min"])
    assert InContact(cfg).accepts("start_sweep", range_deg=step["max"], step_deg=step["max"])
    p = InContact(cfg)
    assert not p.accepts("start_sweep", range_deg=rng["max"] + 1.0, step_deg=1.0)
    assert not p.accepts("start_sweep", range_deg=rng["min"] - 1.0, step_deg=1.0)
    assert not p.accepts("start_sweep", range_deg=10.0, step_deg=step["min"] - EPS)
    assert not p.accepts("start_sweep", range_deg=rng["max"], step_deg=step["max"] + 1.0)
    assert p.wf.state == "contact", "refusals change nothing"


def test_the_defaults_report_the_default_bounds() -> None:
    lim = console_entries(load_config(), None)["limits"]
    assert lim["force_setpoint_n"] == {"min": 1.0, "max": 15.0, "value": 7.0}
    assert lim["target_tilt_deg"]["max"] == pytest.approx(60.0)


@pytest.mark.parametrize(
    ("shape", "fan"),
    [((480, 560), (-40.0, 280.0, 0.6, 520.0)), ((300, 400), (12.5, 190.0, 0.9, 280.0))],
)
def test_roi_is_the_region_fan_roi_mask_scores(cfg, shape, fan) -> None:
    roi = scoring_roi(cfg.workflow, np.array(fan))
    w = cfg.workflow
    mask = fan_roi_mask(
        shape,
        np.array(fan),
        r_min_frac=w.roi_r_min_frac,
        r_max_frac=w.roi_r_max_frac,
        half_angle_frac=w.roi_half_angle_frac,
    )
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    dr, dc = rows - roi["apex_row_px"], cols - roi["apex_col_px"]
    r = np.hypot(dr, dc)
    described = (
        (r >= roi["r_min_px"])
        & (r <= roi["r_max_px"])
        & (np.abs(np.arctan2(dc, dr)) <= roi["half_angle_rad"])
    )
    assert mask.sum() > 1000
    np.testing.assert_array_equal(described, mask)
    assert FanRoi.from_json(roi).r_max_px == roi["r_max_px"], "the console can draw it"


def test_a_fan_that_describes_no_roi_is_reported_not_guessed(cfg) -> None:
    with pytest.raises(ConsoleInfoError, match="max_radius_px > 0"):
        scoring_roi(cfg.workflow, np.array([0.0, 100.0, 0.5, 0.0]))
    with pytest.raises(ConsoleInfoError, match="finite"):
        scoring_roi(cfg.workflow, np.array([np.nan, 100.0, 0.5, 200.0]))
    out = console_entries(cfg, np.array([0.0, 100.0, 2.0, 200.0]))
    assert "roi" not in out and "half_angle_rad" in out["roi_error"]


def test_status_reply_carries_limits_and_the_roi_once_a_frame_arrived(cfg, bus_endpoint) -> None:
    core = BackendCore(cfg)
    fan = np.array([-40.0, 280.0, 0.6, 520.0])
    with open_session(bus_endpoint) as session:
        bus = Bus(session)
        service = BackendService(core, bus)
        before = service.handle_command(Command(name="status")).data
        core.on_bmode(
            BmodeFrame(
                seq=1,
                stamp_s=time.time(),
                pixels=np.zeros((480, 560), np.uint8),
                pixel_spacing_m=np.array([3e-4, 3e-4]),
                fan=fan,
            ),
            time.time(),
        )
        after = service.handle_command(Command(name="status")).data
        bus.close()
    assert before["limits"] == limits(cfg) and "roi" not in before
    assert after["roi"] == scoring_roi(cfg.workflow, fan) and after["limits"] == before["limits"]
