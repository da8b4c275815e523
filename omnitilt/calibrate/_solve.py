"""The calibration solvers: pure maths over board views and flange poses (no I/O, no clock).

- :func:`solve_stereo`: T_cl_cr from views of the board seen by both cameras at once: the per-view
  PnP poses give a first estimate (T_cl_bd · T_cr_bd⁻¹, averaged), then one least-squares problem over
  T_cl_cr and every view's board pose minimises the reprojection error of all corners in both images
  (the intrinsics stay the factory values).
- :func:`solve_hand_eye`: T_f_cl (left camera on the flange) from the board fixed in {b} seen while
  the flange moves: OpenCV's hand-eye solver (Park's method) per camera for a start, then a joint
  least-squares refinement over T_f_cl and the board pose T_b_bd of every corner in both cameras
  (the right camera through T_cl_cr, held fixed).
- :func:`solve_pivot`: the probe tip in the flange frame, p_f (3,), and the divot in {b}, p_b (3,),
  from flange poses pivoting about the divot: the linear least squares ``R_i p_f − p_b = −t_i``.
- :func:`half_split_spread`: how far the solution moves between disjoint halves of the views.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from omnitilt.calibrate import _se3
from omnitilt.calibrate._board import BoardView

MAX_EVALUATIONS = 100  # a refinement that has not converged by then stops (its residual shows it)


@dataclass(frozen=True)
class StereoSolution:
    """T_cl_cr (4, 4); rms_px: reprojection RMS of all corners; view_rms_px: (n,) per view (both
    images of the view together); initial_T_cl_cr: the averaged per-view PnP estimate."""

    T_cl_cr: np.ndarray
    rms_px: float
    view_rms_px: np.ndarray
    initial_T_cl_cr: np.ndarray


@dataclass(frozen=True)
class HandEyeView:
    """One robot pose: T_b_f (4, 4) the flange in {b} (the robot's own kinematics of its encoders) and
    the board as each camera saw it there (None: rejected or not seen)."""

    T_b_f: np.ndarray
    left: BoardView | None
    right: BoardView | None


@dataclass(frozen=True)
class HandEyeSolution:
    """T_f_cl (4, 4) the left camera in the flange frame; T_b_bd (4, 4) the board in {b};
    rms_px / view_rms_px (n,): reprojection RMS overall and per robot pose; initial_T_f_cl: OpenCV's
    hand-eye estimate before the joint refinement."""

    T_f_cl: np.ndarray
    T_b_bd: np.ndarray
    rms_px: float
    view_rms_px: np.ndarray
    initial_T_f_cl: np.ndarray


@dataclass(frozen=True)
class PivotSolution:
    """p_f (3,) the tip in the flange frame (m); p_b (3,) the divot in {b} (m); residuals_m (n,): per
    pose, the distance between where that pose puts the tip and the divot; rms_m their RMS."""

    p_f: np.ndarray
    p_b: np.ndarray
    residuals_m: np.ndarray
    rms_m: float


def _rms(r: np.ndarray) -> float:
    """RMS of the point distances of a residual vector of (u, v) pairs."""
    return float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2.0)) if r.size else float("nan")


def solve_stereo(pairs: Sequence[tuple[BoardView, BoardView]]) -> StereoSolution:
    """T_cl_cr from ``pairs`` of (left, right) views taken at the same instant (at least 2)."""
    if len(pairs) < 2:
        raise ValueError(f"stereo needs at least 2 views seen by both cameras, got {len(pairs)}")
    T0 = _se3.mean_transform([lv.T_c_bd @ _se3.inv(rv.T_c_bd) for lv, rv in pairs])
    x0 = np.concatenate([_se3.to_vector(T0), *(_se3.to_vector(lv.T_c_bd) for lv, _ in pairs)])
    sizes = [2 * (len(lv.ids) + len(rv.ids)) for lv, rv in pairs]

    def residuals(x: np.ndarray) -> np.ndarray:
        T_cr_cl = _se3.inv(_se3.from_vector(x[:6]))
        out = []
        for i, (lv, rv) in enumerate(pairs):
            T_cl_bd = _se3.from_vector(x[6 + 6 * i : 12 + 6 * i])
            out.append((_se3.project(lv.K, T_cl_bd, lv.object_bd) - lv.image_px).ravel())
            out.append((_se3.project(rv.K, T_cr_cl @ T_cl_bd, rv.object_bd) - rv.image_px).ravel())
        return np.concatenate(out)

    fit = least_squares(residuals, x0, x_scale="jac", method="lm", max_nfev=MAX_EVALUATIONS * x0.size)
    r = fit.fun
    bounds = np.cumsum([0, *sizes])
    view_rms = np.array([_rms(r[a:b]) for a, b in itertools.pairwise(bounds)])
    return StereoSolution(_se3.from_vector(fit.x[:6]), _rms(r), view_rms, T0)


def _opencv_hand_eye(T_b_f: Sequence[np.ndarray], T_c_bd: Sequence[np.ndarray]) -> np.ndarray:
    """(4, 4) T_f_c from OpenCV's hand-eye solver (Park) for one camera (at least 3 poses)."""
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in T_b_f],
        [T[:3, 3] for T in T_b_f],
        [T[:3, :3] for T in T_c_bd],
        [T[:3, 3] for T in T_c_bd],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = np.asarray(t).ravel()
    return out


