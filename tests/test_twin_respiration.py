"""Respiration: the truth normal tilts and the skin rises by the set amounts, at the set rate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.twin import Twin, load_scenario


def _trace(
    overrides: list[str], seconds: float, dt: float = 0.01
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # the body's motion does not depend on the physics step: integrate coarsely to keep this short
    tw = Twin(
        load_scenario("abdomen", ["respiration.variability=0.0", "robot.physics_dt_s=0.005", *overrides])
    )
    tw.place_probe(standoff_m=0.0)
    t, normals, points = [], [], []
    for _ in range(round(seconds / dt)):
        tw.step(dt, None)
        tr = tw.truth()
        t.append(tw.t)
        normals.append(tr.normal_b)
        points.append(tr.contact_b)
    return np.array(t), np.array(normals), np.array(points)


@pytest.mark.parametrize(
    ("shape", "tilt_deg", "lift_mm", "tol_deg"),
    # on the curved torso the still probe meets the skin a little further along (lift · sin(tilt)),
    # where the normal differs by that shift over the 0.66 m radius: < 0.05 deg here
    [("ellipsoid", 3.0, 10.0, 0.06), ("plane", 6.0, 14.0, 1e-6)],
)
def test_respiration_tilts_the_normal_and_lifts_the_skin_by_the_set_amount(
    shape: str, tilt_deg: float, lift_mm: float, tol_deg: float
) -> None:
    t, n, p = _trace(
        [
            f"body.shape={shape}",
            f"respiration.tilt_deg={tilt_deg}",
            f"respiration.lift_mm={lift_mm}",
            "respiration.rate_bpm=15",
        ],
        4.0,
    )
    n0 = n[0]  # t = 0 is the end of expiration
    angles = np.degrees(np.arccos(np.clip(n @ n0, -1.0, 1.0)))
    assert angles.max() == pytest.approx(tilt_deg, abs=tol_deg)
    rise = (p - p[0]) @ n0
    assert rise.max() == pytest.approx(lift_mm * 1e-3, abs=3e-4)
    peak = t[np.argmax(angles)]
    assert peak == pytest.approx(2.0, abs=0.02)  # inspiration peaks half a breath in (15 /min: 4 s)


def test_breathing_rate_and_the_still_pause() -> None:
    t, n, _ = _trace(["respiration.rate_bpm=20", "respiration.exponent=2"], 6.0)
    angles = np.degrees(np.arccos(np.clip(n @ n[0], -1.0, 1.0)))
    peaks = t[1:-1][(angles[1:-1] > angles[:-2]) & (angles[1:-1] >= angles[2:]) & (angles[1:-1] > 1.0)]
    assert np.diff(peaks) == pytest.approx([3.0], abs=0.02)  # 20 breaths a minute
    # sin^4: the body spends longer near end-expiration than near end-inspiration
    assert (angles < 0.2 * angles.max()).mean() > (angles > 0.8 * angles.max()).mean()


def test_no_respiration_keeps_the_body_still_and_variability_is_seeded() -> None:
    _, n, p = _trace(["respiration.enabled=false"], 1.0, dt=0.05)
    assert np.ptp(n, axis=0).max() == 0.0 and np.ptp(p, axis=0).max() == 0.0
    amps = []
    for seed in (1, 1, 2):
        tw = Twin(load_scenario("abdomen", [f"seed={seed}", "respiration.variability=0.2"]))
        amps.append([tw.patient.breathing.level(2.0 + 4.0 * k) for k in range(5)])  # the peaks of 5 breaths
    assert amps[0] == amps[1] and amps[0] != amps[2]
    assert len(set(np.round(amps[0], 9))) == 5 and all(0.5 <= a <= 1.5 for a in amps[0])
    assert math.isclose(
        Twin(load_scenario("abdomen", ["respiration.variability=0.0"])).patient.breathing.level(2.0), 1.0
    )


def test_body_pose_read_outs_follow_the_clock_and_are_copies() -> None:
    from drivers.twin.contact import truth_angles

    tw = Twin(load_scenario("abdomen", ["respiration.rate_bpm=15"]))
    tw.place_probe(standoff_m=-0.004, tilt_rad=0.1)
    poses = []
    for _ in range(3):
        tw.step(0.25, None)
        c, s, lift = tw.patient.breathing.pose(tw.t)
        expected = tw.patient.T_b_body0 @ np.array(  # the respiration motion, written out
            [[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, lift], [0, 0, 0, 1.0]]
        )
        T = tw.T_b_body()
        assert T == pytest.approx(expected, rel=0.0, abs=1e-15)
        T[:] = 0.0  # a copy: the twin's own pose is untouched
        snap = tw.snapshot()
        assert np.array_equal(snap.T_b_body, tw.T_b_body()) and snap.t == tw.t
        snap.T_b_p[:] = 0.0
        assert np.array_equal(tw.snapshot().T_b_body, tw.T_b_body()) and tw.T_b_p.any()
        poses.append(tw.T_b_body())
        # the truth is the numpy foot point of the tip and the angles of contact.truth_angles
        T_body_p = np.linalg.inv(poses[-1]) @ tw.T_b_p
        assert tw.T_body_p() == pytest.approx(T_body_p, rel=0.0, abs=1e-12)
        X, N, _ = tw.patient.skin_body.foot(T_body_p[:3, 3][None], iterations=4)
        tr = tw.truth()
        assert tr.normal_b == pytest.approx(poses[-1][:3, :3] @ N[0], rel=0.0, abs=1e-12)
        assert tr.contact_b == pytest.approx(poses[-1][:3, :3] @ X[0] + poses[-1][:3, 3], rel=0.0, abs=1e-12)
        assert (tr.tilt_rad, tr.inplane_rad) == pytest.approx(
            truth_angles(tw.T_b_p[:3, :3], tr.normal_b), rel=0.0, abs=1e-12
        )
        assert tr.in_contact and tr.force_n > 0.5
    assert not np.array_equal(poses[0], poses[1]) and not np.array_equal(poses[1], poses[2])  # it breathes
