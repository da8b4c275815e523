"""Simulated D405 wrist cameras: depth by ray casting against the analytic skin, the table and the
probe housing, with D405-like artefacts, and a registered colour image.

Per frame: the pixel rays (fixed in the camera) are turned into the patient frame {pt}, intersected
with the skin quadric (closed form), clipped to the body footprint, then with the table plane and the
probe housing (a cylinder around the probe axis, constant in the image, computed once). The per-pixel
work runs in three compiled passes (:mod:`drivers.twin.kernels`: rays, colour, depth artefacts); the
flying pixels (sparse, at label edges) and the hole field (drawn from the frame's generator) are
numpy/OpenCV between them.
Artefacts in order: the dimple the probe presses into the skin (:class:`ProbeOnSkin`), flying pixels
beside depth jumps, false depth in the ultrasound gel, the camera's depth-scale error, depth noise
from the stereo relation σ_z = z²·σ_d/(f·B) (white, or spatially correlated: a bank of correlated
noise drawn once, read through a random window per frame), quantisation to the 0.1 mm depth unit,
min-Z of the mode and the maximum range (depth 0), blob-shaped holes (more of them in the gel).
Colour: skin in a warm tone with a texture fixed on the skin, the table dark grey-blue, the housing
light grey, each dimmed with distance. Randomness is seeded by (scenario seed, stream, camera, frame
seq).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from bus.d405 import BASELINE_M, DEPTH_SCALE_M, Resolution, intrinsics
from bus.messages import RgbdFrame
from drivers.twin import kernels
from drivers.twin.kernels import LABEL_HOUSING as LABEL_HOUSING  # what a pixel shows, LABEL_*
from drivers.twin.kernels import LABEL_NONE as LABEL_NONE
from drivers.twin.kernels import LABEL_SKIN as LABEL_SKIN
from drivers.twin.kernels import LABEL_TABLE as LABEL_TABLE

if TYPE_CHECKING:
    from drivers.twin.board import TableBoard
    from drivers.twin.body import SceneGeometry
    from drivers.twin.scenario import Cameras

DIMPLE_MIN_COS = 0.1  # a grazing ray's depth change is divided by at least this (−n·D)


@dataclass(frozen=True)
class Housing:
    """The probe housing seen by the cameras: a cylinder of ``radius_m`` around probe z, from
    z_p = ``z_near_m`` (just behind the face) back to z_p = ``z_far_m`` (towards the flange)."""

    radius_m: float
    z_near_m: float
    z_far_m: float


@dataclass(frozen=True)
class ProbeOnSkin:
    """What the probe does to the skin one camera sees at its exposure.

    gel_xy_pt: (2,) the gel patch's centre, {pt} x, y (m); dimple: (DIMPLE_COEFFICIENTS,) float32
    coefficients of :func:`drivers.twin.kernels.camera_dimple` in {p} (the camera's origin left for the
    camera to fill), or None (the face does not press in, or the dimple is off).
    """

    gel_xy_pt: tuple[float, float]
    dimple: np.ndarray | None


class SkinTexture:
    """A brightness texture (≈ 1 ± amplitude) fixed on the skin, indexed by {pt} x, y.

    Fine grain (about 1 mm), blotches (about 8 mm) and slow tone changes (about 5 cm), seeded.
    """

    def __init__(self, half_extent: tuple[float, float], amplitude: float, seed: int) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 404]))
        res = max(1e-3, 2.0 * max(half_extent) / 2048)
        self.res = res
        self.x0, self.y0 = -half_extent[0], -half_extent[1]
        nx, ny = math.ceil(2 * half_extent[0] / res) + 1, math.ceil(2 * half_extent[1] / res) + 1
        tex = np.zeros((ny, nx), dtype=np.float32)
        for scale_m, weight in ((res, 0.5), (0.008, 0.35), (0.05, 0.15)):
            cells = max(2, round(scale_m / res))
            coarse = rng.standard_normal((ny // cells + 2, nx // cells + 2)).astype(np.float32)
            tex += weight * cv2.resize(
                coarse, (nx, ny), interpolation=cv2.INTER_CUBIC if cells > 1 else cv2.INTER_NEAREST
            )
        tex /= max(float(tex.std()), 1e-6)
        #: (ny, nx) float32 brightness; texel (i, j) covers x = x0 + j·res, y = y0 + i·res
        self.image = np.clip(1.0 + amplitude * tex, 0.5, 1.5).astype(np.float32)
        #: (3,) float32 (x0, y0, 1/res): texel coordinates (x − x0)/res, (y − y0)/res
        self.texel_map = np.array([self.x0, self.y0, 1.0 / res], dtype=np.float32)


class D405:
    """One simulated D405 rigidly mounted on the probe at ``T_p_c`` (4, 4) (its true pose in {p}).

    The pixel rays are constant in {p}; per frame they are turned into the patient frame {pt}, where
    the skin quadric is diagonal, and intersected there in closed form (``kernels.camera_rays``, from
    the frame's coefficients that :meth:`_rays` computes in float64 and rounds to float32).
    """

    NOISE_BANK = 1 << 20  # standard normals drawn once; each frame reads a random window

    def __init__(
        self,
        camera_id: str,
        mode: Resolution,
        T_p_c: np.ndarray,
        cfg: Cameras,
        housing: Housing,
        texture: SkinTexture,
        seed: int,
        index: int,
    ) -> None:
        self.camera_id = camera_id
        self.mode = mode
        self.cfg = cfg
        self.texture = texture
        self.T_p_c = np.array(T_p_c, dtype=float)
        self._seed = seed
        self._index = index
        rng = np.random.default_rng(np.random.SeedSequence([seed, 300, index]))
        ox, oy = rng.uniform(-0.01, 0.01, 2) * np.array([mode.width, mode.height])
        offset = (float(ox), float(oy))
        self.K = intrinsics(mode.width, mode.height, offset)
        W, H = mode.width, mode.height
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u = (np.arange(W) - cx) / fx
        v = (np.arange(H) - cy) / fy
        D_cam = np.stack([np.tile(u, H), np.repeat(v, W), np.ones(W * H)])
        # ray directions in {p} (fixed: the camera is rigid on the probe); t along them is the depth z
        D = self.T_p_c[:3, :3] @ D_cam
        self._D = np.ascontiguousarray(D, dtype=np.float32)  # (3, N)
        self._o = self.T_p_c[:3, 3].copy()
        self._t_housing = self._housing_depth(D, housing)
        palette = np.array(
            [np.array(cfg.background_rgb) * 0.6, cfg.skin_rgb, cfg.background_rgb, cfg.housing_rgb]
        )
        self._palette = np.round(palette).astype(np.uint8)  # (4, 3) label -> RGB base colour
        self._noise = rng.standard_normal(self.NOISE_BANK + W * H, dtype=np.float32)
        self._hole_grid = (math.ceil(H / cfg.hole_size_px) + 1, math.ceil(W / cfg.hole_size_px) + 1)
        self._has_field = max(cfg.hole_fraction, cfg.gel_hole_fraction, cfg.gel_false_depth_fraction) > 0
        self._hole_threshold, self._gel_thresholds = self._calibrate_holes(rng)
        self._no_holes = np.empty(0, dtype=np.float32)
        #: σ_z / z² (1/m) of the stereo relation with this mode's focal length
        self.noise_gain = np.float32(cfg.subpixel_noise_px / (self.K[0, 0] * BASELINE_M))
        self._bank = self._correlated_bank(seed, index) if cfg.noise_correlation_px > 0 else None
        e = cfg.depth_scale_error_fraction
        scale_rng = np.random.default_rng(np.random.SeedSequence([seed, 303, index]))
        #: the factor this camera's depth reads too long (1 + ε, ε uniform in ±depth_scale_error_fraction)
        self.depth_scale = np.float32(1.0 + e * scale_rng.uniform(-1.0, 1.0)) if e > 0 else np.float32(1.0)

    def _housing_depth(self, D: np.ndarray, h: Housing) -> np.ndarray:
        o = self._o
        c = o[0] ** 2 + o[1] ** 2 - h.radius_m**2
        if c <= 0:
            raise ValueError(
                f"camera {self.camera_id} at {o.tolist()} m in {{p}} is inside the probe housing (radius {h.radius_m} m)"
            )
        a = D[0] ** 2 + D[1] ** 2
        b = 2.0 * (o[0] * D[0] + o[1] * D[1])
        with np.errstate(invalid="ignore", divide="ignore"):
            disc = b * b - 4.0 * a * c
            t = (-b - np.sqrt(disc)) / (2.0 * a)
            z = o[2] + t * D[2]
            hit = (disc >= 0) & (t > 0) & (z <= h.z_near_m) & (z >= h.z_far_m)
        return np.where(hit, t, np.inf).astype(np.float32)

    def _calibrate_holes(self, rng: np.random.Generator) -> tuple[float, tuple[float, float]]:
        """The hole field's thresholds from one field drawn now: (the hole threshold; the gel's hole and
        false-depth thresholds). The field lies in [0, 1): -1 means no holes, a gel hole threshold of 0
        no holes in the gel, equal gel thresholds no false depth."""
        cfg = self.cfg
        if not self._has_field:
            return -1.0, (0.0, 0.0)
        W, H = self.mode.width, self.mode.height
        field = cv2.resize(
            rng.random(self._hole_grid, dtype=np.float32), (W, H), interpolation=cv2.INTER_LINEAR
        )
        holes = float(np.quantile(field, cfg.hole_fraction)) if cfg.hole_fraction > 0 else -1.0
        gel_hole = float(np.quantile(field, cfg.gel_hole_fraction)) if cfg.gel_hole_fraction > 0 else 0.0
        both = cfg.gel_hole_fraction + cfg.gel_false_depth_fraction
        gel_false = float(np.quantile(field, both)) if cfg.gel_false_depth_fraction > 0 else gel_hole
        return holes, (gel_hole, gel_false)

    def _correlated_bank(self, seed: int, index: int) -> np.ndarray:
        """(2H, 2W) float32 unit-variance normals whose autocorrelation is ``exp(−(lag/ℓ)²)``,
        ℓ = ``noise_correlation_px`` (white noise blurred by a Gaussian of σ = ℓ/2)."""
        W, H = self.mode.width, self.mode.height
        rng = np.random.default_rng(np.random.SeedSequence([seed, 302, index]))
        white = rng.standard_normal((2 * H, 2 * W), dtype=np.float32)
        sigma = 0.5 * self.cfg.noise_correlation_px
        bank = cv2.GaussianBlur(white, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101)
        return bank / np.float32(bank.std())

    def _rays(self, T_body_p: np.ndarray, scene: SceneGeometry) -> tuple[int, np.ndarray, np.ndarray]:
        """The frame's ray-casting inputs for :mod:`drivers.twin.kernels`: (skin case SKIN_*, W (4, 3)
        float32 rows turning a ray in {p} into {pt} and onto the table normal, c (RAY_COEFFICIENTS,)
        float32)."""
        T_pt_p = scene.T_pt_body @ T_body_p
        R = T_pt_p[:3, :3]
        ox, oy, oz = (R @ self._o + T_pt_p[:3, 3]).tolist()  # the camera in {pt}
        ax, ay, az = scene.skin_alpha  # skin: ax x² + ay y² + az z² + z = 0
        cq = ax * ox * ox + ay * oy * oy + az * oz * oz + oz
        if cq <= 0:
            skin = kernels.SKIN_INSIDE  # the camera is inside the body: it sees nothing
        elif ax == ay == az == 0.0:
            skin = kernels.SKIN_PLANE
        else:
            skin = kernels.SKIN_QUADRIC
        n, d = scene.table_n_pt, scene.table_d_pt  # the table plane n·x = d in {pt} (still in {b})
        W = np.empty((4, 3), dtype=np.float32)
        W[:3] = R
        W[3] = R[2] if (n[0] == 0.0 and n[1] == 0.0 and n[2] == 1.0) else R.T @ n
        c = np.empty(kernels.RAY_COEFFICIENTS, dtype=np.float32)
        c[kernels.RAY_OX], c[kernels.RAY_OY], c[kernels.RAY_OZ] = ox, oy, oz
        c[kernels.RAY_BZ], c[kernels.RAY_AZ] = 2 * az * oz + 1, az
        c[kernels.RAY_BX], c[kernels.RAY_AX] = 2 * ax * ox, ax
        c[kernels.RAY_BY], c[kernels.RAY_AY] = 2 * ay * oy, ay
        c[kernels.RAY_4C], c[kernels.RAY_C], c[kernels.RAY_MINUS_OZ] = 4.0 * cq, cq, -oz
        c[kernels.RAY_HALF_X], c[kernels.RAY_HALF_Y] = scene.half_extent
        c[kernels.RAY_TABLE_Z] = scene.table_z_pt
        c[kernels.RAY_TABLE_NUM] = d - (n[0] * ox + n[1] * oy + n[2] * oz)
        c[kernels.RAY_BELOW_TABLE] = 1.0 if (ax or ay or az) else 0.0
        return skin, W, c

    def ray_depth(
        self, T_body_p: np.ndarray, scene: SceneGeometry
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Noise-free ray casting. Returns (t (N,) depth along the optical axis, inf where nothing is hit;
        label (N,) uint8 of LABEL_*; x_pt, y_pt (N,) {pt} coordinates where each ray meets the skin's
        surface, NaN or inf where it does not)."""
        N = self.mode.width * self.mode.height
        t, x_pt, y_pt = (np.empty(N, dtype=np.float32) for _ in range(3))
        label = np.empty(N, dtype=np.uint8)
        kernels.camera_rays(*self._rays(T_body_p, scene), self._D, self._t_housing, t, label, x_pt, y_pt)
        return t, label, x_pt, y_pt

    def render(
        self,
        seq: int,
        stamp_s: float,
        T_body_p: np.ndarray,
        scene: SceneGeometry,
        skin: ProbeOnSkin,
        board: tuple[TableBoard, np.ndarray] | None = None,
    ) -> RgbdFrame:
        """The frame this camera sees with the probe at ``T_body_p`` (4, 4) in a ``SceneGeometry``, the
        probe acting on the skin as ``skin`` says; stamped ``stamp_s``. ``board``: a calibration board
        and its pose T_p_bd (4, 4) in {p}, drawn into the colour image (None: no board, and the frame
        is exactly what it is without one)."""
        cfg, mode = self.cfg, self.mode
        W, H = mode.width, mode.height
        N = W * H
        rng = np.random.default_rng(np.random.SeedSequence([self._seed, 301, self._index, seq]))
        start = int(rng.integers(0, self.NOISE_BANK))
        noise = self._noise[start : start + N]
        # colour (before the depth artefacts: the imager sees colour where depth drops out)
        t, label, x_pt, y_pt = self.ray_depth(T_body_p, scene)
        if skin.dimple is not None:
            d = skin.dimple.copy()
            d[kernels.DIMPLE_OX], d[kernels.DIMPLE_OY], d[kernels.DIMPLE_OZ] = self._o
            kernels.camera_dimple(t, label, self._D, d)
        color = np.empty((H, W, 3), dtype=np.uint8)
        tex = self.texture
        kernels.camera_colour(
            t, label, x_pt, y_pt, noise, tex.image, tex.texel_map, self._palette, color.reshape(N, 3)
        )
        if board is not None:
            board_rng = np.random.default_rng(np.random.SeedSequence([self._seed, 305, self._index, seq]))
            T_c_bd = np.linalg.inv(self.T_p_c) @ board[1]
            board[0].paint(color, t.reshape(H, W), self.K, T_c_bd, board_rng)
        if cfg.flying_pixel_fraction > 0:
            self._flying_pixels(t.reshape(H, W), label.reshape(H, W), rng)
        if self._has_field:
            field = cv2.resize(
                rng.random(self._hole_grid, dtype=np.float32), (W, H), interpolation=cv2.INTER_LINEAR
            ).ravel()
        else:
            field = self._no_holes
        if self._bank is not None:
            r0, c0 = (int(v) for v in rng.integers(0, [H + 1, W + 1]))
            depth_noise = np.ascontiguousarray(self._bank[r0 : r0 + H, c0 : c0 + W]).reshape(N)
        else:
            depth_noise = noise
        depth = np.empty((H, W), dtype=np.uint16)
        kernels.camera_depth(
            t,
            label,
            x_pt,
            y_pt,
            depth_noise,
            self.noise_gain,
            self.depth_scale,
            np.float32(cfg.max_range_m),
            np.float32(mode.min_z_m),
            field,
            np.float32(self._hole_threshold),
            self._gel(skin.gel_xy_pt),
            np.float32(1.0 / DEPTH_SCALE_M),
            depth.reshape(N),
        )
        return RgbdFrame(
            camera_id=self.camera_id,
            seq=seq,
            stamp_s=stamp_s,
            depth_scale_m=DEPTH_SCALE_M,
            K=self.K.copy(),
            depth=depth,
            color=color,
        )

    def _gel(self, centre_xy_pt: tuple[float, float]) -> np.ndarray:
        """(GEL_COEFFICIENTS,) float32 of :func:`drivers.twin.kernels.camera_depth` for a gel patch
        centred at ``centre_xy_pt`` ({pt} x, y, m); no patch when the gel fractions are 0."""
        cfg = self.cfg
        g = np.zeros(kernels.GEL_COEFFICIENTS, dtype=np.float32)
        hole, false = self._gel_thresholds
        g[kernels.GEL_X], g[kernels.GEL_Y] = centre_xy_pt
        has_gel = max(cfg.gel_hole_fraction, cfg.gel_false_depth_fraction) > 0
        g[kernels.GEL_R2] = cfg.gel_radius_m**2 if has_gel else -1.0
        g[kernels.GEL_HOLE], g[kernels.GEL_FALSE] = hole, false
        g[kernels.GEL_FALSE_DEPTH] = cfg.gel_false_depth_m
        g[kernels.GEL_INV_BAND] = 1.0 / (false - hole) if false > hole else 0.0
        return g

    def _flying_pixels(self, Z: np.ndarray, label: np.ndarray, rng: np.random.Generator) -> None:
        """Move a fraction of the pixels beside a depth jump to a depth between the two sides (in place).

        Depth jumps only happen where the label changes (skin, table and housing are each convex or
        flat), so only those neighbours are examined."""
        far = np.float32(2.0 * self.cfg.max_range_m)
        W = label.shape[1]
        flat_label, flat_z = label.ravel(), Z.ravel()
        updates = []
        for step in (1, W):  # right neighbour, neighbour below (in the raveled image)
            if step == 1:
                idx = np.flatnonzero(label[:, :-1] != label[:, 1:])
                idx += idx // (W - 1)  # (H, W-1) positions -> raveled (H, W) positions
            else:
                idx = np.flatnonzero(flat_label[:-W] != flat_label[W:])
            za, zb = np.minimum(flat_z[idx], far), np.minimum(flat_z[idx + step], far)
            keep = (np.abs(zb - za) > self.cfg.edge_jump_m) & (
                rng.random(idx.size) < 0.5 * self.cfg.flying_pixel_fraction
            )
            idx, za, zb = idx[keep], za[keep], zb[keep]
            target = np.where(zb > za, idx + step, idx)  # the pixel on the far side takes the mixed depth
            near, farther = np.minimum(za, zb), np.maximum(za, zb)
            updates.append(
                (target, near + rng.uniform(0.15, 0.85, near.size).astype(np.float32) * (farther - near))
            )
        for target, value in updates:  # both from the unmixed depths
            flat_z[target] = value
