"""Simulated curvilinear B-mode scanner: slices an anatomy along the probe's imaging plane.

A C1-6-like convex probe: the array is an arc of radius ``radius_of_curvature_m`` whose centre (the fan
apex) lies behind the face, at ``(0, 0, -radius_of_curvature_m)`` in the probe frame ``{p}`` (origin at the
centre of the face, ``z_p`` into the body, ``x_p`` along the array; the imaging plane is ``x_p``–``z_p``).
Beams leave the face radially over ``fan_angle_deg`` and reach ``depth_m`` below it.

The echo model is a convolution model computed on a beam × sample grid, then scan-converted:

1. Each sample point is moved into ``{body}`` with the probe pose and labelled by the anatomy.
2. Scatterers are a complex random field fixed in ``{body}``: a seeded 3-D lattice of random values,
   periodic over ``speckle_lattice_m · 128`` and sampled with trilinear interpolation at the point's
   (rotated) body coordinates, so the speckle moves with the tissue and is the same every frame.
   Pressing the probe in displaces the tissue under it with the face: the image is formed from the pose
   moved back along the probe axis to the undeformed skin, so indentation does not shift the anatomy.
3. The scatterer field is weighted by each tissue's echogenicity and by the two-way attenuation
   accumulated along the beam (bone attenuates so much that it leaves an acoustic shadow), and by the
   acoustic coupling: a smooth step of the contact force (dark below ``coupling_force_min_n``, full from
   ``coupling_force_full_n``) times, per beam, whether that part of the curved face touches the skin.
4. A Gaussian point-spread function blurs it axially and laterally; receiver noise is added (redrawn
   every frame from the seeded generator); time-gain compensation, gain and envelope detection follow.
5. Log compression maps ``white_db - dynamic_range_db … white_db`` (dB relative to the mean liver echo)
   to 0…255, and the beam grid is scan-converted into an (rows, cols) image with square pixels.

No clock and no I/O: ``render`` is a pure function of the pose, the force and the frame count.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from bus.messages import BmodeFrame
from drivers.twin.anatomy import Anatomy, make_anatomy


class UltrasoundError(ValueError):
    """A bad scanner configuration or render input."""


DEFAULT_CONFIG: dict[str, float] = {
    "rows": 300,  # image height, pixels
    "cols": 400,  # image width, pixels
    "fan_angle_deg": 70.0,  # full opening angle of the fan
    "depth_m": 0.18,  # imaging depth below the face
    "radius_of_curvature_m": 0.05,  # radius of the convex array (apex behind the face)
    "n_beams": 128,  # beams across the fan
    "n_samples": 256,  # samples along each beam
    "frequency_mhz": 3.5,  # centre frequency (attenuation scales with it)
    "axial_psf_m": 0.0005,  # Gaussian sigma of the point-spread function along the beam
    "lateral_psf_beams": 1.0,  # Gaussian sigma of the point-spread function across beams
    "speckle_lattice_m": 0.001,  # spacing of the scatterer lattice (band-limits the speckle to the beam grid)
    "gain_db": 0.0,  # overall receive gain
    "dynamic_range_db": 60.0,  # log-compression window
    "white_db": 28.0,  # echo level (dB re. mean liver echo) shown as 255
    "tgc_db_cm_mhz": 0.5,  # attenuation the time-gain compensation undoes (one-way, dB/cm/MHz)
    "coupling_force_min_n": 0.5,  # no acoustic coupling at or below this contact force
    "coupling_force_full_n": 4.0,  # full coupling from this contact force on
    "conform_m": 0.012,  # how far above the undeformed skin a face element still couples
    "noise_db": -95.0,  # receiver noise before TGC, dB re. mean liver echo at the face
}
_INT_KEYS = ("rows", "cols", "n_beams", "n_samples")
_POSITIVE_KEYS = (
    "depth_m",
    "radius_of_curvature_m",
    "frequency_mhz",
    "axial_psf_m",
    "lateral_psf_beams",
    "speckle_lattice_m",
    "dynamic_range_db",
    "conform_m",
)
_LATTICE_N = 128  # scatterer lattice size per axis (a power of two)
_MAX_LOSS_DB = 200.0  # attenuation beyond this is black anyway; the cap keeps float32 finite


def _check_config(config: dict[str, Any] | None) -> dict[str, float]:
    config = dict(config or {})
    unknown = sorted(set(config) - set(DEFAULT_CONFIG))
    if unknown:
        raise UltrasoundError(
            f"unknown ultrasound config key(s) {unknown}; valid keys: {sorted(DEFAULT_CONFIG)}"
        )
    cfg = {**DEFAULT_CONFIG, **config}
    for key, value in cfg.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise UltrasoundError(f"ultrasound config {key} must be a finite number, got {value!r}")
    for key in _INT_KEYS:
        if int(cfg[key]) != cfg[key] or not 16 <= cfg[key] <= 2048:
            raise UltrasoundError(f"ultrasound config {key} must be an integer in 16..2048, got {cfg[key]!r}")
        cfg[key] = int(cfg[key])
    for key in _POSITIVE_KEYS:
        if cfg[key] <= 0:
            raise UltrasoundError(f"ultrasound config {key} must be > 0, got {cfg[key]!r}")
    if not 0 < cfg["fan_angle_deg"] < 180:
        raise UltrasoundError(f"fan_angle_deg must be in (0, 180), got {cfg['fan_angle_deg']!r}")
    if not 0 <= cfg["coupling_force_min_n"] < cfg["coupling_force_full_n"]:
        raise UltrasoundError(
            "need 0 <= coupling_force_min_n < coupling_force_full_n, got "
            f"{cfg['coupling_force_min_n']!r} and {cfg['coupling_force_full_n']!r}"
        )
    return cfg


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T)
    if T.shape != (4, 4) or T.dtype.kind != "f":
        raise UltrasoundError(f"T_body_p must be a (4, 4) float array, got shape {T.shape} dtype {T.dtype}")
    rows = T.tolist()  # plain floats: cheaper than array calls on a 4×4
    if not all(math.isfinite(v) for row in rows for v in row):
        raise UltrasoundError("T_body_p contains NaN or infinity")
    if any(abs(v - w) > 1e-9 + 1e-5 * w for v, w in zip(rows[3], (0.0, 0.0, 0.0, 1.0))):
        raise UltrasoundError(f"T_body_p last row must be [0, 0, 0, 1], got {rows[3]}")
    c = [[row[k] for row in rows[:3]] for k in range(3)]  # the columns of R
    err = max(
        abs(sum(a * b for a, b in zip(c[i], c[j])) - (1.0 if i == j else 0.0))
        for i in range(3)
        for j in range(3)
    )
    (a1, a2, a3), (b1, b2, b3), (c1, c2, c3) = c
    det = a1 * (b2 * c3 - b3 * c2) - a2 * (b1 * c3 - b3 * c1) + a3 * (b1 * c2 - b2 * c1)
    if err > 1e-6 or det < 0:
        raise UltrasoundError(f"T_body_p rotation is not a proper rotation (orthonormality error {err:.2e})")
    return T.astype(np.float64)


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class BmodeSimulator:
    """A curvilinear B-mode scanner over an anatomy.

    Args:
        anatomy: an :class:`~drivers.twin.anatomy.Anatomy` or a scene name (``"phantom"``, ``"abdomen"``,
            ``"flat"``, ``"forearm"``) with default parameters.
        config: overrides of :data:`DEFAULT_CONFIG` (unknown keys are refused).
        seed: seeds the scatterer lattice and the receiver noise; equal seeds give equal frame sequences.
    """

    def __init__(self, anatomy: str | Anatomy, config: dict | None = None, seed: int = 0) -> None:
        self.anatomy = make_anatomy(anatomy) if isinstance(anatomy, str) else anatomy
        if not isinstance(self.anatomy, Anatomy):
            raise UltrasoundError(f"anatomy must be a scene name or an Anatomy, got {type(anatomy).__name__}")
        self.config = _check_config(config)
        cfg = self.config
        self._rng = np.random.default_rng([seed, 1])
        self._seq = 0
        nb, ns = int(cfg["n_beams"]), int(cfg["n_samples"])
        rc, depth = cfg["radius_of_curvature_m"], cfg["depth_m"]
        half = math.radians(cfg["fan_angle_deg"]) / 2.0

        # Beam × sample grid in {p}: x_p and z_p of N = n_samples · n_beams points (y_p = 0), sample-major
        # (grid rows are samples along the beam, grid columns beams left to right along +x_p).
        phi = np.linspace(-half, half, nb)
        radius = rc + np.linspace(0.0, depth, ns)
        x = radius[:, None] * np.sin(phi)[None, :]
        z = radius[:, None] * np.cos(phi)[None, :] - rc
        self._xp = x.astype(np.float32).ravel()
        self._zp = z.astype(np.float32).ravel()
        self._face_p = np.stack([rc * np.sin(phi), np.zeros(nb), rc * np.cos(phi) - rc, np.ones(nb)], axis=1)
        dr_cm = depth / (ns - 1) * 100.0
        self._loss_per_alpha = np.float32(2.0 * cfg["frequency_mhz"] * dr_cm)  # dB per (dB/cm/MHz) per sample
        depth_cm = np.linspace(0.0, depth, ns) * 100.0
        tgc_db = 2.0 * cfg["tgc_db_cm_mhz"] * cfg["frequency_mhz"] * depth_cm + cfg["gain_db"]
        self._tgc_db = tgc_db.astype(np.float32)[:, None]
        self._axial_sigma = cfg["axial_psf_m"] / (depth / (ns - 1))

        # Scan conversion: square pixels that fit the whole fan into rows × cols.
        rows, cols = int(cfg["rows"]), int(cfg["cols"])
        z_top = rc * math.cos(half) - rc
        spacing = max((depth - z_top) / rows, 2.0 * (rc + depth) * math.sin(half) / cols)
        #: (2,) metres per pixel along rows (depth) and columns (lateral).
        self.pixel_spacing_m = np.array([spacing, spacing])
        apex_row = (-rc - z_top) / spacing
        apex_col = (cols - 1) / 2.0
        #: (4,) [apex_row_px, apex_col_px, half_angle_rad, max_radius_px] as in BmodeFrame.
        self.fan = np.array([apex_row, apex_col, half, (rc + depth) / spacing])
        #: (rows, cols) of every frame.
        self.shape: tuple[int, int] = (rows, cols)
        ii, jj = np.mgrid[0:rows, 0:cols].astype(np.float64)
        dy, dx = (ii - apex_row) * spacing, (jj - apex_col) * spacing
        ang = np.arctan2(dx, dy)
        beam = (ang + half) / (2 * half) * (nb - 1)
        sample = (np.hypot(dx, dy) - rc) / depth * (ns - 1)
        outside = (beam < 0) | (beam > nb - 1) | (sample < 0) | (sample > ns - 1)
        beam[outside] = -10.0
        sample[outside] = -10.0
        self._scan_maps = cv2.convertMaps(beam.astype(np.float32), sample.astype(np.float32), cv2.CV_16SC2)

        # Scatterers: a periodic lattice of independent complex values (8-bit, uniform, zero mean about 127.5;
        # interpolation and the point-spread function sum many of them, so the echo is Gaussian and its
        # envelope Rayleigh-distributed, as fully developed speckle is), stored as a 2-D atlas of z slices for
        # cv2.remap. Each atlas pixel holds (re, im) of its slice and of the next slice, so one bilinear lookup
        # gives both z neighbours; the last row and column repeat the first so that interpolation wraps
        # around. A fixed random rotation keeps the lattice axes out of view.
        n = _LATTICE_N
        lattice = self._rng.integers(0, 256, (n, n, n, 2), dtype=np.uint8)
        lattice = np.concatenate([lattice, np.roll(lattice, -1, axis=0)], axis=3)
        lattice = np.concatenate([lattice, lattice[:, :1]], axis=1)
        lattice = np.concatenate([lattice, lattice[:, :, :1]], axis=2)
        self._atlas = np.ascontiguousarray(lattice.reshape(n * (n + 1), n + 1, 4))
        q, _ = np.linalg.qr(self._rng.standard_normal((3, 3)))
        lat = np.eye(4)
        lat[:3, :3] = q / cfg["speckle_lattice_m"]
        lat[:3, 3] = self._rng.uniform(0.0, n, 3)
        self._lattice_from_body = lat  # (4, 4): lattice units from {body}
        # Receiver noise: a bank of normals from which each frame takes a random window.
        self._noise_bank = self._rng.standard_normal(4 * ns * nb, dtype=np.float32)
        self._env_ref = 1.0
        re, im = (self._blur(part) for part in self._speckle(np.eye(4)))
        self._env_ref = float(np.mean(cv2.magnitude(re, im)))

    # ----------------------------------------------------------------------------------------------

    def _in_plane(self, M: np.ndarray) -> np.ndarray:
        """(3, N) float32 rows ``M @ [x_p, 0, z_p, 1]`` of the beam grid for a (4, 4) or (3, 4) transform ``M``."""
        m = M[:3].astype(np.float32)
        return m[:, 0:1] * self._xp + m[:, 2:3] * self._zp + m[:, 3:4]

    def _speckle(self, T_body_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Real and imaginary parts, each (n_samples, n_beams) float32, of the scatterers on the beam grid."""
        n = np.float32(_LATTICE_N)
        grid = (self.config["n_samples"], self.config["n_beams"])
        g = self._in_plane(self._lattice_from_body @ T_body_p)
        g -= np.floor(g * (1.0 / n)) * n  # wrap into [0, n)
        fz = np.floor(g[2])
        wz = (g[2] - fz).reshape(grid)
        rows = (fz * (n + 1) + g[1]).reshape(grid)
        map_xy, map_frac = cv2.convertMaps(g[0].reshape(grid), rows, cv2.CV_16SC2)
        v = cv2.remap(self._atlas, map_xy, map_frac, cv2.INTER_LINEAR)
        re0, im0, re1, im1 = (c.astype(np.float32) for c in cv2.split(v))
        offset = np.float32(127.5)
        re1 -= re0
        re1 *= wz
        re1 += re0 - offset
        im1 -= im0
        im1 *= wz
        im1 += im0 - offset
        return re1, im1

    def _blur(self, field: np.ndarray) -> np.ndarray:
        """Point-spread-function blur of an (n_samples, n_beams) field."""
        return cv2.GaussianBlur(
            field,
            (0, 0),
            sigmaX=self.config["lateral_psf_beams"],
            sigmaY=self._axial_sigma,
            borderType=cv2.BORDER_REFLECT,
        )

    def coupling(self, force_n: float) -> float:
        """Acoustic coupling factor in [0, 1] for a contact force (N): a smooth step between the config limits."""
        lo, hi = self.config["coupling_force_min_n"], self.config["coupling_force_full_n"]
        return _smoothstep((force_n - lo) / (hi - lo))

    def _imaging_pose(self, T: np.ndarray) -> np.ndarray:
        """The pose the image is formed from: the probe pose moved back along its axis to the undeformed skin.

        Pressing the probe in displaces the tissue under the face along with it, so the image shows the
        skin at the face and the anatomy at its undeformed depth, whatever the indentation; a probe above
        the skin is left where it is (the gap is coupling gel, or air when the force is low).
        """
        tip, axis = T[:3, 3], T[:3, 2]
        depth = float(self.anatomy.depth_below_skin(tip[None, :])[0])
        if depth <= 0.0:
            return T
        # Rate at which depth grows along the probe axis (the cosine of the tilt on a plane), clamped so a
        # probe lying almost flat on the skin is moved back by at most 10 × its indentation.
        step = 1e-3
        slope = (depth - float(self.anatomy.depth_below_skin((tip - step * axis)[None, :])[0])) / step
        out = T.copy()
        out[:3, 3] = tip - depth / max(slope, 0.1) * axis
        return out

    def render(self, T_body_p: np.ndarray, force_n: float, t: float) -> BmodeFrame:
        """Render one B-mode frame.

        Args:
            T_body_p: (4, 4) probe tip pose in {body}, metres.
            force_n: contact force along the probe axis, N (pressing > 0).
            t: simulated time, s (the frame stamp).
        Returns:
            BmodeFrame with (rows, cols) uint8 pixels, square pixel spacing and the fan geometry.
        """
        T = _check_pose(T_body_p)
        if isinstance(force_n, bool) or not isinstance(force_n, int | float) or not math.isfinite(force_n):
            raise UltrasoundError(f"force_n must be a finite number of newtons, got {force_n!r}")
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
            raise UltrasoundError(f"t must be a finite time >= 0 s, got {t!r}")
        cfg = self.config
        nb, ns = int(cfg["n_beams"]), int(cfg["n_samples"])
        T_img = self._imaging_pose(T)
        labels, gain = self.anatomy.echo(self._in_plane(T_img).T, T_img[:3, 1])
        labels = labels.reshape(ns, nb)
        echo = self.anatomy.echogenicity.astype(np.float32).take(labels)
        echo *= gain.reshape(ns, nb)
        alpha = self.anatomy.attenuation_db_cm_mhz.astype(np.float32).take(labels)
        # Two-way loss down to each sample (half of its own cell), as an amplitude factor.
        loss_db = np.cumsum(alpha, axis=0)
        loss_db -= 0.5 * alpha
        loss_db *= self._loss_per_alpha
        np.minimum(loss_db, _MAX_LOSS_DB, out=loss_db)
        amp = cv2.exp(loss_db * np.float32(-math.log(10.0) / 20.0))
        amp *= echo
        face_depth = self.anatomy.depth_below_skin(self._face_p @ T[:3].T)
        beam_coupling = np.clip((face_depth + cfg["conform_m"]) / cfg["conform_m"], 0.0, 1.0)
        amp *= (beam_coupling * self.coupling(float(force_n))).astype(np.float32)[None, :]
        noise_amp = np.float32(self._env_ref * 10.0 ** (cfg["noise_db"] / 20.0))
        rf = []
        for part in self._speckle(T_img):
            part *= amp
            part = self._blur(part)
            start = int(self._rng.integers(0, self._noise_bank.size - ns * nb))
            part += noise_amp * self._noise_bank[start : start + ns * nb].reshape(ns, nb)
            rf.append(part)
        env = np.asarray(cv2.magnitude(rf[0], rf[1]), np.float32)  # float32 already: no copy
        env *= np.float32(1.0 / self._env_ref)
        np.maximum(env, np.float32(1e-12), out=env)
        db = np.asarray(cv2.log(env), np.float32)
        db *= np.float32(20.0 / math.log(10.0))
        db += self._tgc_db
        # Log compression into 0..255 (the noise floor and anything below the window are black).
        db -= np.float32(cfg["white_db"] - cfg["dynamic_range_db"])
        db *= np.float32(255.0 / cfg["dynamic_range_db"])
        polar = cv2.convertScaleAbs(np.maximum(db, 0.0, out=db))  # rounds and saturates to 0..255 uint8
        map_x, map_y = self._scan_maps
        image = cv2.remap(
            polar, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        frame = BmodeFrame(
            seq=self._seq,
            stamp_s=float(t),
            pixels=image,
            pixel_spacing_m=self.pixel_spacing_m.copy(),
            fan=self.fan.copy(),
        )
        self._seq += 1
        return frame
