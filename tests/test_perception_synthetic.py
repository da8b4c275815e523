"""The synthetic D405-like scenes that benchmarks and tests score against: their ground truth must hold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.perception import synthetic as syn
from bus import d405

BASE = syn.pose(syn.axis_rotation("x", 0.4) @ syn.axis_rotation("z", 0.7), (0.5, -0.1, 0.1))


def test_d405_intrinsics_and_min_z() -> None:
    K = d405.intrinsics(848, 480)
    assert K[0, 0] == pytest.approx(424 / math.tan(math.radians(43.5)))
    assert K[0, 2] == pytest.approx(423.5) and K[1, 2] == pytest.approx(239.5)
    assert syn.d405_min_z_m(848) == 0.07 and syn.d405_min_z_m(1280) == 0.1


@pytest.mark.parametrize(
    "surface",
    [
        syn.plane_surface(BASE),
        syn.sphere_surface(0.05, BASE),
        syn.cylinder_surface(0.035, BASE),
        syn.ellipsoid_surface((0.16, 0.25, 0.12), BASE),
        syn.saddle_surface(0.1, BASE),
    ],
    ids=lambda s: s.name,
)
def test_ray_hits_lie_on_the_surface_with_outward_normals(surface: syn.Surface) -> None:
    rng = np.random.default_rng(0)
    origin = BASE[:3, 3] + 0.3 * BASE[:3, 2]  # 30 cm outside, above the surface's origin
    dirs = -BASE[:3, 2] + rng.uniform(-0.15, 0.15, (500, 3))
    t = surface.intersect(origin, dirs)
    hit = np.isfinite(t)
    assert hit.mean() > 0.5
    p = origin + t[hit, None] * dirs[hit]
    assert np.abs(surface.value(p)).max() < 1e-9
    n = surface.normal(p)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert (surface.value(p + 1e-4 * n) > 0).all() and (surface.value(p - 1e-4 * n) < 0).all()
    assert (np.einsum("ij,ij->i", n, dirs[hit]) < 0).all()  # seen from outside


def test_sphere_normal_is_radial() -> None:
    s = syn.sphere_surface(0.05, BASE)
    centre = BASE[:3, 3] - 0.05 * BASE[:3, 2]
    p = s.point_at(0.02, -0.01)
    assert np.linalg.norm(p - centre) == pytest.approx(0.05)
    assert np.allclose(s.normal(p[None])[0], (p - centre) / 0.05)
    assert s.distance((centre + 0.0501 * (p - centre) / 0.05)[None])[0] == pytest.approx(1e-4, rel=2e-3)


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0, -45.0])
def test_probe_sits_on_the_surface_at_the_requested_tilt(tilt_deg: float) -> None:
    s = syn.cylinder_surface(0.04, BASE)
    T = syn.probe_on_surface(s, 0.01, 0.02, tilt_rad=math.radians(tilt_deg), yaw_rad=math.pi / 2)
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    assert abs(s.value(T[None, :3, 3])[0]) < 1e-12
    n = s.normal(T[None, :3, 3])[0]
    x, z = T[:3, 0], T[:3, 2]
    assert abs(x @ n) < 1e-12  # probe x in the tangent plane: the tilt is purely about probe x
    tilt = math.degrees(math.atan2(np.cross(-n, z) @ x, -n @ z))
    assert tilt == pytest.approx(tilt_deg, abs=1e-9)


def test_sensor_noise_quantisation_and_min_z() -> None:
    surface, where = syn.named_surface("flat")
    scene = syn.Scene(surface, syn.probe_on_surface(surface, **where))
    view = syn.render_view(scene, "left", 212, 120)
    sensor = syn.SensorModel(hole_fraction=0.0, flying_fraction=0.0, min_z_m=0.12)
    a = syn.sensor_frame(view, np.random.default_rng(1), sensor)
    b = syn.sensor_frame(view, np.random.default_rng(1), sensor)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.color, b.color)  # seeded
    z = a.depth * a.depth_scale_m
    ok = (a.depth > 0) & (view.material == syn.SKIN)
    assert (z[a.depth > 0] >= 0.12).all() and (
        (view.depth_m < 0.119) & (view.depth_m > 0) & (a.depth > 0)
    ).sum() == 0
    err = (z - view.depth_m)[ok]
    sigma = sensor.sigma_m(view.depth_m[ok])
    # Gaussian noise of σ(z) plus uniform quantisation of 0.1 mm
    assert np.std(err / np.sqrt(sigma**2 + sensor.depth_scale_m**2 / 12)) == pytest.approx(1.0, abs=0.08)
    assert sensor.sigma_m(0.1) == pytest.approx(0.08e-3) and sensor.sigma_m(0.2) == pytest.approx(0.32e-3)


def test_holes_and_flying_pixels() -> None:
    surface, where = syn.named_surface("forearm")
    scene = syn.Scene(surface, syn.probe_on_surface(surface, **where))
    view = syn.render_view(scene, "right", 212, 120)
    f = syn.sensor_frame(
        view, np.random.default_rng(2), syn.SensorModel(hole_fraction=0.05, flying_fraction=1.0)
    )
    valid = (view.depth_m >= 0.07) & (view.depth_m <= 1.0)
    lost = valid & (f.depth == 0)
    assert 0.02 < lost.sum() / valid.sum() < 0.1
    edge = valid & (np.abs(view.edge_jump_m) > 0.005) & (f.depth > 0)
    z = f.depth[edge] * f.depth_scale_m
    # flying pixels sit between their own depth and the neighbour's
    assert np.mean(np.abs(z - view.depth_m[edge]) > 0.002) > 0.5


def test_patch_samples_the_visible_skin_around_the_tip() -> None:
    surface, where = syn.named_surface("abdomen")
    scene = syn.Scene(surface, syn.probe_on_surface(surface, **where))
    P = syn.sample_patch(scene, 5000, np.random.default_rng(3), syn.SensorModel(), radius_m=0.04)
    assert P.shape == (5000, 3)
    assert np.abs(surface.distance(P)).max() < 3e-3  # noise ≈ 0.2 mm at 14 cm
    local = (P - scene.tip_b) @ scene.T_b_p[:3, :3]
    assert np.hypot(local[:, 0], local[:, 1]).max() < 0.045
    # nothing under the transducer face: the housing hides it from both cameras
    under = (np.abs(local[:, 0]) < 0.026) & (np.abs(local[:, 1]) < 0.009)
    assert not under.any()
    # both sides of the probe are seen (left camera at −y_p, right at +y_p)
    assert (local[:, 1] < -0.011).mean() > 0.25 and (local[:, 1] > 0.011).mean() > 0.25
