"""Local surface fit at the probe tip and its outward normal (paper eqs. 3–5, made frame-invariant and robust).

The paper fits ``z = f(x, y)`` (eq. 3) to the fused cloud in the robot base frame by least squares
(eq. 4) and takes the normal from the gradient at the tip (eq. 5). Here the same quadric is fitted in a
*local* frame ``{l}`` whose z axis is the patch's own normal, so the result does not depend on how the
body is oriented in ``{b}`` (rotating the cloud, the tip and ``view_dir`` rotates the normal the same
way), with four further changes:

1. Patch: the points whose distance from the tip *in the tangent plane* is at most ``patch_radius_m``
   and whose height over the tangent plane is at most ``slab_m``; each is weighted by the smooth kernel
   ``(1 − (t/R)²)²`` of its tangential distance ``t`` so the fit is local to the tip.
2. Robust: iteratively reweighted least squares with Tukey's biweight on the residual heights, scale
   from their median absolute deviation, started from the weights of the heights about their median
   (a plane cannot bend toward a one-sided outlier cluster the way a first least-squares quadric can),
   so flying pixels, hole edges and stray housing points get zero weight instead of bending the surface.
3. Honest: the result carries rmse, inlier count and the conditioning of the solve, and the fit refuses
   (raises a :class:`~backend.perception.errors.PerceptionError`) rather than guess: too few points,
   collinear or clustered points, an ill-conditioned solve, a surface seen edge-on, too large an rmse or
   too small an inlier fraction, and a strongly curved surface seen from one side only, whose normal at
   the tip would be an extrapolation (``max_tip_outside``, ``max_extrapolated_turn_rad``).
4. Per-source offsets (optional ``groups``, e.g. the camera each point came from): one shared surface
   plus one constant height offset per group. Two cameras whose calibrations disagree by a fraction of
   a millimetre see two parallel sheets; each camera sees mostly its own side of the patch, so a single
   surface through both would tilt by about offset / baseline (0.5 mm over 3 cm ≈ 1°). With an offset
   per group the sheets' separation no longer has to be explained by a slope.

Algorithm for ``"quadric"`` and ``"plane"``:

- thin the input by a fixed index stride to at most ``max_points`` points (the cost is then bounded
  whatever N; pass a cloud already cropped around the tip to spend the budget inside the patch);
- first frame: principal axes of the points within ``sqrt(patch_radius_m² + slab_m²)`` of the tip; z
  is the least-variance axis, turned to the ``view_dir`` side (out of the body);
- select and weight the patch in that frame, then solve the 6×6 (quadric) or 3×3 (plane) weighted
  normal equations on coordinates scaled by ``patch_radius_m`` (with ``groups``: one more unknown, an
  indicator column, per group that has its own offset): ``1 + max_iter`` solves, each reweighted from
  the previous residuals;
- when the fitted normal is more than ``refine_angle_rad`` from that frame's z, select the patch again
  in the frame whose z is the fitted normal (so the tangent radius is measured in the tangent plane)
  and solve twice more, starting from the robust weights already found;
- normal at the tip from eq. 5 in ``{l}``: ``(−a1, −a2, 1)`` normalised, rotated to ``{b}``.

Groups: the group with the most patch points is the reference; every other group gets its own
offset when it has at least ``max(min_points / 2, 5 % of the patch points)`` patch points (enough that
its offset is measured, not guessed); a smaller group is fitted as part of the reference group, so a
handful of stray points of one camera can never make the solve singular. The reported surface
(``coeffs``, ``tip_on_surface_b``) is the inlier-weighted mean sheet: its height is the final-weight
average of the groups' sheets, so with a symmetric calibration error it lies between the cameras.
Offsets are told from shape only where the model describes the patch: a quadric whose curvature
implies a misfit above ``max_offset_misfit_m`` after the first pass is fitted again as one sheet
(a limb a few centimetres across, where each camera sees its own flank). The "plane" model has no
curvature to check; its offsets assume the patch is flat.

``"nearest"`` is the paper's naive baseline: the plane through the ``k_nearest`` input points nearest
the tip (their least-variance principal axis), turned to the ``view_dir`` side.

The numeric core of ``"quadric"`` and ``"plane"`` (everything after the argument checks) is one call of
a compiled kernel, :func:`backend.perception.kernels.fit_height_field`; this module checks the input,
raises its refusals and builds the :class:`SurfaceFit`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from backend.perception import kernels
from backend.perception.errors import (
    DegenerateGeometry,
    InvalidInput,
    NonFiniteInput,
    PerceptionError,
    TooFewPoints,
)

MODELS: tuple[str, ...] = ("quadric", "plane", "nearest")

MAX_GROUP = 255  # largest accepted group label (groups are small source indices, e.g. cameras)
OWN_OFFSET_FRACTION = 0.05  # a group needs this fraction of the patch points (and min_points / 2) ...
# ... for an offset of its own


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit_surface` (all lengths in metres, angles in radians).

    patch_radius_m: radius of the patch around the tip, measured in the tangent plane (R).
    slab_m: points farther than this from the tip along the patch normal are not part of the patch
        (background, housing).
    robust: reweight by Tukey's biweight (True) or plain weighted least squares (False).
    max_iter: solves after the first, each reweighted from the previous residuals (robust fits only).
    tukey_c: Tukey's constant in robust standard deviations; residuals beyond it get zero weight and
        are not inliers (4.685 gives 95 % efficiency on Gaussian noise).
    min_scale_m: floor of the robust residual scale (keeps noise-free input from collapsing the weights).
    kernel: weight each point by ``(1 − (t/R)²)²`` of its tangential distance t (True) or uniformly.
    refine_angle_rad: refit in the frame of the fitted normal when it is farther than this from the
        first frame's z (0: always; π or more: never).
    max_points: point budget: the input is thinned by a fixed index stride to at most this many points
        before anything else ("quadric"/"plane"; "nearest" searches every point).
    min_points: fewest patch points, and fewest inliers, a fit accepts.
    k_nearest: neighbours of the tip used by the "nearest" model.
    min_spread_m: the patch must extend at least this (standard deviation) along its second principal
        axis; less means the points lie on a line.
    max_condition: largest accepted 2-norm condition number of the scaled normal-equation matrix
        (for "nearest": of the neighbours' in-plane covariance).
    max_rmse_m: largest accepted inlier rmse; a worse patch is not a smooth surface.
    min_inlier_fraction: smallest accepted fraction of patch points that are inliers.
    max_view_angle_rad: largest accepted angle between the normal and ``view_dir``; a surface seen more
        edge-on than this cannot be told inside from outside.
    max_tip_outside, max_extrapolated_turn_rad: a quadric fit is refused when the tip lies farther than
        max_tip_outside (Mahalanobis distance in the tangent plane) from the inliers' centroid *and* the
        fitted surface turns by more than max_extrapolated_turn_rad between that centroid and the tip.
    max_abs_m: largest accepted absolute coordinate of the tip and of the points the fit reads (metres
        near a robot; beyond it float64 geometry loses the precision the fit needs).
    max_offset_misfit_m: a "quadric" fit with groups keeps its per-group offsets only while the
        quadric's own misfit over the patch, ``κ³ R⁴ / 8`` for its largest principal curvature κ (the
        quartic term of a circle of radius 1/κ at the patch edge R), is at most this. On a more curved
        surface (a limb, each camera seeing its own flank) that misfit differs between the cameras'
        sides, an offset cannot be told from the shape and would tilt the normal by degrees, so the
        fit uses one sheet (0.1 mm: radii of curvature below about 12 cm at R = 3.5 cm).
    """

    patch_radius_m: float = 0.035
    slab_m: float = 0.04
    robust: bool = True
    max_iter: int = 2
    tukey_c: float = 4.685
    min_scale_m: float = 5e-5
    kernel: bool = True
    refine_angle_rad: float = math.radians(1.0)
    max_points: int = 1024
    min_points: int = 30
    k_nearest: int = 10
    min_spread_m: float = 0.002
    max_condition: float = 1e7
    max_rmse_m: float = 0.003
    min_inlier_fraction: float = 0.5
    max_view_angle_rad: float = math.radians(85.0)
    max_tip_outside: float = 2.5
    max_extrapolated_turn_rad: float = 0.3
    max_abs_m: float = 1e3
    max_offset_misfit_m: float = 1e-4

    def __post_init__(self) -> None:
        positive = (
            "patch_radius_m",
            "slab_m",
            "tukey_c",
            "min_scale_m",
            "min_spread_m",
            "max_rmse_m",
            "max_abs_m",
            "max_tip_outside",
            "max_extrapolated_turn_rad",
            "max_offset_misfit_m",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InvalidInput(f"fit option {name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.max_condition, int | float) and self.max_condition > 1):
            raise InvalidInput(f"fit option max_condition must be > 1, got {self.max_condition!r}")
        for name, lo in (("max_iter", 0), ("max_points", 16), ("min_points", 6), ("k_nearest", 3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InvalidInput(f"fit option {name} must be an integer >= {lo}, got {v!r}")
        if not 0.0 < self.min_inlier_fraction <= 1.0:
            raise InvalidInput(
                f"fit option min_inlier_fraction must be in (0, 1], got {self.min_inlier_fraction!r}"
            )
        if not 0.0 < self.max_view_angle_rad < math.pi / 2:
            raise InvalidInput(
                f"fit option max_view_angle_rad must be in (0, π/2), got {self.max_view_angle_rad!r}"
            )
        if not (isinstance(self.refine_angle_rad, int | float) and self.refine_angle_rad >= 0):
            raise InvalidInput(
                f"fit option refine_angle_rad must be a number >= 0, got {self.refine_angle_rad!r}"
            )
        for name in ("robust", "kernel"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInput(f"fit option {name} must be true or false, got {getattr(self, name)!r}")

    @functools.cached_property
    def _vector(self) -> np.ndarray:
        """These options as the compiled fit's option vector (:func:`kernels.options_vector`)."""
        return kernels.options_vector(
            patch_radius_m=self.patch_radius_m,
            slab_m=self.slab_m,
            robust=self.robust,
            max_iter=self.max_iter,
            tukey_c=self.tukey_c,
            min_scale_m=self.min_scale_m,
            kernel=self.kernel,
            refine_angle_rad=self.refine_angle_rad,
            min_points=self.min_points,
            min_spread_m=self.min_spread_m,
            max_condition=self.max_condition,
            max_rmse_m=self.max_rmse_m,
            min_inlier_fraction=self.min_inlier_fraction,
            max_view_angle_rad=self.max_view_angle_rad,
            max_tip_outside=self.max_tip_outside,
            max_extrapolated_turn_rad=self.max_extrapolated_turn_rad,
            max_abs_m=self.max_abs_m,
            max_offset_misfit_m=self.max_offset_misfit_m,
            own_offset_fraction=OWN_OFFSET_FRACTION,
        )


_OPTION_NAMES = tuple(f.name for f in dataclasses.fields(FitOptions))
_DEFAULT_OPTIONS = FitOptions()
_CHECKED: dict[tuple, FitOptions] = {}  # already checked option sets (value types in the key: 1 is not True)
_CHECKED_MAX = 64


def fit_options(**options: object) -> FitOptions:
    """:class:`FitOptions` from keyword options; an unknown name is refused with the valid names.

    The defaults and recently used option sets are checked once and then reused (FitOptions is frozen).
    """
    if not options:
        return _DEFAULT_OPTIONS
    try:
        key = tuple(sorted((k, type(v), v) for k, v in options.items()))
        hit = _CHECKED.get(key)
    except TypeError:  # an unhashable value: check it every time (FitOptions refuses it)
        key, hit = None, None
    if hit is not None:
        return hit
    unknown = sorted(set(options) - set(_OPTION_NAMES))
    if unknown:
        raise InvalidInput(f"unknown fit option(s) {unknown}; valid options: {list(_OPTION_NAMES)}")
    opts = FitOptions(**options)  # type: ignore[arg-type]
    if key is not None:
        if len(_CHECKED) >= _CHECKED_MAX:
            _CHECKED.clear()
        _CHECKED[key] = opts
    return opts


@dataclass(frozen=True, eq=False)
class SurfaceFit:
    """A local surface fitted at the probe tip.

    normal: (3,) unit surface normal at the tip in {b}, pointing out of the body (toward view_dir).
    coeffs: (6,) [a0..a5] of ``z_l = a0 + a1 x_l + a2 y_l + a3 x_l² + a4 x_l y_l + a5 y_l²`` (metres) in
        the local frame (a3..a5 are 0 for "plane" and "nearest"). With groups this is the inlier-weighted
        mean sheet; group g's own sheet is this plus ``group_offsets_m[g]`` along z_l.
    T_b_l: (4, 4) the local frame in {b}: origin at the tip, z along the fit's reference normal.
    rmse_m: root mean square residual height of the inliers (m).
    n_inliers: patch points the robust fit kept (all patch points when not robust; k for "nearest").
    n_points: patch points the fit considered (after the point budget).
    condition: 2-norm condition number of the final scaled normal-equation matrix ("nearest": ratio of
        the largest to the middle covariance eigenvalue).
    model: "quadric", "plane" or "nearest".
    tip_on_surface_b: (3,) the surface point under the tip, ``T_b_l · (0, 0, a0)``, in {b} (with groups:
        on the mean sheet).
    patch_radius_m: the tangent-plane radius of the patch (m; the neighbours' radius for "nearest").
    iterations: weighted solves in the final pass (0 for "nearest").
    group_offsets_m: group label → height (m, along z_l) of that group's sheet above the reported
        surface, for every label among the patch points; their mean weighted by the final fit weights
        is 0. A group too small for its own offset has the reference (largest) group's value. Empty
        without groups, and when a quadric is too curved for offsets (``max_offset_misfit_m``).
    deflection_m: after the indentation-aware refit (:mod:`backend.perception.indentation`), side of
        the probe face ("+y", "-y", "ends") → the fitted sink of the skin at the face's edge (m,
        positive into the body); empty without the refit.
    """

    normal: np.ndarray
    coeffs: np.ndarray
    T_b_l: np.ndarray
    rmse_m: float
    n_inliers: int
    n_points: int
    condition: float
    model: str
    tip_on_surface_b: np.ndarray
    patch_radius_m: float
    iterations: int = 0
    group_offsets_m: dict[int, float] = dataclasses.field(default_factory=dict)
    deflection_m: dict[str, float] = dataclasses.field(default_factory=dict)

    def residuals(self, points_b: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
        """(N,) height of each point of ``points_b`` (N, 3) in {b} above the fitted surface, along z_l (m).

        groups: (N,) labels of the points; each point's height is then measured from its own group's
            sheet (the surface plus ``group_offsets_m`` of its label). A label the fit did not see is
            refused (:class:`InvalidInput`).
        """
        P = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
        r = height_above(self.T_b_l, self.coeffs, P)
        if groups is not None:
            g = _as_groups(groups, len(P))
            unseen = sorted(set(np.unique(g).tolist()) - set(self.group_offsets_m))
            if unseen:
                raise InvalidInput(
                    f"group labels {unseen} were not among the fit's patch points {sorted(self.group_offsets_m)}"
                )
            table = np.zeros(int(g.max()) + 1 if len(g) else 1)
            for label, offset in self.group_offsets_m.items():
                if label < len(table):
                    table[label] = offset
            r -= table[g]
        return r


def height_above(T_b_l: np.ndarray, coeffs: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """(N,) height (m) of each of ``points_b`` (N, 3) in {b} above the quadric ``coeffs`` (6,) of the
    local frame ``T_b_l`` (4, 4), measured along z_l (out of the body: positive above the skin)."""
    L = (np.asarray(points_b, dtype=np.float64).reshape(-1, 3) - T_b_l[:3, 3]) @ T_b_l[:3, :3]
    x, y, z = L[:, 0], L[:, 1], L[:, 2]
    a = coeffs
    return z - (a[0] + a[1] * x + a[2] * y + a[3] * x * x + a[4] * x * y + a[5] * y * y)


# --------------------------------------------------------------------------------------------------
# input checks


def _as_points(points_b: object) -> np.ndarray:
    try:
        P = np.asarray(points_b)
        if P.dtype.kind != "f":
            P = P.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"points_b must be an (N, 3) numeric array ({exc})") from None
    if P.size == 0:
        raise TooFewPoints("points_b is empty: no points to fit")
    if P.ndim != 2 or P.shape[1] != 3:
        raise InvalidInput(f"points_b must have shape (N, 3), got {P.shape}")
    return P


def _check_read(D: np.ndarray, max_abs_m: float, n_in: int) -> None:
    """Refuse NaN, infinity or coordinates beyond ``max_abs_m`` among the points read, D (3, n)."""
    lo, hi = float(D.min()), float(D.max())  # NaN propagates through both
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise _non_finite(int((~np.isfinite(D).all(axis=0)).sum()), D.shape[1], n_in)
    big = max(-lo, hi)
    if big > max_abs_m:
        raise _too_large(big, max_abs_m)


def _non_finite(bad: int, n_read: int, n_in: int) -> NonFiniteInput:
    return NonFiniteInput(
        f"{bad} of the {n_read} points read (of {n_in}) have NaN or infinite coordinates; all must be finite"
    )


def _too_large(big: float, max_abs_m: float) -> NonFiniteInput:
    return NonFiniteInput(f"a coordinate of {big:.3g} m exceeds max_abs_m = {max_abs_m:g} m; expected metres")


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _frame(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed rotation with columns x, z × x, z (x ⟂ z, both unit)."""
    return np.array([x, _cross(z, x), z]).T


def _as_vector(name: str, value: object, max_abs_m: float) -> np.ndarray:
    try:
        v = np.array(value, dtype=np.float64)  # a contiguous copy (the compiled fit takes C order)
    except (TypeError, ValueError):
        raise InvalidInput(f"{name} must be a (3,) numeric vector, got {value!r}") from None
    if v.shape != (3,):
        raise InvalidInput(f"{name} must have shape (3,), got {v.shape}")
    x, y, z = v.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise NonFiniteInput(f"{name} {[x, y, z]} is not finite")
    if max(abs(x), abs(y), abs(z)) > max_abs_m:
        raise NonFiniteInput(f"{name} {[x, y, z]} exceeds max_abs_m = {max_abs_m:g} m")
    return v


def _as_direction(view_dir: object) -> np.ndarray:
    if view_dir is None:
        return np.array([0.0, 0.0, 1.0])
    x, y, z = _as_vector("view_dir", view_dir, math.inf).tolist()
    n = math.sqrt(x * x + y * y + z * z)
    if not n > 1e-12:
        raise InvalidInput(f"view_dir {[x, y, z]} has no direction; give a nonzero vector out of the body")
    return np.array([x / n, y / n, z / n])


def _as_groups(groups: object, n: int) -> np.ndarray:
    """``groups`` as an (n,) integer array of labels in [0, MAX_GROUP], or :class:`InvalidInput`."""
    try:
        g = np.asarray(groups)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"groups must be an (N,) array of integer labels ({exc})") from None
    if g.shape != (n,):
        raise InvalidInput(f"groups must have shape ({n},), one label per point, got {g.shape}")
    if g.dtype.kind not in "iu":
        if g.dtype.kind == "f" and n and not np.isfinite(g).all():
            raise InvalidInput(f"groups contains NaN or infinity; labels must be integers 0..{MAX_GROUP}")
        raise InvalidInput(f"groups must be integer labels 0..{MAX_GROUP}, got dtype {g.dtype}")
    if n:
        lo, hi = int(g.min()), int(g.max())
        if lo < 0 or hi > MAX_GROUP:
            raise InvalidInput(
                f"group labels must lie in 0..{MAX_GROUP} (small source indices), got {lo}..{hi}"
            )
    return g


# --------------------------------------------------------------------------------------------------
# the fits


def fit_surface(
    points_b: np.ndarray,
    tip_b: np.ndarray,
    model: str = "quadric",
    view_dir: np.ndarray | None = None,
    groups: np.ndarray | None = None,
    **options: object,
) -> SurfaceFit:
    """Fit the local surface at the probe tip and return its outward normal.

    Args:
        points_b: (N, 3) points in {b}, metres (any float dtype and memory order; float64 points
            are read in place, others converted after the point budget's stride).
        tip_b: (3,) probe tip in {b}, metres.
        model: "quadric" (eq. 3 in a local frame, robust), "plane" (first-order, same machinery) or
            "nearest" (plane through the tip's k nearest points, the paper's naive baseline).
        view_dir: (3,) a direction out of the body (toward the cameras: −probe z); it sets the normal's
            sign. None means +z of {b} (a patient lying under the robot).
        groups: (N,) integer labels in 0..MAX_GROUP of the points' sources (e.g. 0 left camera, 1 right
            camera), thinned with the points; "quadric" and "plane" then fit one shared surface plus a
            constant height offset per group (see the module docstring). None: one sheet.
        **options: any field of :class:`FitOptions` (patch_radius_m, slab_m, robust, max_iter, tukey_c,
            min_scale_m, kernel, refine_angle_rad, max_points, min_points, k_nearest, min_spread_m,
            max_condition, max_rmse_m, min_inlier_fraction, max_view_angle_rad, max_tip_outside,
            max_extrapolated_turn_rad, max_abs_m, max_offset_misfit_m).

    Raises:
        InvalidInput: wrong shapes, unknown model or option, groups of the wrong length, not integers,
        negative or above MAX_GROUP, or groups with "nearest". NonFiniteInput: NaN/inf or coordinates
        beyond ``max_abs_m`` in the tip or among the points the fit reads (all points when N <=
        max_points and for "nearest"; otherwise the budget subset, the only points that can affect the
        result). TooFewPoints: fewer than ``min_points`` in the patch or inliers.
        DegenerateGeometry: collinear or ill-conditioned points, a surface seen edge-on, an rmse above
        ``max_rmse_m``, too small an inlier fraction, or a curved surface whose normal would be
        extrapolated to a tip outside the data (``max_tip_outside``, ``max_extrapolated_turn_rad``).
    """
    return fit_with_options(points_b, tip_b, model, view_dir, fit_options(**options), groups)


def fit_with_options(
    points_b: np.ndarray,
    tip_b: np.ndarray,
    model: str,
    view_dir: np.ndarray | None,
    opts: FitOptions,
    groups: np.ndarray | None = None,
) -> SurfaceFit:
    """:func:`fit_surface` with an already checked :class:`FitOptions` (what the per-frame pipeline calls)."""
    if model not in MODELS:
        raise InvalidInput(f"model {model!r} is not one of {list(MODELS)}")
    P = _as_points(points_b)
    tip = _as_vector("tip_b", tip_b, opts.max_abs_m)
    view = _as_direction(view_dir)
    g = None if groups is None else _as_groups(groups, len(P))
    if model == "nearest":
        if g is not None:
            raise InvalidInput('groups apply to the "quadric" and "plane" fits; "nearest" fits one plane')
        return _fit_nearest(P, tip, view, opts)
    return _fit_height_field(P, tip, view, model == "quadric", opts, g)


def _fit_nearest(P: np.ndarray, tip: np.ndarray, view: np.ndarray, o: FitOptions) -> SurfaceFit:
    k = o.k_nearest
    if len(P) < k:
        raise TooFewPoints(f"{len(P)} points; the nearest-point normal needs k_nearest = {k}")
    D = np.array(P.T, dtype=np.float64)
    _check_read(D, o.max_abs_m, len(P))
    D -= tip[:, None]
    r2 = np.einsum("ij,ij->j", D, D)
    idx = np.argpartition(r2, k - 1)[:k]
    Q = D[:, idx]
    c = Q.mean(axis=1)
    Qc = Q - c[:, None]
    evals, evecs = np.linalg.eigh(Qc @ Qc.T / k)
    if not evals[1] > evals[2] / o.max_condition:
        raise DegenerateGeometry(
            f"the {k} points nearest the tip are collinear (covariance eigenvalues {evals.tolist()} m²)"
        )
    n = evecs[:, 0]
    cos_view = float(n @ view)
    if cos_view < 0:
        n, cos_view = -n, -cos_view
    _check_view(cos_view, o, "the nearest points' plane")
    R = _frame(evecs[:, 2], n)
    a0 = float(c @ n)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, tip
    return SurfaceFit(
        normal=n,
        coeffs=np.array([a0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        T_b_l=T,
        rmse_m=math.sqrt(max(float(evals[0]), 0.0)),
        n_inliers=k,
        n_points=k,
        condition=float(evals[2] / evals[1]),
        model="nearest",
        tip_on_surface_b=tip + a0 * n,
        patch_radius_m=math.sqrt(float(r2[idx].max())),
    )


def _check_view(cos_view: float, o: FitOptions, what: str) -> None:
    if cos_view < math.cos(o.max_view_angle_rad):
        raise _edge_on(cos_view, o, what)


def _edge_on(cos_view: float, o: FitOptions, what: str) -> DegenerateGeometry:
    angle = math.degrees(math.acos(max(-1.0, min(1.0, cos_view))))
    return DegenerateGeometry(
        f"{what} is seen edge-on: its normal is {angle:.1f}° from view_dir, more than "
        f"max_view_angle_rad = {math.degrees(o.max_view_angle_rad):.1f}°"
    )


_NO_GROUPS = np.zeros(0, np.int64)


def _fit_height_field(
    P: np.ndarray, tip: np.ndarray, view: np.ndarray, quadric: bool, o: FitOptions, groups: np.ndarray | None
) -> SurfaceFit:
    """The "quadric" / "plane" fit (the algorithm of the module docstring) by one call of the compiled
    :func:`kernels.fit_height_field` on the points read: P (N, 3), tip and view (3,) in {b}."""
    n_in = len(P)
    if n_in < o.min_points:
        raise TooFewPoints(f"{n_in} points; the fit needs min_points = {o.min_points}")
    step = -(-n_in // o.max_points)
    D = P.T[:, ::step]  # (3, n) view of the points read
    if D.dtype != np.float64 or not D.flags.writeable:  # the kernel takes writeable float64, any strides
        D = D.astype(np.float64)
    g = _NO_GROUPS if groups is None else np.ascontiguousarray(groups[::step], dtype=np.int64)
    status, out = kernels.fit_height_field(D, tip, view, g, quadric, groups is not None, o._vector)
    if status != kernels.OK:
        raise _refusal(status, out, o, quadric, D.shape[1], n_in)
    m, n_inl, solves, grouped = out[: kernels.OUT_COUNT].tolist()
    offsets = {}
    if grouped:
        labels = np.flatnonzero(out[kernels.OUT_PRESENT :])
        offsets = dict(zip(labels.tolist(), out[kernels.OUT_OFFSETS + labels].tolist()))
    rmse, condition = out[kernels.OUT_RMSE : kernels.OUT_CONDITION + 1].tolist()
    return SurfaceFit(
        normal=out[kernels.OUT_NORMAL : kernels.OUT_NORMAL + 3],
        coeffs=out[kernels.OUT_COEFFS : kernels.OUT_COEFFS + 6],
        T_b_l=out[kernels.OUT_T : kernels.OUT_T + 16].reshape(4, 4),
        rmse_m=rmse,
        n_inliers=int(n_inl),
        n_points=int(m),
        condition=condition,
        model="quadric" if quadric else "plane",
        tip_on_surface_b=out[kernels.OUT_TIP : kernels.OUT_TIP + 3],
        patch_radius_m=o.patch_radius_m,
        iterations=int(solves),
        group_offsets_m=offsets,
    )


def _refusal(
    status: int, out: np.ndarray, o: FitOptions, quadric: bool, n_read: int, n_in: int
) -> PerceptionError:
    """The error of the compiled fit's refusal ``status`` with its numbers in ``out`` (see
    :mod:`backend.perception.kernels`)."""
    m, n_inl = int(out[kernels.OUT_POINTS]), int(out[kernels.OUT_INLIERS])
    count, value, value2 = (
        int(out[kernels.OUT_COUNT]),
        float(out[kernels.OUT_VALUE]),
        float(out[kernels.OUT_VALUE2]),
    )
    R = o.patch_radius_m
    if status == kernels.NON_FINITE:
        return _non_finite(count, n_read, n_in)
    if status == kernels.TOO_LARGE:
        return _too_large(value, o.max_abs_m)
    if status == kernels.FEW_NEAR_TIP:
        return TooFewPoints(
            f"{count} points lie within {math.hypot(R, o.slab_m) * 100:.1f} cm of the tip "
            f"(patch_radius_m = {R:g} m, slab_m = {o.slab_m:g} m); need min_points = {o.min_points}"
        )
    if status == kernels.ON_A_LINE:
        return DegenerateGeometry(
            f"the patch spans only {value * 1e3:.3g} mm (std) along its second axis, less than "
            f"min_spread_m = {o.min_spread_m * 1e3:g} mm: the points lie on a line"
        )
    if status == kernels.PATCH_EDGE_ON:
        return _edge_on(value, o, "the patch")
    if status == kernels.FEW_IN_PATCH:
        return TooFewPoints(
            f"{m} points lie within patch_radius_m = {R:g} m of the tip in the tangent plane and "
            f"slab_m = {o.slab_m:g} m of it; need min_points = {o.min_points}"
        )
    if status == kernels.SINGULAR:
        return DegenerateGeometry(
            f"the {m} patch points do not determine a {'quadric' if quadric else 'plane'} "
            "(singular normal equations): they cluster or lie on a line"
        )
    if status == kernels.ILL_CONDITIONED:
        return DegenerateGeometry(
            f"the patch's normal equations have condition number {float(out[kernels.OUT_CONDITION]):.3g} > max_condition = "
            f"{o.max_condition:g}: the {m} points do not spread over the tangent plane"
        )
    if status == kernels.FEW_INLIERS:
        return TooFewPoints(f"only {n_inl} of {m} patch points are inliers; need min_points = {o.min_points}")
    if status == kernels.LOW_INLIER_FRACTION:
        return DegenerateGeometry(
            f"only {n_inl} of {m} patch points ({100 * n_inl / m:.0f} %) are inliers, fewer than "
            f"min_inlier_fraction = {100 * o.min_inlier_fraction:.0f} %: not one smooth surface"
        )
    if status == kernels.HIGH_RMSE:
        return DegenerateGeometry(
            f"inlier rmse {float(out[kernels.OUT_RMSE]) * 1e3:.2f} mm exceeds max_rmse_m = {o.max_rmse_m * 1e3:g} mm: "
            "the points do not lie on a smooth surface"
        )
    if status == kernels.FIT_EDGE_ON:
        return _edge_on(value, o, "the fitted surface")
    if status == kernels.EXTRAPOLATION:
        return DegenerateGeometry(
            f"the tip lies outside the seen surface (Mahalanobis distance {value:.1f} > max_tip_outside = "
            f"{o.max_tip_outside:g}) and the surface turns by {math.degrees(value2):.0f}° between the data and "
            f"the tip (> max_extrapolated_turn_rad = {math.degrees(o.max_extrapolated_turn_rad):.0f}°): "
            "the normal would be an extrapolation; is one camera's view blocked?"
        )
    raise AssertionError(f"unknown status {status} of the compiled fit")
