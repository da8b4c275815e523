"""Probe–skin contact: a spring-damper tissue under sample points of the probe face, with friction.

The probe face is a curvilinear array: an arc of radius ``face_radius_m`` along probe x (footprint
``footprint_x_m``), straight along probe y (``footprint_y_m``), its centre at the tip (the origin of
{p}); the face bulges towards +z_p, so its edges sit behind the tip. Each of M sample points carries
1/M of the tissue's stiffness and damping, so a face pressed flat into a plane feels
``k·δ + k2·δ² + c·dδ/dt``. Indentation δ_i is how far sample i lies below the undeformed skin along
the surface normal. Friction opposes the face's sliding over the skin: Coulomb ``μ·F_n`` regularised
as ``μ·F_n·v_t / sqrt(|v_t|² + v_s²)`` plus a viscous part (the relative velocity comes from
consecutive positions in the patient frame, so respiration drags the skin under a still probe).

The skin is static in the patient frame {pt} (respiration moves {pt} rigidly with the body), so the
contact works there. Output: the wrench the probe exerts on the body, in {p} about the tip (pressing
gives fz > 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.twin.scenario import Tissue
from drivers.twin.surface import SkinShape


def face_points(
    footprint_x_m: float, footprint_y_m: float, face_radius_m: float, samples: tuple[int, int]
) -> np.ndarray:
    """(M, 3) sample points of the probe face in {p}, M = samples[0] · samples[1]."""
    nx, ny = samples
    half = min(0.5 * footprint_x_m, 0.95 * face_radius_m)
    xs = np.linspace(-half, half, nx) if nx > 1 else np.zeros(1)
    ys = np.linspace(-0.5 * footprint_y_m, 0.5 * footprint_y_m, ny) if ny > 1 else np.zeros(1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = -(face_radius_m - np.sqrt(face_radius_m**2 - X**2))
    return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


@dataclass(frozen=True)
class ContactState:
    """The contact at one instant.

    wrench_p: (6,) [f; τ] the probe exerts on the body, N and N·m, in {p} about the tip.
    normal_force_n: sum of the normal (indentation) forces, N; in_contact: any face point touches;
    max_indentation_m: the deepest face point.
    """

    wrench_p: np.ndarray
    normal_force_n: float
    in_contact: bool
    max_indentation_m: float


NO_CONTACT = ContactState(np.zeros(6), 0.0, False, 0.0)


class ContactModel:
    """Evaluates the contact wrench from the probe pose in {pt}; keeps the previous face positions."""

    def __init__(self, tissue: Tissue, points_p: np.ndarray) -> None:
        self.cfg = tissue
        self.points_p = np.asarray(points_p, dtype=float)
        m = len(self.points_p)
        self.weight = w = 1.0 / m
        self._points_h = np.column_stack([self.points_p, np.ones(m)])  # (M, 4) homogeneous, in {p}
        # (6, 3M): stacked per-point forces in {p} -> [Σ f; Σ r × f] about the tip
        W = np.zeros((6, 3 * m))
        for i, (x, y, z) in enumerate(self.points_p):
            W[:3, 3 * i : 3 * i + 3] = np.eye(3)
            W[3:, 3 * i : 3 * i + 3] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
        self._W = W

        # the tissue law per sample point (each carries 1/M of it), as (M,) rows for cheap products
        def row(value: float) -> np.ndarray:
            return np.full(m, value)

        self._k = row(tissue.stiffness_n_per_m * w)
        self._k2 = row(tissue.stiffening_n_per_m2 * w)
        self._c = row(tissue.damping_n_s_per_m * w)
        self._cv = row(tissue.friction_viscous_n_s_per_m * w)
        self._mu = row(tissue.friction_coefficient)
        self._vs2 = row(tissue.friction_slip_speed_m_s**2)
        self._zero = np.zeros(m)
        self._prev: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous positions (after the probe was placed): the next velocity is zero."""
        self._prev = None

    def evaluate(self, skin: SkinShape, T_pt_p: np.ndarray, dt_s: float | None) -> ContactState:
        """Contact for probe pose ``T_pt_p`` (4, 4) in the patient frame of ``skin``.

        dt_s: time since the previous call (None: do not differentiate and do not remember).
        """
        X = np.dot(self._points_h, T_pt_p.T)  # (M, 4) homogeneous face points in {pt}
        prev = self._prev
        if dt_s is not None:
            self._prev = X
        d, N = skin.distance(X)  # N: (M, 4) rows [n, 0]
        d_min = float(np.minimum.reduce(d))
        if not d_min < 0.0:
            return NO_CONTACT
        touching = d < 0.0
        # normal force per point (the tissue law at indentation -d, weighted), zero where not touching
        fn = d * self._k2
        fn -= self._k
        fn *= d
        if dt_s is not None and prev is not None and dt_s > 0.0:
            V = X - prev  # (M, 4) rows [v·dt, 0]
            V *= 1.0 / dt_s
            vn = np.dot(V * N, _ONES4)
            Vt = V - vn[:, None] * N
            fn -= self._c * vn
            np.maximum(fn, self._zero, out=fn)
            fn *= touching
            # force the probe exerts on the body at each point, in {pt}: pushes in, drags along its motion
            slip = np.dot(Vt * Vt, _ONES4)
            slip += self._vs2
            np.sqrt(slip, out=slip)
            drag = fn * self._mu
            drag /= slip
            drag += self._cv * touching
            F = drag[:, None] * Vt
            F -= fn[:, None] * N
        else:
            np.maximum(fn, self._zero, out=fn)
            fn *= touching
            F = (-fn)[:, None] * N
        # rows [f, 0] · T[:, :3] = f · R: the forces in {p}
        wrench = np.dot(self._W, np.dot(F, T_pt_p[:, :3]).ravel())
        return ContactState(wrench, float(np.add.reduce(fn)), True, -d_min)


_ONES4 = np.ones(4)


def truth_angles(R_b_p: np.ndarray, normal_b: np.ndarray) -> tuple[float, float]:
    """(tilt, in-plane) rad of the probe ``R_b_p`` (3, 3) relative to the outward normal ``normal_b`` (3,).

    In the normal frame (u, y0, m): m = −n (into the body), u = probe x projected off m, y0 = m × u,
    with the probe axis a = probe z: tilt = atan2(−a·y0, a·m) (about u, i.e. about probe x) and
    in-plane = atan2(a·u, hypot(a·y0, a·m)). A probe ``R0 · Rx(tilt) · Ry(in-plane)`` built on the
    normal-aligned R0 = [u, y0, m] gives back exactly these two angles (the backend's convention).
    """
    m = -np.asarray(normal_b, dtype=float)
    m = m / np.linalg.norm(m)
    x = R_b_p[:, 0]
    u = x - (x @ m) * m
    u = u / np.linalg.norm(u)
    y0 = np.cross(m, u)
    a = R_b_p[:, 2]
    ay, az, ax = float(a @ y0), float(a @ m), float(a @ u)
    return math.atan2(-ay, az), math.atan2(ax, math.hypot(ay, az))
