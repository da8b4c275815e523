"""View presets: a locked target saves to a named file and reloads exactly; bad names and files are refused."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backend.workflow.errors import PresetError
from backend.workflow.presets import Preset, PresetStore, check_name


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _preset(name: str = "s4c-patient7") -> Preset:
    return Preset(
        name=name,
        exam="echocardiography",
        view="S4C",
        R_n_a=_rotation(np.array([1.0, 0.2, 0.0]), math.radians(21.5)),
        x_axis_b=np.array([0.0, 1.0, 0.0]),
        tilt_rad=math.radians(21.5),
        inplane_rad=math.radians(-2.0),
        force_n=7.2,
        created_s=123.25,
    )


def test_round_trip(tmp_path):
    store = PresetStore(tmp_path / "presets")
    p = _preset()
    path = store.save(p)
    assert path == tmp_path / "presets" / "s4c-patient7.json"
    back = PresetStore(tmp_path / "presets").load("s4c-patient7")
    np.testing.assert_allclose(back.R_n_a, p.R_n_a, atol=1e-15)
    np.testing.assert_allclose(back.x_axis_b, p.x_axis_b)
    assert back.tilt_rad == pytest.approx(p.tilt_rad, abs=1e-12)
    assert back.inplane_rad == pytest.approx(p.inplane_rad, abs=1e-12)
    assert (back.name, back.exam, back.view, back.force_n, back.created_s) == (
        "s4c-patient7",
        "echocardiography",
        "S4C",
        7.2,
        123.25,
    )
    assert store.names() == ["s4c-patient7"]
    assert store.list() == [back.summary()]


def test_save_replaces_same_name(tmp_path):
    store = PresetStore(tmp_path)
    store.save(_preset())
    newer = Preset(**{**_preset().__dict__, "force_n": 6.0})
    store.save(newer)
    assert store.load("s4c-patient7").force_n == 6.0
    assert store.names() == ["s4c-patient7"]


@pytest.mark.parametrize(
    "name", ["", "../escape", "a/b", ".hidden", "x" * 65, "with space", "ok.json", None, 3]
)
def test_bad_names_are_refused(name):
    with pytest.raises(PresetError, match="preset name"):
        check_name(name)


def test_missing_preset_lists_known(tmp_path):
    store = PresetStore(tmp_path)
    store.save(_preset("first"))
    with pytest.raises(PresetError, match=r"no preset 'second'.*known: \['first'\]"):
        store.load("second")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"schema": 2}, "schema"),
        ({"R_n_a": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}, "not a rotation"),
        ({"R_n_a": [[1, 0], [0, 1]]}, "3×3"),
        ({"x_axis_b": [1.0, 1.0, 0.0]}, "unit"),
        ({"force_n": -1.0}, "force > 0"),
        ({"tilt_deg": "steep"}, "not numeric"),
        ({"name": "other"}, "holds preset 'other'"),
    ],
)
def test_malformed_files_are_refused(tmp_path, change, match):
    store = PresetStore(tmp_path)
    path = store.save(_preset())
    data = json.loads(path.read_text())
    data.update(change)
    path.write_text(json.dumps(data))
    with pytest.raises(PresetError, match=match):
        store.load("s4c-patient7")
    assert "error" in store.list()[0]


def test_not_json_is_refused(tmp_path):
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(PresetError, match="not valid JSON"):
        PresetStore(tmp_path).load("broken")
