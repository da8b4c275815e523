"""Synthetic D405-like RGB-D frames and point patches of analytic body surfaces, with ground truth.

Benchmarks, experiments and tests use this instead of the twin: every quantity perception estimates is
known exactly here.

- A :class:`Surface` is a quadric ``F(p) = pᵀ A p + bᵀ p + c = 0`` in its own frame ``{s}`` (outside the
  body where ``F > 0``, so the outward normal is ``∇F / |∇F|``), cut to ``|x_s| ≤ ex, |y_s| ≤ ey``
  and placed in ``{b}`` by ``T_b_s``: planes, spheres, cylinders, ellipsoids and saddles, exactly
  ray-traceable. :func:`named_surface` gives the scenes of the paper's Fig. 4 (flat, abdomen, forearm).
- A :class:`Scene` is a surface, a probe pose ``T_b_p`` with the tip on the surface, the wrist
  calibration, the probe housing (a box over the transducer face) and a background plane below the body.
- :func:`render_view` ray-casts one camera's clean depth, material and shading; :func:`sensor_frame`
  turns it into an :class:`~bus.messages.RgbdFrame` with D405-like artefacts (:class:`SensorModel`):
  depth noise ``σ_z = noise_at_10cm_m · (z / 0.1 m)²`` along the ray, 0.1 mm quantisation, min-Z,
  dropout holes, flying pixels at depth edges and optional outliers along the ray.
- :func:`sample_patch` draws N noisy points of the surface around the tip as the two cameras see it
  (the probe hides the skin under it), for fit benchmarks at any N.

Colours (RGB): skin in warm tones (hue ≈ 20°), the background a dark grey-blue, the housing light grey.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from bus import d405
from bus.calibration import Calibration, load_calibration
from bus.messages import RgbdFrame

SKIN, HOUSING, BACKGROUND = 1, 2, 3  # material ids of a rendered pixel (0 = nothing hit)
SKIN_RGB = (214.0, 160.0, 128.0)
HOUSING_RGB = (224.0, 226.0, 230.0)
BACKGROUND_RGB = (56.0, 66.0, 84.0)


def d405_min_z_m(width: int) -> float:
    """D405 min-Z (m) of a depth mode ``width`` pixels wide: the datasheet's, else 0.07 m · width / 848."""
    known = {r.width: r.min_z_m for r in d405.RESOLUTIONS.values()}
    return known.get(width, 0.07 * width / 848)


