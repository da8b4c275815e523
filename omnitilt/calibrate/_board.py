"""The ChArUco board and what one camera image tells about it: corner detection, the board's pose by
PnP with the camera's fixed (factory) intrinsics, and the reasons a view is rejected.

Board frame {bd}: OpenCV's ChArUco object frame (origin at the chessboard area's top-left outer
corner, x along the columns, y along the rows, z into the board).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from omnitilt.calibrate import _se3


@dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board: ``squares`` (columns, rows), ``square_m`` and ``marker_m`` (m) and the
    OpenCV ArUco dictionary name. The default is a 7 × 5 board of 20 mm squares with 15 mm markers."""

    squares: tuple[int, int] = (7, 5)
    square_m: float = 0.020
    marker_m: float = 0.015
    dictionary: str = "DICT_4X4_50"

    def cv_board(self) -> Any:
        """The ``cv2.aruco.CharucoBoard`` of this spec."""
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"board dictionary {self.dictionary!r} is not an OpenCV cv2.aruco.DICT_* name")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square_m, self.marker_m, dictionary)

    @property
    def corners(self) -> int:
        """Number of inner chessboard corners (the ChArUco corners)."""
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    @property
    def centre_bd(self) -> np.ndarray:
        """(3,) the board's centre in {bd}, m."""
        return np.array([0.5 * self.squares[0] * self.square_m, 0.5 * self.squares[1] * self.square_m, 0.0])

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["squares"] = list(self.squares)
        d["type"] = "charuco"
        return d


@dataclass(frozen=True)
class ViewRules:
    """When a view is good enough to use.

    min_corners: ChArUco corners needed; max_obliquity_deg: largest angle between the camera's optical
    axis and the board's normal; max_rms_px: largest reprojection RMS of the view's own PnP pose;
    max_joint_speed_rad_s: the fastest joint while the images are taken; max_pose_change_mm /
    max_pose_change_deg: the largest flange motion between the robot states read before and after.
    """

    min_corners: int = 8
    max_obliquity_deg: float = 60.0
    max_rms_px: float = 0.5
    max_joint_speed_rad_s: float = 1e-3
    max_pose_change_mm: float = 0.05
    max_pose_change_deg: float = 0.01


@dataclass(frozen=True)
class BoardView:
    """The board seen in one camera image.

    ids: (n,) ChArUco corner ids; object_bd: (n, 3) those corners in {bd} (m); image_px: (n, 2) where
    they were detected (px); K: (3, 3) the intrinsics; T_c_bd: (4, 4) the PnP pose of {bd} in the
    camera; rms_px: reprojection RMS of that pose; obliquity_deg: angle between the optical axis and
    the board normal.
    """

    camera_id: str
    ids: np.ndarray
    object_bd: np.ndarray
    image_px: np.ndarray
    K: np.ndarray
    T_c_bd: np.ndarray
    rms_px: float
    obliquity_deg: float


class BoardDetector:
    """ChArUco detection and PnP for one board spec and its rules."""

    def __init__(self, spec: BoardSpec, rules: ViewRules) -> None:
        self.spec = spec
        self.rules = rules
        self.board = spec.cv_board()
        self._detector = cv2.aruco.CharucoDetector(self.board)

    def view(self, camera_id: str, color: np.ndarray, K: np.ndarray) -> BoardView | str:
        """The board in one RGB image ``color`` (H, W, 3) uint8 seen with intrinsics K (3, 3), or the
        reason it cannot be used ("board not found", "too few corners ...", "too oblique ...",
        "poor fit ...")."""
        gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        corners, ids, _, marker_ids = self._detector.detectBoard(gray)
        if marker_ids is None or len(marker_ids) == 0:
            return "board not found"
        n = 0 if ids is None else len(ids)
        if n < self.rules.min_corners:
            return f"too few corners: {n} < {self.rules.min_corners}"
        obj, img = self.board.matchImagePoints(corners, ids)
        obj = obj.reshape(-1, 3).astype(np.float64)
        img = img.reshape(-1, 2).astype(np.float64)
        K = np.asarray(K, dtype=np.float64)
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return "board pose not found (PnP failed)"
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
        T = _se3.from_vector(np.concatenate([rvec.ravel(), tvec.ravel()]))
        rms = float(np.sqrt(np.mean(np.sum((_se3.project(K, T, obj) - img) ** 2, axis=1))))
        obliquity = math.degrees(math.acos(min(1.0, abs(float(T[2, 2])))))
        if obliquity > self.rules.max_obliquity_deg:
            return f"too oblique: {obliquity:.1f} deg > {self.rules.max_obliquity_deg:g} deg"
        if rms > self.rules.max_rms_px:
            return f"poor fit: reprojection RMS {rms:.3f} px > {self.rules.max_rms_px:g} px"
        return BoardView(camera_id, ids.ravel().astype(int), obj, img, K, T, rms, obliquity)


def robot_moving(
    rules: ViewRules, dq: np.ndarray, T_b_f_before: np.ndarray, T_b_f_after: np.ndarray
) -> str | None:
    """The reason a capture is refused because the robot moved ("robot moving ..."), or None.

    dq: (7,) joint velocities read with the images (rad/s); T_b_f_before, T_b_f_after: (4, 4) the
    flange poses read before and after the images."""
    speed = float(np.max(np.abs(dq)))
    if speed > rules.max_joint_speed_rad_s:
        return f"robot moving: joint speed {speed:.4f} rad/s > {rules.max_joint_speed_rad_s:g} rad/s"
    mm, deg = _se3.difference(T_b_f_before, T_b_f_after)
    if mm > rules.max_pose_change_mm or deg > rules.max_pose_change_deg:
        return (
            f"robot moving: flange moved {mm:.3f} mm / {deg:.4f} deg during the capture "
            f"(limits {rules.max_pose_change_mm:g} mm / {rules.max_pose_change_deg:g} deg)"
        )
    return None
