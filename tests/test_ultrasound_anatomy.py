"""Tissue anatomy: labels at known points, the phantom's four-chamber plane, specular walls, parameters."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from drivers.twin.anatomy import SCENES, AnatomyError, Tissue, make_anatomy


def _label(name: str, point: list[float], **params: object) -> Tissue:
    return Tissue(make_anatomy(name, params or None).labels(np.array([point]))[0])


def _view_plane(
    anatomy, tilt_deg: float, size: int = 200, extent: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) of the plane through the pivot line tilted by ``tilt_deg`` about x, depth 0–0.2 m, and
    that plane's unit normal (the probe y axis)."""
    t = math.radians(tilt_deg)
    pivot = anatomy.window_body - np.array([0.0, 0.0, anatomy.params["pivot_depth_m"]])
    z_p = np.array([0.0, math.sin(t), -math.cos(t)])
    u, d = np.meshgrid(np.linspace(-extent, extent, size), np.linspace(0.0, 2 * extent, size))
    pts = pivot + u.reshape(-1, 1) * np.array([1.0, 0.0, 0.0]) + d.reshape(-1, 1) * z_p
    return pts, np.cross(z_p, [1.0, 0.0, 0.0])


def test_labels_at_known_points() -> None:
    assert _label("flat", [0.0, 0.0, 0.01]) == Tissue.OUTSIDE
    assert _label("flat", [0.05, -0.03, -0.05]) == Tissue.SOFT
    assert _label("phantom", [0.0, 0.0, -0.0007]) == Tissue.SKIN
    assert _label("phantom", [0.0, 0.012, -0.046]) == Tissue.LIVER
    assert _label("phantom", [0.2, 0.0, -0.05]) == Tissue.OUTSIDE  # beside the block
    assert _label("phantom", [0.0, 0.0, -0.3]) == Tissue.OUTSIDE  # below it (the table)
    abdomen = make_anatomy("abdomen")
    p = abdomen.params
    layers = [p["skin_m"], p["fat_m"], p["muscle_m"]]
    edges = np.cumsum(layers)
    mids = [0.5 * layers[0], edges[0] + 0.5 * layers[1], edges[1] + 0.5 * layers[2]]
    got = abdomen.labels(np.array([[0.0, 0.0, -m] for m in mids]))
    assert list(got) == [Tissue.SKIN, Tissue.FAT, Tissue.MUSCLE]
    assert _label("abdomen", [p["rib_offsets_x_m"][0], 0.0, -p["rib_depth_m"]]) == Tissue.BONE
    assert _label("abdomen", [-0.03, 0.03, -0.085]) == Tissue.LIVER
    forearm = make_anatomy("forearm").params
    dx, depth = forearm["radius_bone_xz_m"]
    assert _label("forearm", [dx, 0.0, -depth]) == Tissue.BONE
    assert _label("forearm", [0.0, 0.0, -0.012]) == Tissue.MUSCLE
    assert _label("forearm", [0.05, 0.0, -0.01]) == Tissue.OUTSIDE  # beside the arm


def test_window_moves_the_anatomy() -> None:
    a = make_anatomy("phantom", {"window_xy_m": [0.03, -0.02]})
    b = make_anatomy("phantom")
    pts = np.random.default_rng(0).uniform([-0.1, -0.1, -0.2], [0.1, 0.1, 0.0], (2000, 3))
    assert np.array_equal(a.labels(pts + np.array([0.03, -0.02, 0.0])), b.labels(pts))


@pytest.mark.parametrize("tilt", [12.0, 20.0, 28.0])
def test_four_chambers_appear_only_in_the_four_chamber_plane(tilt: float) -> None:
    anatomy = make_anatomy("phantom", {"s4c_tilt_deg": tilt})

    def chambers(view_tilt: float) -> int:
        pts, _ = _view_plane(anatomy, view_tilt)
        blood = (anatomy.labels(pts) == Tissue.BLOOD).reshape(200, 200).astype(np.uint8)
        _, _, stats, _ = cv2.connectedComponentsWithStats(blood)
        return int((stats[1:, cv2.CC_STAT_AREA] > 20).sum())

    assert chambers(tilt) == 4
    assert chambers(tilt + 6.0) == 0
    assert chambers(tilt - 6.0) == 0


def test_specular_walls_shine_only_when_cut_at_right_angles() -> None:
    anatomy = make_anatomy("phantom")
    s4c = anatomy.params["s4c_tilt_deg"]

    def wall_gain(view_tilt: float) -> float:
        pts, normal = _view_plane(anatomy, view_tilt)
        labels, gain = anatomy.echo(pts, normal)
        assert np.array_equal(labels, anatomy.labels(pts))
        assert np.all(gain[labels != Tissue.ENDOCARDIUM] == 1.0)
        return float(gain[labels == Tissue.ENDOCARDIUM].mean())

    at, off = wall_gain(s4c), wall_gain(s4c + 2.0)
    assert at > 0.9
    assert off < 0.8 * at
    with pytest.raises(AnatomyError, match="unit vector"):
        anatomy.echo(np.zeros((3, 3)), np.array([0.0, 2.0, 0.0]))


def test_acoustic_tables_and_parameters() -> None:
    for name in SCENES:
        a = make_anatomy(name)
        assert a.echogenicity.shape == (len(Tissue),)
        assert a.attenuation_db_cm_mhz.shape == (len(Tissue),)
        assert a.echogenicity[Tissue.LIVER] == pytest.approx(1.0)
        assert a.attenuation_db_cm_mhz[Tissue.BONE] > 10 * a.attenuation_db_cm_mhz[Tissue.LIVER]
    assert make_anatomy("flat", {"echogenicity_db": {"soft": -6.0}}).echogenicity[
        Tissue.SOFT
    ] == pytest.approx(10 ** (-6 / 20))
    with pytest.raises(AnatomyError, match="valid parameters"):
        make_anatomy("phantom", {"s4c_tilt": 20})
    with pytest.raises(AnatomyError, match="2 finite numbers"):
        make_anatomy("phantom", {"window_xy_m": [0.0]})
    with pytest.raises(AnatomyError, match="finite"):
        make_anatomy("phantom", {"s4c_tilt_deg": math.inf})
    with pytest.raises(AnatomyError, match="unknown tissue"):
        make_anatomy("flat", {"echogenicity_db": {"lung": 3.0}})
    with pytest.raises(AnatomyError, match=r"\(N, 3\)"):
        make_anatomy("flat").labels(np.zeros((4, 2)))
    # a skin flat along one axis has an infinite radius of curvature there
    flat_y = make_anatomy("abdomen", {"surface_radius_y_m": math.inf})
    assert flat_y.depth_below_skin(np.array([[0.0, 0.1, -0.01]]))[0] == pytest.approx(0.01)
