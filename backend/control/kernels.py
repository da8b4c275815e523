"""Compiled numeric core of the twist-to-joint-velocity mapping (numba, compiled once and cached on disk).

:mod:`backend.control.mapping` runs once or twice per 1 ms control period on a 6 × 7 Jacobian and
7-vectors, where numpy's per-call overhead is most of the cost. These kernels do the same arithmetic in
one call each, with the formulas and the order of operations of that module's docstrings:

- :func:`damped_solve_into`: J† x with the adaptive damping, from one symmetric eigen-decomposition of the
  smaller Gram matrix (J Jᵀ for a wide J, Jᵀ J for a tall one), J† x = Jᵀ V diag(1/(w + λ²)) Vᵀ x.
- :func:`solve_into`: the whole :meth:`~backend.control.mapping.TwistMapper.solve` (position-velocity
  bounds, the joint-locking loop with its re-solves on the free columns, the velocity saturation and the
  scaling into the bounds).
- :func:`rate_limit_into`: the common-scale limit on the change of a joint velocity command.

Each has one explicit signature on float64 C-contiguous arrays (inputs typed read-only, so writeable and
read-only arrays both match), so one compilation serves every call and a wrongly typed argument raises
``TypeError`` instead of compiling a second version. The first import on a fresh install compiles them
(seconds); then the machine code is loaded from the cache next to this module.

The eigen-decomposition of the (at most 7 × 7) Gram matrix is a cyclic Jacobi iteration written here:
on matrices this small it costs a fraction of a LAPACK call's overhead. Eigenvectors may differ in sign
from another solver's, which the formula does not see; the results agree with any other symmetric
eigen-solver to rounding. NaN propagates the way numpy's ``maximum`` /
``minimum`` / ``max`` propagate it, so a non-finite input still gives a non-finite command.

Results go into caller-provided buffers (returning fresh arrays from a kernel costs more than the
arithmetic). The layout of :func:`solve_into`'s ``out`` is given by the ``OUT_*`` slots below.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_F64 = numba.float64[::1]
_F64_2D = numba.float64[:, ::1]
_RO = numba.types.Array(numba.float64, 1, "C", readonly=True)
_RO_2D = numba.types.Array(numba.float64, 2, "C", readonly=True)
_B1 = numba.boolean[::1]

# rows of the (6, 7) ``limits`` argument of solve_into
LIM_Q_MIN, LIM_Q_MAX, LIM_DQ_MAX, LIM_DDQ_BRAKE, LIM_Q_FREE_LO, LIM_Q_FREE_HI = range(6)
# entries of the (4,) ``scalars`` argument of solve_into
SC_STOP_MARGIN, SC_SLOW_ZONE, SC_SIGMA_THRESHOLD, SC_DAMPING_MAX = range(4)
# slots of solve_into's ``out`` (OUT_SIZE,): three (7,) vectors, then the scalars
OUT_DQ = slice(0, 7)
OUT_LO = slice(7, 14)
OUT_HI = slice(14, 21)
OUT_SIGMA_MIN = 21
OUT_DAMPING = 22
OUT_MANIPULABILITY = 23
OUT_SCALE = 24
OUT_FREE = 25  # 1.0 when q lies where the bounds are ±dq_max (lo, hi then hold -dq_max, dq_max)
OUT_SIZE = 26

LOCK_TOLERANCE = 1e-12  # rad/s a solution may exceed a position bound before its joint is locked
RATE_ROUNDING = 1e-9  # relative excess over the rate limit that still passes unchanged


@numba.njit(numba.float64(numba.float64, numba.float64), cache=True, error_model="numpy")
def _np_max(a: float, b: float) -> float:
    """numpy's ``maximum`` on two floats: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@numba.njit(numba.float64(numba.float64, numba.float64), cache=True, error_model="numpy")
