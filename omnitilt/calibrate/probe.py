"""``omnitilt calibrate probe``: the probe tip point in the flange frame by pivoting about a divot.

The tip rests in a divot (a cone in the plate beside the board) and the probe is tilted about it
(:func:`omnitilt.calibrate._poses.pivot_poses`: 10–30° from vertical, about horizontal axes spread
round the divot, yawed ±45°). On the twin the divot holds the true tip: each pose is solved on the
true arm with the true tool, and the procedure reads only the encoders (the flange pose from the
robot's URDF, so the arm's kinematic errors are in it as on a bench). A pose read while the robot
moves is rejected. Solution: :func:`omnitilt.calibrate._solve.solve_pivot` (linear least squares),
its residual per pose and the spread of the tip between disjoint halves of the poses. Written (when
accepted): the translation of T_f_p (its rotation, the probe axis, is not seen by a pivot and stays),
and T_p_cl re-expressed so that the cameras stay where they are on the flange.
"""

from __future__ import annotations

import numpy as np

from omnitilt.calibrate import _cli, _poses, _se3, _solve
from omnitilt.calibrate._board import ViewRules, robot_moving

VIEWS = 16
THRESHOLDS = (
    _cli.Threshold("views_used", 8, at_least=True),
    _cli.Threshold("rotation_spread_deg", 5.0, at_least=True),
    _cli.Threshold("rms_residual_mm", 1.0),
    _cli.Threshold("max_residual_mm", 2.0),
    _cli.Threshold("half_split_spread_mm", 0.5),
)
SPLITS = 5


def main(argv: list[str]) -> int:
    run = _cli.open_run("probe", __doc__, VIEWS, argv)  # the board stays off the table: no images
    if run is None:
        return 2
    args, log, base, bench = run.args, run.log, run.base, run.bench
    rules = ViewRules()
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, 702]))
    poses = _poses.pivot_poses(bench.divot_b, args.views, rng, _poses.PivotRanges())
    flanges, used, rejected = [], [], []
    for i, T in enumerate(poses):
        reason = bench.pivot_to(T)
        if reason is None:
            cap = bench.capture(images=False)
            reason = robot_moving(rules, cap.dq, cap.T_b_f_before, cap.T_b_f_after)
        if reason is not None:
            rejected.append({"pose": i, "camera": "robot", "reason": reason})
            log(bench.t, f"pose {i}: {reason}")
            continue
        flanges.append(cap.T_b_f_before)
        used.append(i)
        log(bench.t, f"pose {i}: flange read")
    figures: dict = {"procedure": "probe", "poses": len(poses), "views_used": len(flanges)}
    figures["rotation_spread_deg"] = (
        _solve.rotation_spread_deg([T[:3, :3] for T in flanges]) if len(flanges) >= 4 else 0.0
    )
    if len(flanges) < 3:
        figures.update({t.key: float("nan") for t in THRESHOLDS if t.key not in figures})
        figures["rejected"] = rejected
        return _cli.finish("probe", args, log, figures, THRESHOLDS, None)
    sol = _solve.solve_pivot(flanges)

    def tip(idx: list[int]) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = _solve.solve_pivot([flanges[i] for i in idx]).p_f
        return T

    spread_mm, _ = _solve.half_split_spread(len(flanges), tip, SPLITS, rng)
    T_f_p = base.T_f_p.copy()
    T_f_p[:3, 3] = sol.p_f
    T_p_cl = _se3.inv(T_f_p) @ base.T_f_p @ base.T_p_cl
    figures.update(
        rms_residual_mm=sol.rms_m * 1e3,
        max_residual_mm=float(sol.residuals_m.max() * 1e3),
        half_split_spread_mm=spread_mm,
        sim_s=bench.t,
        tip_f_mm=(sol.p_f * 1e3).tolist(),
        view_residual_mm=[{"pose": i, "residual_mm": float(r * 1e3)} for i, r in zip(used, sol.residuals_m)],
        rejected=rejected,
    )
    if args.backend == "sim":
        truth = bench.truth()
        figures["truth_tip_error_mm"] = float(np.linalg.norm(sol.p_f - truth.T_f_p[:3, 3]) * 1e3)
        figures["truth_base_tip_error_mm"] = float(
            np.linalg.norm(base.T_f_p[:3, 3] - truth.T_f_p[:3, 3]) * 1e3
        )

    def document(f: dict) -> dict:
        prov = _cli.provenance("probe", args, base, None, f)
        prov["views_used"] = used
        return _cli.result_document(base, "probe", {"T_f_p": T_f_p, "T_p_cl": T_p_cl}, prov)

    return _cli.finish("probe", args, log, figures, THRESHOLDS, document)
