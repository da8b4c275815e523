"""Visiting poses and collecting board views, with the reason for every view that is not used."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from omnitilt.calibrate import _poses
from omnitilt.calibrate._board import BoardDetector, BoardView, ViewRules, robot_moving

CAMERA_IDS = ("left", "right")


@dataclass
class Stop:
    """One visited pose: index, the flange pose T_b_f (4, 4) read before the images, the board views
    by camera id (a camera missing: rejected)."""

    index: int
    T_b_f: np.ndarray
    views: dict[str, BoardView] = field(default_factory=dict)


@dataclass
class Collection:
    """The stops with at least one usable view and the rejections: (pose index, camera id or "robot",
    reason)."""

    stops: list[Stop] = field(default_factory=list)
    rejected: list[tuple[int, str, str]] = field(default_factory=list)

    def rejections_json(self) -> list[dict[str, object]]:
        return [{"pose": i, "camera": c, "reason": r} for i, c, r in self.rejected]


def collect_board_views(
    bench, detector: BoardDetector, poses: Sequence[np.ndarray], log: Callable[[float, str], None]
) -> Collection:
    """Visit each probe pose (4, 4) on ``bench``, take both images, detect the board in each."""
    out = Collection()
    for i, T_b_p in enumerate(poses):
        reason = bench.move(T_b_p)
        if reason is not None:
            out.rejected.append((i, "robot", reason))
            log(bench.t, f"pose {i}: {reason}")
            continue
        cap = bench.capture(images=True)
        moving = robot_moving(detector.rules, cap.dq, cap.T_b_f_before, cap.T_b_f_after)
        if moving is not None:
            out.rejected.append((i, "robot", moving))
            log(bench.t, f"pose {i}: {moving}")
            continue
        stop = Stop(i, cap.T_b_f_before)
        for frame in cap.frames:
            view = detector.view(frame.camera_id, frame.color, frame.K)
            if isinstance(view, str):
                out.rejected.append((i, frame.camera_id, view))
            else:
                stop.views[frame.camera_id] = view
        seen = {
            c: (f"{len(v.ids)} corners, {v.rms_px:.3f} px" if (v := stop.views.get(c)) else "rejected")
            for c in CAMERA_IDS
        }
        log(bench.t, f"pose {i}: left {seen['left']}; right {seen['right']}")
        if stop.views:
            out.stops.append(stop)
    return out


def board_session(run, stream: int) -> tuple[np.random.Generator, list[np.ndarray], Collection]:
    """Lay the board on the table, draw ``run.args.views`` poses looking at it from the seeded stream
    (seed, ``stream``) and collect the views: (the generator, for later draws; the poses; the views).
    ``run``: the procedure's :class:`omnitilt.calibrate._cli.Run`."""
    bench = run.bench
    bench.show_board(True)
    rng = np.random.default_rng(np.random.SeedSequence([run.args.seed, stream]))
    poses = _poses.board_poses(bench.board_centre_b, run.args.views, rng, _poses.BoardPoseRanges())
    return rng, poses, collect_board_views(bench, BoardDetector(run.spec, ViewRules()), poses, run.log)