def _np_min(a: float, b: float) -> float:
    """numpy's ``minimum`` on two floats: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


@numba.njit(numba.float64(numba.float64, numba.float64, numba.float64), cache=True, error_model="numpy")
def adaptive_damping(sigma_min: float, threshold: float, damping_max: float) -> float:
    """Damping λ for the pseudo-inverse: 0 while σ_min ≥ threshold, rising to damping_max as σ_min → 0.

    λ² = damping_max² (1 - (σ_min / threshold)²) below the threshold (continuous at the threshold).
    """
    if sigma_min >= threshold:
        return 0.0
    r = sigma_min / threshold
    return damping_max * math.sqrt(1.0 - r * r)


JACOBI_MAX_SWEEPS = 30  # cyclic sweeps; a 6 × 6 Gram matrix converges in about 6


@numba.njit(cache=True, error_model="numpy")
def _jacobi_eigh(G: np.ndarray, w: np.ndarray, V: np.ndarray) -> None:
    """Eigen-decomposition of the symmetric G (k, k) by cyclic Jacobi rotations (G is overwritten).

    Writes the eigenvalues ascending to w (k,) and the unit eigenvectors to the columns of V (k, k), so
    that G = V diag(w) Vᵀ. A pair (p, q) is rotated while |G_pq| > ε √|G_pp G_qq| (the relative
    criterion, under which the small eigenvalues of a graded matrix come out to rounding of themselves).
    """
    k = G.shape[0]
    eps = 2.220446049250313e-16
    for i in range(k):
        for j in range(k):
            V[i, j] = 1.0 if i == j else 0.0
    for _ in range(JACOBI_MAX_SWEEPS):
        rotated = False
        for p in range(k - 1):
            for q in range(p + 1, k):
                apq = G[p, q]
                if abs(apq) <= eps * math.sqrt(abs(G[p, p] * G[q, q])) or abs(apq) < 1e-300:
                    continue
                rotated = True
                tau = (G[q, q] - G[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(tau) + math.sqrt(1.0 + tau * tau))
                if tau < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = t * c
                for r in range(k):  # G ← G R on columns p, q
                    grp, grq = G[r, p], G[r, q]
                    G[r, p] = c * grp - s * grq
                    G[r, q] = s * grp + c * grq
                for r in range(k):  # G ← Rᵀ G on rows p, q
                    gpr, gqr = G[p, r], G[q, r]
                    G[p, r] = c * gpr - s * gqr
                    G[q, r] = s * gpr + c * gqr
                G[p, q] = 0.0
                G[q, p] = 0.0
                for r in range(k):
                    vrp, vrq = V[r, p], V[r, q]
                    V[r, p] = c * vrp - s * vrq
                    V[r, q] = s * vrp + c * vrq
        if not rotated:
            break
    for i in range(k):
        w[i] = G[i, i]
    for i in range(k - 1):  # ascending order, eigenvectors with their eigenvalues
        j_min = i
        for j in range(i + 1, k):
            if w[j] < w[j_min]:
                j_min = j
        if j_min != i:
            w[i], w[j_min] = w[j_min], w[i]
            for r in range(k):
                V[r, i], V[r, j_min] = V[r, j_min], V[r, i]


@numba.njit(cache=True, error_model="numpy")
def _damped_solve(
    J: np.ndarray, x: np.ndarray, threshold: float, damping_max: float, y: np.ndarray
) -> tuple[float, float, float]:
    """y (n,) ← J† x for J (m, n), x (m,); returns (σ_min, λ, manipulability Πσ) (the body of
    :func:`damped_solve_into`, typed by its callers).

    σ_min = √(max(w_min, 0)) and Πσ = √(max(Π w, 0)) from the eigenvalues w (ascending) of the smaller Gram
    matrix; λ = :func:`adaptive_damping` (σ_min, threshold, damping_max).
    """
    m, n = J.shape
    wide = n >= m
    k = m if wide else n
    G = np.empty((k, k))
    if wide:
        for i in range(m):
            for j in range(m):
                acc = 0.0
                for col in range(n):
                    acc += J[i, col] * J[j, col]
                G[i, j] = acc
    else:
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for r in range(m):
                    acc += J[r, i] * J[r, j]
                G[i, j] = acc
    w = np.empty(k)
    V = np.empty((k, k))
    _jacobi_eigh(G, w, V)
    sigma_min = math.sqrt(max(w[0], 0.0))
    lam = adaptive_damping(sigma_min, threshold, damping_max)
    lam2 = lam * lam
    prod = 1.0
    for i in range(k):
        prod *= w[i]
    # b = the right-hand side in the Gram space: x (wide) or Jᵀ x (tall)
    b = np.empty(k)
    if wide:
        for i in range(m):
            b[i] = x[i]
    else:
        for i in range(n):
            acc = 0.0
            for r in range(m):
                acc += J[r, i] * x[r]
            b[i] = acc
    # c = Vᵀ b / d, then z = V c
    c = np.empty(k)
    for j in range(k):
        acc = 0.0
        for i in range(k):
            acc += b[i] * V[i, j]
        c[j] = acc / (w[j] + lam2 if lam > 0.0 else w[j])
    z = np.empty(k)
    for i in range(k):
        acc = 0.0
        for j in range(k):
            acc += V[i, j] * c[j]
        z[i] = acc
    if wide:
        for col in range(n):
            acc = 0.0
            for r in range(m):
                acc += J[r, col] * z[r]
            y[col] = acc
    else:
        for i in range(n):
            y[i] = z[i]
    return sigma_min, lam, math.sqrt(max(prod, 0.0))


@numba.njit(cache=True, error_model="numpy")
def _scale_into_bounds(dq: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """dq ← dq · s with the largest s in [0, 1] that puts lo ≤ dq ≤ hi (in place); returns s."""
    n = dq.shape[0]
    any_out = False
    s = 1.0
    for i in range(n):  # the bounds above, then below, as the numpy form takes its minima
        if dq[i] > hi[i]:
            any_out = True
            r = hi[i] / dq[i]
            s = r if r < s else s
    for i in range(n):
        if dq[i] < lo[i]:
            any_out = True
            r = lo[i] / dq[i]
            s = r if r < s else s
    if not any_out:
        return 1.0
    s = s if s > 0.0 else 0.0
    for i in range(n):
        dq[i] = dq[i] * s
    return s


@numba.njit(
    numba.types.UniTuple(numba.float64, 3)(_RO_2D, _RO, numba.float64, numba.float64, _F64),
    cache=True,
    error_model="numpy",
)
def damped_solve_into(
    J: np.ndarray, x: np.ndarray, threshold: float, damping_max: float, y: np.ndarray
) -> tuple[float, float, float]:
    """y (n,) ← J† x for J (m, n), x (m,); returns (σ_min, λ, manipulability Πσ).

    σ_min = √(max(w_min, 0)) and Πσ = √(max(Π w, 0)) from the eigenvalues w (ascending) of the smaller Gram
    matrix; λ = :func:`adaptive_damping` (σ_min, threshold, damping_max).
    """
    return _damped_solve(J, x, threshold, damping_max, y)


@numba.njit(numba.void(_RO, _RO_2D, _RO, _RO_2D, _RO, _F64, _B1), cache=True, error_model="numpy")
def solve_into(
    q: np.ndarray,
    J: np.ndarray,
    twist: np.ndarray,
    limits: np.ndarray,
    scalars: np.ndarray,
    out: np.ndarray,
    locked: np.ndarray,
) -> None:
    """The whole twist-to-joint-velocity mapping for q (7,) rad, J (6, 7), twist (6,) [v; w] in {b}.

    ``limits`` (6, 7) holds the rows ``LIM_*`` (q_min, q_max rad, dq_max rad/s, ddq_brake rad/s², and the
    range q_free_lo..q_free_hi where the bounds are ±dq_max); ``scalars`` (4,) the ``SC_*`` entries
    (stop_margin, slow_zone rad; sigma_threshold, damping_max). Writes dq, lo, hi, σ_min, λ,
    manipulability, scale and the free flag to ``out`` (OUT_SIZE,) at the ``OUT_*`` slots and the locked
    joints to ``locked`` (7,).
    """
    nj = 7
    q_min, q_max, dq_max = limits[LIM_Q_MIN], limits[LIM_Q_MAX], limits[LIM_DQ_MAX]
    ddq_brake = limits[LIM_DDQ_BRAKE]
    stop_margin, slow_zone = scalars[SC_STOP_MARGIN], scalars[SC_SLOW_ZONE]
    threshold, damping_max = scalars[SC_SIGMA_THRESHOLD], scalars[SC_DAMPING_MAX]
    dq = out[0:7]
    lo = out[7:14]
    hi = out[14:21]
    sigma_min, damping, manip = _damped_solve(J, twist, threshold, damping_max, dq)
    free_zone = True
    for i in range(nj):
        if not (q[i] >= limits[LIM_Q_FREE_LO, i] and q[i] <= limits[LIM_Q_FREE_HI, i]):
            free_zone = False
    for i in range(nj):
        locked[i] = False
    lam = damping
    if free_zone:
        for i in range(nj):
            lo[i] = -dq_max[i]
            hi[i] = dq_max[i]
    else:
        ramp = 1.0 / (slow_zone - stop_margin)
        for i in range(nj):
            d_up = _np_max(q_max[i] - q[i] - stop_margin, 0.0)
            d_dn = _np_max(q[i] - q_min[i] - stop_margin, 0.0)
            up = _np_min(dq_max[i] * _np_min(d_up * ramp, 1.0), math.sqrt((2.0 * ddq_brake[i]) * d_up))
            dn = _np_min(dq_max[i] * _np_min(d_dn * ramp, 1.0), math.sqrt((2.0 * ddq_brake[i]) * d_dn))
            lo[i] = -dn
            hi[i] = up
        # lock the joints the solution drives through their bound, worst first, re-solving on the rest
        fixed = np.zeros(nj)
        for _ in range(6):
            worst = -1
            worst_over = -math.inf
            for i in range(nj):
                over = _np_max(dq[i] - hi[i], lo[i] - dq[i])
                limited = hi[i] < dq_max[i] or lo[i] > -dq_max[i]
                if limited and not locked[i] and over > LOCK_TOLERANCE and over > worst_over:
                    worst, worst_over = i, over
            if worst < 0:
                break
            locked[worst] = True
            v = dq[worst]
            v = v if v > lo[worst] else lo[worst]  # max(lo, dq) then min(hi, ·), as Python's max/min
            fixed[worst] = v if v < hi[worst] else hi[worst]
            n_free = 0
            for i in range(nj):
                n_free += not locked[i]
            Jf = np.empty((6, n_free))
            rest = np.empty(6)
            for r in range(6):
                acc = 0.0
                c = 0
                for i in range(nj):
                    if locked[i]:
                        acc += J[r, i] * fixed[i]
                    else:
                        Jf[r, c] = J[r, i]
                        c += 1
                rest[r] = twist[r] - acc
            y = np.empty(n_free)
            _, lam, _ = _damped_solve(Jf, rest, threshold, damping_max, y)
            c = 0
            for i in range(nj):
                if locked[i]:
                    dq[i] = fixed[i]
                else:
                    dq[i] = y[c]
                    c += 1
    # saturate the joint velocities with one common scale, then scale into the position bounds
    s_v = 1.0
    any_over = False
    for i in range(nj):
        a = abs(dq[i])
        if a > dq_max[i]:
            any_over = True
            r = dq_max[i] / a
            s_v = r if r < s_v else s_v
    if any_over:
        for i in range(nj):
            dq[i] = dq[i] * s_v
    s_b = _scale_into_bounds(dq, lo, hi)
    out[OUT_SIGMA_MIN] = sigma_min
    out[OUT_DAMPING] = damping if damping >= lam else lam
    out[OUT_MANIPULABILITY] = manip
    out[OUT_SCALE] = s_v * s_b
    out[OUT_FREE] = 1.0 if free_zone else 0.0


@numba.njit(numba.float64(_RO, _RO, _RO, numba.float64, _F64), cache=True, error_model="numpy")
def rate_limit_into(
    dq: np.ndarray, dq_prev: np.ndarray, ddq_max: np.ndarray, dt: float, out: np.ndarray
) -> float:
    """The scale s in (0, 1] of the change dq - dq_prev (n,) that keeps every |change_i| ≤ ddq_max_i · dt.

    Returns 1.0 (``out`` untouched) when the largest change is within the limit up to RATE_ROUNDING (or
    is NaN, as numpy's ``max`` gives NaN and NaN > 1 is false); otherwise writes dq_prev + s (dq - dq_prev)
    to ``out`` (n,) and returns s < 1.
    """
    n = dq.shape[0]
    use = -math.inf
    for i in range(n):
        u = abs(dq[i] - dq_prev[i]) / (ddq_max[i] * dt)
        use = _np_max(use, u)
    if not use > 1.0 + RATE_ROUNDING:
        return 1.0
    s = 1.0 / use
    for i in range(n):
        out[i] = dq_prev[i] + s * (dq[i] - dq_prev[i])
    return s
