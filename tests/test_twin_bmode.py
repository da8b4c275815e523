"""The twin's B-mode read-out: the scanner gets the probe pose in {body} and the true force, the
S4C view peaks at the scenario's tilt through the twin's own placement, and a missing scanner
module is a clear ImportError."""

from __future__ import annotations

import importlib.util
import math
import sys

import numpy as np
import pytest

from drivers.twin import BmodeUnavailableError, Twin, load_scenario

needs_bmode = pytest.mark.skipif(
    importlib.util.find_spec("drivers.twin.ultrasound") is None,
    reason="the B-mode simulator module drivers.twin.ultrasound is not installed",
)


@needs_bmode
def test_the_scanner_gets_the_body_frame_pose_and_the_true_force() -> None:
    tw = Twin(load_scenario("abdomen", ["respiration.enabled=true"]))
    tw.step(1.3, None)  # mid-breath: {body} has moved in {b}
    tw.place_probe(standoff_m=-0.01, tilt_rad=0.1)
    sim = tw.bmode_simulator()
    seen = []
    render = sim.render
    sim.render = lambda T, f, t: seen.append((T, f, t)) or render(T, f, t)
    frame = tw.bmode()
    T, force, t = seen[0]
    assert np.allclose(T, np.linalg.inv(tw.T_b_body()) @ tw.T_b_p, atol=1e-12)
    assert force == tw.truth().force_n > 1.0 and t == tw.t
    assert frame.stamp_s == tw.t and frame.seq == 0 and frame.validate() is frame
    assert tw.anatomy_params()["surface_radius_x_m"] == pytest.approx(tw.skin_radii_m()[0])


@needs_bmode
def test_no_contact_force_darkens_the_image() -> None:
    tw = Twin(load_scenario("phantom"))
    tw.place_probe(standoff_m=-0.006)
    pressed = tw.bmode().pixels.mean()
    tw.place_probe(standoff_m=0.01)
    lifted = tw.bmode().pixels.mean()
    assert lifted < 0.2 * pressed


@needs_bmode
@pytest.mark.parametrize("s4c_tilt_deg", [20.0, 26.0])
def test_s4c_view_peaks_at_the_scenario_tilt_through_place_probe(s4c_tilt_deg: float) -> None:
    scoring = pytest.importorskip("backend.scoring")
    tw = Twin(load_scenario("phantom", [f"phantom.s4c_tilt_deg={s4c_tilt_deg}"]))
    tilts = np.arange(s4c_tilt_deg - 10.0, s4c_tilt_deg + 10.5, 2.0)
    scores = []
    for tilt in tilts:
        tw.place_probe(tilt_rad=math.radians(tilt), standoff_m=-0.006)
        frame = tw.bmode()
        roi = scoring.fan_roi_mask(frame.pixels.shape, frame.fan)
        scores.append(scoring.score_s4c(frame.pixels, roi).score)
    assert abs(tilts[int(np.argmax(scores))] - s4c_tilt_deg) <= 2.0, dict(
        zip(tilts.tolist(), np.round(scores, 3))
    )


def test_a_missing_scanner_module_is_a_clear_import_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "drivers.twin.ultrasound", None)
    tw = Twin(load_scenario("flat"))
    with pytest.raises(BmodeUnavailableError, match="B-mode simulator") as err:
        tw.bmode()
    assert isinstance(err.value, ImportError)
    assert tw.camera_frames() and tw.robot_state()  # the other devices do not need it
