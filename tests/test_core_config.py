"""BackendConfig: defaults, TOML files, ``--set`` overrides and the errors for bad keys and values."""

from __future__ import annotations

import pytest

from backend.config import BackendConfig, ConfigError, keys, load_config, parse_set


def test_defaults_and_keys():
    cfg = load_config()
    assert cfg == BackendConfig()
    names = keys(cfg)
    for key in (
        "workflow.sweep_step_deg",
        "control.k_orient_per_s",
        "safety.force_limit_n",
        "perception.fit.patch_radius_m",
        "core.pair_tolerance_s",
    ):
        assert key in names


def test_file_then_overrides(tmp_path):
    path = tmp_path / "backend.toml"
    path.write_text(
        '[workflow]\nsweep_step_deg = 0.5\nscore = "intensity"\n'
        "[control]\nk_orient_per_s = 5\ndq_max_rad_s = [0.5, 0.5, 0.5, 0.5, 1, 1, 1]\n"
        "[perception.fit]\npatch_radius_m = 0.03\n"
    )
    cfg = load_config(path, ["workflow.sweep_step_deg=2", "workflow.auto_lock=false", "core.exam=abdominal"])
    assert cfg.workflow.sweep_step_deg == 2.0 and cfg.workflow.score == "intensity"
    assert cfg.workflow.auto_lock is False and cfg.core.exam == "abdominal"
    assert cfg.control.k_orient_per_s == 5.0 and isinstance(cfg.control.k_orient_per_s, float)
    assert cfg.control.dq_max_rad_s == (0.5, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0)
    assert cfg.perception.fit.patch_radius_m == 0.03


def test_a_fixed_length_tuple_field_takes_its_values():
    cfg = load_config(None, ["safety.workspace_min_b_m=[0.1, -0.5, 0.0]"])
    assert cfg.safety.workspace_min_b_m == (0.1, -0.5, 0.0)
    assert all(isinstance(v, float) for v in cfg.safety.workspace_min_b_m)
    with pytest.raises(ConfigError, match=r"workspace_min_b_m.*3 values"):
        load_config(None, ["safety.workspace_min_b_m=[0.1, 0.2]"])


def test_parse_set_values():
    assert parse_set("a.b=1.5") == {"a": {"b": 1.5}}
    assert parse_set("a=true") == {"a": True}
    assert parse_set("a.b.c=[1, 2]") == {"a": {"b": {"c": [1, 2]}}}
    assert parse_set("a=intensity") == {"a": "intensity"}  # bare words are strings
    assert parse_set('a="x y"') == {"a": "x y"}


@pytest.mark.parametrize(
    ("item", "match"),
    [
        (
            "workflow.sweep_stepdeg=1",
            r"unknown configuration key 'workflow.sweep_stepdeg'.*workflow.sweep_step_deg",
        ),
        ("nothing=1", "unknown configuration key 'nothing'"),
        ("workflow.sweep_step_deg=fast", "expected a number"),
        ("workflow.frames_per_step=1.5", "expected an integer"),
        ("workflow.auto_lock=1", "expected true or false"),
        ("workflow=3", "expected a table"),
        ("workflow.score=loudness", "not one of"),
        ("control.dq_max_rad_s=[1, 1]", "7 values"),
        ("noequals", "KEY=VALUE"),
        ("a..b=1", "KEY=VALUE"),
    ],
)
def test_bad_overrides_are_refused(item, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [item])


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[workflow\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
