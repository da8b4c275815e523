"""The per-frame-pair perception pipeline: mask → deproject → fuse (eq. 2) → fit (eqs. 3–5).

:class:`Perception` is what the backend calls at camera rate. It is deterministic and holds no state
between calls beyond its configuration and calibration; ``timings`` measure the stages' compute time
and never influence a result.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from backend.perception.deprojection import deproject_pixels, grid_pixels
from backend.perception.errors import InvalidInput, PerceptionError, TooFewPoints
from backend.perception.fitting import MODELS, FitOptions, SurfaceFit, fit_with_options
from backend.perception.fusion import check_pose, fuse
from backend.perception.indentation import Footprint, IndentationConfig, refit
from backend.perception.masking import MaskConfig, expand_grid, mask_grid
from bus.calibration import Calibration
from bus.messages import RgbdFrame

CAMERAS = ("left", "right")
STAGES = ("mask", "deproject", "fuse", "fit")


@dataclass(frozen=True)
class PerceptionConfig:
    """Configuration of :class:`Perception`.

    mask: depth and colour thresholds (:class:`MaskConfig`).
    fit: options of the surface fit (:class:`FitOptions`).
    model: "quadric", "plane" or "nearest".
    stride: pixel stride of the colour test and of deprojection (4 on 848×480 keeps ≈ 1.3 mm point
        spacing at 14 cm and the whole pipeline within a few milliseconds).
    max_points_per_camera: budget of deprojected points per camera (thinned by a fixed index step).
    display_points: at most this many fused points (with colours) are returned for display.
    camera_offsets: label each fused point with its camera (0 left, 1 right) so the "quadric" and
        "plane" fits solve one surface plus a height offset per camera (``fit_surface``'s ``groups``):
        an unknown calibration error between the cameras then shifts the sheets, not the normal.
        False fits one sheet through both clouds. "nearest" always fits one plane.
    indentation: the indentation-aware refit of "quadric" and "plane" fits
        (:mod:`backend.perception.indentation`): the normal of the skin without the dimple the probe
        presses in. Needs the calibration's probe footprint when enabled.
    """

    mask: MaskConfig = field(default_factory=MaskConfig)
    fit: FitOptions = field(default_factory=FitOptions)
    model: str = "quadric"
    stride: int = 4
    max_points_per_camera: int = 40000
    display_points: int = 8000
    camera_offsets: bool = True
    indentation: IndentationConfig = field(default_factory=IndentationConfig)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise InvalidInput(f"perception model {self.model!r} is not one of {list(MODELS)}")
        for name in ("stride", "max_points_per_camera", "display_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidInput(f"perception {name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.camera_offsets, bool):
            raise InvalidInput(
                f"perception camera_offsets must be true or false, got {self.camera_offsets!r}"
            )


@dataclass(frozen=True, eq=False)
class PerceptionResult:
    """The outcome of one frame pair.

    fit: the surface, or None when perception refused (then ``error`` says why).
    error: the refusal, or None.
    cloud_b: (M, 3) float32 fused points in {b} for display, M <= display_points (C order).
    cloud_rgb: (M, 3) uint8 RGB colours of those points.
    masks: camera id → (H, W) bool foreground mask of that camera's frame (as :func:`mask_frame` with
        the pipeline's stride; expanded from the stride grid when first read, so that reading it is
        display work, not pipeline work).
    timings: compute time (s) of each stage: "mask", "deproject", "fuse" (eq. 2 and the display
        subset), "fit" (cropping around the tip and the fit).
    n_points: camera id → number of points deprojected from that camera.
    """

    fit: SurfaceFit | None
    error: PerceptionError | None
    cloud_b: np.ndarray
    cloud_rgb: np.ndarray
    masks: Mapping[str, np.ndarray]
    timings: dict[str, float]
    n_points: dict[str, int]


class _GridMasks(Mapping[str, np.ndarray]):
    """camera id → (H, W) bool mask, expanded from its stride-grid mask on first access."""

    def __init__(self, stride: int) -> None:
        self._stride = stride
        self._grids: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
        self._full: dict[str, np.ndarray] = {}

    def add(self, camera_id: str, grid: np.ndarray, shape: tuple[int, int]) -> None:
        self._grids[camera_id] = (grid, shape)

    def __getitem__(self, camera_id: str) -> np.ndarray:
        if camera_id not in self._full:
            grid, shape = self._grids[camera_id]
            self._full[camera_id] = expand_grid(grid, self._stride, shape)
        return self._full[camera_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self._grids)

    def __len__(self) -> int:
        return len(self._grids)


class Perception:
    """The pipeline of one probe's two wrist cameras.

    Args:
        cfg: the configuration.
        calibration: the wrist calibration (T_p_cl, T_cl_cr).
    """

    def __init__(self, cfg: PerceptionConfig, calibration: Calibration) -> None:
        if not isinstance(cfg, PerceptionConfig):
            raise InvalidInput(f"cfg must be a PerceptionConfig, got {type(cfg).__name__}")
        if not isinstance(calibration, Calibration):
            raise InvalidInput(
                f"calibration must be a bus.calibration.Calibration, got {type(calibration).__name__}"
            )
        self.cfg = cfg
        self.calibration = calibration
        R = cfg.fit.patch_radius_m
        self._crop2 = (
            R * R + cfg.fit.slab_m**2
        )  # every patch point lies within this squared distance of the tip
        ind = cfg.indentation
        self._refit = ind.enabled and cfg.model != "nearest"
        self._footprint = Footprint.from_probe(calibration.probe, calibration.source) if self._refit else None
        R2 = max(R, ind.patch_radius_m)
        self._refit_crop2 = R2 * R2 + cfg.fit.slab_m**2  # the same for the refit's patch
        C = np.asarray(calibration.R_p_normal_correction, dtype=np.float64)
        self._correction = None if np.array_equal(C, np.eye(3)) else C  # identity: no correction

    def process(
        self,
        frames: dict[str, RgbdFrame],
        T_b_p: np.ndarray,
        *,
        frame_poses: Mapping[str, np.ndarray] | None = None,
    ) -> PerceptionResult:
        """Fit the surface at the probe tip from one frame pair.

        Args:
            frames: camera id ("left", "right") → its frame; either may be missing.
            T_b_p: (4, 4) probe tip pose in {b} where the normal is wanted (the newer frame's time).
                The tip is ``T_b_p[:3, 3]`` and the outside of the body is toward the cameras,
                ``view_dir = −T_b_p[:3, 2]``.
            frame_poses: camera id → (4, 4) the tip pose when that frame was exposed, used to place
                its points (eq. 2); a camera missing from it (or None) uses ``T_b_p``.

        Each camera's frame is masked and deprojected on the ``stride`` grid, both clouds are fused into
        {b} (eq. 2), and the fit gets the fused points within sqrt(patch_radius_m² + slab_m²) of the tip
        (every point its patch can use), so its point budget is spent around the tip; with
        ``camera_offsets`` each carries its camera's label (its index in ``CAMERAS``). With
        ``indentation.enabled`` the "quadric" or "plane" fit is refitted without the probe's dimple
        (:mod:`backend.perception.indentation`, on the points within its own patch radius). Last, the
        calibration's ``R_p_normal_correction`` turns the normal in {p} (``T_b_p``'s rotation): the
        place of the flat-plate tilt self-check's correction; identity (the default) leaves it as fitted,
        and only the normal is corrected (not ``coeffs`` or ``T_b_l``).

        Returns:
            A :class:`PerceptionResult`; refusals (bad input, too few points, degenerate geometry) are
            reported in ``error``, never raised.
        """
        timings = dict.fromkeys(STAGES, 0.0)
        masks = _GridMasks(self.cfg.stride)
        counts: dict[str, int] = {}
        empty = np.zeros((0, 3), np.float32)
        cloud_b, cloud_rgb = empty, np.zeros((0, 3), np.uint8)
        try:
            T = check_pose("T_b_p", T_b_p)
            unknown = sorted(set(frames) - set(CAMERAS))
            if unknown or not frames:
                raise InvalidInput(f"camera ids {sorted(frames)}: expected one or both of {list(CAMERAS)}")
            points: dict[str, np.ndarray] = {}
            pixels: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            s = self.cfg.stride
            for cid in CAMERAS:
                if cid not in frames:
                    points[cid] = empty
                    continue
                frame = frames[cid]
                if frame.camera_id != cid:
                    raise InvalidInput(f"frame under {cid!r} says it comes from camera {frame.camera_id!r}")
                t0 = time.perf_counter()
                grid = mask_grid(frame.depth, frame.color, frame.depth_scale_m, self.cfg.mask, stride=s)
                t1 = time.perf_counter()
                rows, cols = grid_pixels(grid, s, self.cfg.max_points_per_camera)
                points[cid] = deproject_pixels(frame.depth, frame.K, frame.depth_scale_m, rows, cols)
                t2 = time.perf_counter()
                timings["mask"] += t1 - t0
                timings["deproject"] += t2 - t1
                masks.add(cid, grid, frame.depth.shape)
                pixels[cid], counts[cid] = (rows, cols), len(rows)
            t0 = time.perf_counter()
            poses = frame_poses or {}
            fused = fuse(
                points["left"],
                points["right"],
                poses.get("left", T),
                self.calibration,
                poses.get("right", T),
            )
            cloud_b, cloud_rgb = self._display(fused, frames, pixels)
            t1 = time.perf_counter()
            timings["fuse"] = t1 - t0
            fit = self._fit(fused, T, counts)
            timings["fit"] = time.perf_counter() - t1
        except PerceptionError as exc:
            return PerceptionResult(None, exc, cloud_b, cloud_rgb, masks, timings, counts)
        return PerceptionResult(fit, None, cloud_b, cloud_rgb, masks, timings, counts)

    def _display(
        self,
        fused: np.ndarray,
        frames: dict[str, RgbdFrame],
        pixels: dict[str, tuple[np.ndarray, np.ndarray]],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every k-th fused point (k the smallest step within display_points), C order, and its colour."""
        step = max(1, -(-len(fused) // self.cfg.display_points))
        cloud = np.ascontiguousarray(fused[::step], dtype=np.float32)
        parts = []
        offset = 0
        for cid in CAMERAS:
            if cid in pixels:
                rows, cols = pixels[cid]
                first = (-offset) % step  # the first of this camera's points that lies on the global step
                parts.append(frames[cid].color[rows[first::step], cols[first::step]])
                offset += len(rows)
        rgb = np.concatenate(parts) if parts else np.zeros((0, 3), np.uint8)
        return cloud, rgb

    def _fit(self, fused: np.ndarray, T: np.ndarray, counts: dict[str, int]) -> SurfaceFit:
        o = self.cfg.fit
        if len(fused) < o.min_points:
            per = ", ".join(f"{cid}: {n}" for cid, n in counts.items())
            raise TooFewPoints(
                f"only {len(fused)} points survive masking and depth truncation ({per}); "
                f"the fit needs min_points = {o.min_points}"
            )
        tip = T[:3, 3]
        view = -T[:3, 2]
        Pt = fused.T  # (3, N) view
        d = Pt - tip.astype(Pt.dtype)[:, None]
        near = np.einsum("ij,ij->j", d, d) <= self._crop2
        crop = np.compress(near, Pt, axis=1).T
        if len(crop) < o.min_points:
            raise TooFewPoints(
                f"only {len(crop)} of {len(fused)} points lie within {math.sqrt(self._crop2) * 100:.1f} cm of the "
                f"probe tip; the fit needs min_points = {o.min_points} (is the probe over the body?)"
            )
        labels = None
        if self.cfg.camera_offsets and self.cfg.model != "nearest":
            labels = np.zeros(len(fused), np.uint8)  # fuse orders the points as CAMERAS: left, then right
            labels[counts.get(CAMERAS[0], 0) :] = 1
        groups = None if labels is None else np.compress(near, labels)
        fit = fit_with_options(crop, tip, self.cfg.model, view, o, groups)
        if self._footprint is not None and self._touches(fit, tip):  # set exactly when refitting
            wide = np.einsum("ij,ij->j", d, d) <= self._refit_crop2
            points = np.compress(wide, Pt, axis=1).T
            wide_groups = None if labels is None else np.compress(wide, labels)
            fit = refit(points, wide_groups, T, fit, o, self.cfg.indentation, self._footprint)
        if self._correction is not None:
            R = T[:3, :3]
            fit = dataclasses.replace(fit, normal=R @ (self._correction @ (R.T @ fit.normal)))
        return fit

    def _touches(self, fit: SurfaceFit, tip: np.ndarray) -> bool:
        """Whether the tip ``tip`` (3,) in {b} lies no more than ``indentation.touch_gap_m`` above the
        fitted surface (only then can the probe press a dimple the refit should leave out)."""
        return bool(fit.residuals(tip[None, :])[0] <= self.cfg.indentation.touch_gap_m)
