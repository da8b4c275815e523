"""``omnitilt calibrate hand-eye``: T_p_cl (the left camera on the probe) from the ChArUco board fixed
on the table while the robot moves through a generated set of poses around it.

The poses (:func:`omnitilt.calibrate._poses.board_poses`) look at the board from many directions
(yaw spread evenly over ±60°, tilts ±20° about probe x and y, tip 3–7 cm above the board), so that the
relative rotations excite every axis; a pose the robot cannot reach is skipped with the reason. Per
pose: the flange pose from the encoders (the robot's URDF), both images, ChArUco corners and PnP per
camera; rejected views carry their reason. Solution: :func:`omnitilt.calibrate._solve.solve_hand_eye`
(OpenCV's hand-eye solver per camera, then one joint refinement of T_f_cl and the board pose over
every corner of both cameras, the right one through the base calibration's T_cl_cr). Its consistency:
reprojection RMS per pose and the spread of T_f_cl between disjoint halves. Written (when accepted):
T_p_cl = T_f_p⁻¹ · T_f_cl with the base calibration's T_f_p; T_f_p and T_cl_cr stay.
"""

from __future__ import annotations

from omnitilt.calibrate import _cli, _se3, _solve
from omnitilt.calibrate._collect import board_session
from omnitilt.calibrate._twin import error

VIEWS = 20
THRESHOLDS = (
    _cli.Threshold("views_used", 8, at_least=True),
    _cli.Threshold("rotation_spread_deg", 5.0, at_least=True),
    _cli.Threshold("rms_px", 0.5),
    _cli.Threshold("max_view_rms_px", 1.0),
    _cli.Threshold("half_split_spread_mm", 0.5),
    _cli.Threshold("half_split_spread_deg", 0.2),
)
SPLITS = 3


def main(argv: list[str]) -> int:
    run = _cli.open_run("hand-eye", __doc__, VIEWS, argv)
    if run is None:
        return 2
    args, log, spec, base, bench = run.args, run.log, run.spec, run.base, run.bench
    rng, poses, got = board_session(run, 701)
    views = [_solve.HandEyeView(s.T_b_f, s.views.get("left"), s.views.get("right")) for s in got.stops]
    figures: dict = {"procedure": "hand-eye", "poses": len(poses), "views_used": len(views)}
    figures["rotation_spread_deg"] = (
        _solve.rotation_spread_deg([v.T_b_f[:3, :3] for v in views]) if len(views) >= 4 else 0.0
    )
    if len(views) < 3:
        figures.update({t.key: float("nan") for t in THRESHOLDS if t.key not in figures})
        figures["rejected"] = got.rejections_json()
        return _cli.finish("hand-eye", args, log, figures, THRESHOLDS, None)
    sol = _solve.solve_hand_eye(views, base.T_cl_cr)
    spread = _solve.half_split_spread(
        len(views),
        lambda idx: _solve.solve_hand_eye([views[i] for i in idx], base.T_cl_cr).T_f_cl,
        SPLITS,
        rng,
    )
    T_p_cl = _se3.inv(base.T_f_p) @ sol.T_f_cl
    figures.update(
        rms_px=sol.rms_px,
        max_view_rms_px=float(sol.view_rms_px.max()),
        half_split_spread_mm=spread[0],
        half_split_spread_deg=spread[1],
        sim_s=bench.t,
        view_rms_px=[{"pose": s.index, "rms_px": float(r)} for s, r in zip(got.stops, sol.view_rms_px)],
        rejected=got.rejections_json(),
        T_p_cl=T_p_cl.tolist(),
    )
    if args.backend == "sim":
        truth = bench.truth()
        figures["truth_T_f_cl_error_mm"], figures["truth_T_f_cl_error_deg"] = error(sol.T_f_cl, truth.T_f_cl)
        figures["truth_T_p_cl_error_mm"], figures["truth_T_p_cl_error_deg"] = error(T_p_cl, truth.T_p_cl)
        figures["truth_opencv_T_f_cl_error_mm"], figures["truth_opencv_T_f_cl_error_deg"] = error(
            sol.initial_T_f_cl, truth.T_f_cl
        )
        figures["truth_base_T_f_cl_error_mm"], figures["truth_base_T_f_cl_error_deg"] = error(
            base.T_f_p @ base.T_p_cl, truth.T_f_cl
        )

    def document(f: dict) -> dict:
        prov = _cli.provenance("hand-eye", args, base, spec, f)
        prov["views_used"] = [s.index for s in got.stops]
        return _cli.result_document(base, "hand-eye", {"T_p_cl": T_p_cl}, prov)

    return _cli.finish("hand-eye", args, log, figures, THRESHOLDS, document)
