"""The indentation-aware refit: the skin's normal without the dimple the probe presses in.

The cameras see the skin as the probe deforms it. Under the face the skin follows the face; around it
the skin sinks by a rigid punch's surface deflection, ``w = δ·(2/π)·asin(a / (a + s))`` at a distance
``s`` outside a punch of half-width ``a`` pressed ``δ`` deep (Johnson, Contact Mechanics, 1985, §3.8),
deeper on the side a tilted probe presses harder. That deflection decays as 1/s: at 3 cm it is still
about a fifth of the indentation, so a quadric fitted to the seen points tilts toward the deep side
(1–4° at the working forces on the twin's plate and abdomen). The clinician's angle refers to the
undeformed skin, so this refit

1. leaves out the indentation zone: every point whose position, projected along the first fit's
   normal onto the probe's face plane (z_p = 0), lies within ``margin_m`` of the face's footprint
   rectangle (``footprint_x_m`` × ``footprint_y_m`` of the calibration file's probe section);
2. fits, beside the quadric of the undeformed skin (eq. 3 in the local frame of the first fit's
   normal) and the per-camera offsets, the deflection outside the face: on each long side of the
   footprint (±y_p) ``φ(s)·(d0 + d1 ξ + d2 ξ²)`` with ξ the position along the side (−1…1), and at the
   two ends (±x_p) ``φ(s)·d``, with ``φ(s) = (2/π)·asin(a / (a + s))``, ``a`` the face's half-width
   (``footprint_y_m / 2``) and s the distance of the projected point from the footprint. A side with
   fewer than ``min_side_points`` patch points gets no deflection unknowns, and so does a side whose
   fitted mean sink comes out negative (no pressing probe lifts the skin: the terms were taking up the
   skin's own shape), the most negative first, solving again each time;
3. weights every patch point alike (the far points carry the least deflection) over a patch of
   ``patch_radius_m``, shrunk on a strongly curved surface to the radius where the quadric's own
   quartic misfit ``κ³R⁴/8`` (κ the first fit's largest principal curvature) reaches
   ``max_quartic_misfit_m`` (never below the first fit's radius), and reweights the residuals by
   Tukey's biweight (the first fit's constant) as the first fit does;
4. solves twice, the second time in the frame of the first solve's normal; the normal is the
   quadric's at the tip (eq. 5), the deflection terms are not part of the skin.

The refit keeps the first fit's decision on per-camera offsets (none on a strongly curved surface). It
refuses (:class:`~backend.perception.errors.TooFewPoints`,
:class:`~backend.perception.errors.DegenerateGeometry`) rather than guess: too few points outside the
zone, an ill-conditioned solve, too small an inlier fraction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from backend.perception import kernels
from backend.perception.errors import DegenerateGeometry, InvalidInput, TooFewPoints
from backend.perception.fitting import OWN_OFFSET_FRACTION, FitOptions, SurfaceFit

UNCONSTRAINED = "the indentation refit has an unknown that no patch point constrains"
SINGULAR = "the indentation refit's normal equations are singular"


@dataclass(frozen=True)
class IndentationConfig:
    """Options of the indentation-aware refit (module docstring).

    enabled: refit "quadric" and "plane" fits without the indentation (False: the first fit's normal).
    touch_gap_m: the refit runs only when the probe tip lies no more than this above the first fit's
        surface (m): a probe in the air presses no dimple, and the first fit's normal stands.
    margin_m: points within this of the face's footprint (after projection onto the face plane) are
        left out (m).
    patch_radius_m: the refit's patch radius in the tangent plane on a flat enough surface (m).
    max_quartic_misfit_m: the quadric's quartic misfit allowed at the patch edge; sets the patch
        radius on a curved surface (m).
    max_points: point budget of the refit (thinned by a fixed index stride).
    min_side_points: fewest patch points beside a side of the footprint for its deflection unknowns.
    max_condition: largest accepted condition number of the scaled normal equations.
    """

    enabled: bool = True
    touch_gap_m: float = 0.002
    margin_m: float = 0.003
    patch_radius_m: float = 0.05
    max_quartic_misfit_m: float = 1e-4
    max_points: int = 2048
    min_side_points: int = 20
    max_condition: float = 1e9

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise InvalidInput(f"indentation enabled must be true or false, got {self.enabled!r}")
        for name in ("touch_gap_m", "margin_m", "patch_radius_m", "max_quartic_misfit_m", "max_condition"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InvalidInput(f"indentation {name} must be a finite number > 0, got {v!r}")
        for name, lo in (("max_points", 64), ("min_side_points", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InvalidInput(f"indentation {name} must be an integer >= {lo}, got {v!r}")


@dataclass(frozen=True)
class Footprint:
    """The probe face's footprint in {p}: half-length along x_p, half-width along y_p (m)."""

    half_x_m: float
    half_y_m: float

    @classmethod
    def from_probe(cls, probe: dict, source: str) -> Footprint:
        """From a calibration file's probe section (``footprint_x_m``, ``footprint_y_m``)."""
        missing = [k for k in ("footprint_x_m", "footprint_y_m") if k not in probe]
        if missing:
            raise InvalidInput(
                f"calibration {source!r}: the indentation refit needs the probe section's {missing} "
                "(or perception.indentation.enabled = false)"
            )
        fx, fy = float(probe["footprint_x_m"]), float(probe["footprint_y_m"])
        if not (0.001 <= fy <= fx <= 0.2):
            raise InvalidInput(
                f"calibration {source!r}: probe footprint {fx} × {fy} m must satisfy "
                "0.001 <= footprint_y_m <= footprint_x_m <= 0.2"
            )
        return cls(0.5 * fx, 0.5 * fy)


def _frame(n: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
    """(3, 3) columns x, y, z: z = n, x = x_ref made perpendicular to n."""
    x = x_ref - (x_ref @ n) * n
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(n, x), n])


