"""Short versions of the three experiments, end to end through their command-line entry points."""

from __future__ import annotations

import json

import pytest

from omnitilt.experiments import flat, phantom, respiration, surface_models


def run(module, tmp_path, *argv: str) -> tuple[int, dict]:
    out = tmp_path / "result.json"
    code = module.main([*argv, "-q", "--json", str(out), "--plots", str(tmp_path / "plots")])
    return code, json.loads(out.read_text())


def test_flat_two_targets(tmp_path):
    code, res = run(
        flat, tmp_path, "--targets", "25", "-12", "--hold-s", "2.0", "--steady-s", "0.5", "--return-s", "1.0"
    )
    assert code in (0, 1)
    s = res["summary"]
    assert s["targets"] == 2 and s["settled"] == 2
    assert s["contact_held"] and s["safety_trips"] == []
    for trial in res["trials"]:
        assert trial["estimated"]["abs_error_deg"] < 0.2  # the controller holds the commanded angle
        assert trial["truth"]["abs_error_deg"] < 1.0  # the estimated normal is close to the true one
        assert trial["truth"]["settling_s"] <= 1.5
        assert trial["truth"]["std_deg"] <= 0.05
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "flat_run.png",
        "flat_tilt_responses.png",
    ]


def test_phantom_sweep_finds_the_true_tilt(tmp_path):
    code, res = run(
        phantom,
        tmp_path,
        "--start-deg",
        "16",
        "--range-deg",
        "6",
        "--step-deg",
        "1",
        "--track-s",
        "1.5",
        "--final-s",
        "1.0",
        "--set",
        "phantom.s4c_tilt_deg=19",
    )
    assert res["true_s4c_deg"] == 19.0
    assert res["selected_deg"] == pytest.approx(19.0, abs=1.0)
    assert res["recovered_deg"] == pytest.approx(res["selected_deg"], abs=1.0)
    assert res["sweep"]["targets_deg"] == pytest.approx([float(a) for a in range(16, 23)])
    assert res["force_error_n"][1] <= 0.3
    assert [p["state"] for p in res["phases"]] == ["approach", "contact", "sweep", "lock", "recover", "track"]
    assert code == 0


def test_respiration_short(tmp_path):
    code, res = run(
        respiration, tmp_path, "--duration-s", "2.5", "--transition-s", "1.0", "--expert-deg", "30"
    )
    assert res["locked_tilt_deg"] == pytest.approx(30.0, abs=1.0)
    assert abs(res["tilt_error_deg"][0]) <= 0.5 and res["tilt_error_deg"][1] <= 1.0
    assert res["contact_held"] and res["safety_trips"] == []
    assert res["normal_spread_deg"]["peak_to_peak"] > 0.5
    assert code in (0, 1)


def test_surface_models_on_twin_frames(tmp_path, capsys):
    code, res = run(surface_models, tmp_path, "--frames", "3")
    assert code in (0, 1)
    table = capsys.readouterr().out
    assert list(res["sequences"]) == list(surface_models.SEQUENCES)
    for label, seq in res["sequences"].items():
        assert seq["in_contact_fraction"] == 1.0 and seq["tip_motion_mm"] < 0.01  # the probe held still
        assert list(seq["models"]) == list(surface_models.ROWS)
        for name, model in seq["models"].items():
            assert model["frames"] == 3, (label, name, model["refusals"])
            assert 0.0 <= model["error_deg_median"] < 10.0  # finite, and a normal of the right side
            assert 0.0 <= model["normal_change_deg_median"] < 10.0
            assert any(line.split()[:1] == [label] and name in line for line in table.splitlines())
    forearm = res["sequences"]["forearm"]["models"]
    assert forearm["quadric"]["patch_rmse_mm_median"] < forearm["plane"]["patch_rmse_mm_median"]
    assert res["sequences"]["forearm"]["rmse_reduction_pct"] > 50.0  # a cylinder is far from a plane
    assert res["sequences"]["abdomen"]["breathing"] and not res["sequences"]["abdomen-still"]["breathing"]
    assert [p.name for p in (tmp_path / "plots").iterdir()] == ["surface_models_fig4.png"]
