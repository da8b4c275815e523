"""Equations 7–9 against hand-worked cases and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend.control import (
    ControlInputError,
    desired_axis,
    direct_axis,
    orientation_law,
    relative_rotation,
    tilt_angles,
)
from backend.control.geometry import rotation_angle

PROPS = settings(deadline=None, max_examples=40, derandomize=True)

unit_vectors = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False) for _ in range(3)])
    .map(np.array)
    .filter(lambda v: np.linalg.norm(v) > 0.2)
    .map(lambda v: v / np.linalg.norm(v))
)
angles = st.floats(-math.radians(80), math.radians(80), allow_nan=False)


def test_relative_rotation_hand_case_tilt_about_x() -> None:
    # normal +z, probe axis tilted 30° from -z toward +y: k = (-n × a)/|.| = -x... worked by hand:
    # -n = (0,0,-1), a = (0, sin30, -cos30); -n × a = (0·(-cos30) - (-1)·sin30, ..., 0) = (sin30, 0, 0)
    n = np.array([0.0, 0.0, 1.0])
    a = np.array([0.0, 0.5, -math.sqrt(3) / 2])
    R = relative_rotation(n, a)
    expected = np.array(
        [
            [1.0, 0.0, 0.0],
            [0.0, math.cos(math.pi / 6), -math.sin(math.pi / 6)],
            [0.0, math.sin(math.pi / 6), math.cos(math.pi / 6)],
        ]
    )
    np.testing.assert_allclose(R, expected, atol=1e-12)
    np.testing.assert_allclose(R @ -n, a, atol=1e-12)


def test_relative_rotation_aligned_and_opposite() -> None:
    n = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(relative_rotation(n, -n), np.eye(3), atol=1e-12)
    R = relative_rotation(n, n + np.array([1e-13, 0.0, 0.0]))
    np.testing.assert_allclose(R @ -n, n, atol=1e-9)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert rotation_angle(R) == pytest.approx(math.pi)
    # the axis chosen for a ≈ n_s is orthogonal to n_s
    w, V = np.linalg.eig(R)
    axis = np.real(V[:, np.argmin(np.abs(w - 1.0))])
    assert abs(axis @ n) < 1e-9


def test_desired_axis_hand_case_moving_normal() -> None:
    # lock 20° about x with a flat normal, then the surface turns 10° about x: a_des turns with it
    n0 = np.array([0.0, 0.0, 1.0])
    a0 = direct_axis(n0, np.array([1.0, 0.0, 0.0]), math.radians(20))
    R = relative_rotation(n0, a0)
    n1 = np.array([0.0, -math.sin(math.radians(10)), math.cos(math.radians(10))])
    a1 = desired_axis(R, n1)
    # rotation by 30° about x of -z: (0, sin 30, -cos 30)
    np.testing.assert_allclose(a1, [0.0, 0.5, -math.sqrt(3) / 2], atol=1e-12)


def test_direct_axis_and_tilt_angles_hand_case() -> None:
    n = np.array([0.0, 0.0, 1.0])
    x = np.array([1.0, 0.0, 0.0])
    # positive tilt about probe x rotates -z toward +y (Rot_x(θ) · (0,0,-1) = (0, sin θ, -cos θ))
    a = direct_axis(n, x, math.radians(25))
    np.testing.assert_allclose(a, [0.0, math.sin(math.radians(25)), -math.cos(math.radians(25))], atol=1e-12)
    tilt, inplane = tilt_angles(a, n, x)
    assert math.degrees(tilt) == pytest.approx(25.0)
    assert inplane == pytest.approx(0.0, abs=1e-12)
    # in-plane 10° about the probe y tips the axis toward +x
    a2 = direct_axis(n, x, 0.0, math.radians(10))
    np.testing.assert_allclose(a2, [math.sin(math.radians(10)), 0.0, -math.cos(math.radians(10))], atol=1e-12)


def test_orientation_law_hand_cases() -> None:
    z = np.array([0.0, 0.0, -1.0])
    x = np.array([1.0, 0.0, 0.0])
    a_des = np.array([0.0, math.sin(0.1), -math.cos(0.1)])
    w = orientation_law(z, a_des, x, x, 2.0, 3.0)
    # a × a_des = (0,0,-1) × (0, s, -c) = (0·(-c) - (-1)·s, 0, 0) = (s, 0, 0): rotate about +x
    np.testing.assert_allclose(w, [2.0 * math.sin(0.1), 0.0, 0.0], atol=1e-12)
    # pure axial error of 0.2 rad about a = -z: x_des = Rot_{-z}(0.2) x = (cos .2, -sin .2, 0)
    x_des = np.array([math.cos(0.2), -math.sin(0.2), 0.0])
    w = orientation_law(z, z, x, x_des, 2.0, 3.0)
    # e_ax = x × x_des = (0, 0, -sin .2); e_ax · a = sin .2 → ω = 3 sin(.2) a
    np.testing.assert_allclose(w, 3.0 * math.sin(0.2) * z, atol=1e-12)


def test_inputs_are_checked() -> None:
    with pytest.raises(ControlInputError, match="non-zero"):
        relative_rotation(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ControlInputError, match="parallel"):
        direct_axis(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), 0.1)
    with pytest.raises(ControlInputError, match=r"\(3, 3\)"):
        desired_axis(np.eye(4), np.array([0.0, 0.0, 1.0]))


@PROPS
@given(unit_vectors, unit_vectors)
def test_relative_rotation_round_trips(n: np.ndarray, a: np.ndarray) -> None:
    R = relative_rotation(n, a)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(desired_axis(R, n), a, atol=1e-9)
    # the rotation angle is the angle between -n and a (the axis is orthogonal to n)
    assert rotation_angle(R) == pytest.approx(math.acos(np.clip(-n @ a, -1, 1)), abs=1e-6)


@PROPS
@given(unit_vectors, unit_vectors, st.floats(0, 2 * math.pi), st.floats(0, math.pi / 2))
def test_desired_axis_stays_unit(n: np.ndarray, a: np.ndarray, phi: float, tilt: float) -> None:
    R = relative_rotation(n, a)
    # any other normal: a_des stays unit
    n2 = np.array([math.sin(tilt) * math.cos(phi), math.sin(tilt) * math.sin(phi), math.cos(tilt)])
    assert np.linalg.norm(desired_axis(R, n2)) == pytest.approx(1.0)


@PROPS
@given(unit_vectors, unit_vectors, angles, angles)
def test_direct_axis_round_trips_through_tilt_angles(
    n: np.ndarray, x: np.ndarray, tilt: float, inplane: float
) -> None:
    if abs(x @ n) > 0.95:
        return
    a = direct_axis(n, x, tilt, inplane)
    assert np.linalg.norm(a) == pytest.approx(1.0)
    t2, i2 = tilt_angles(a, n, x)
    assert t2 == pytest.approx(tilt, abs=1e-9)
    assert i2 == pytest.approx(inplane, abs=1e-9)
    # the total angle from -n is acos(cos tilt · cos inplane)
    assert math.acos(np.clip(-n @ a, -1, 1)) == pytest.approx(
        math.acos(math.cos(tilt) * math.cos(inplane)), abs=1e-7
    )


@PROPS
@given(unit_vectors, unit_vectors)
def test_orientation_law_turns_toward_target(a: np.ndarray, a_des: np.ndarray) -> None:
    if a @ a_des < -0.99:
        return
    x = np.cross(a, np.array([0.3, 0.5, 0.8]))
    if np.linalg.norm(x) < 0.1:
        return
    x /= np.linalg.norm(x)
    w = orientation_law(a, a_des, x, x, 4.0, 0.0)
    # the rate of change of a under ω is ω × a; it reduces the angle to a_des
    assert (np.cross(w, a) @ a_des) >= -1e-12
