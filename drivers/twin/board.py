"""A ChArUco calibration board lying on the table, as the twin's cameras see it.

The board frame {bd} is OpenCV's ChArUco object frame: origin at the board's outer top-left corner
(of the chessboard area), x along the ``squares_x`` columns, y along the ``squares_y`` rows, z into
the board (the printed face is seen from −z). The printed sheet adds a white margin of ``margin_m``
around the chessboard area. The board is a thin rigid plate: it changes the colour image only (its
few millimetres of thickness are not in the depth image), and it is drawn wherever its plane is
nearer to the camera than whatever the depth ray cast hit (skin, table or probe housing).

Rendering: the board's texture (``pixels_per_m``) is warped by the plane's homography into an image
supersampled ``SUPERSAMPLE``× per axis, lightly blurred (the optics), averaged down to the camera's
pixels, shaded and given white noise from its own seeded stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

SUPERSAMPLE = 2  # the board is warped at this many samples per camera pixel and axis
OPTICS_BLUR_PX = 0.6  # Gaussian σ of the lens blur, in camera pixels
WHITE_GREY = 215.0  # the printed paper's grey level seen by the camera at 10 cm
BLACK_GREY = 25.0  # the printed ink
DIM_PER_M = 1.2  # brightness falls by this fraction per metre of depth (as the other surfaces dim)
NOISE_GREY = 2.0  # σ of the colour noise on the board, grey levels


@dataclass(frozen=True)
class TableBoard:
    """A ChArUco board at ``T_b_bd`` (4, 4), {bd} in {b}.

    squares: (columns, rows) of chessboard squares; square_m, marker_m: the square's and the ArUco
    marker's side (m); dictionary: the name of an OpenCV predefined ArUco dictionary
    (``cv2.aruco.DICT_*``); margin_m: the white border of the printed sheet (m); pixels_per_m: the
    texture's resolution.
    """

    squares: tuple[int, int]
    square_m: float
    marker_m: float
    dictionary: str
    T_b_bd: np.ndarray
    margin_m: float = 0.01
    pixels_per_m: float = 8000.0

    def __post_init__(self) -> None:
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"board dictionary {self.dictionary!r} is not an OpenCV cv2.aruco.DICT_* name")
        if not (0.0 < self.marker_m < self.square_m <= 0.2):
            raise ValueError(
                f"board sizes must satisfy 0 < marker_m ({self.marker_m}) < square_m ({self.square_m}) <= 0.2 m"
            )
        T = np.asarray(self.T_b_bd, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_b_bd must be a finite (4, 4) transform, got shape {T.shape}")
        texture = _texture(self)
        object.__setattr__(self, "T_b_bd", T)
        object.__setattr__(self, "_texture", texture)

    @property
    def size_m(self) -> tuple[float, float]:
        """(x, y) extent of the chessboard area, m."""
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m

    def texture_to_board(self) -> np.ndarray:
        """(3, 3) from texture pixel coordinates (u, v, 1) (OpenCV convention: pixel centres at integer
        coordinates) to board-plane coordinates (x, y, 1) in {bd}, metres."""
        s, m = self.pixels_per_m, self.margin_m
        return np.array([[1.0 / s, 0.0, 0.5 / s - m], [0.0, 1.0 / s, 0.5 / s - m], [0.0, 0.0, 1.0]])

    def paint(
        self,
        color: np.ndarray,
        depth_z: np.ndarray,
        K: np.ndarray,
        T_c_bd: np.ndarray,
        rng: np.random.Generator,
    ) -> None:
        """Draw the board into ``color`` (H, W, 3) uint8 in place.

        depth_z: (H, W) float32 depth (m, along the optical axis) of what the ray cast hit, inf where
        nothing; K: (3, 3) the camera's intrinsics; T_c_bd: (4, 4) {bd} in the camera optical frame;
        rng: the frame's board noise stream (drawn from only when the board is in view).
        """
        H, W = depth_z.shape
        R, t = T_c_bd[:3, :3], T_c_bd[:3, 3]
        normal_c = R[:, 2]
        if float(normal_c @ t) <= 0.0:  # the camera is behind the board's printed face
            return
        A = np.column_stack([R[:, 0], R[:, 1], t]) @ self.texture_to_board()
        S = np.array(
            [
                [SUPERSAMPLE, 0.0, 0.5 * (SUPERSAMPLE - 1)],
                [0.0, SUPERSAMPLE, 0.5 * (SUPERSAMPLE - 1)],
                [0, 0, 1.0],
            ]
        )
        Hs = S @ K @ A
        size = (W * SUPERSAMPLE, H * SUPERSAMPLE)
        tex = self._texture  # type: ignore[attr-defined]
        grey = cv2.warpPerspective(
            tex, Hs, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0
        )
        cover = (grey >= 0.0).astype(np.float32)
        grey = np.where(cover > 0, grey, 0.0).astype(np.float32)
        sigma = OPTICS_BLUR_PX * SUPERSAMPLE
        grey = cv2.GaussianBlur(grey, (0, 0), sigma)
        cover = cv2.GaussianBlur(cover, (0, 0), sigma)
        grey = cv2.resize(grey, (W, H), interpolation=cv2.INTER_AREA)
        cover = cv2.resize(cover, (W, H), interpolation=cv2.INTER_AREA)
        z_board = self._plane_depth(K, R, t, H, W)
        visible = (cover > 1e-3) & (z_board > 0.0) & (z_board < depth_z)
        if not visible.any():
            return
        with np.errstate(invalid="ignore", divide="ignore"):
            value = grey / np.maximum(cover, 1e-6)
        shade = np.clip(1.0 - DIM_PER_M * (z_board - 0.1), 0.3, 1.2)
        value = (BLACK_GREY + (WHITE_GREY - BLACK_GREY) * value) * shade
        value = value + rng.standard_normal(value.shape, dtype=np.float32) * NOISE_GREY
        alpha = np.where(visible, np.clip(cover, 0.0, 1.0), 0.0)[..., None]
        out = (1.0 - alpha) * color.astype(np.float32) + alpha * value[..., None]
        color[...] = np.clip(np.round(out), 0, 255).astype(np.uint8)

    @staticmethod
    def _plane_depth(K: np.ndarray, R: np.ndarray, t: np.ndarray, H: int, W: int) -> np.ndarray:
        """(H, W) depth z (m) at which each pixel's ray meets the board plane (inf: parallel or behind)."""
        n = R[:, 2]
        d = float(n @ t)
        Kinv = np.linalg.inv(K)
        # n · (z · K⁻¹ [u, v, 1]) = d  →  z = d / (n · K⁻¹ [u, v, 1])
        a = n @ Kinv  # (3,)
        u = np.arange(W, dtype=np.float32)
        v = np.arange(H, dtype=np.float32)
        denom = a[0] * u[None, :] + a[1] * v[:, None] + a[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = d / denom
        return np.where(np.isfinite(z) & (z > 0), z, np.inf).astype(np.float32)


def _texture(board: TableBoard) -> np.ndarray:
    """(rows, cols) float32 reflectance in [0, 1] of the printed sheet (1 white, 0 ink)."""
    sx, sy = board.squares
    cv_board = cv2.aruco.CharucoBoard(
        (sx, sy),
        board.square_m,
        board.marker_m,
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)),
    )
    s = board.pixels_per_m
    inner = (round(sx * board.square_m * s), round(sy * board.square_m * s))
    margin = round(board.margin_m * s)
    if not math.isclose(inner[0], sx * board.square_m * s, abs_tol=1e-6) or not math.isclose(
        margin, board.margin_m * s, abs_tol=1e-6
    ):
        raise ValueError(
            f"pixels_per_m {s} must put a whole number of texture pixels in each square ({board.square_m} m) "
            f"and in the margin ({board.margin_m} m)"
        )
    image = cv_board.generateImage(
        (inner[0] + 2 * margin, inner[1] + 2 * margin), marginSize=margin, borderBits=1
    )
    return (image.astype(np.float32) / 255.0).copy()