def axis_rotation(axis: str, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about the coordinate axis "x", "y" or "z"."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def pose(R: np.ndarray, t: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


# --------------------------------------------------------------------------------------------------
# surfaces


@dataclass(frozen=True, eq=False)
class Surface:
    """A quadric body surface ``pᵀ A p + bᵀ p + c = 0`` in {s}, outside where positive, placed by T_b_s.

    A (3, 3) symmetric, b (3,), c in {s} metres; half_extent_m (ex, ey): the surface exists only where
    ``|x_s| ≤ ex`` and ``|y_s| ≤ ey``; background_m: the background plane lies at ``z_s = −background_m``.
    """

    name: str
    A: np.ndarray
    b: np.ndarray
    c: float
    T_b_s: np.ndarray
    half_extent_m: tuple[float, float]
    background_m: float = 0.25

    def _to_s(self, p_b: np.ndarray) -> np.ndarray:
        """(3, N) coordinates in {s} of points (N, 3) in {b}."""
        p = np.asarray(p_b, dtype=np.float64).reshape(-1, 3)
        return self.T_b_s[:3, :3].T @ (p.T - self.T_b_s[:3, 3:4])

    def value(self, points_b: np.ndarray) -> np.ndarray:
        """(N,) F at points (N, 3) in {b}: 0 on the surface, > 0 outside the body."""
        p = self._to_s(points_b)
        return np.einsum("ij,ij->j", p, self.A @ p) + self.b @ p + self.c

    def distance(self, points_b: np.ndarray) -> np.ndarray:
        """(N,) signed distance (m, > 0 outside) of points (N, 3) in {b} near the surface: F / |∇F|,
        exact for planes and correct to first order in the distance d otherwise (relative error ≈ d·κ/2
        for curvature κ)."""
        p = self._to_s(points_b)
        g = 2.0 * (self.A @ p) + self.b[:, None]
        F = np.einsum("ij,ij->j", p, self.A @ p) + self.b @ p + self.c
        return F / np.sqrt(np.einsum("ij,ij->j", g, g))

    def normal(self, points_b: np.ndarray) -> np.ndarray:
        """(N, 3) outward unit normals in {b} at points (N, 3) in {b} on the surface."""
        g = 2.0 * (self.A @ self._to_s(points_b)) + self.b[:, None]
        g /= np.sqrt(np.einsum("ij,ij->j", g, g))
        return (self.T_b_s[:3, :3] @ g).T

    def intersect(self, origin_b: np.ndarray, dirs_b: np.ndarray) -> np.ndarray:
        """(N,) ray parameter t of the first hit of rays ``origin_b + t · dirs_b`` (dirs (N, 3), origin
        (3,) outside the body) with the surface inside its extent; ``inf`` where a ray misses."""
        return self._intersect(np.asarray(origin_b, dtype=np.float64), np.asarray(dirs_b, dtype=np.float64).T)

    def _intersect(self, origin_b: np.ndarray, d_b: np.ndarray) -> np.ndarray:
        """:meth:`intersect` with directions as (3, N)."""
        R = self.T_b_s[:3, :3]
        o = R.T @ (origin_b - self.T_b_s[:3, 3])
        d = R.T @ d_b
        Ad = self.A @ d
        qa = np.einsum("ij,ij->j", d, Ad)
        qb = 2.0 * (o @ Ad) + self.b @ d
        qc = float(o @ self.A @ o + self.b @ o + self.c)
        with np.errstate(divide="ignore", invalid="ignore"):
            disc = qb * qb - 4.0 * qa * qc
            np.sqrt(disc, out=disc)  # NaN where the ray misses
            q = -0.5 * (qb + np.copysign(disc, qb))
            t1, t2 = q / qa, qc / q  # the two roots (t1 is inf or NaN when qa = 0: a plane)
        t1[~(t1 > 1e-9)] = np.inf
        t2[~(t2 > 1e-9)] = np.inf
        t = np.minimum(t1, t2)
        ex, ey = self.half_extent_m
        with np.errstate(invalid="ignore"):
            outside = (np.abs(o[0] + t * d[0]) > ex) | (np.abs(o[1] + t * d[1]) > ey)
        t[outside] = np.inf
        return t

    def intersect_background(self, origin_b: np.ndarray, dirs_b: np.ndarray) -> np.ndarray:
        """(N,) ray parameter of the hit with the background plane ``z_s = −background_m`` (inf if none)."""
        return self._intersect_background(np.asarray(origin_b, dtype=np.float64), np.asarray(dirs_b).T)

    def _intersect_background(self, origin_b: np.ndarray, d_b: np.ndarray) -> np.ndarray:
        n = self.T_b_s[:3, 2]
        p0 = self.T_b_s[:3, 3] - self.background_m * n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p0 - origin_b) @ n) / (n @ d_b)
        t[~((t > 1e-9) & np.isfinite(t))] = np.inf
        return t

    def point_at(self, x_s: float, y_s: float) -> np.ndarray:
        """(3,) the outer surface point over (x_s, y_s) of {s}, in {b} (seen from +z_s)."""
        R, t0 = self.T_b_s[:3, :3], self.T_b_s[:3, 3]
        origin = t0 + R @ np.array([x_s, y_s, 1.0])
        t = self.intersect(origin, -R[:, 2][None, :])[0]
        if not math.isfinite(t):
            raise ValueError(f"no surface of {self.name!r} over (x_s, y_s) = ({x_s}, {y_s}) m")
        return origin - t * R[:, 2]


