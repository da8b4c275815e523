"""The calibration procedures end to end on the twin: the board drawn at its true pose, results
against the twin's hidden truth, refusals that write nothing, versioned files the backend can load."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bus.calibration import load_calibration, newest_calibration_path, versioned_name
from omnitilt.calibrate import _se3, probe, stereo
from omnitilt.calibrate._board import BoardDetector, BoardSpec, ViewRules
from omnitilt.calibrate._twin import TwinBench

CALIBRATED_ARM = ["--set", "arm.joint_offset_rad=0", "--set", "arm.link_length_m=0"]


def _figures(path: Path) -> dict:
    return json.loads(path.read_text())


def test_board_is_drawn_at_its_true_pose_and_only_in_colour() -> None:
    spec = BoardSpec()
    frames = []
    for shown in (False, True):  # two twins of one seed, in one state: the same frame with and without
        bench = TwinBench("bench", [], 3, spec, load_calibration())
        bench.move(
            np.array(
                [[1, 0, 0, 0.5], [0, -1, 0, 0], [0, 0, -1, bench.board_centre_b[2] + 0.05], [0, 0, 0, 1.0]]
            )
        )
        bench.capture(images=False)
        bench.show_board(shown)
        frames.append(bench.twin.camera_frames())
    plain, boarded = frames
    detector = BoardDetector(spec, ViewRules())
    for a, b in zip(plain, boarded):
        assert np.array_equal(a.depth, b.depth)  # the board is thin: depth unchanged
        assert not np.array_equal(a.color, b.color)
        view = detector.view(b.camera_id, b.color, b.K)
        assert not isinstance(view, str), view
        T_b_c = bench.twin.T_b_p @ bench.twin.T_p_c_true[b.camera_id]
        mm, deg = _se3.difference(_se3.inv(T_b_c) @ bench.board.T_b_bd, view.T_c_bd)
        assert mm < 0.5 and deg < 0.3, (b.camera_id, mm, deg)
        assert view.rms_px < 0.2


def test_stereo_on_the_bench_profile_recovers_T_cl_cr(tmp_path: Path) -> None:
    out, fig = tmp_path / "cal.json", tmp_path / "fig.json"
    rc = stereo.main(["--seed", "5", "--views", "8", "--out", str(out), "--json", str(fig), "-q"])
    f = _figures(fig)
    assert rc == 0 and f["accepted"], f["failures"]
    assert f["truth_T_cl_cr_error_mm"] < 0.3 and f["truth_T_cl_cr_error_deg"] < 0.1
    assert f["truth_base_T_cl_cr_error_deg"] > f["truth_T_cl_cr_error_deg"]  # it improved on the file
    cal = load_calibration(out)
    assert cal.provenance["procedure"] == "stereo" and cal.provenance["board"]["squares"] == [7, 5]
    assert cal.provenance["camera_serials"] == {"left": "sim-left", "right": "sim-right"}
    assert np.array_equal(cal.T_p_cl, load_calibration().T_p_cl)  # the left camera stays


def test_probe_pivot_with_a_calibrated_arm_finds_the_tip(tmp_path: Path) -> None:
    out, fig = tmp_path / "cal.json", tmp_path / "fig.json"
    rc = probe.main(["--seed", "2", *CALIBRATED_ARM, "--out", str(out), "--json", str(fig), "-q"])
    f = _figures(fig)
    assert rc == 0 and f["accepted"]
    assert f["truth_tip_error_mm"] < 0.5 and f["rms_residual_mm"] > 0.01  # the divot's seating shows
    base, cal = load_calibration(), load_calibration(out)
    # the cameras stay where they were on the flange
    assert _se3.difference(base.T_f_p @ base.T_p_cl, cal.T_f_p @ cal.T_p_cl) < (1e-9, 1e-6)
    assert all(k.endswith(("_mm", "_deg", "_px", "_s")) or not isinstance(v, float) for k, v in f.items())


def test_probe_on_an_uncalibrated_arm_is_refused_and_writes_nothing(tmp_path: Path, capsys) -> None:
    out, fig = tmp_path / "cal.json", tmp_path / "fig.json"
    rc = probe.main(["--seed", "0", "--out", str(out), "--json", str(fig), "-q"])
    assert rc == 1 and not out.exists()
    f = _figures(fig)
    assert not f["accepted"] and any("half_split_spread_mm" in x for x in f["failures"])
    assert "refused, nothing written" in capsys.readouterr().err


def test_real_backend_and_seed_through_set_are_refused(capsys) -> None:
    assert probe.main(["--backend", "real", "-q"]) == 2
    assert "not available here" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        probe.main(["--set", "seed=3"])


def test_the_newest_versioned_file_wins_and_default_still_loads(tmp_path: Path) -> None:
    from datetime import UTC, datetime, timedelta

    assert newest_calibration_path(tmp_path).name == "default.json"
    src = Path(load_calibration().source).read_text()
    t0 = datetime(2026, 1, 1, tzinfo=UTC)
    for dt, proc in ((0, "stereo"), (1, "probe"), (2, "hand-eye")):
        (tmp_path / versioned_name(t0 + timedelta(seconds=dt), proc)).write_text(src)
    newest = newest_calibration_path(tmp_path)
    assert newest.name.endswith("-hand-eye.json")
    assert math.isclose(load_calibration(newest).T_f_p[2, 3], 0.2)
    with pytest.raises(ValueError):
        versioned_name(datetime(2026, 1, 1), "stereo")  # not UTC-aware