def solve_hand_eye(views: Sequence[HandEyeView], T_cl_cr: np.ndarray) -> HandEyeSolution:
    """T_f_cl and T_b_bd from robot poses with the board fixed in {b}; ``T_cl_cr`` (4, 4) the stereo
    calibration. Needs at least 3 poses seen by one camera."""
    starts = []
    for side, to_left in (("left", np.eye(4)), ("right", _se3.inv(T_cl_cr))):
        used = [v for v in views if getattr(v, side) is not None]
        if len(used) >= 3:
            T_f_c = _opencv_hand_eye([v.T_b_f for v in used], [getattr(v, side).T_c_bd for v in used])
            starts.append(T_f_c @ to_left)
    if not starts:
        raise ValueError("hand-eye needs at least 3 robot poses in which one camera saw the board")
    T0 = _se3.mean_transform(starts)
    T_b_bd0 = _se3.mean_transform(
        [v.T_b_f @ T0 @ v.left.T_c_bd for v in views if v.left is not None]
        or [v.T_b_f @ T0 @ T_cl_cr @ v.right.T_c_bd for v in views if v.right is not None]
    )
    T_cr_cl = _se3.inv(T_cl_cr)
    T_f_b = [_se3.inv(v.T_b_f) for v in views]

    def per_view(x: np.ndarray) -> list[np.ndarray]:
        T_cl_f = _se3.inv(_se3.from_vector(x[:6]))
        T_b_bd = _se3.from_vector(x[6:])
        out = []
        for v, Tfb in zip(views, T_f_b):
            T_cl_bd = T_cl_f @ Tfb @ T_b_bd
            parts = []
            if v.left is not None:
                parts.append((_se3.project(v.left.K, T_cl_bd, v.left.object_bd) - v.left.image_px).ravel())
            if v.right is not None:
                T_cr_bd = T_cr_cl @ T_cl_bd
                parts.append((_se3.project(v.right.K, T_cr_bd, v.right.object_bd) - v.right.image_px).ravel())
            out.append(np.concatenate(parts) if parts else np.zeros(0))
        return out

    x0 = np.concatenate([_se3.to_vector(T0), _se3.to_vector(T_b_bd0)])
    fit = least_squares(
        lambda x: np.concatenate(per_view(x)), x0, x_scale="jac", method="lm", max_nfev=MAX_EVALUATIONS * 13
    )
    view_rms = np.array([_rms(r) for r in per_view(fit.x)])
    return HandEyeSolution(
        _se3.from_vector(fit.x[:6]), _se3.from_vector(fit.x[6:]), _rms(fit.fun), view_rms, T0
    )


def solve_pivot(T_b_f: Sequence[np.ndarray]) -> PivotSolution:
    """The tip p_f and the divot p_b from flange poses (4, 4) pivoting about one point (at least 3,
    with the flange turned about two axes)."""
    n = len(T_b_f)
    if n < 3:
        raise ValueError(f"pivot calibration needs at least 3 flange poses, got {n}")
    A = np.zeros((3 * n, 6))
    b = np.zeros(3 * n)
    for i, T in enumerate(T_b_f):
        A[3 * i : 3 * i + 3, :3] = T[:3, :3]
        A[3 * i : 3 * i + 3, 3:] = -np.eye(3)
        b[3 * i : 3 * i + 3] = -T[:3, 3]
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    res = (A @ x - b).reshape(n, 3)
    d = np.linalg.norm(res, axis=1)
    return PivotSolution(x[:3], x[3:], d, float(np.sqrt(np.mean(d**2))))


def half_split_spread(
    n: int, solve: Callable[[list[int]], np.ndarray], splits: int, rng: np.random.Generator
) -> tuple[float, float]:
    """The largest difference (mm, deg) between the (4, 4) solutions ``solve(indices)`` of the two
    halves of ``splits`` random splits of the views 0 … n−1 into disjoint halves."""
    worst_mm, worst_deg = 0.0, 0.0
    for _ in range(splits):
        order = rng.permutation(n)
        a, b = sorted(order[: n // 2].tolist()), sorted(order[n // 2 :].tolist())
        mm, deg = _se3.difference(solve(a), solve(b))
        worst_mm, worst_deg = max(worst_mm, mm), max(worst_deg, deg)
    return worst_mm, worst_deg


def rotation_spread_deg(Rs: Sequence[np.ndarray]) -> float:
    """How well the rotations (3, 3) about the first excite every axis: the smallest singular value
    (deg) of the stack of their relative rotation vectors, over √n. Near 0: all turned about one axis
    (hand-eye and pivot are then ill-conditioned)."""
    R0 = Rs[0]
    v = np.array([cv2.Rodrigues(np.ascontiguousarray(R0.T @ R))[0].ravel() for R in Rs[1:]])
    if len(v) < 3:
        return 0.0
    return float(np.degrees(np.linalg.svd(v, compute_uv=False)[-1]) / np.sqrt(len(v)))