def plane_surface(T_b_s: np.ndarray, half_extent_m: tuple[float, float] = (0.15, 0.15)) -> Surface:
    """The plane z_s = 0 (outside: z_s > 0)."""
    return Surface("flat", np.zeros((3, 3)), np.array([0.0, 0.0, 1.0]), 0.0, T_b_s, half_extent_m)


def sphere_surface(radius_m: float, T_b_s: np.ndarray) -> Surface:
    """A sphere of radius r centred at (0, 0, −r) of {s} (top at the origin)."""
    r = radius_m
    return Surface("sphere", np.eye(3), np.array([0.0, 0.0, 2 * r]), 0.0, T_b_s, (r, r))


def cylinder_surface(
    radius_m: float, T_b_s: np.ndarray, half_length_m: float = 0.15, name: str = "cylinder"
) -> Surface:
    """A cylinder of radius r along y_s with its axis at z_s = −r (top line through the origin)."""
    r = radius_m
    return Surface(
        name, np.diag([1.0, 0.0, 1.0]), np.array([0.0, 0.0, 2 * r]), 0.0, T_b_s, (r, half_length_m)
    )


def ellipsoid_surface(
    semi_axes_m: tuple[float, float, float], T_b_s: np.ndarray, name: str = "ellipsoid"
) -> Surface:
    """An ellipsoid with semi-axes (ax, ay, az) centred at (0, 0, −az) of {s} (top at the origin)."""
    ax, ay, az = semi_axes_m
    A = np.diag([1 / ax**2, 1 / ay**2, 1 / az**2])
    return Surface(name, A, np.array([0.0, 0.0, 2 / az]), 0.0, T_b_s, (ax, ay))


def saddle_surface(
    radius_m: float, T_b_s: np.ndarray, half_extent_m: tuple[float, float] = (0.1, 0.1)
) -> Surface:
    """The saddle z_s = (x_s² − y_s²) / (2ρ): principal curvatures ±1/ρ at the origin."""
    k = 0.5 / radius_m
    return Surface("saddle", np.diag([-k, k, 0.0]), np.array([0.0, 0.0, 1.0]), 0.0, T_b_s, half_extent_m)


#: Where the body sits in {b}: 0.5 m in front of the robot, 0.1 m above its base plane.
BODY_ORIGIN_B = (0.5, 0.0, 0.1)


def named_surface(name: str) -> tuple[Surface, dict[str, float]]:
    """One of the Fig. 4 scenes and where to put the probe on it.

    - "flat": a flat plate tilted 20° about {b} x;
    - "abdomen": an ellipsoid with semi-axes 0.16 × 0.25 × 0.12 m (lateral, cranial, anterior), probe
      6 cm lateral and 4 cm cranial of the apex;
    - "forearm": a cylinder of radius 3.5 cm along y_s, probe along the forearm, 0.8 cm off its top
      line, the forearm rolled 10° about its axis.

    Returns the surface and the keyword arguments of :func:`probe_on_surface` (x_s, y_s, yaw_rad).
    """
    if name == "flat":
        return plane_surface(pose(axis_rotation("x", math.radians(20.0)), BODY_ORIGIN_B)), {
            "x_s": 0.0,
            "y_s": 0.0,
            "yaw_rad": 0.0,
        }
    if name == "abdomen":
        s = ellipsoid_surface((0.16, 0.25, 0.12), pose(np.eye(3), BODY_ORIGIN_B), name="abdomen")
        return s, {"x_s": 0.06, "y_s": 0.04, "yaw_rad": 0.0}
    if name == "forearm":
        s = cylinder_surface(
            0.035, pose(axis_rotation("y", math.radians(10.0)), BODY_ORIGIN_B), name="forearm"
        )
        return s, {"x_s": 0.008, "y_s": 0.0, "yaw_rad": math.pi / 2}
    raise ValueError(f"surface {name!r} is not one of ['flat', 'abdomen', 'forearm']")


