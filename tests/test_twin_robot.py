"""The simulated FR3: URDF limits enforced, delayed and lagged velocity tracking, command timeout,
place_probe reaches its target, Jacobian consistent with the kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.twin import IKError, Twin, load_scenario

SERVO = ["robot.lag_s=0.015", "robot.delay_s=0.002", "robot.command_timeout_s=0.1"]


def _twin(*extra: str) -> Twin:
    return Twin(load_scenario("flat", [*SERVO, *extra]))


def test_velocity_and_position_limits_hold() -> None:
    tw = _twin()
    lo, hi, vmax = tw.kinematics.lower, tw.kinematics.upper, tw.kinematics.velocity_limit
    assert vmax == pytest.approx([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
    cmd = np.array([10.0, 0.0, 0.0, 10.0, 0.0, 0.0, -10.0])  # far beyond every limit
    peak = np.zeros(7)
    for _ in range(2000):
        tw.step(0.001, cmd)
        q, dq = tw.q, tw.dq
        peak = np.maximum(peak, np.abs(dq))
        assert np.all(q >= lo) and np.all(q <= hi)
        assert np.all(np.abs(dq) <= vmax + 1e-12)
    assert peak[0] == pytest.approx(vmax[0]) and peak[6] == pytest.approx(vmax[6])
    assert tw.q[3] == pytest.approx(hi[3]) and tw.dq[3] == 0.0  # joint 4 stopped at its upper limit
    assert tw.servo.limit_hits > 0


def test_velocity_tracking_has_delay_then_first_order_lag() -> None:
    tw = _twin()
    cmd = np.zeros(7)
    cmd[0] = 0.05  # small enough that the acceleration limit does not bind
    tw.step(0.001, cmd)
    assert tw.dq[0] == 0.0  # still in transit (2 ms delay)
    tw.step(0.001, None)
    assert tw.dq[0] == 0.0
    samples = []
    for _ in range(60):
        tw.step(0.001, None)
        samples.append(tw.dq[0])
    # the command acts from t = 2 ms; after k further 1 ms steps: 0.05 (1 - exp(-k dt / tau))
    k = np.arange(1, 61)
    assert samples == pytest.approx(0.05 * (1 - np.exp(-k * 0.001 / 0.015)), rel=1e-9)


def test_acceleration_limit_binds_on_large_steps() -> None:
    tw = _twin()
    cmd = np.zeros(7)
    cmd[1] = 1.0
    tw.step(0.001, cmd)
    tw.step(0.002, None)  # the command acts from the physics step that starts at 2 ms
    assert tw.dq[1] == pytest.approx(7.5 * 0.001)  # joint 2: 7.5 rad/s²
    tw.step(0.001, None)
    assert tw.dq[1] == pytest.approx(2 * 7.5 * 0.001)


def test_a_stale_command_counts_as_zero() -> None:
    tw = _twin()
    cmd = np.zeros(7)
    cmd[6] = 0.2
    tw.step(0.001, cmd)
    for _ in range(90):
        tw.step(0.001, None)
    moving = tw.dq[6]
    assert moving > 0.19
    for _ in range(200):
        tw.step(0.001, None)
    assert abs(tw.dq[6]) < 1e-4 * moving  # the command expired at 100 ms and the joint stopped


def test_stepping_coarsely_equals_stepping_finely() -> None:
    a, b = _twin(), _twin()
    cmd = np.array([0.1, -0.05, 0.02, 0.1, 0.0, -0.1, 0.2])
    a.step(0.005, cmd)
    b.step(0.001, cmd)
    for _ in range(4):
        b.step(0.001, None)
    assert a.t == b.t and np.array_equal(a.q, b.q) and np.array_equal(a.dq, b.dq)
    with pytest.raises(ValueError, match="dt must be"):
        a.step(0.0, None)
    with pytest.raises(ValueError, match="7 finite joint velocities"):
        a.step(0.001, np.zeros(6))


@pytest.fixture(scope="module")
def scene_twins() -> dict[str, Twin]:
    return {name: Twin(load_scenario(name)) for name in ("flat", "abdomen", "forearm", "phantom")}


@pytest.mark.parametrize("scene", ["flat", "abdomen", "forearm", "phantom"])
@pytest.mark.parametrize("tilt_deg", [-40.0, 0.0, 25.0, 40.0])
def test_place_probe_reaches_the_target(scene_twins: dict[str, Twin], scene: str, tilt_deg: float) -> None:
    tw = scene_twins[scene]
    standoff = 0.01
    tw.place_probe(tilt_rad=math.radians(tilt_deg), standoff_m=standoff)
    tr = tw.truth()
    target = tw.target_b()
    assert math.degrees(tr.tilt_rad) == pytest.approx(tilt_deg, abs=1e-3)
    assert abs(math.degrees(tr.inplane_rad)) < 1e-3
    assert np.allclose(tw.T_b_p[:3, 3], target + standoff * tr.normal_b, atol=1e-5)
    assert np.allclose(tr.contact_b, target, atol=1e-5)
    q = tw.q
    assert np.all(q >= tw.kinematics.lower) and np.all(q <= tw.kinematics.upper)
    assert not tr.in_contact and tr.force_n == 0.0
    # the array lies along the body's x axis (a transverse view) when the probe is not tilted
    if tilt_deg == 0.0:
        x_p = tw.T_b_p[:3, 0]
        assert x_p @ tw.T_b_body()[:3, 0] == pytest.approx(1.0, abs=1e-6)


def test_place_probe_refuses_what_it_cannot_do() -> None:
    tw = _twin()
    with pytest.raises(ValueError, match="not over the body"):
        tw.place_probe(point_on_skin_b=np.array([0.5, 0.6, 0.15]))
    with pytest.raises(ValueError, match="tilt_rad"):
        tw.place_probe(tilt_rad=math.radians(85))
    far = np.eye(4)
    far[:3, 3] = [1.5, 0.0, 0.3]
    with pytest.raises(IKError, match="best residual"):
        tw.kinematics.solve_ik(far, [tw.q], q_rest=tw.q, max_iter=50)


def test_jacobian_matches_finite_differences() -> None:
    tw = _twin()
    tw.place_probe(tilt_rad=0.3)
    q = tw.q
    J = tw.kinematics.jacobian_p(q)
    eps = 1e-7
    T0 = tw.kinematics.T_b_p(q)
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        T1 = tw.kinematics.T_b_p(q + dq)
        v = (T1[:3, 3] - T0[:3, 3]) / eps
        dR = (T1[:3, :3] - T0[:3, :3]) / eps @ T0[:3, :3].T
        w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
        assert J[:3, j] == pytest.approx(v, abs=1e-5)
        assert J[3:, j] == pytest.approx(w, abs=1e-5)


def test_truth_angles_match_the_tilt_convention() -> None:
    from drivers.twin.contact import truth_angles
    from drivers.twin.geometry import frame_from_z_x, rot_x, rot_y

    rng = np.random.default_rng(3)
    poses = []
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        R0 = frame_from_z_x(-n, rng.normal(size=3))
        tilt, inplane = rng.uniform(-1.2, 1.2), rng.uniform(-0.8, 0.8)
        assert truth_angles(R0 @ rot_x(tilt), n) == pytest.approx((tilt, 0.0), abs=1e-12)
        assert truth_angles(R0 @ rot_y(inplane), n) == pytest.approx((0.0, inplane), abs=1e-12)
        poses.append((R0 @ rot_x(tilt) @ rot_y(inplane), n))
    # the backend measures its tilt the same way (probe z against the normal, about probe x)
    geometry = pytest.importorskip("backend.control.geometry")
    for R, n in poses:
        assert truth_angles(R, n) == pytest.approx(geometry.tilt_angles(R[:, 2], n, R[:, 0]), abs=1e-12)
