"""Compiled numeric core of the "quadric" and "plane" surface fits (numba, compiled once and cached on disk).

The fit in :mod:`backend.perception.fitting` used to spend its time in the per-call overhead of about a
hundred small numpy operations on at most ``max_points`` points. :func:`fit_height_field` does the whole
fit in one call, with the algorithm of that module's docstring and the same formulas as the numpy code it
replaces (sums and products over points are grouped differently, so results may differ in the last bits;
the medians are exact order statistics, the upper one on an even count, as ``np.partition`` gives).

It has one explicit signature on float64 / int64 arrays (C-contiguous, except the points, which may be a
strided view), so one compilation serves all calls and a wrongly typed argument raises ``TypeError``
instead of compiling a second version. The first use on a fresh install compiles it (about 20 s on one
core), then the machine code is cached next to this module and loads in about half a second.

It releases the interpreter lock while it runs (it touches no Python object), so in the live backend
the 1 kHz control thread keeps its period while a fit runs on the perception thread.

The kernel returns a status code (``OK`` is 0) and one float64 vector ``out`` (OUT_SIZE,) holding the
result at the ``OUT_*`` slots (one array, because returning each piece as an array of its own costs
more than the arithmetic of a small fit). A refusal carries the numbers its message needs (OUT_COUNT,
OUT_VALUE, OUT_VALUE2 and the counts); the caller raises the matching
:class:`~backend.perception.errors.PerceptionError`.

The eigen-decompositions (3×3 principal axes, eigenvalues of the ≤ 8×8 normal matrix) call LAPACK through
numba's ``np.linalg`` (which needs SciPy installed): the routines numpy's ``eigh``/``eigvalsh`` call, so
the principal axes come out with the same signs.

Conventions: ``P`` (3, n) are the points read (after the stride) in {b}, ``D`` (3, n) the same relative to
the tip; the local frame ``R_bl`` (3, 3) has columns x_l, y_l, z_l in {b}; u = x_l/R, v = y_l/R,
w = z_l/R are the scaled patch coordinates.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# status codes of fit_height_field, and the slots of ``out`` their messages read
OK = 0
NON_FINITE = 1  # OUT_COUNT: points read with a NaN or infinite coordinate
TOO_LARGE = 2  # OUT_VALUE: largest absolute coordinate read (m)
FEW_NEAR_TIP = 3  # OUT_COUNT: points within sqrt(R² + slab²) of the tip
ON_A_LINE = 4  # OUT_VALUE: standard deviation along the second principal axis (m)
PATCH_EDGE_ON = 5  # OUT_VALUE: cosine between the patch's principal normal and view_dir
FEW_IN_PATCH = 6  # OUT_POINTS
SINGULAR = 7  # OUT_POINTS
ILL_CONDITIONED = 8  # OUT_CONDITION, OUT_POINTS
FEW_INLIERS = 9  # OUT_INLIERS, OUT_POINTS
LOW_INLIER_FRACTION = 10  # OUT_INLIERS, OUT_POINTS
HIGH_RMSE = 11  # OUT_RMSE
FIT_EDGE_ON = 12  # OUT_VALUE: cosine between the fitted normal and view_dir
EXTRAPOLATION = 13  # OUT_VALUE: Mahalanobis distance of the tip; OUT_VALUE2: turn (rad)

N_LABELS = 256  # group labels are 0..N_LABELS - 1

# slots of ``out`` (counts are whole numbers in float64)
OUT_POINTS = 0  # patch points m
OUT_INLIERS = 1
OUT_ITERATIONS = 2  # solves in the final pass
OUT_GROUPED = 3  # 1 when the result has group offsets
OUT_COUNT = 4
OUT_RMSE = 5  # inlier rmse (m)
OUT_CONDITION = 6
OUT_VALUE = 7
OUT_VALUE2 = 8
OUT_NORMAL = 9  # (3,) unit normal in {b}
OUT_COEFFS = 12  # (6,) a0..a5 (m)
OUT_T = 18  # (16,) T_b_l row by row
OUT_TIP = 34  # (3,) tip_on_surface_b
OUT_OFFSETS = 37  # (N_LABELS,) group sheet heights above the reported surface (m)
OUT_PRESENT = OUT_OFFSETS + N_LABELS  # (N_LABELS,) 1 for the labels among the patch points
OUT_SIZE = OUT_PRESENT + N_LABELS

# slots of the option vector (see options_vector)
R_M = 0
INV_R = 1
SLAB_OVER_R = 2
NEAR_R2 = 3
TUKEY_C = 4
SCALE_FLOOR = 5
ROBUST = 6
MAX_ITER = 7
KERNEL = 8
REFINE = 9
COS_REFINE = 10
MIN_POINTS = 11
MIN_SPREAD = 12
MAX_CONDITION = 13
MAX_RMSE = 14
MIN_INLIER_FRACTION = 15
COS_MAX_VIEW = 16
MAX_TIP_OUTSIDE = 17
MAX_TURN = 18
R4 = 19
MAX_OFFSET_MISFIT = 20
MAX_ABS = 21
OWN_MIN_POINTS = 22
OWN_FRACTION = 23
N_OPTIONS = 24

MAD_TO_SIGMA = 1.4826  # median absolute deviation of a standard normal is 1/1.4826


def options_vector(
    *,
    patch_radius_m: float,
    slab_m: float,
    robust: bool,
    max_iter: int,
    tukey_c: float,
    min_scale_m: float,
    kernel: bool,
    refine_angle_rad: float,
    min_points: int,
    min_spread_m: float,
    max_condition: float,
    max_rmse_m: float,
    min_inlier_fraction: float,
    max_view_angle_rad: float,
    max_tip_outside: float,
    max_extrapolated_turn_rad: float,
    max_abs_m: float,
    max_offset_misfit_m: float,
    own_offset_fraction: float,
) -> np.ndarray:
    """(N_OPTIONS,) float64 option vector of :func:`fit_height_field` (units as ``FitOptions``; flags
    and counts as 0/1 and whole numbers), with the derived constants computed once here."""
    v = np.zeros(N_OPTIONS)
    R = float(patch_radius_m)
    v[R_M], v[INV_R], v[SLAB_OVER_R] = R, 1.0 / R, slab_m / R
    v[NEAR_R2] = R**2 + slab_m**2
    v[TUKEY_C], v[SCALE_FLOOR] = tukey_c, min_scale_m / R
    v[ROBUST], v[MAX_ITER], v[KERNEL] = float(robust), float(max_iter), float(kernel)
    v[REFINE], v[COS_REFINE] = float(refine_angle_rad < math.pi), math.cos(refine_angle_rad)
    v[MIN_POINTS], v[MIN_SPREAD], v[MAX_CONDITION] = float(min_points), min_spread_m, max_condition
    v[MAX_RMSE], v[MIN_INLIER_FRACTION] = max_rmse_m, min_inlier_fraction
    v[COS_MAX_VIEW] = math.cos(max_view_angle_rad)
    v[MAX_TIP_OUTSIDE], v[MAX_TURN] = max_tip_outside, max_extrapolated_turn_rad
    v[R4], v[MAX_OFFSET_MISFIT], v[MAX_ABS] = R**4, max_offset_misfit_m, max_abs_m
    v[OWN_MIN_POINTS], v[OWN_FRACTION] = min_points / 2, own_offset_fraction
    return v


# --------------------------------------------------------------------------------------------------
# small pieces (the ones a caller may use on their own have explicit signatures)

_F64 = numba.float64[::1]
_F64_2D = numba.float64[:, ::1]
_I64 = numba.int64[::1]
_POWERS = np.array([[0, 0], [1, 0], [0, 1], [2, 0], [1, 1], [0, 2]], np.int64)  # (p, q) of the basis uᵖvᑫ


@numba.njit(numba.float64(_F64, numba.int64), cache=True)
def kth_smallest(a: np.ndarray, k: int) -> float:
    """The k-th smallest (0-based) value of ``a`` (n,) by selection (Hoare partitions, median-of-three
    pivot), in O(n) on average; ``a`` is reordered. ``a`` must not contain NaN."""
    lo, hi = 0, len(a) - 1
    while hi > lo:
        mid = (lo + hi) // 2
        if a[mid] < a[lo]:
            a[mid], a[lo] = a[lo], a[mid]
        if a[hi] < a[lo]:
            a[hi], a[lo] = a[lo], a[hi]
        if a[hi] < a[mid]:
            a[hi], a[mid] = a[mid], a[hi]
        pivot = a[mid]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return a[k]
    return a[k]


@numba.njit(numba.void(_F64, numba.float64, numba.float64, _F64, _F64), cache=True)
def tukey_weights(r: np.ndarray, c: float, floor: float, out: np.ndarray, scratch: np.ndarray) -> None:
    """Tukey's biweight ``max(1 − (r/(c·s))², 0)²`` of the residuals r (m,) into ``out`` (m,), with the
    robust scale s = max(1.4826 × the upper median of |r|, floor); ``scratch`` (m,) is overwritten."""
    m = len(r)
    for i in range(m):
        scratch[i] = abs(r[i])
    scale = max(MAD_TO_SIGMA * kth_smallest(scratch, m // 2), floor)
    inv = 1.0 / (c * scale)
    for i in range(m):
        t = r[i] * inv
        t = 1.0 - t * t
        t = max(t, 0.0)
        out[i] = t * t


@numba.njit(numba.boolean(_F64_2D, _F64, _F64), cache=True)
def solve_lu(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> bool:
    """Solve A x = b for A (n, n) by LU with partial pivoting (A and b are overwritten); False when a
    pivot is exactly zero (a singular matrix, as LAPACK's gesv reports it)."""
    n = len(b)
    for c in range(n):
        p = c
        big = abs(A[c, c])
        for i in range(c + 1, n):
            if abs(A[i, c]) > big:
                p, big = i, abs(A[i, c])
        if big == 0.0:
            return False
        if p != c:
            for j in range(n):
                A[c, j], A[p, j] = A[p, j], A[c, j]
            b[c], b[p] = b[p], b[c]
        for i in range(c + 1, n):
            f = A[i, c] / A[c, c]
            A[i, c] = f
            for j in range(c + 1, n):
                A[i, j] -= f * A[c, j]
            b[i] -= f * b[c]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= A[i, j] * x[j]
        x[i] = s / A[i, i]
    return True


@numba.njit(numba.float64(_F64, numba.int64), cache=True)
def median(a: np.ndarray, m: int) -> float:
    """The median of the first ``m`` (≥ 1) values of ``a`` as ``np.median`` gives it (the mean of the two
    middle values on an even count); those values are reordered."""
    hi = kth_smallest(a[:m], m // 2)
    if m % 2:
        return hi
    lo = a[0]
    for i in range(1, m // 2):  # after the selection the m // 2 smallest lie before index m // 2
        lo = max(lo, a[i])
    return 0.5 * (lo + hi)


REWEIGHT_OK = 0
REWEIGHT_UNCONSTRAINED = 1  # a column with no weight on it: an unknown no point constrains
REWEIGHT_SINGULAR = 2  # the scaled normal equations are exactly singular


@numba.njit(
    numba.int64(_F64_2D, _F64, numba.int64, numba.float64, numba.float64, _F64), cache=True, nogil=True
)
def reweight(A: np.ndarray, z: np.ndarray, solves: int, c: float, min_scale: float, w: np.ndarray) -> int:
    """Iteratively reweighted least squares of ``A`` (n, k) x = ``z`` (n,): ``solves`` times, solve the
    weighted normal equations on columns scaled to unit norm, then set ``w`` (n,; in: the start weights)
    to Tukey's biweight with constant ``c`` of the residuals, on the scale 1.4826 × the median absolute
    deviation (about their median) of the residuals of the points of positive weight, at least
    ``min_scale``. The indentation refit's reweighting (:mod:`backend.perception.indentation`); returns
    REWEIGHT_OK, or the status of the solve that failed (``w`` then holds the weights it was given)."""
    n, k = A.shape
    M = np.empty((k, k))
    rhs, x, d = np.empty(k), np.empty(k), np.empty(k)
    r, scratch = np.empty(n), np.empty(n)
    for _ in range(solves):
        M[:, :] = 0.0
        rhs[:] = 0.0
        for i in range(n):
            wi = w[i]
            if wi == 0.0:
                continue
            for a in range(k):
                f = wi * A[i, a]
                rhs[a] += f * z[i]
                for b in range(a, k):
                    M[a, b] += f * A[i, b]
        for a in range(k):
            if not M[a, a] > 0.0:
                return REWEIGHT_UNCONSTRAINED
            d[a] = math.sqrt(M[a, a])
        for a in range(k):
            rhs[a] /= d[a]
            for b in range(a, k):
                M[a, b] /= d[a] * d[b]
                M[b, a] = M[a, b]
        if not solve_lu(M, rhs, x):
            return REWEIGHT_SINGULAR
        m = 0
        for i in range(n):
            t = z[i]
            for a in range(k):
                t -= A[i, a] * (x[a] / d[a])
            r[i] = t
            if w[i] > 0.0:
                scratch[m] = t
                m += 1
        centre = median(scratch, m)
        m = 0
        for i in range(n):
            if w[i] > 0.0:
                scratch[m] = abs(r[i] - centre)
                m += 1
        inv = 1.0 / (c * max(MAD_TO_SIGMA * median(scratch, m), min_scale))
        for i in range(n):
            t = r[i] * inv
            w[i] = (1.0 - t * t) ** 2 if abs(t) < 1.0 else 0.0
    return REWEIGHT_OK


@numba.njit(numba.void(_F64, _F64, _F64, _F64, _I64, numba.int64, _F64_2D), cache=True)
def normal_equations(u, v, w, wts, col, k, G):
    """Lower triangle of the weighted normal equations ``Xᵀ·diag(wts)·X`` into G (nu + 1, nu + 1) of the
    patch rows X = [basis, group indicators, w]; the last row of G is then the right-hand side (its
    corner, Σ wt·w², which no solve uses, is left 0).

    u, v, w (m,): scaled patch coordinates; wts (m,): weights; the basis is [1, u, v, u², uv, v²]
    (k = 6; [1, u, v] for k = 3), then a 0/1 indicator per group with its own offset (the point's own
    one in column ``col`` (m,), −1 for none). The basis block comes from the weighted moments
    Σ wt·uᵖvᑫ (p + q ≤ 4) and Σ wt·w·uᵖvᑫ (p + q ≤ 2), accumulated in registers.
    """
    m = len(u)
    nu = G.shape[0] - 1
    G[:] = 0.0
    s00 = s10 = s01 = s20 = s11 = s02 = s30 = s21 = s12 = s03 = s40 = s31 = s22 = s13 = s04 = 0.0
    t00 = t10 = t01 = t20 = t11 = t02 = 0.0
    for i in range(m):
        ui, vi, wi = u[i], v[i], w[i]
        a00 = wts[i]
        a10, a01 = a00 * ui, a00 * vi
        a20, a11, a02 = a10 * ui, a10 * vi, a01 * vi
        a30, a21, a12, a03 = a20 * ui, a20 * vi, a11 * vi, a02 * vi
        s00 += a00
        s10 += a10
        s01 += a01
        s20 += a20
        s11 += a11
        s02 += a02
        s30 += a30
        s21 += a21
        s12 += a12
        s03 += a03
        s40 += a30 * ui
        s31 += a30 * vi
        s22 += a21 * vi
        s13 += a12 * vi
        s04 += a03 * vi
        t00 += a00 * wi
        t10 += a10 * wi
        t01 += a01 * wi
        t20 += a20 * wi
        t11 += a11 * wi
        t02 += a02 * wi
    if nu > k:
        for i in range(m):
            c = col[i]
            if c >= 0:
                a00 = wts[i]
                a10, a01 = a00 * u[i], a00 * v[i]
                G[c, 0] += a00
                G[c, 1] += a10
                G[c, 2] += a01
                if k == 6:
                    G[c, 3] += a10 * u[i]
                    G[c, 4] += a10 * v[i]
                    G[c, 5] += a01 * v[i]
                G[c, c] += a00
                G[nu, c] += a00 * w[i]
    S = np.array(
        [
            [s00, s01, s02, s03, s04],
            [s10, s11, s12, s13, 0.0],
            [s20, s21, s22, 0.0, 0.0],
            [s30, s31, 0.0, 0.0, 0.0],
            [s40, 0.0, 0.0, 0.0, 0.0],
        ]
    )  # S[p, q] = Σ wt·uᵖvᑫ
    Tm = np.array([[t00, t01, t02], [t10, t11, 0.0], [t20, 0.0, 0.0]])  # Σ wt·w·uᵖvᑫ
    for a in range(k):
        pa, qa = _POWERS[a, 0], _POWERS[a, 1]
        for b in range(a + 1):
            G[a, b] = S[pa + _POWERS[b, 0], qa + _POWERS[b, 1]]
        G[nu, a] = Tm[pa, qa]


@numba.njit(cache=True)
def residuals(u, v, w, col, k, beta, r):
    """Residual heights r (m,) = w − the fit ``beta`` (nu,) at the patch points (see normal_equations)."""
    for i in range(len(u)):
        ui, vi = u[i], v[i]
        f = beta[0] + beta[1] * ui + beta[2] * vi
        if k == 6:
            f += beta[3] * (ui * ui) + beta[4] * (ui * vi) + beta[5] * (vi * vi)
        if col[i] >= 0:
            f += beta[col[i]]
        r[i] = w[i] - f


@numba.njit(cache=True)
def frame(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed rotation with columns x, z × x, z (x ⟂ z, both unit)."""
    R = np.empty((3, 3))
    R[:, 0] = x
    R[0, 1] = z[1] * x[2] - z[2] * x[1]
    R[1, 1] = z[2] * x[0] - z[0] * x[2]
    R[2, 1] = z[0] * x[1] - z[1] * x[0]
    R[:, 2] = z
    return R


@numba.njit(cache=True)
def normal_b(beta: np.ndarray, R_bl: np.ndarray) -> np.ndarray:
    """(3,) unit normal at the tip in {b} of the fit ``beta`` in the frame R_bl (eq. 5 in {l})."""
    g1, g2 = -beta[1], -beta[2]
    f = 1.0 / math.sqrt(g1 * g1 + g2 * g2 + 1.0)
    a, b = g1 * f, g2 * f
    n = np.empty(3)
    for i in range(3):
        n[i] = R_bl[i, 0] * a + R_bl[i, 1] * b + R_bl[i, 2] * f
    return n


@numba.njit(cache=True)
def kappa(beta: np.ndarray, R: float) -> float:
    """Largest absolute principal curvature (1/m) of the fitted quadric at the tip (small slopes)."""
    h11, h12, h22 = 2 * beta[3] / R, beta[4] / R, 2 * beta[5] / R
    return abs((h11 + h22) / 2) + math.hypot((h11 - h22) / 2, h12)


# --------------------------------------------------------------------------------------------------
# the patch and its robust fit


@numba.njit(cache=True)
def select_patch(D, R_bl, quadric, groups, use_groups, opt):
    """The patch in the frame R_bl: the points of D (3, n) (relative to the tip) within the tangent
    radius and the slab.

    Returns (idx (m,) indices into D; u, v, w (m,) scaled coordinates in R_bl; col (m,) the column of
    each point's group indicator (−1: none); kernel weights (m,); labels (m,); own (labels with their
    own offset, ascending); k basis functions): nu = k + len(own) unknowns; m may be below
    min_points (the caller refuses)."""
    n = D.shape[1]
    inv_R = opt[INV_R]
    k = 6 if quadric else 3
    u = np.empty(n)
    v = np.empty(n)
    w = np.empty(n)
    s = np.empty(n)
    idx = np.empty(n, np.int64)
    m = 0
    slab = opt[SLAB_OVER_R]
    for i in range(n):
        x0, x1, x2 = D[0, i], D[1, i], D[2, i]
        ui = R_bl[0, 0] * inv_R * x0 + R_bl[1, 0] * inv_R * x1 + R_bl[2, 0] * inv_R * x2
        vi = R_bl[0, 1] * inv_R * x0 + R_bl[1, 1] * inv_R * x1 + R_bl[2, 1] * inv_R * x2
        wi = R_bl[0, 2] * inv_R * x0 + R_bl[1, 2] * inv_R * x1 + R_bl[2, 2] * inv_R * x2
        si = ui * ui + vi * vi
        if si <= 1.0 and abs(wi) <= slab:
            u[m], v[m], w[m], s[m], idx[m] = ui, vi, wi, si, i
            m += 1
    labels = np.zeros(m, np.int64)
    own = np.zeros(0, np.int64)
    if use_groups:
        counts = np.zeros(N_LABELS, np.int64)
        for j in range(m):
            labels[j] = groups[idx[j]]
            counts[labels[j]] += 1
        ref = 0
        for g in range(N_LABELS):
            if counts[g] > counts[ref]:
                ref = g
        need = max(opt[OWN_MIN_POINTS], opt[OWN_FRACTION] * m)
        n_own = 0
        for g in range(N_LABELS):
            if g != ref and counts[g] >= need:
                n_own += 1
        own = np.empty(n_own, np.int64)
        n_own = 0
        for g in range(N_LABELS):
            if g != ref and counts[g] >= need:
                own[n_own] = g
                n_own += 1
    base = np.ones(m)
    col = np.full(m, -1, np.int64)
    slot = np.full(N_LABELS, -1, np.int64)
    for j in range(len(own)):
        slot[own[j]] = k + j
    use_kernel = opt[KERNEL] != 0.0
    for j in range(m):
        if use_groups:
            col[j] = slot[labels[j]]
        if use_kernel:
            t = 1.0 - s[j]
            base[j] = t * t
    return idx[:m].copy(), u[:m].copy(), v[:m].copy(), w[:m].copy(), col, base, labels, own, k


@numba.njit(cache=True)
def irls(u, v, w, col, k, nu, base, start, robust, solves, opt, beta, M, r, tukey, scratch):
    """``solves`` weighted solves of the patch u, v, w (m,) with ``nu`` unknowns (``col``, k: see
    normal_equations) and kernel weights ``base`` (m,), starting from the robust weights ``start`` (m,)
    (ignored when not robust); each solve after the first is reweighted by Tukey's biweight of the
    previous residuals.

    Writes the last solution ``beta`` (nu,), its normal matrix M (nu, nu) (symmetric), the residual
    heights r (m,) and, when robust, the final residuals' Tukey weights ``tukey`` (m,). Returns the solves
    done, or −1 when a normal matrix is singular."""
    m = len(u)
    wts = np.empty(m)
    G = np.empty((nu + 1, nu + 1))
    A = np.empty((nu, nu))
    rhs = np.empty(nu)
    cur = start.copy()
    for it in range(solves):
        for i in range(m):
            wts[i] = base[i] * cur[i] if robust else base[i]
        normal_equations(u, v, w, wts, col, k, G)
        for a in range(nu):
            for b in range(a + 1):
                A[a, b] = G[a, b]
                A[b, a] = G[a, b]
                M[a, b] = G[a, b]
                M[b, a] = G[a, b]
            rhs[a] = G[nu, a]
        if not solve_lu(A, rhs, beta):
            return -1
        residuals(u, v, w, col, k, beta, r)
        if not robust:
            return it + 1
        tukey_weights(r, opt[TUKEY_C], opt[SCALE_FLOOR], cur, scratch)
    tukey[:] = cur
    return solves


@numba.njit(cache=True)
def plane_start(w, opt, out, scratch):
    """The robust start into ``out`` (m,): Tukey weights, with a loose constant (3 × tukey_c), of the
    patch heights w (m,) about their upper median."""
    m = len(w)
    scratch[:] = w
    h = w - kth_smallest(scratch, m // 2)
    tukey_weights(h, 3.0 * opt[TUKEY_C], opt[SCALE_FLOOR], out, scratch)


# --------------------------------------------------------------------------------------------------
# the fit


@numba.njit(cache=True)
def _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present):
    """out (OUT_SIZE,) from the pieces of a result."""
    out = np.zeros(OUT_SIZE)
    for j in range(5):
        out[OUT_POINTS + j] = ints[j]
    for j in range(4):
        out[OUT_RMSE + j] = floats[j]
    out[OUT_NORMAL : OUT_NORMAL + 3] = normal
    out[OUT_COEFFS : OUT_COEFFS + 6] = coeffs
    for a in range(4):
        for b in range(4):
            out[OUT_T + 4 * a + b] = T[a, b]
    out[OUT_TIP : OUT_TIP + 3] = tip_s
    out[OUT_OFFSETS : OUT_OFFSETS + N_LABELS] = offsets
    for g in range(N_LABELS):
        out[OUT_PRESENT + g] = 1.0 if present[g] else 0.0
    return out


_SIGNATURE = numba.types.Tuple((numba.int64, _F64))(
    numba.float64[:, :], _F64, _F64, _I64, numba.boolean, numba.boolean, _F64
)


@numba.njit(_SIGNATURE, cache=True, nogil=True)
def fit_height_field(P, tip, view, groups, quadric, use_groups, opt):
    """The robust local "quadric" (or "plane") fit at the tip: the whole algorithm of
    :mod:`backend.perception.fitting` for the points read.

    Args:
        P: (3, n) the points read (after the stride) in {b}, metres, with any strides (a view of the
            caller's cloud serves; it is only read).
        tip: (3,) probe tip in {b}, metres. view: (3,) unit direction out of the body in {b}.
        groups: (n,) labels 0..N_LABELS − 1 of P's points (read only when ``use_groups``).
        quadric: the quadric (True) or plane (False) model.
        opt: (N_OPTIONS,) from :func:`options_vector`.

    Returns:
        (status, out (OUT_SIZE,)): the status code and the result at the ``OUT_*`` slots (normal,
        coeffs, T_b_l, tip_on_surface_b and offsets are meaningful only when status is OK).
    """
    ints = np.zeros(5, np.int64)
    floats = np.zeros(4)
    normal = np.zeros(3)
    coeffs = np.zeros(6)
    T = np.eye(4)
    tip_s = np.zeros(3)
    offsets = np.zeros(N_LABELS)
    present = np.zeros(N_LABELS, np.bool_)
    n = P.shape[1]
    R = opt[R_M]
    robust = opt[ROBUST] != 0.0
    min_points = int(opt[MIN_POINTS])

    # the read check, then D (3, n): coordinates relative to the tip
    D = np.empty((3, n))
    lo, hi, bad = np.inf, -np.inf, 0
    for i in range(n):
        finite = True
        for a in range(3):
            x = P[a, i]
            D[a, i] = x
            if math.isfinite(x):
                lo = min(lo, x)
                hi = max(hi, x)
            else:
                finite = False
        if not finite:
            bad += 1
    if bad:
        ints[4] = bad
        return NON_FINITE, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    big = max(-lo, hi)
    if big > opt[MAX_ABS]:
        floats[2] = big
        return TOO_LARGE, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    for a in range(3):
        for i in range(n):
            D[a, i] -= tip[a]

    # first frame: principal axes of the points near the tip
    near = np.empty(n, np.int64)
    c = np.zeros(3)
    q = 0
    for i in range(n):
        if D[0, i] * D[0, i] + D[1, i] * D[1, i] + D[2, i] * D[2, i] <= opt[NEAR_R2]:
            near[q] = i
            q += 1
            for a in range(3):
                c[a] += D[a, i]
    if q < min_points:
        ints[4] = q
        return FEW_NEAR_TIP, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    for a in range(3):
        c[a] *= 1.0 / q
    C = np.zeros((3, 3))
    for j in range(q):
        i = near[j]
        d0, d1, d2 = D[0, i] - c[0], D[1, i] - c[1], D[2, i] - c[2]
        C[0, 0] += d0 * d0
        C[1, 0] += d1 * d0
        C[1, 1] += d1 * d1
        C[2, 0] += d2 * d0
        C[2, 1] += d2 * d1
        C[2, 2] += d2 * d2
    for a in range(3):
        for b in range(a + 1):
            C[a, b] *= 1.0 / q
            C[b, a] = C[a, b]
    evals, evecs = np.linalg.eigh(C)
    spread = math.sqrt(max(evals[1], 0.0))
    if spread < opt[MIN_SPREAD]:
        floats[2] = spread
        return ON_A_LINE, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    z = evecs[:, 0].copy()
    cos_view = z[0] * view[0] + z[1] * view[1] + z[2] * view[2]
    if cos_view < 0:
        z, cos_view = -z, -cos_view
    if cos_view < opt[COS_MAX_VIEW]:
        floats[2] = cos_view
        return PATCH_EDGE_ON, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    R_bl = frame(evecs[:, 2].copy(), z)

    # first pass, and the one-sheet refit of a quadric too curved for offsets
    solves = 1 + int(opt[MAX_ITER]) if robust else 1
    grouped = use_groups
    for attempt in range(2):
        idx, u, v, w, col, base, labels, own, k = select_patch(D, R_bl, quadric, groups, grouped, opt)
        m = len(idx)
        ints[0] = m
        if m < min_points:
            return FEW_IN_PATCH, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
        nu = k + len(own)
        beta, M = np.zeros(nu), np.eye(nu)
        r, tukey, scratch = np.empty(m), np.zeros(m), np.empty(m)
        start = np.ones(m)
        if robust:
            plane_start(w, opt, start, scratch)
        done = irls(u, v, w, col, k, nu, base, start, robust, solves, opt, beta, M, r, tukey, scratch)
        if done < 0:
            return SINGULAR, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
        if not (
            attempt == 0
            and quadric
            and len(own) > 0
            and kappa(beta, R) ** 3 * opt[R4] / 8 > opt[MAX_OFFSET_MISFIT]
        ):
            break
        grouped = False  # too curved for offsets to be told from the shape: one sheet

    # refine in the frame of the fitted normal
    nb = normal_b(beta, R_bl)
    if opt[REFINE] != 0.0 and nb[0] * R_bl[0, 2] + nb[1] * R_bl[1, 2] + nb[2] * R_bl[2, 2] < opt[COS_REFINE]:
        x0 = R_bl[:, 0].copy()
        p = x0[0] * nb[0] + x0[1] * nb[1] + x0[2] * nb[2]
        x = x0 - p * nb
        x = x / math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
        R_bl = frame(x, nb)
        carried = np.zeros(n)
        if robust:
            for j in range(m):
                carried[idx[j]] = tukey[j]
        idx, u, v, w, col, base, labels, own, k = select_patch(D, R_bl, quadric, groups, grouped, opt)
        m = len(idx)
        ints[0] = m
        if m < min_points:
            return FEW_IN_PATCH, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
        nu = k + len(own)
        beta, M = np.zeros(nu), np.eye(nu)
        r, tukey, scratch = np.empty(m), np.zeros(m), np.empty(m)
        start = np.empty(m)
        for j in range(m):
            start[j] = carried[idx[j]]
        done = irls(
            u, v, w, col, k, nu, base, start, robust, 2 if robust else 1, opt, beta, M, r, tukey, scratch
        )
        if done < 0:
            return SINGULAR, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    ints[2] = done

    # the final stats and checks
    if robust:  # inliers: the points with a nonzero final Tukey weight
        n_inl, ss = 0, 0.0
        for j in range(m):
            if tukey[j] > 0.0:
                n_inl += 1
                ss += r[j] * r[j]
        rms = math.sqrt(ss / n_inl) * R if n_inl else np.inf
    else:
        n_inl, ss = m, 0.0
        for j in range(m):
            ss += r[j] * r[j]
        rms = math.sqrt(ss / m) * R
    ints[1] = n_inl
    floats[0] = rms
    ev = np.linalg.eigvalsh(M)
    condition = ev[-1] / ev[0] if ev[0] > 0 else np.inf
    floats[1] = condition
    if not condition <= opt[MAX_CONDITION]:
        return ILL_CONDITIONED, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    if n_inl < min_points:
        return FEW_INLIERS, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    if n_inl < opt[MIN_INLIER_FRACTION] * m:
        return LOW_INLIER_FRACTION, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    if rms > opt[MAX_RMSE]:
        return HIGH_RMSE, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    normal[:] = normal_b(beta, R_bl)
    cos_fit = normal[0] * view[0] + normal[1] * view[1] + normal[2] * view[2]
    if cos_fit < opt[COS_MAX_VIEW]:
        floats[2] = cos_fit
        return FIT_EDGE_ON, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
    if quadric:  # refuse to extrapolate a curved surface's normal to a tip outside the data
        cnt = su = sv = suu = suv = svv = 0.0
        for j in range(m):
            if not robust or tukey[j] > 0.0:
                cnt += 1.0
                su += u[j]
                sv += v[j]
                suu += u[j] * u[j]
                suv += u[j] * v[j]
                svv += v[j] * v[j]
        cu, cv = su / cnt, sv / cnt
        a, b, d = suu / cnt - cu * cu, suv / cnt - cu * cv, svv / cnt - cv * cv
        det = a * d - b * b
        mahal = (
            math.sqrt(max((d * cu * cu - 2 * b * cu * cv + a * cv * cv) / det, 0.0)) if det > 0 else np.inf
        )
        if mahal > opt[MAX_TIP_OUTSIDE]:
            turn = kappa(beta, R) * math.hypot(cu, cv) * R
            if turn > opt[MAX_TURN]:
                floats[2], floats[3] = mahal, turn
                return EXTRAPOLATION, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)

    # the surface in metres, and the groups' sheets about the weighted mean sheet
    coeffs[0], coeffs[1], coeffs[2] = beta[0] * R, beta[1], beta[2]
    if quadric:
        inv_R = opt[INV_R]
        coeffs[3], coeffs[4], coeffs[5] = beta[3] * inv_R, beta[4] * inv_R, beta[5] * inv_R
    if grouped:
        ints[3] = 1
        d_label = np.zeros(N_LABELS)
        for j in range(len(own)):
            d_label[own[j]] = beta[k + j] * R
        w_label = np.zeros(N_LABELS)
        total = 0.0
        for j in range(m):
            wj = base[j] * tukey[j] if robust else base[j]
            w_label[labels[j]] += wj
            total += wj
            present[labels[j]] = True
        mean = 0.0
        for g in range(N_LABELS):
            mean += w_label[g] * d_label[g]
        mean /= total
        for g in range(N_LABELS):
            if present[g]:
                offsets[g] = d_label[g] - mean
        coeffs[0] += mean
    for a in range(3):
        for b in range(3):
            T[a, b] = R_bl[a, b]
        T[a, 3] = tip[a]
        tip_s[a] = tip[a] + coeffs[0] * R_bl[a, 2]
    return OK, _packed(ints, floats, normal, coeffs, T, tip_s, offsets, present)
