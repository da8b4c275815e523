"""The simulated twin as the calibration bench: the procedures drive it directly on its simulated clock.

How the arm moves: the procedure asks for a probe pose; the robot reaches it with its own model (the
URDF with the base calibration's tool, inverse kinematics of :class:`drivers.twin.robot.Fr3Kinematics`),
so the true arm lands where its kinematic errors put it, as a real FR3 would. The joint positions are
set directly (the motion between poses is not simulated), then the arm rests ``SETTLE_S`` on the
simulated clock before the robot state and the images are read, and once more one camera period
after (the "robot moving" check compares the two). The pivot is the exception: a divot holds the
true tip, so its poses are solved on the twin's true arm with the true tool (that is what the divot
does physically); the procedure still only reads the encoders.

What the procedures read: the encoders (the flange pose is the URDF's forward kinematics of them) and
the colour images with their intrinsics. The twin's truth (:meth:`TwinBench.truth`) is read only to
score a result, never to compute one; the twin's true mounting comes from the nominal file
(``static/calibration/default.json``), never from the calibration being improved.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bus.calibration import Calibration
from bus.messages import RgbdFrame
from omnitilt.calibrate import _se3
from omnitilt.calibrate._board import BoardSpec

SCENE = "flat"  # a rigid plate on the table: the board lies on it, the divot is in it
CALIBRATION_MODE = "1280x720"  # the D405 mode the images are taken in (extrinsics do not depend on it)
SETTLE_S = 0.3  # rest after each move before reading, s (simulated)
BOARD_LIFT_M = 0.002  # the board's thickness: its face above the plate, m
DIVOT_OFFSET_B_M = (0.0, 0.12, 0.0)  # the divot beside the board, from the plate's target point, m
# Estimate: a conical divot centres the probe's face within ≈ 0.1 mm per seating (σ per axis, m)
DIVOT_SEAT_M = 0.0001


@dataclass(frozen=True)
class Capture:
    """What one stop reads: the flange pose before and after the images (4, 4) each, the joint
    velocities (7,) rad/s, and the camera frames (empty when not asked for)."""

    T_b_f_before: np.ndarray
    T_b_f_after: np.ndarray
    dq: np.ndarray
    frames: tuple[RgbdFrame, ...]


@dataclass(frozen=True)
class Truth:
    """The twin's hidden truth, for scoring: T_f_p, T_p_cl, T_cl_cr (4, 4) each."""

    T_f_p: np.ndarray
    T_p_cl: np.ndarray
    T_cl_cr: np.ndarray

    @property
    def T_f_cl(self) -> np.ndarray:
        return self.T_f_p @ self.T_p_cl


class TwinBench:
    """The twin of scene ``flat`` with a board on the plate, for one seed.

    profile: the twin's error profile; sets: scenario overrides (``cameras.mode`` defaults to
    ``CALIBRATION_MODE``); base: the calibration the procedure starts from (its tool is the robot's
    tool for moving; its flange link names the flange).
    """

    def __init__(self, profile: str, sets: list[str], seed: int, spec: BoardSpec, base: Calibration) -> None:
        from drivers.twin import Twin, load_scenario
        from drivers.twin.board import TableBoard
        from drivers.twin.robot import Fr3Kinematics

        scenario = load_scenario(
            SCENE, [f"cameras.mode={CALIBRATION_MODE}", *sets, f"seed={seed}"], profile=profile
        )
        self.twin = Twin(scenario)
        self.arm = Fr3Kinematics(base.T_f_p, base.flange_link)  # the robot's own model with its tool
        self.flange_model = Fr3Kinematics(np.eye(4), base.flange_link)
        self.plate_b = self.twin.target_b()
        R = np.diag([1.0, -1.0, -1.0])  # face up: board z (into the board) along −z_b
        centre = self.plate_b + np.array([0.0, 0.0, BOARD_LIFT_M])
        T_b_bd = np.eye(4)
        T_b_bd[:3, :3] = R
        T_b_bd[:3, 3] = centre - R @ spec.centre_bd
        self.board = TableBoard(spec.squares, spec.square_m, spec.marker_m, spec.dictionary, T_b_bd)
        self.divot_b = self.plate_b + np.array(DIVOT_OFFSET_B_M)
        self._q_rest = np.array(scenario.robot.q_start)
        self._seat = np.random.default_rng(np.random.SeedSequence([seed, 710]))

    @property
    def t(self) -> float:
        """The twin's simulated clock, s."""
        return self.twin.t

    @property
    def board_centre_b(self) -> np.ndarray:
        """(3,) the board's face centre in {b}, m (where the procedure aims the cameras; a bench would
        measure it roughly by hand: the solvers do not use it)."""
        return self.plate_b + np.array([0.0, 0.0, BOARD_LIFT_M])

    def show_board(self, shown: bool) -> None:
        self.twin.place_board(self.board if shown else None)

    def move(self, T_b_p: np.ndarray) -> str | None:
        """Move the probe to ``T_b_p`` (4, 4) with the robot's own model; the reason when it cannot."""
        return self._set(self.arm, T_b_p)

    def pivot_to(self, T_b_p_true: np.ndarray) -> str | None:
        """Put the true tip and axis at ``T_b_p_true`` (4, 4): the divot holds the tip, within its
        seating error (``DIVOT_SEAT_M`` per axis, drawn per pose from the stream (seed, 710))."""
        T = np.array(T_b_p_true, dtype=float)
        T[:3, 3] += self._seat.normal(0.0, DIVOT_SEAT_M, 3)
        return self._set(self.twin.kinematics, T)

    def _set(self, kinematics, T_b_p: np.ndarray) -> str | None:
        from drivers.twin import IKError

        try:
            q = kinematics.solve_ik(T_b_p, [self.twin.q, self._q_rest], q_rest=self._q_rest)
        except IKError as exc:
            return f"unreachable: {exc}"
        self.twin.set_joint_positions(q)
        return None

    def capture(self, *, images: bool) -> Capture:
        """Rest, read the state, take the images (``images``), read the state again one camera period
        later."""
        tw = self.twin
        tw.step(SETTLE_S, np.zeros(7))
        before = self.flange_model.T_b_p(tw.robot_state().q)
        state = tw.robot_state()
        frames = tuple(tw.camera_frames()) if images else ()
        tw.step(1.0 / tw.camera_hz, None)
        after = self.flange_model.T_b_p(tw.robot_state().q)
        return Capture(before, after, state.dq, frames)

    def truth(self) -> Truth:
        tw = self.twin
        return Truth(
            tw.T_f_p_true, tw.T_p_c_true["left"], _se3.inv(tw.T_p_c_true["left"]) @ tw.T_p_c_true["right"]
        )


def error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between an estimated and the true (4, 4) transform."""
    mm, deg = _se3.difference(truth, estimate)
    return mm, deg if math.isfinite(deg) else math.nan
