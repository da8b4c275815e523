"""The calibration maths on synthetic data with known answers: pivot, stereo and hand-eye solvers
recover the transforms they were generated from; the consistency figures see bad geometry."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from omnitilt.calibrate import _se3, _solve
from omnitilt.calibrate._board import BoardDetector, BoardSpec, BoardView, ViewRules, robot_moving

K = np.array([[640.0, 0.0, 639.5], [0.0, 640.0, 359.5], [0.0, 0.0, 1.0]])
PIXEL_NOISE = 0.05  # px, about what the twin's ChArUco corners show
SPEC = BoardSpec()


def _random_T(rng: np.random.Generator, angle_rad: float, shift_m: float) -> np.ndarray:
    axis = rng.standard_normal(3)
    x = np.concatenate([axis / np.linalg.norm(axis) * angle_rad, rng.standard_normal(3) * shift_m])
    return _se3.from_vector(x)


def _board_points() -> np.ndarray:
    nx, ny = SPEC.squares
    g = np.array([(i * SPEC.square_m, j * SPEC.square_m, 0.0) for j in range(1, ny) for i in range(1, nx)])
    return g


def _view(camera: str, T_c_bd: np.ndarray, rng: np.random.Generator) -> BoardView:
    X = _board_points()
    uv = _se3.project(K, T_c_bd, X) + rng.normal(0.0, PIXEL_NOISE, (len(X), 2))
    return BoardView(camera, np.arange(len(X)), X, uv, K, T_c_bd, 0.0, 0.0)


def _looking_at_board(rng: np.random.Generator, distance_m: float = 0.2) -> np.ndarray:
    """A camera pose T_c_bd with the board centred ahead at ``distance_m``, turned up to 25°."""
    T = _random_T(rng, math.radians(rng.uniform(0, 25)), 0.0)
    T[:3, 3] = -T[:3, :3] @ SPEC.centre_bd + np.array([0.0, 0.0, distance_m])
    return T


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_se3_vector_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = _random_T(rng, rng.uniform(0, math.pi - 0.01), 0.5)
    assert _se3.difference(T, _se3.from_vector(_se3.to_vector(T))) < (1e-9, 1e-6)
    assert np.allclose(_se3.inv(T) @ T, np.eye(4), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.0005))
def test_pivot_recovers_the_tip_and_its_residual_reflects_the_noise(seed: int, noise_m: float) -> None:
    rng = np.random.default_rng(seed)
    p_f = rng.uniform(-0.05, 0.05, 3) + np.array([0.0, 0.0, 0.2])
    p_b = rng.uniform(-0.2, 0.2, 3) + np.array([0.5, 0.0, 0.2])
    poses = []
    for _ in range(16):
        T = _random_T(rng, math.radians(rng.uniform(10, 40)), 0.0)
        T[:3, 3] = p_b - T[:3, :3] @ p_f + rng.normal(0.0, noise_m, 3)
        poses.append(T)
    sol = _solve.solve_pivot(poses)
    assert np.linalg.norm(sol.p_f - p_f) <= 1e-9 + 6.0 * noise_m
    assert sol.rms_m <= 1e-9 + 3.0 * noise_m
    if noise_m > 1e-4:
        assert sol.rms_m > 0.2 * noise_m  # the residual sees the noise


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_stereo_recovers_T_cl_cr(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # the right camera beside the left one, both converging on a point 0.2 m ahead (± a few degrees)
    side = rng.uniform(0.05, 0.12)
    T_cl_cr = _se3.from_vector(np.array([0.0, -math.atan2(side, 0.2), 0.0, side, 0.0, 0.0]))
    T_cl_cr = T_cl_cr @ _random_T(rng, math.radians(3), 0.003)
    pairs = []
    for _ in range(8):
        T_cl_bd = _looking_at_board(rng)
        pairs.append((_view("left", T_cl_bd, rng), _view("right", _se3.inv(T_cl_cr) @ T_cl_bd, rng)))
    # the per-view PnP poses the solver starts from: off by a little, as a single view's PnP is
    pairs = [
        (
            BoardView(
                lv.camera_id,
                lv.ids,
                lv.object_bd,
                lv.image_px,
                K,
                lv.T_c_bd @ _random_T(rng, 0.01, 0.001),
                0,
                0,
            ),
            rv,
        )
        for lv, rv in pairs
    ]
    sol = _solve.solve_stereo(pairs)
    mm, deg = _se3.difference(T_cl_cr, sol.T_cl_cr)
    assert mm < 0.2 and deg < 0.05, (mm, deg)  # 8 views at 0.05 px: ≈ 0.05 mm, 0.015° typical
    assert sol.rms_px < 2 * PIXEL_NOISE


def test_hand_eye_recovers_the_camera_on_the_flange_and_sees_inconsistent_poses() -> None:
    rng = np.random.default_rng(4)
    T_f_cl = _random_T(rng, 0.5, 0.08)
    T_cl_cr = _random_T(rng, 0.8, 0.06)
    T_b_bd = _random_T(rng, 0.1, 0.0)
    T_b_bd[:3, 3] = [0.5, 0.0, 0.15]
    views = []
    for _ in range(12):
        T_cl_bd = _looking_at_board(rng)
        T_b_f = T_b_bd @ _se3.inv(T_cl_bd) @ _se3.inv(T_f_cl)
        views.append(
            _solve.HandEyeView(
                T_b_f, _view("left", T_cl_bd, rng), _view("right", _se3.inv(T_cl_cr) @ T_cl_bd, rng)
            )
        )
    sol = _solve.solve_hand_eye(views, T_cl_cr)
    mm, deg = _se3.difference(T_f_cl, sol.T_f_cl)
    assert mm < 0.1 and deg < 0.05, (mm, deg)
    assert sol.rms_px < 2 * PIXEL_NOISE
    # flange poses 1 mm / 0.2° off (an arm without kinematic calibration): the residual shows it
    bad = [
        _solve.HandEyeView(v.T_b_f @ _random_T(rng, math.radians(0.2), 0.001), v.left, v.right) for v in views
    ]
    assert _solve.solve_hand_eye(bad, T_cl_cr).rms_px > 5 * PIXEL_NOISE


def test_half_split_spread_and_rotation_spread() -> None:
    rng = np.random.default_rng(1)
    same = [np.eye(4)] * 10
    assert _solve.half_split_spread(10, lambda idx: same[idx[0]], 3, rng) == (0.0, 0.0)
    about_one_axis = [
        _se3.from_vector(np.array([0.0, 0.0, a, 0, 0, 0]))[:3, :3] for a in np.linspace(0, 1, 10)
    ]
    about_all = [_random_T(rng, 0.4, 0.0)[:3, :3] for _ in range(10)]
    assert _solve.rotation_spread_deg(about_one_axis) < 1e-6
    assert _solve.rotation_spread_deg(about_all) > 5.0


def test_view_rejections_name_their_reason() -> None:
    rules = ViewRules()
    detector = BoardDetector(SPEC, rules)
    blank = np.full((240, 320, 3), 128, dtype=np.uint8)
    assert detector.view("left", blank, K) == "board not found"
    T = np.eye(4)
    moved = T.copy()
    moved[0, 3] = 0.001
    assert robot_moving(rules, np.zeros(7), T, T) is None
    assert "robot moving" in robot_moving(rules, np.full(7, 0.01), T, T)
    assert "flange moved" in robot_moving(rules, np.zeros(7), T, moved)
