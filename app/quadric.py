"""The fitted surface for display: the quadric patch as a triangle mesh in {b}.

The surface model (eq. 3) is a height field in the fit frame {l}:
``z_l = a0 + a1 x_l + a2 y_l + a3 x_l² + a4 x_l y_l + a5 y_l²``, with ``T_b_l`` mapping {l} to {b}.
"""

from __future__ import annotations

import numpy as np


def height_in_fit_frame(coeffs: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """z_l of eq. 3 at (x, y) in {l} (metres); ``coeffs`` (6,) = [a0..a5]."""
    a0, a1, a2, a3, a4, a5 = (float(c) for c in coeffs)
    return a0 + a1 * x + a2 * y + a3 * x * x + a4 * x * y + a5 * y * y


def to_fit_frame(points_b: np.ndarray, T_b_l: np.ndarray) -> np.ndarray:
    """(N, 3) points in {b} → the same points in {l}."""
    R, t = T_b_l[:3, :3], T_b_l[:3, 3]
    return (points_b - t) @ R


def patch_mesh(
    T_b_l: np.ndarray,
    coeffs: np.ndarray,
    center_b: np.ndarray,
    radius_m: float,
    *,
    rings: int = 8,
    sectors: int = 24,
) -> tuple[np.ndarray, np.ndarray]:
    """A disc-shaped patch of the fitted surface around ``center_b`` (projected onto {l}'s x–y).

    Returns vertices (1 + rings·sectors, 3) float32 in {b} and faces (M, 3) uint32, counter-clockwise
    seen from the surface's +z_l side.
    """
    if radius_m <= 0:
        raise ValueError(f"patch radius {radius_m} m must be positive")
    c = to_fit_frame(np.asarray(center_b, dtype=np.float64)[None], T_b_l)[0]
    r = np.linspace(radius_m / rings, radius_m, rings)
    a = np.linspace(0.0, 2.0 * np.pi, sectors, endpoint=False)
    x = np.concatenate([[c[0]], (c[0] + r[:, None] * np.cos(a)[None]).ravel()])
    y = np.concatenate([[c[1]], (c[1] + r[:, None] * np.sin(a)[None]).ravel()])
    p_l = np.stack([x, y, height_in_fit_frame(coeffs, x, y)], axis=1)
    p_b = p_l @ T_b_l[:3, :3].T + T_b_l[:3, 3]
    faces: list[tuple[int, int, int]] = []
    for s in range(sectors):  # the centre fan
        faces.append((0, 1 + s, 1 + (s + 1) % sectors))
    for k in range(rings - 1):  # quads between ring k and k + 1
        inner, outer = 1 + k * sectors, 1 + (k + 1) * sectors
        for s in range(sectors):
            s1 = (s + 1) % sectors
            faces.append((inner + s, outer + s, outer + s1))
            faces.append((inner + s, outer + s1, inner + s1))
    return p_b.astype(np.float32), np.asarray(faces, dtype=np.uint32)