def refit_radius(first: SurfaceFit, opts: FitOptions, cfg: IndentationConfig) -> float:
    """The refit's patch radius (m): ``patch_radius_m``, or on a surface curved enough that the
    quadric's quartic misfit ``κ³R⁴/8`` would pass ``max_quartic_misfit_m`` that radius, but never
    less than the first fit's ``opts.patch_radius_m``."""
    a = first.coeffs
    kappa = float(np.abs(np.linalg.eigvalsh([[2 * a[3], a[4]], [a[4], 2 * a[5]]])).max())
    limit = (8.0 * cfg.max_quartic_misfit_m / kappa**3) ** 0.25 if kappa > 0 else math.inf
    return max(opts.patch_radius_m, min(cfg.patch_radius_m, limit))


def _deflection_columns(
    Q: np.ndarray, foot: Footprint, margin_m: float, min_side: int
) -> tuple[np.ndarray, dict[str, list[np.ndarray]]]:
    """For points Q (n, 3) in {p} projected onto the face plane: (outside (n,) bool, side → its
    deflection columns (n,) each: φ, φ·ξ, φ·ξ² beside a long side, φ at the ends; module docstring)."""
    ex = np.abs(Q[:, 0]) - foot.half_x_m
    ey = np.abs(Q[:, 1]) - foot.half_y_m
    s = np.hypot(np.maximum(ex, 0.0), np.maximum(ey, 0.0))
    outside = s > margin_m
    a = foot.half_y_m
    phi = (2.0 / math.pi) * np.arcsin(a / (a + s))
    beside_y = ey >= ex
    xi = np.clip(Q[:, 0] / foot.half_x_m, -1.0, 1.0)
    sides = {"+y": beside_y & (Q[:, 1] > 0), "-y": beside_y & (Q[:, 1] <= 0), "ends": ~beside_y}
    out: dict[str, list[np.ndarray]] = {}
    for side, member in sides.items():
        if int(np.count_nonzero(member & outside)) < min_side:
            continue
        base = np.where(member, phi, 0.0)
        out[side] = [base] if side == "ends" else [base, base * xi, base * xi * xi]
    return outside, out


def _sinks(coef: np.ndarray, sides: dict[str, list[np.ndarray]], first: int) -> dict[str, float]:
    """Side → its mean fitted sink along the footprint's edge (m, positive into the body: z_l points out
    of it; φ = 1 at the edge, and ξ² averages 1/3 along a long side), from the solution ``coef`` whose
    deflection unknowns start at index ``first``, in the order of ``sides``."""
    out, k = {}, first
    for side, cols in sides.items():
        c = coef[k : k + len(cols)]
        out[side] = -float(c[0] + (c[2] / 3.0 if len(c) == 3 else 0.0))
        k += len(cols)
    return out