def probe_on_surface(
    surface: Surface, x_s: float, y_s: float, tilt_rad: float = 0.0, yaw_rad: float = 0.0
) -> np.ndarray:
    """(4, 4) T_b_p with the tip on the surface over (x_s, y_s): z_p = −n_s tilted by ``tilt_rad`` about
    probe x; probe x is x_s turned by ``yaw_rad`` about the normal, in the tangent plane."""
    p0 = surface.point_at(x_s, y_s)
    n = surface.normal(p0[None, :])[0]
    R_s = surface.T_b_s[:3, :3]
    ref = R_s @ np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    x0 = ref - (ref @ n) * n
    x0 /= np.linalg.norm(x0)
    z0 = -n
    y0 = np.cross(z0, x0)
    R = np.column_stack([x0, y0, z0]) @ axis_rotation("x", tilt_rad)
    return pose(R, p0)


# --------------------------------------------------------------------------------------------------
# scene and rendering


@dataclass(frozen=True, eq=False)
class Scene:
    """A surface, the probe on it and the wrist cameras.

    T_b_p: (4, 4) probe tip pose in {b}; the tip lies on the surface. housing_half_m: half sizes (x, y)
    of the box over the transducer face and its height toward the cameras (m).
    """

    surface: Surface
    T_b_p: np.ndarray
    calibration: Calibration = field(default_factory=load_calibration)
    housing_half_m: tuple[float, float] = (0.028, 0.011)
    housing_height_m: float = 0.10

    @property
    def tip_b(self) -> np.ndarray:
        """(3,) the probe tip in {b}."""
        return self.T_b_p[:3, 3].copy()

    @property
    def true_normal_b(self) -> np.ndarray:
        """(3,) the exact outward unit normal of the surface at the tip, in {b}."""
        return self.surface.normal(self.T_b_p[None, :3, 3])[0]

    def T_b_c(self, camera_id: str) -> np.ndarray:
        """(4, 4) camera ``left``/``right`` optical frame in {b}."""
        return self.T_b_p @ self.calibration.T_p_c(camera_id)

    def cast(self, origin_b: np.ndarray, dirs_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays (dirs (N, 3), origin (3,)): ray parameter (N,) and material (N,) uint8."""
        return self._cast(np.asarray(origin_b, dtype=np.float64), np.asarray(dirs_b, dtype=np.float64).T)

    def _cast(self, origin_b: np.ndarray, d_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`cast` with directions as (3, N)."""
        n = d_b.shape[1]
        R_pb = self.T_b_p[:3, :3].T
        o = R_pb @ (origin_b - self.T_b_p[:3, 3])
        d = R_pb @ d_b
        hx, hy = self.housing_half_m
        t_near = np.zeros(n)
        t_far = np.full(n, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for i, (lo, hi) in enumerate(((-hx, hx), (-hy, hy), (-self.housing_height_m, 0.0))):
                a = (lo - o[i]) / d[i]
                b = (hi - o[i]) / d[i]
                np.fmax(t_near, np.minimum(a, b), out=t_near)
                np.fmin(t_far, np.maximum(a, b), out=t_far)
        t_h = np.where((t_far >= t_near) & (t_far > 1e-9), t_near, np.inf)
        stack = np.stack([np.full(n, np.inf), self.surface._intersect(origin_b, d_b), t_h,
                          self.surface._intersect_background(origin_b, d_b)])  # fmt: skip
        mat = np.argmin(stack, axis=0).astype(np.uint8)
        t = np.take_along_axis(stack, mat[None].astype(np.intp), axis=0)[0]
        return t, mat


@dataclass(frozen=True, eq=False)
class View:
    """One camera's clean render: depth_m (H, W) metres along the optical axis (0 = nothing hit),
    material (H, W) uint8 (SKIN, HOUSING, BACKGROUND or 0), shade (H, W) float32 in [0, 1], K (3, 3),
    edge_jump_m (H, W) float32: the largest signed depth step to a 4-neighbour (m)."""

    camera_id: str
    depth_m: np.ndarray
    material: np.ndarray
    shade: np.ndarray
    K: np.ndarray
    edge_jump_m: np.ndarray


def render_view(scene: Scene, camera_id: str, width: int = 848, height: int = 480) -> View:
    """Ray-cast the clean view of camera ``left``/``right`` at ``width`` × ``height`` (D405 intrinsics)."""
    K = d405.intrinsics(width, height)
    T = scene.T_b_c(camera_id)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d_c = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)])
    d_b = T[:3, :3] @ d_c
    t, mat = scene._cast(T[:3, 3], d_b)
    depth = np.where(mat > 0, t, 0.0)  # t is the optical-axis depth because d_c has z = 1
    shade = np.ones(u.size, dtype=np.float32)
    skin = mat == SKIN
    if skin.any():
        ds = d_b[:, skin]
        n = scene.surface.normal((T[:3, 3:4] + t[skin] * ds).T)
        cos = np.abs(np.einsum("ij,ji->i", n, ds)) / np.sqrt(np.einsum("ij,ij->j", ds, ds))
        shade[skin] = 0.55 + 0.45 * cos
    depth = depth.reshape(height, width)
    zp = np.pad(depth, 1, mode="edge")
    jumps = np.stack([zp[:-2, 1:-1], zp[2:, 1:-1], zp[1:-1, :-2], zp[1:-1, 2:]]) - depth
    k = np.argmax(np.abs(jumps), axis=0)
    jump = np.take_along_axis(jumps, k[None], axis=0)[0].astype(np.float32)
    return View(camera_id, depth, mat.reshape(height, width), shade.reshape(height, width), K, jump)


