"""Tissue anatomy of the simulated scenes: which tissue lies at each point of the body.

The body frame ``{body}`` (metres) is the same for every scene:

- ``x_body`` points to the patient's left (lateral), ``y_body`` to the head (cranial) and
  ``z_body = x_body × y_body`` out of the body (anterior; "up" for a supine patient or a phantom on a
  table). For the forearm scene ``y_body`` runs along the forearm.
- The skin window point is ``(window_xy_m[0], window_xy_m[1], 0)``; the skin surface through it is
  horizontal there (``z_body = 0``, outward normal ``+z_body``), so a probe held normal to the skin at the
  window has ``z_p = -z_body``. Points with ``z_body < 0`` under the window are inside the body.
- The anatomy is static in ``{body}``: the twin moves ``{body}`` in the world (respiration, placement)
  and hands the scanner the probe pose ``T_body_p``.

Scenes (see each class for its parameters):

- ``"phantom"``: a cardiac phantom: a gel block with a liver window under the skin and a four-chamber
  heart whose four-chamber plane contains the line along ``x_body`` ``pivot_depth_m`` below the window
  and is tilted by ``s4c_tilt_deg`` about ``x_body`` (towards ``+y_body``). A probe pressed in at the
  window with its array along ``x_body``, tilted by ``s4c_tilt_deg`` about its x axis relative to the skin
  normal, images all four chambers with bright (specular) walls; a few degrees either side the walls
  fade and the chambers shrink and vanish.
- ``"abdomen"``: skin, fat, muscle, liver, ribs along the costal margins and the heart behind the liver.
- ``"flat"``: homogeneous soft tissue below a flat surface ``z_body = 0``.
- ``"forearm"``: a limb of radius ``radius_m`` along ``y_body`` with skin, fat, muscle and two bones.

Every scene exposes ``labels(points_body) -> (N,) uint8`` (values of :class:`Tissue`), ``echo(points_body,
plane_normal_body)`` (labels and the angle-dependent gain of specular walls for one imaging plane),
``depth_below_skin(points_body)``, and per-label acoustic properties ``echogenicity`` (linear
backscatter amplitude relative to liver) and ``attenuation_db_cm_mhz``.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np


class AnatomyError(ValueError):
    """A bad scene name, parameter or point array."""


class Tissue(IntEnum):
    """Tissue labels. ``OUTSIDE`` is what lies outside the body (coupling gel above the skin)."""

    OUTSIDE = 0
    SKIN = 1
    FAT = 2
    MUSCLE = 3
    LIVER = 4
    BLOOD = 5
    MYOCARDIUM = 6
    BONE = 7
    SOFT = 8  # generic soft tissue (abdominal contents) or a phantom's tissue-mimicking gel
    FIBROUS = 9  # valves, septal fibrous body, pericardium
    ENDOCARDIUM = 10  # chamber walls: specular, brightest where the imaging plane cuts them at right angles


@dataclass(frozen=True)
class TissueAcoustics:
    """Acoustic properties of one tissue.

    echogenicity_db: backscatter amplitude in dB relative to liver (0 dB).
    attenuation_db_cm_mhz: one-way attenuation in dB per cm per MHz.
    """

    echogenicity_db: float
    attenuation_db_cm_mhz: float


# Textbook-order values (soft tissue ≈ 0.5–1 dB/cm/MHz, blood ≈ 0.15, bone ≫ 10: a full acoustic shadow).
DEFAULT_ACOUSTICS: dict[Tissue, TissueAcoustics] = {
    Tissue.OUTSIDE: TissueAcoustics(-100.0, 0.0),
    Tissue.SKIN: TissueAcoustics(6.0, 0.8),
    Tissue.FAT: TissueAcoustics(-10.0, 0.6),
    Tissue.MUSCLE: TissueAcoustics(-5.0, 1.0),
    Tissue.LIVER: TissueAcoustics(0.0, 0.5),
    Tissue.BLOOD: TissueAcoustics(-40.0, 0.15),
    Tissue.MYOCARDIUM: TissueAcoustics(-3.0, 0.5),
    Tissue.BONE: TissueAcoustics(14.0, 20.0),
    Tissue.SOFT: TissueAcoustics(-3.0, 0.5),
    Tissue.FIBROUS: TissueAcoustics(9.0, 0.8),
    Tissue.ENDOCARDIUM: TissueAcoustics(10.0, 0.6),
}


def _as_rows(points: np.ndarray) -> np.ndarray:
    """Check (N, 3) float points and return them as a (3, N) float32 array (x, y, z rows)."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise AnatomyError(f"points_body must have shape (N, 3), got {p.shape}")
    if p.dtype.kind != "f":
        raise AnatomyError(f"points_body must be a float array, got dtype {p.dtype}")
    return np.ascontiguousarray(p.T, dtype=np.float32)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class _Ellipsoid:
    """A solid ellipsoid: centre (3,) m, orthonormal axes (3, 3) as rows, semi-axes (3,) m."""

    def __init__(self, center: np.ndarray, axes: np.ndarray, semi: np.ndarray) -> None:
        self.center = np.asarray(center, dtype=np.float64)
        # q = M (P - c) is the point in unit-sphere coordinates of the ellipsoid.
        m = np.asarray(axes, dtype=np.float64) / np.asarray(semi, dtype=np.float64)[:, None]
        self._m = m.astype(np.float32)
        self._mc = (m @ self.center).astype(np.float32)[:, None]
        self.radius = float(np.max(semi))

    def inside(self, pt: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the (3, N) points lie inside."""
        q = self._m @ pt - self._mc
        q *= q
        return q[0] + q[1] + q[2] < 1.0


class _Capsule:
    """A solid capsule (rod with round ends) around the segment a–b (3,) m with the given radius."""

    def __init__(self, a: np.ndarray, b: np.ndarray, radius: float) -> None:
        a = np.asarray(a, dtype=np.float64)
        ab = np.asarray(b, dtype=np.float64) - a
        self._len = float(np.linalg.norm(ab))
        direction = ab / self._len
        # Rows: the axis direction and two directions across it, so local = B (P - a).
        helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = _unit(np.cross(direction, helper))
        basis = np.stack([direction, e1, np.cross(direction, e1)])
        self._b = basis.astype(np.float32)
        self._ba = (basis @ a).astype(np.float32)[:, None]
        self._r2 = radius * radius
        self.center = a + 0.5 * ab
        self.radius = 0.5 * self._len + radius

    def inside(self, pt: np.ndarray) -> np.ndarray:
        """(N,) bool: which of the (3, N) points lie inside."""
        q = self._b @ pt - self._ba
        s = q[0] - np.clip(q[0], 0.0, self._len)
        return s * s + q[1] * q[1] + q[2] * q[2] < self._r2


def _near(pt: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the (3, N) points within ``radius`` of ``center`` (3,)."""
    d = pt - center.astype(np.float32)[:, None]
    d *= d
    return np.flatnonzero(d[0] + d[1] + d[2] < radius * radius)


class _Specular:
    """What specular walls need to know about one imaging plane, and where they write their gain.

    plane_normal: (3,) unit normal of the imaging plane in {body}; gain: (N,) float32 echo gain per point
    (1 for diffuse tissue), written in place; floor: the gain of a wall seen edge-on (its echo falls to
    that of the surrounding myocardium).
    """

    def __init__(self, plane_normal: np.ndarray, n_points: int, floor: float) -> None:
        self.plane_normal = plane_normal
        self.gain = np.ones(n_points, dtype=np.float32)
        self.floor = np.float32(floor)


class _FourChamberHeart:
    """A heart whose four chambers lie in one plane (its four-chamber plane).

    The heart frame has its origin at the crux (where the septa and the valve planes cross), ``long`` the
    base-to-apex axis and ``trans`` the axis across the septum, both in the four-chamber plane, and
    ``normal`` perpendicular to it. Chambers are blood-filled ellipsoids of out-of-plane semi-axis
    ``chamber_half_thickness`` lined by a specular wall (endocardium) ``wall`` metres thick, inside a
    myocardium ellipsoid inside a fibrous pericardium; the septa and the atrioventricular valve plane are
    fibrous plates. Right-sided chambers lie towards ``-trans``.

    A specular wall echoes in proportion to ``(1 - cos²)^(exponent / 2)``, where cos is the cosine between its
    surface normal and the imaging plane's normal: cut at right angles (its normal in the plane, as at the
    four-chamber plane) it shines; cut obliquely it fades to the myocardium's echo.
    """

    def __init__(
        self,
        crux: np.ndarray,
        long: np.ndarray,
        trans: np.ndarray,
        *,
        chamber_half_thickness: float,
        heart_half_thickness: float,
        wall: float,
        exponent: float,
        scale: float,
    ) -> None:
        self._exponent = exponent / 2.0
        long, trans = _unit(long), _unit(trans)
        normal = np.cross(long, trans)
        axes = np.stack([long, trans, normal])
        self.crux = np.asarray(crux, dtype=np.float64)
        self._axes64 = axes
        self._axes = axes.astype(np.float32)
        self._axes_crux = (axes @ self.crux).astype(np.float32)[:, None]
        s = scale
        c = chamber_half_thickness
        # Everything below is in the heart frame (metres): (long, trans, normal) about the crux.
        # Ventricles towards the apex (+long), atria towards the base; the left heart (+trans) is larger.
        chambers = [
            (s * np.array([0.027, 0.014, 0.0]), np.array([0.025 * s, 0.0115 * s, c])),  # left ventricle
            (s * np.array([0.023, -0.013, 0.0]), np.array([0.020 * s, 0.0095 * s, c])),  # right ventricle
            (s * np.array([-0.017, 0.0135, 0.0]), np.array([0.014 * s, 0.011 * s, c])),  # left atrium
            (s * np.array([-0.017, -0.0125, 0.0]), np.array([0.014 * s, 0.010 * s, c])),  # right atrium
        ]
        # Per chamber: centre (3, 1) and 1 / semi-axes (3, 1), float32; the wall is the shell
        # 1 <= rho² < (1 + wall / smallest semi-axis)² in the chamber's unit-sphere coordinates.
        self._chambers = [
            (
                cen.astype(np.float32)[:, None],
                (1.0 / semi).astype(np.float32)[:, None],
                (1.0 + wall / semi.min()) ** 2,
            )
            for cen, semi in chambers
        ]
        eye = np.eye(3)
        body_center = s * np.array([0.008, 0.0, 0.0])
        myo_semi = np.array([0.047 * s, 0.030 * s, heart_half_thickness])
        self._myocardium = _Ellipsoid(body_center, eye, myo_semi)
        self._pericardium = _Ellipsoid(body_center, eye, myo_semi + 0.0025)
        self._plate_half = 0.0012 * s
        self.center = self.crux + axes.T @ body_center
        self.radius = self._pericardium.radius

    def paint(self, pt: np.ndarray, labels: np.ndarray, specular: _Specular | None) -> None:
        """Overwrite ``labels`` (N,) with the heart's tissues where the (3, N) points lie in the heart, and
        ``specular.gain`` (when given) with the walls' angle-dependent gain."""
        near = _near(pt, self.center, self.radius)
        if near.size == 0:
            return
        local = self._axes @ pt[:, near] - self._axes_crux
        sub = labels[near]
        sub[self._pericardium.inside(local)] = Tissue.FIBROUS
        myo = self._myocardium.inside(local)
        sub[myo] = Tissue.MYOCARDIUM
        h = self._plate_half
        sub[myo & ((np.abs(local[1]) < h) | (np.abs(local[0]) < h))] = Tissue.FIBROUS
        blood = np.zeros(near.size, dtype=bool)
        wall_gain = np.zeros(near.size, dtype=np.float32) if specular is not None else None
        if specular is not None:
            e = (self._axes64 @ specular.plane_normal).astype(np.float32)[:, None]
        for center, inv_semi, wall_outer in self._chambers:
            q = (local - center) * inv_semi
            rho2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
            blood |= rho2 < 1.0
            wall = myo & (rho2 >= 1.0) & (rho2 < wall_outer)
            sub[wall] = Tissue.ENDOCARDIUM
            if wall_gain is not None and wall.any():
                g = q[:, wall] * inv_semi  # surface normal direction, heart frame
                cos2 = (g * e).sum(axis=0) ** 2 / (g * g).sum(axis=0)
                w = np.flatnonzero(wall)
                wall_gain[w] = np.maximum(wall_gain[w], (1.0 - cos2) ** self._exponent)
        sub[blood & myo] = Tissue.BLOOD
        labels[near] = sub
        if specular is not None and wall_gain is not None:
            walls = sub == Tissue.ENDOCARDIUM
            specular.gain[near[walls]] = specular.floor + (1.0 - specular.floor) * wall_gain[walls]


class Anatomy(abc.ABC):
    """Base of every scene: parameters, per-label acoustics, skin depth and tissue labels.

    Args:
        params: scene parameters overriding the scene's ``DEFAULTS`` (unknown names are refused).
            ``echogenicity_db`` may map tissue names (lower case, e.g. ``"liver"``) to dB values.
    """

    name: ClassVar[str]
    DEFAULTS: ClassVar[dict[str, Any]]
    ACOUSTICS: ClassVar[dict[Tissue, TissueAcoustics]] = DEFAULT_ACOUSTICS
    #: parameters that may be +inf (radii of curvature of a surface that is flat along one axis)
    MAY_BE_INFINITE: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, params: dict[str, Any] | None = None) -> None:
        params = dict(params or {})
        allowed = set(self.DEFAULTS) | {"echogenicity_db"}
        unknown = sorted(set(params) - allowed)
        if unknown:
            raise AnatomyError(
                f"unknown {self.name} parameter(s) {unknown}; valid parameters: {sorted(allowed)}"
            )
        echo_override = params.pop("echogenicity_db", {})
        self.params: dict[str, Any] = {**self.DEFAULTS, **params}
        for key, default in self.DEFAULTS.items():
            value = self.params[key]
            if isinstance(default, list):
                try:
                    arr = np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError):
                    arr = np.full(0, np.nan)
                if arr.shape != (len(default),) or not np.isfinite(arr).all():
                    raise AnatomyError(
                        f"{self.name}.{key} must be {len(default)} finite numbers, got {value!r}"
                    )
                self.params[key] = [float(v) for v in arr]
            else:
                if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
                    raise AnatomyError(f"{self.name}.{key} must be a number, got {value!r}")
                if math.isinf(value) and not (key in self.MAY_BE_INFINITE and value > 0):
                    wanted = "finite or +inf" if key in self.MAY_BE_INFINITE else "finite"
                    raise AnatomyError(f"{self.name}.{key} must be {wanted}, got {value!r}")
                self.params[key] = float(value)
        acoustics = dict(self.ACOUSTICS)
        names = {t.name.lower(): t for t in Tissue}
        if not isinstance(echo_override, dict):
            raise AnatomyError(
                f"{self.name}.echogenicity_db must map tissue names to dB, got {echo_override!r}"
            )
        for tissue_name, db in echo_override.items():
            if tissue_name not in names:
                raise AnatomyError(
                    f"unknown tissue {tissue_name!r} in echogenicity_db; choose from {sorted(names)}"
                )
            if isinstance(db, bool) or not isinstance(db, int | float) or not math.isfinite(db):
                raise AnatomyError(f"echogenicity_db.{tissue_name} must be a finite number of dB, got {db!r}")
            t = names[tissue_name]
            acoustics[t] = TissueAcoustics(float(db), acoustics[t].attenuation_db_cm_mhz)
        n = len(Tissue)
        self.echogenicity_db = np.array([acoustics[Tissue(i)].echogenicity_db for i in range(n)])
        #: (n_labels,) backscatter amplitude per label, linear, liver = 1.
        self.echogenicity = 10.0 ** (self.echogenicity_db / 20.0)
        #: (n_labels,) one-way attenuation per label, dB/cm/MHz.
        self.attenuation_db_cm_mhz = np.array([acoustics[Tissue(i)].attenuation_db_cm_mhz for i in range(n)])
        wx, wy = self.params.get("window_xy_m", [0.0, 0.0])
        #: (3,) the skin window point in {body}, metres.
        self.window_body = np.array([wx, wy, 0.0])
        self._build()

    def _build(self) -> None:  # noqa: B027 - scenes without shapes need no precomputation
        """Precompute the scene's shapes from ``self.params``."""

    def depth_below_skin(self, points_body: np.ndarray) -> np.ndarray:
        """(N,) float32 metres below the skin of each point of ``points_body`` (N, 3) in {body}; < 0 outside."""
        return self._depth(_as_rows(points_body))

    def labels(self, points_body: np.ndarray) -> np.ndarray:
        """Tissue label (values of :class:`Tissue`) at each point.

        Args:
            points_body: (N, 3) float points in {body}, metres (a transposed (3, N) float32 array is read
                without a copy).
        Returns:
            (N,) uint8 labels.
        """
        pt = _as_rows(points_body)
        return self._labels(pt, self._depth(pt), None)

    def echo(self, points_body: np.ndarray, plane_normal_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Labels and echo gains of the points of one imaging plane.

        Args:
            points_body: (N, 3) float points in {body}, metres, on the imaging plane.
            plane_normal_body: (3,) unit normal of the imaging plane in {body} (the probe's y axis).
        Returns:
            labels (N,) uint8 as :meth:`labels`; gain (N,) float32 multiplying each point's echogenicity:
            1 for diffuse tissue, the angle-dependent reflection of specular walls (:data:`Tissue.ENDOCARDIUM`).
        """
        pt = _as_rows(points_body)
        normal = np.asarray(plane_normal_body, dtype=np.float64)
        if normal.shape != (3,) or not np.isfinite(normal).all() or abs(np.linalg.norm(normal) - 1.0) > 1e-6:
            raise AnatomyError(f"plane_normal_body must be a (3,) unit vector, got {normal.tolist()}")
        floor = self.echogenicity[Tissue.MYOCARDIUM] / self.echogenicity[Tissue.ENDOCARDIUM]
        specular = _Specular(normal, pt.shape[1], min(1.0, floor))
        return self._labels(pt, self._depth(pt), specular), specular.gain

    @abc.abstractmethod
    def _depth(self, pt: np.ndarray) -> np.ndarray:
        """(N,) depth below the skin of the (3, N) float32 points."""

    @abc.abstractmethod
    def _labels(self, pt: np.ndarray, depth: np.ndarray, specular: _Specular | None) -> np.ndarray:
        """(N,) uint8 labels of the (3, N) float32 points given their ``depth`` (N,) below the skin; specular
        structures write their gain into ``specular`` when it is given."""

    @staticmethod
    def _layers(depth: np.ndarray, layers: list[tuple[float, Tissue]], deep: Tissue) -> np.ndarray:
        """Label by depth below the skin: OUTSIDE above, then each (thickness, tissue) layer, then ``deep``."""
        edges = np.cumsum([0.0] + [t for t, _ in layers]).astype(np.float32)
        table = np.array([Tissue.OUTSIDE] + [tissue for _, tissue in layers] + [deep], dtype=np.uint8)
        return table.take(np.searchsorted(edges, depth, side="right"))


class PhantomAnatomy(Anatomy):
    """A cardiac phantom: a gel block, a liver window under the skin and a four-chamber heart.

    Parameters (metres, degrees):
        s4c_tilt_deg: tilt about ``x_body`` (towards ``+y_body``) of the four-chamber plane.
        window_xy_m: the skin window point (x, y) in {body}.
        pivot_depth_m: the four-chamber plane contains the line along ``x_body`` this far below the window:
            where the probe tip sits when pressed at the imaging force (about 5 mm for 7.2 N on a
            1500 N/m phantom), so that a probe pivoting about its pressed tip sees the view at exactly
            ``s4c_tilt_deg``. (A tip δ deeper or shallower than this shifts the best tilt by about
            δ · sin(s4c_tilt) / heart_depth_m rad.)
        heart_depth_m: distance from the pivot line to the crux along the four-chamber view axis.
        heart_lateral_m: offset of the crux along ``x_body``.
        heart_rotation_deg: in-plane angle of the heart's long axis from ``x_body`` towards depth.
        chamber_half_thickness_m: out-of-plane semi-axis of the chambers (sets how fast the view degrades).
        heart_half_thickness_m: out-of-plane semi-axis of the myocardium.
        wall_m: thickness of the specular chamber walls; specular_exponent: sharpness of their angular
            fall-off (see the heart's description).
        block_half_size_m: half extent of the gel block along x and y about the window; block_depth_m: its depth.
        skin_m: thickness of the phantom's skin membrane.
        liver_semi_axes_m: semi-axes (x, y, z) of the liver ellipsoid; liver_center_m: its centre relative
            to the window.
    """

    name = "phantom"
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "s4c_tilt_deg": 20.0,
        "window_xy_m": [0.0, 0.0],
        "pivot_depth_m": 0.005,
        "heart_depth_m": 0.115,
        "heart_lateral_m": 0.0,
        "heart_rotation_deg": 20.0,
        "chamber_half_thickness_m": 0.008,
        "heart_half_thickness_m": 0.02,
        "wall_m": 0.002,
        "specular_exponent": 4.0,
        "block_half_size_m": 0.15,
        "block_depth_m": 0.25,
        "skin_m": 0.0015,
        "liver_semi_axes_m": [0.08, 0.06, 0.036],
        "liver_center_m": [0.0, 0.012, -0.046],
    }
    # The phantom's gel is nearly anechoic (water-based), its heart a bright silicone with glossy chamber walls.
    ACOUSTICS: ClassVar[dict[Tissue, TissueAcoustics]] = {
        **DEFAULT_ACOUSTICS,
        Tissue.SOFT: TissueAcoustics(-30.0, 0.2),
        Tissue.MYOCARDIUM: TissueAcoustics(2.0, 0.5),
        Tissue.ENDOCARDIUM: TissueAcoustics(14.0, 0.6),
    }

    def _build(self) -> None:
        p = self.params
        tilt = math.radians(p["s4c_tilt_deg"])
        u = np.array([1.0, 0.0, 0.0])
        w = np.array([0.0, math.sin(tilt), -math.cos(tilt)])  # the four-chamber view axis, into the body
        rot = math.radians(p["heart_rotation_deg"])
        pivot = self.window_body - np.array([0.0, 0.0, p["pivot_depth_m"]])
        self.heart = _FourChamberHeart(
            pivot + p["heart_depth_m"] * w + p["heart_lateral_m"] * u,
            math.cos(rot) * u + math.sin(rot) * w,
            -math.sin(rot) * u + math.cos(rot) * w,
            chamber_half_thickness=p["chamber_half_thickness_m"],
            heart_half_thickness=p["heart_half_thickness_m"],
            wall=p["wall_m"],
            exponent=p["specular_exponent"],
            scale=1.0,
        )
        self.liver = _Ellipsoid(
            self.window_body + np.asarray(p["liver_center_m"]), np.eye(3), np.asarray(p["liver_semi_axes_m"])
        )

    def _depth(self, pt: np.ndarray) -> np.ndarray:
        return -pt[2]

    def _labels(self, pt: np.ndarray, depth: np.ndarray, specular: _Specular | None) -> np.ndarray:
        p = self.params
        labels = self._layers(depth, [(p["skin_m"], Tissue.SKIN)], Tissue.SOFT)
        half = p["block_half_size_m"]
        wx, wy, _ = self.window_body
        outside = (np.abs(pt[0] - wx) > half) | (np.abs(pt[1] - wy) > half) | (depth > p["block_depth_m"])
        labels[outside] = Tissue.OUTSIDE
        labels[(labels == Tissue.SOFT) & self.liver.inside(pt)] = Tissue.LIVER
        self.heart.paint(pt, labels, specular)
        return labels


class AbdomenAnatomy(Anatomy):
    """A supine torso around the xiphoid: skin, fat, muscle, liver, ribs and the heart behind the liver.

    The skin is the dome ``z = -(x - wx)²/(2 surface_radius_x_m) - (y - wy)²/(2 surface_radius_y_m)``;
    layer thicknesses are measured along ``-z_body``. Ribs are bone rods along the costal margins that
    run laterally and caudally from beside the xiphoid; the heart's four-chamber plane is tilted by
    ``s4c_tilt_deg`` about ``x_body`` through the window, as in the phantom.

    Parameters (metres, degrees): s4c_tilt_deg, window_xy_m, surface_radius_x_m, surface_radius_y_m,
    skin_m, fat_m, muscle_m, pivot_depth_m and heart_depth_m (as for the phantom), rib_radius_m,
    rib_depth_m (rib axis below the skin), rib_offsets_x_m (lateral distances from the window at which
    the ribs cross y = wy, mirrored on both sides), rib_angle_deg (angle of the ribs from ``-y_body``
    towards lateral), rib_medial_m / rib_lateral_m (how far each rib runs medially / laterally from that
    crossing).
    """

    name = "abdomen"
    MAY_BE_INFINITE: ClassVar[frozenset[str]] = frozenset({"surface_radius_x_m", "surface_radius_y_m"})
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "s4c_tilt_deg": 40.0,
        "window_xy_m": [0.0, 0.0],
        "surface_radius_x_m": 0.2,
        "surface_radius_y_m": 0.6,
        "skin_m": 0.002,
        "fat_m": 0.014,
        "muscle_m": 0.009,
        "pivot_depth_m": 0.01,
        "heart_depth_m": 0.12,
        "rib_radius_m": 0.006,
        "rib_depth_m": 0.03,
        "rib_offsets_x_m": [0.035, 0.065],
        "rib_angle_deg": 60.0,
        "rib_medial_m": 0.015,
        "rib_lateral_m": 0.08,
    }

    def _build(self) -> None:
        p = self.params
        wx, wy, _ = self.window_body
        tilt = math.radians(p["s4c_tilt_deg"])
        u = np.array([1.0, 0.0, 0.0])
        w = np.array([0.0, math.sin(tilt), -math.cos(tilt)])
        rot = math.radians(25.0)
        self.heart = _FourChamberHeart(
            self.window_body - np.array([0.0, 0.0, p["pivot_depth_m"]]) + p["heart_depth_m"] * w,
            math.cos(rot) * u + math.sin(rot) * w,
            -math.sin(rot) * u + math.cos(rot) * w,
            chamber_half_thickness=0.012,
            heart_half_thickness=0.03,
            wall=0.002,
            exponent=4.0,
            scale=1.1,
        )
        # Liver: mostly on the patient's right (-x), its left lobe crossing the midline under the window.
        self.liver = _Ellipsoid(
            np.array([wx - 0.03, wy + 0.03, -0.085]), np.eye(3), np.array([0.12, 0.09, 0.06])
        )
        ang = math.radians(p["rib_angle_deg"])
        self.ribs: list[_Capsule] = []
        for side in (-1.0, 1.0):
            lateral = np.array([side * math.sin(ang), -math.cos(ang), 0.0])
            for off in p["rib_offsets_x_m"]:
                x0 = wx + side * off
                z0 = float(self._depth_xy(x0, wy)) - p["rib_depth_m"]
                c = np.array([x0, wy, z0])
                self.ribs.append(
                    _Capsule(
                        c - p["rib_medial_m"] * lateral, c + p["rib_lateral_m"] * lateral, p["rib_radius_m"]
                    )
                )

    def _depth_xy(self, x: Any, y: Any) -> Any:
        """Skin height z(x, y) of the dome (metres); works on scalars and arrays."""
        wx, wy, _ = self.window_body
        p = self.params
        return -((x - wx) ** 2) / (2 * p["surface_radius_x_m"]) - (y - wy) ** 2 / (
            2 * p["surface_radius_y_m"]
        )

    def _depth(self, pt: np.ndarray) -> np.ndarray:
        return (self._depth_xy(pt[0], pt[1]) - pt[2]).astype(np.float32)

    def _labels(self, pt: np.ndarray, depth: np.ndarray, specular: _Specular | None) -> np.ndarray:
        p = self.params
        layers = [(p["skin_m"], Tissue.SKIN), (p["fat_m"], Tissue.FAT), (p["muscle_m"], Tissue.MUSCLE)]
        labels = self._layers(depth, layers, Tissue.SOFT)
        labels[(labels == Tissue.SOFT) & self.liver.inside(pt)] = Tissue.LIVER
        self.heart.paint(pt, labels, specular)
        reach = p["rib_depth_m"] + 2 * p["rib_radius_m"]
        near = np.flatnonzero((depth > 0) & (depth < reach))
        if near.size:
            sub = pt[:, near]
            bone = np.zeros(near.size, dtype=bool)
            for rib in self.ribs:
                bone |= rib.inside(sub)
            labels[near[bone]] = Tissue.BONE
        return labels


class FlatAnatomy(Anatomy):
    """Homogeneous soft tissue below the flat surface ``z_body = 0`` (the flat-surface experiment's plate).

    Parameters: window_xy_m (the reference point on the surface).
    """

    name = "flat"
    DEFAULTS: ClassVar[dict[str, Any]] = {"window_xy_m": [0.0, 0.0]}

    def _depth(self, pt: np.ndarray) -> np.ndarray:
        return -pt[2]

    def _labels(self, pt: np.ndarray, depth: np.ndarray, specular: _Specular | None) -> np.ndarray:
        return self._layers(depth, [], Tissue.SOFT)


class ForearmAnatomy(Anatomy):
    """A forearm along ``y_body``: a cylinder of radius ``radius_m`` whose top line passes through the window.

    Parameters (metres): window_xy_m, radius_m, skin_m, fat_m, and the two bones: ``radius_bone_xz_m`` /
    ``ulna_xz_m`` (x offset from the window, depth below the window) of each bone's axis and
    ``radius_bone_r_m`` / ``ulna_r_m`` their radii.
    """

    name = "forearm"
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "window_xy_m": [0.0, 0.0],
        "radius_m": 0.035,
        "skin_m": 0.0015,
        "fat_m": 0.003,
        "radius_bone_xz_m": [0.013, 0.022],
        "radius_bone_r_m": 0.007,
        "ulna_xz_m": [-0.014, 0.026],
        "ulna_r_m": 0.006,
    }

    def _build(self) -> None:
        p = self.params
        wx, wy, _ = self.window_body
        self.bones = []
        for (dx, depth), r in (
            (p["radius_bone_xz_m"], p["radius_bone_r_m"]),
            (p["ulna_xz_m"], p["ulna_r_m"]),
        ):
            self.bones.append(
                _Capsule(np.array([wx + dx, wy - 0.2, -depth]), np.array([wx + dx, wy + 0.2, -depth]), r)
            )

    def _depth(self, pt: np.ndarray) -> np.ndarray:
        r = np.float32(self.params["radius_m"])
        dx = pt[0] - np.float32(self.window_body[0])
        dz = pt[2] + r
        return r - np.sqrt(dx * dx + dz * dz)

    def _labels(self, pt: np.ndarray, depth: np.ndarray, specular: _Specular | None) -> np.ndarray:
        p = self.params
        labels = self._layers(depth, [(p["skin_m"], Tissue.SKIN), (p["fat_m"], Tissue.FAT)], Tissue.MUSCLE)
        inside = np.flatnonzero(depth > p["skin_m"] + p["fat_m"])
        if inside.size:
            sub = pt[:, inside]
            bone = np.zeros(inside.size, dtype=bool)
            for b in self.bones:
                bone |= b.inside(sub)
            labels[inside[bone]] = Tissue.BONE
        return labels


SCENES: dict[str, type[Anatomy]] = {
    cls.name: cls for cls in (PhantomAnatomy, AbdomenAnatomy, FlatAnatomy, ForearmAnatomy)
}


def make_anatomy(name: str, params: dict[str, Any] | None = None) -> Anatomy:
    """The anatomy of scene ``name`` (one of :data:`SCENES`) with ``params`` overriding its defaults."""
    if name not in SCENES:
        raise AnatomyError(f"unknown anatomy {name!r}; choose one of {sorted(SCENES)}")
    return SCENES[name](params)
