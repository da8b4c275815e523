"""Scenario files: every shipped scene loads, overrides apply with type checks, bad keys are refused."""

from __future__ import annotations

import json

import pytest

from drivers.twin import Scenario, ScenarioError, load_scenario, scenario_names, valid_keys


def test_shipped_scenes_load_with_their_character() -> None:
    assert {"flat", "abdomen", "forearm", "phantom"} <= set(scenario_names())
    flat, abdomen = load_scenario("flat"), load_scenario("abdomen")
    forearm, phantom = load_scenario("forearm"), load_scenario("phantom")
    assert isinstance(flat, Scenario) and flat.name == "flat"
    assert (
        flat.body.shape == "plane" and flat.tissue.stiffness_n_per_m >= 2000 and not flat.respiration.enabled
    )
    assert abdomen.respiration.enabled and 12 <= abdomen.respiration.rate_bpm <= 20
    assert 5 <= abdomen.respiration.lift_mm <= 15 and 300 <= abdomen.tissue.stiffness_n_per_m <= 800
    assert forearm.body.shape == "cylinder" and 0.03 <= forearm.body.radius_m <= 0.04
    assert phantom.body.anatomy == "phantom" and phantom.phantom.s4c_tilt_deg == 20.0
    for sc in (flat, abdomen, forearm, phantom):
        json.dumps(sc.to_dict())  # every parameter is plain data


def test_overrides_list_and_dict_apply_with_types() -> None:
    sc = load_scenario(
        "abdomen", ["respiration.rate_bpm=12", "seed=3", "cameras.mode=848x480", "body.shape=plane"]
    )
    assert sc.respiration.rate_bpm == 12.0 and isinstance(sc.respiration.rate_bpm, float)
    assert sc.seed == 3 and sc.cameras.mode == "848x480" and sc.body.shape == "plane"
    sc = load_scenario("phantom", {"phantom.s4c_tilt_deg": 25, "tissue": {"damping_n_s_per_m": 10}})
    assert sc.phantom.s4c_tilt_deg == 25.0 and sc.tissue.damping_n_s_per_m == 10.0
    assert sc.tissue.stiffness_n_per_m == load_scenario("phantom").tissue.stiffness_n_per_m
    sc = load_scenario("flat", ["placement.target_b_m=[0.45, 0.05, 0.12]", "ultrasound.gain_db=3"])
    assert sc.placement.target_b_m == (0.45, 0.05, 0.12) and sc.ultrasound == {"gain_db": 3}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("respiration.rate=15", "valid keys in [respiration]"),
        ("breathing.rate_bpm=15", "valid keys"),
        ("respiration.rate_bpm=fast", "expected a finite number"),
        ("respiration.enabled=1", "expected true or false"),
        ("seed=1.5", "expected an integer"),
        ("placement.target_b_m=[0.5, 0.0]", "list of 3 values"),
        ("respiration.rate_bpm=200", "[1, 60]"),
        ("body.shape=cube", "choose one of"),
        ("cameras.mode=320x240", "choose a D405 mode"),
        ("rates.camera_hz=25", "runs at"),
        ("nonsense", "is not 'key=value'"),
    ],
)
def test_bad_overrides_are_refused_with_the_valid_choices(override: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario("abdomen", [override])
    assert message in str(err.value)


def test_unknown_key_lists_every_valid_key() -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario("flat", {"colour": 1})
    text = str(err.value)
    for key in ("respiration.rate_bpm", "phantom.s4c_tilt_deg", "cameras.mode", "ultrasound.*"):
        assert key in text
    assert "respiration.rate_bpm" in valid_keys()


def test_unknown_scene_and_file_errors(tmp_path) -> None:
    with pytest.raises(ScenarioError, match="choose one of"):
        load_scenario("moon")
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(str(bad))


def test_a_file_can_extend_a_shipped_scene(tmp_path) -> None:
    path = tmp_path / "slow_breather.toml"
    path.write_text('base = "abdomen"\n[respiration]\nrate_bpm = 8.0\n')
    sc = load_scenario(str(path))
    assert sc.name == "slow_breather" and sc.respiration.rate_bpm == 8.0
    assert sc.body == load_scenario("abdomen").body
    loop = tmp_path / "loop.toml"
    loop.write_text(f'base = "{loop}"\n')
    with pytest.raises(ScenarioError, match="extends itself"):
        load_scenario(str(loop))