@dataclass(frozen=True)
class SensorModel:
    """D405-like depth artefacts (metres).

    noise_at_10cm_m: depth noise σ at 10 cm; σ_z = noise_at_10cm_m · (z / 0.1 m)².
    depth_scale_m: metres per depth unit (quantisation step); max_range_m: farther returns read 0.
    min_z_m: nearest measurable depth (None: the D405 min-Z of the frame's width).
    hole_fraction: fraction of pixels lost in dropout blobs of about 5 px diameter.
    flying_fraction: fraction of depth-edge pixels (a neighbour differs by more than edge_jump_m) that
        take a depth between the two sides.
    outlier_fraction: fraction of valid pixels (points) moved along their ray by up to ± outlier_range_m.
    color_noise: standard deviation of the colour noise in 8-bit levels.
    """

    noise_at_10cm_m: float = 0.08e-3
    depth_scale_m: float = 1e-4
    max_range_m: float = 1.0
    min_z_m: float | None = None
    hole_fraction: float = 0.01
    flying_fraction: float = 0.5
    edge_jump_m: float = 0.005
    outlier_fraction: float = 0.0
    outlier_range_m: float = 0.02
    color_noise: float = 3.0

    def sigma_m(self, z_m: np.ndarray) -> np.ndarray:
        """Depth noise standard deviation (m) at depth z (m)."""
        return self.noise_at_10cm_m * (np.asarray(z_m) / 0.1) ** 2


def sensor_frame(
    view: View,
    rng: np.random.Generator,
    sensor: SensorModel = SensorModel(),
    *,
    seq: int = 0,
    stamp_s: float = 0.0,
) -> RgbdFrame:
    """An :class:`RgbdFrame` of ``view`` with the artefacts of ``sensor`` drawn from ``rng``."""
    H, W = view.depth_m.shape
    z = view.depth_m.copy()
    valid = z > 0
    z[valid] += rng.standard_normal(int(valid.sum())) * sensor.sigma_m(z[valid])
    # flying pixels: at depth edges the stereo matcher reports depths between the two sides
    jump = view.edge_jump_m
    edge = valid & (np.abs(jump) > sensor.edge_jump_m)
    edge[edge] = rng.random(int(edge.sum())) < sensor.flying_fraction
    z[edge] += rng.random(int(edge.sum())) * jump[edge]
    if sensor.outlier_fraction > 0:
        out = valid & (rng.random((H, W), dtype=np.float32) < sensor.outlier_fraction)
        z[out] += rng.uniform(-sensor.outlier_range_m, sensor.outlier_range_m, int(out.sum()))
    holes = (rng.random((H, W), dtype=np.float32) < sensor.hole_fraction / 19.0).astype(np.uint8)
    holes = np.asarray(cv2.dilate(holes, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))), np.uint8)
    min_z = sensor.min_z_m if sensor.min_z_m is not None else d405_min_z_m(W)
    keep = valid & (holes == 0) & (z >= min_z) & (z <= sensor.max_range_m)
    depth = np.zeros((H, W), np.uint16)
    depth[keep] = np.clip(np.rint(z[keep] / sensor.depth_scale_m), 1, 65535).astype(np.uint16)
    base = np.zeros((H, W, 3), np.float32)
    for material, rgb in ((SKIN, SKIN_RGB), (HOUSING, HOUSING_RGB), (BACKGROUND, BACKGROUND_RGB)):
        base[view.material == material] = rgb
    color = (
        base * view.shade[..., None] + rng.standard_normal((H, W, 3), dtype=np.float32) * sensor.color_noise
    )
    return RgbdFrame(
        camera_id=view.camera_id,
        seq=seq,
        stamp_s=stamp_s,
        depth_scale_m=sensor.depth_scale_m,
        K=view.K.copy(),
        depth=depth,
        color=np.clip(np.rint(color), 0, 255).astype(np.uint8),
    )