def _solve(A: np.ndarray, b: np.ndarray, w: np.ndarray, max_condition: float) -> tuple[np.ndarray, float]:
    """(x, condition number): weighted least squares of A (n, k) x = b (n,) with weights w (n,), on
    columns scaled to unit norm; DegenerateGeometry when the normal equations are singular or
    ill-conditioned (condition number above ``max_condition``)."""
    Aw = A * w[:, None]
    M = Aw.T @ A
    d = np.sqrt(np.diag(M))
    if not (d > 0).all():
        raise DegenerateGeometry(UNCONSTRAINED)
    Ms = M / np.outer(d, d)
    cond = float(np.linalg.cond(Ms))
    if not cond <= max_condition:
        raise DegenerateGeometry(
            f"the indentation refit's normal equations have condition number {cond:.3g} > "
            f"max_condition = {max_condition:g}: the points outside the indentation zone do not determine "
            "the skin and its deflection apart"
        )
    try:
        return np.linalg.solve(Ms, (Aw.T @ b) / d) / d, cond
    except np.linalg.LinAlgError:
        raise DegenerateGeometry(SINGULAR) from None


def refit(
    points_b: np.ndarray,
    groups: np.ndarray | None,
    T_b_p: np.ndarray,
    first: SurfaceFit,
    opts: FitOptions,
    cfg: IndentationConfig,
    foot: Footprint,
) -> SurfaceFit:
    """The indentation-aware refit of ``first`` (module docstring).

    Args:
        points_b: (N, 3) fused points in {b} around the tip (every point the refit's patch can use).
        groups: (N,) camera labels (0 left, 1 right), or None for one sheet.
        T_b_p: (4, 4) probe tip pose in {b} (the face plane is its z = 0).
        first: the first fit (its normal starts the refit, its offsets decide the refit's).
        opts: the first fit's options (slab, Tukey's constant, min_points, min_inlier_fraction).
        cfg: the refit's options. foot: the probe face's footprint.

    Returns:
        ``first`` with the refit's normal, coefficients, local frame, rmse, counts and condition, the
        surface point under the tip on the undeformed skin, and ``deflection_m`` (side → the fitted
        mean sink along the face's edge, m, positive into the body; the sides that kept deflection
        unknowns).
    """
    if first.model not in ("quadric", "plane"):
        raise InvalidInput(f'the indentation refit takes a "quadric" or "plane" fit, got {first.model!r}')
    P = np.asarray(points_b, dtype=np.float64)
    step = max(1, -(-len(P) // cfg.max_points))
    P = P[::step]
    g = None if groups is None or not first.group_offsets_m else np.asarray(groups)[::step]
    radius = refit_radius(first, opts, cfg)
    fit = first
    for _ in range(2):
        fit = _refit_once(
            P, g, T_b_p, np.asarray(fit.normal, dtype=np.float64), radius, first, opts, cfg, foot
        )
    return fit


def _robust_solve(
    A: np.ndarray, z: np.ndarray, opts: FitOptions, cfg: IndentationConfig
) -> tuple[np.ndarray, np.ndarray, float]:
    """(solution, final Tukey weights, condition number) of the reweighted solves of A x = z, as the first
    fit: ``max_iter + 2`` reweightings from uniform weights, then the final solve (the only one whose
    condition is checked: the reweightings only move the weights)."""
    w = np.ones(len(z))
    status = kernels.reweight(
        np.ascontiguousarray(A), np.ascontiguousarray(z), opts.max_iter + 2, opts.tukey_c, opts.min_scale_m, w
    )
    if status == kernels.REWEIGHT_UNCONSTRAINED:
        raise DegenerateGeometry(UNCONSTRAINED)
    if status == kernels.REWEIGHT_SINGULAR:
        raise DegenerateGeometry(SINGULAR)
    m, n_in = len(z), int(np.count_nonzero(w > 0))
    if n_in < max(opts.min_points, opts.min_inlier_fraction * m):
        raise DegenerateGeometry(
            f"only {n_in} of {m} points of the indentation refit are inliers (need {opts.min_points} and "
            f"{100 * opts.min_inlier_fraction:.0f} %): not one smooth skin around the indentation"
        )
    coef, cond = _solve(A, z, w, cfg.max_condition)
    return coef, w, cond


def _skin_columns(L: np.ndarray, use: np.ndarray, g: np.ndarray | None, radius: float, quadric: bool, opts):
    """The undeformed skin's columns (eq. 3 on coordinates scaled by ``radius``; a plane for "plane")
    and the right camera's offset column when both cameras have enough patch points for one."""
    m = int(np.count_nonzero(use))
    x, y = L[use, 0] / radius, L[use, 1] / radius
    skin = [np.ones(m), x, y, x * x, x * y, y * y] if quadric else [np.ones(m), x, y]
    if g is not None:
        right = g[use] == 1
        need = max(opts.min_points // 2, math.ceil(OWN_OFFSET_FRACTION * m))
        if min(int(np.count_nonzero(right)), m - int(np.count_nonzero(right))) >= need:
            return skin, [right.astype(np.float64)]
    return skin, []


def _refit_once(
    P: np.ndarray,
    g: np.ndarray | None,
    T_b_p: np.ndarray,
    n: np.ndarray,
    radius: float,
    first: SurfaceFit,
    opts: FitOptions,
    cfg: IndentationConfig,
    foot: Footprint,
) -> SurfaceFit:
    """One solve of :func:`refit` in the local frame whose z is ``n``. A side whose mean fitted sink
    comes out negative (the skin would rise beside a pressing probe: the deflection terms are taking up
    the skin's own shape) loses its deflection unknowns, the most negative first, and the solve is
    repeated."""
    tip, R_b_p = T_b_p[:3, 3], T_b_p[:3, :3]
    R_b_l = _frame(n, R_b_p[:, 0])
    D = P - tip
    L = D @ R_b_l
    in_patch = (L[:, 0] ** 2 + L[:, 1] ** 2 <= radius * radius) & (np.abs(L[:, 2]) <= opts.slab_m)
    n_p = R_b_p.T @ n
    Pp = D @ R_b_p
    outside, sides = _deflection_columns(
        Pp - (Pp[:, 2] / n_p[2])[:, None] * n_p[None, :], foot, cfg.margin_m, cfg.min_side_points
    )
    use = in_patch & outside
    m = int(np.count_nonzero(use))
    if m < opts.min_points:
        raise TooFewPoints(
            f"only {m} points lie in the indentation refit's patch (radius {radius * 100:.1f} cm) outside "
            f"{cfg.margin_m * 1000:.0f} mm of the probe face; need min_points = {opts.min_points}"
        )
    skin, offsets = _skin_columns(L, use, g, radius, first.model == "quadric", opts)
    z, k = L[use, 2], len(skin) + len(offsets)
    while True:
        A = np.column_stack([*skin, *offsets, *(c[use] for cols in sides.values() for c in cols)])
        coef, w, cond = _robust_solve(A, z, opts, cfg)
        sinks = _sinks(coef, sides, k)
        rising = min(sinks, key=lambda side: sinks[side], default=None)
        if rising is None or sinks[rising] >= 0.0:
            break
        del sides[rising]
    return _result(first, coef, len(skin), z - A @ coef, w, cond, R_b_l, tip, radius, sinks)


def _result(
    first: SurfaceFit,
    coef: np.ndarray,
    n_skin: int,
    r: np.ndarray,
    w: np.ndarray,
    cond: float,
    R_b_l: np.ndarray,
    tip: np.ndarray,
    radius: float,
    sinks: dict[str, float],
) -> SurfaceFit:
    """``first`` with the refit's skin (its first ``n_skin`` unknowns, on coordinates scaled by
    ``radius``, in the local frame R_b_l at the tip), residuals r and weights w."""
    a = np.zeros(6)
    scale = np.array([1.0, radius, radius, radius**2, radius**2, radius**2])
    a[:n_skin] = coef[:n_skin] / scale[:n_skin]
    normal_l = np.array([-a[1], -a[2], 1.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_b_l, tip
    return dataclasses.replace(
        first,
        normal=R_b_l @ (normal_l / np.linalg.norm(normal_l)),
        coeffs=a,
        T_b_l=T,
        rmse_m=float(np.sqrt(np.sum(w * r * r) / np.sum(w))),
        n_inliers=int(np.count_nonzero(w > 0)),
        n_points=len(r),
        condition=cond,
        tip_on_surface_b=tip + a[0] * R_b_l[:, 2],
        patch_radius_m=radius,
        deflection_m=sinks,
    )
