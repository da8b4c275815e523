"""``omnitilt calibrate stereo``: T_cl_cr (right camera in the left camera's frame) from the ChArUco
board seen by both cameras at once, from a set of robot poses around it.

Per pose: both colour images, ChArUco corners and a PnP pose per camera (factory intrinsics); views
with the board missing, too few corners, too oblique, a poor fit or the robot moving are rejected with
the reason. Solution: :func:`omnitilt.calibrate._solve.solve_stereo` over the poses both cameras saw;
its consistency: reprojection RMS per pose and the spread of T_cl_cr between disjoint halves of the
poses. Written (when accepted): T_cl_cr; T_p_cl and T_f_p stay the base calibration's.
"""

from __future__ import annotations

from omnitilt.calibrate import _cli, _solve
from omnitilt.calibrate._collect import board_session
from omnitilt.calibrate._twin import error

VIEWS = 12
THRESHOLDS = (
    _cli.Threshold("views_used", 6, at_least=True),
    _cli.Threshold("rms_px", 0.3),
    _cli.Threshold("max_view_rms_px", 0.5),
    _cli.Threshold("half_split_spread_mm", 0.3),
    _cli.Threshold("half_split_spread_deg", 0.1),
)
SPLITS = 3


def main(argv: list[str]) -> int:
    run = _cli.open_run("stereo", __doc__, VIEWS, argv)
    if run is None:
        return 2
    args, log, spec, base, bench = run.args, run.log, run.spec, run.base, run.bench
    rng, poses, got = board_session(run, 700)
    stops = [s for s in got.stops if len(s.views) == 2]
    figures: dict = {"procedure": "stereo", "poses": len(poses), "views_used": len(stops)}
    if len(stops) < 2:
        figures.update(rms_px=float("nan"), max_view_rms_px=float("nan"))
        figures.update(half_split_spread_mm=float("nan"), half_split_spread_deg=float("nan"))
        figures["rejected"] = got.rejections_json()
        return _cli.finish("stereo", args, log, figures, THRESHOLDS, None)
    pairs = [(s.views["left"], s.views["right"]) for s in stops]
    sol = _solve.solve_stereo(pairs)
    spread = _solve.half_split_spread(
        len(pairs), lambda idx: _solve.solve_stereo([pairs[i] for i in idx]).T_cl_cr, SPLITS, rng
    )
    figures.update(
        rms_px=sol.rms_px,
        max_view_rms_px=float(sol.view_rms_px.max()),
        half_split_spread_mm=spread[0],
        half_split_spread_deg=spread[1],
        sim_s=bench.t,
        view_rms_px=[{"pose": s.index, "rms_px": float(r)} for s, r in zip(stops, sol.view_rms_px)],
        rejected=got.rejections_json(),
        T_cl_cr=sol.T_cl_cr.tolist(),
    )
    if args.backend == "sim":
        truth = bench.truth()
        figures["truth_T_cl_cr_error_mm"], figures["truth_T_cl_cr_error_deg"] = error(
            sol.T_cl_cr, truth.T_cl_cr
        )
        figures["truth_base_T_cl_cr_error_mm"], figures["truth_base_T_cl_cr_error_deg"] = error(
            base.T_cl_cr, truth.T_cl_cr
        )

    def document(f: dict) -> dict:
        prov = _cli.provenance("stereo", args, base, spec, f)
        prov["views_used"] = [s.index for s in stops]
        return _cli.result_document(base, "stereo", {"T_cl_cr": sol.T_cl_cr}, prov)

    return _cli.finish("stereo", args, log, figures, THRESHOLDS, document)