def sample_patch(
    scene: Scene,
    n_points: int,
    rng: np.random.Generator,
    sensor: SensorModel = SensorModel(),
    *,
    radius_m: float = 0.045,
    width: int = 848,
    height: int = 480,
) -> np.ndarray:
    """(n_points, 3) float64 noisy surface points in {b} within ``radius_m`` of the tip (measured in the
    true tangent plane), as the left and right cameras see them (alternately; the housing hides the skin
    under the probe), each displaced along its ray by D405 noise, quantised, and a
    ``sensor.outlier_fraction`` of them moved by up to ± ``sensor.outlier_range_m``.

    Rays are drawn at random sub-pixel positions of a ``width`` × ``height`` D405 image inside the
    bounding box of the patch's projection.
    """
    K = d405.intrinsics(width, height)
    tip, n = scene.tip_b, scene.true_normal_b
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    around = [tip + radius_m * (math.cos(a) * e1 + math.sin(a) * e2) for a in np.linspace(0, 2 * math.pi, 33)]
    ring = np.array([*around, tip])
    chunks: list[np.ndarray] = []
    have = 0
    cams = ("left", "right")
    turn = 0
    while have < n_points:
        T = scene.T_b_c(cams[turn % 2])
        turn += 1
        pc = (ring - T[:3, 3]) @ T[:3, :3]
        pc = pc[pc[:, 2] > 1e-3]
        uv = (pc[:, :2] / pc[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        lo = np.clip(uv.min(axis=0), [0, 0], [width - 1, height - 1])
        hi = np.clip(uv.max(axis=0), [0, 0], [width - 1, height - 1])
        m = max(4096, min(400_000, 2 * (n_points - have)))
        uvs = lo + rng.random((m, 2)) * (hi - lo)
        d_c = np.stack([(uvs[:, 0] - K[0, 2]) / K[0, 0], (uvs[:, 1] - K[1, 2]) / K[1, 1], np.ones(m)])
        d_b = T[:3, :3] @ d_c
        t, mat = scene._cast(T[:3, 3], d_b)
        with np.errstate(invalid="ignore"):
            rel = T[:3, 3:4] + t * d_b - tip[:, None]
            tang2 = np.einsum("ij,ij->j", rel, rel) - (n @ rel) ** 2
            ok = (mat == SKIN) & (tang2 <= radius_m**2)
        z = t[ok]
        z = z + rng.standard_normal(z.size) * sensor.sigma_m(z)
        out = rng.random(z.size) < sensor.outlier_fraction
        z[out] += rng.uniform(-sensor.outlier_range_m, sensor.outlier_range_m, int(out.sum()))
        z = np.rint(z / sensor.depth_scale_m) * sensor.depth_scale_m
        chunks.append((T[:3, 3:4] + z * d_b[:, ok]).T)
        have += int(z.size)
    return np.concatenate(chunks)[:n_points]
