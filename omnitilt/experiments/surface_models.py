"""``omnitilt experiment surface-models``: the paper's Fig. 4 — quadric vs plane vs nearest-point.

Static sequences of a flat plate, an abdomen (breathing off) and a forearm (radius 3.5 cm), each seen
by both wrist cameras for ``--frames`` frames of 848×480 with fresh D405-like noise every frame (depth
noise growing with z², quantisation, holes, flying pixels at depth edges, ``--outliers`` along the
rays). Until the twin renders these scenes, the frames come from ``backend.perception.synthetic``, whose
surfaces have the same geometry and whose ground truth is exact.

Each frame goes through the perception pipeline once per model ("quadric", "plane", "nearest"); the
paper's own formulation (eq. 4 by ``lstsq`` in {b}, eq. 5 at the tip, on the same points the fit sees)
is added as a fourth row. Per model and surface:

(``max_rmse_m`` is relaxed to 50 mm here so that every model reports on every frame.)

- point-fitting rmse: the fit's own inlier rmse, and the rmse over the common patch (every fused point
  within the patch radius of the tip in the true tangent plane) of the quadric and the plane — the
  paper's Fig. 4d, reported as the quadric's reduction relative to the plane;
- frame-to-frame normal change (the paper's Fig. 4e; the surfaces do not move);
- angular error against the true normal, which the paper could not measure.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

from backend.perception import Perception, PerceptionConfig, deproject, fuse, mask_frame
from backend.perception import synthetic as syn
from omnitilt.bench.perception import angle_deg, paper_normal

SURFACES = ("flat", "abdomen", "forearm")
MODELS = ("quadric", "plane", "nearest")
PAPER_ROW = "paper eq. 4 in {b}"
#: Fig. 4 of the paper: median rmse reduction of the quadric relative to the plane per surface, and the
#: range over the three surfaces of the median frame-to-frame normal change (degrees).
PAPER = {
    "rmse_reduction_pct": {"flat": 13.2, "abdomen": 11.8, "forearm": 77.9},
    "normal_change_deg": {"quadric": (0.32, 1.09), "nearest": (5.09, 6.56)},
}


def _sequence(name: str, frames: int, sensor: syn.SensorModel, cfg: PerceptionConfig, seed: int) -> dict:
    surface, where = syn.named_surface(name)
    scene = syn.Scene(surface, syn.probe_on_surface(surface, **where))
    cal = scene.calibration
    views = {cid: syn.render_view(scene, cid, 848, 480) for cid in ("left", "right")}
    fit_cfg = dataclasses.replace(cfg.fit, max_rmse_m=0.05)  # keep the plane on the forearm, to compare
    pipelines = {m: Perception(dataclasses.replace(cfg, model=m, fit=fit_cfg), cal) for m in MODELS}
    rng = np.random.default_rng(seed)
    truth, tip, view = scene.true_normal_b, scene.tip_b, -scene.T_b_p[:3, 2]
    rows = {m: {"normal": [], "rmse_m": [], "common_rmse_m": [], "refused": 0} for m in (*MODELS, PAPER_ROW)}
    R = cfg.fit.patch_radius_m
    for k in range(frames):
        pair = {cid: syn.sensor_frame(v, rng, sensor, seq=k, stamp_s=k / 30) for cid, v in views.items()}
        clouds = []
        for cid in ("left", "right"):
            f = pair[cid]
            mask = mask_frame(f.depth, f.color, f.depth_scale_m, cfg.mask, stride=cfg.stride)
            clouds.append(deproject(f.depth, f.K, f.depth_scale_m, mask, stride=cfg.stride))
        P = np.asarray(fuse(clouds[0], clouds[1], scene.T_b_p, cal), dtype=np.float64)
        d = P - tip
        h = d @ truth
        common = P[(np.einsum("ij,ij->i", d, d) - h * h <= R * R) & (np.abs(h) <= cfg.fit.slab_m)]
        near = P[np.einsum("ij,ij->i", d, d) <= R * R + cfg.fit.slab_m**2]
        for m, per in pipelines.items():
            res = per.process(pair, scene.T_b_p)
            row = rows[m]
            if res.fit is None:
                row["refused"] += 1
                continue
            row["normal"].append(res.fit.normal)
            row["rmse_m"].append(res.fit.rmse_m)
            row["common_rmse_m"].append(float(np.sqrt(np.mean(res.fit.residuals(common) ** 2))))
        rows[PAPER_ROW]["normal"].append(paper_normal(near, tip, view))
    out: dict = {"truth": truth.tolist(), "models": {}}
    for m, row in rows.items():
        normals = np.array(row["normal"])
        change = [angle_deg(a, b) for a, b in itertools.pairwise(normals)]
        err = [angle_deg(n, truth) for n in normals]
        out["models"][m] = {
            "frames": len(normals),
            "refused": row["refused"],
            "rmse_mm_median": float(np.median(row["rmse_m"]) * 1e3) if row["rmse_m"] else None,
            "common_rmse_mm_median": float(np.median(row["common_rmse_m"]) * 1e3)
            if row["common_rmse_m"]
            else None,
            "normal_change_deg_median": float(np.median(change)) if change else None,
            "error_deg_median": float(np.median(err)) if err else None,
            "error_deg_p95": float(np.percentile(err, 95)) if err else None,
            "series": {
                "rmse_mm": [x * 1e3 for x in row["rmse_m"]],
                "common_rmse_mm": [x * 1e3 for x in row["common_rmse_m"]],
                "normal_change_deg": change,
                "error_deg": err,
            },
        }
    q, p = out["models"]["quadric"]["common_rmse_mm_median"], out["models"]["plane"]["common_rmse_mm_median"]
    out["rmse_reduction_pct"] = 100.0 * (1.0 - q / p) if q is not None and p else None
    return out


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def report(result: dict) -> list[str]:
    lines = [
        f"{result['frames']} frames per surface, 848x480 pairs, outliers {100 * result['outliers']:.0f} %, stride "
        f"{result['stride']}, patch radius {result['patch_radius_m'] * 100:.1f} cm; max_rmse_m relaxed to 50 mm so that "
        "the plane reports on the forearm too",
        "rmse: the fit's own inlier rmse; patch rmse: over every fused point within the patch radius (true tangent "
        "plane); err: angle to the true normal",
        "",
        f"{'surface':<9} {'model':<20} {'rmse mm':>8} {'patch rmse mm':>14} {'Δn/frame °':>11} "
        f"{'err med °':>10} {'err p95 °':>10} {'refused':>8}",
    ]
    for s in SURFACES:
        seq = result["surfaces"][s]
        for m, r in seq["models"].items():
            lines.append(
                f"{s:<9} {m:<20} {_fmt(r['rmse_mm_median'], '.3f'):>8} {_fmt(r['common_rmse_mm_median'], '.3f'):>14} "
                f"{_fmt(r['normal_change_deg_median'], '.3f'):>11} {_fmt(r['error_deg_median'], '.3f'):>10} "
                f"{_fmt(r['error_deg_p95'], '.3f'):>10} {r['refused']:>8}"
            )
        lines.append("")
    lines.append("beside the paper (Fig. 4; medians)")
    lines.append(f"   {'':<44} {'ours':>14} {'paper':>14}")
    for s in SURFACES:
        ours = result["surfaces"][s]["rmse_reduction_pct"]
        lines.append(
            f"   {'quadric vs plane patch-rmse reduction, ' + s:<44} {_fmt(ours, '.1f') + ' %':>14} "
            f"{PAPER['rmse_reduction_pct'][s]:>12.1f} %"
        )
    for m in ("quadric", "nearest"):
        vals = [result["surfaces"][s]["models"][m]["normal_change_deg_median"] for s in SURFACES]
        vals = [v for v in vals if v is not None]
        lo, hi = PAPER["normal_change_deg"][m]
        rng = f"{min(vals):.2f}–{max(vals):.2f}°" if vals else "-"
        lines.append(f"   {'frame-to-frame normal change, ' + m:<44} {rng:>14} {f'{lo:.2f}–{hi:.2f}°':>14}")
    lines.append("   normal error against ground truth: measured above; the paper had none")
    return lines


def _plots(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    colors = {"quadric": "tab:red", "plane": "tab:green", "nearest": "tab:blue", PAPER_ROW: "tab:gray"}

    def boxes(ax, key: str, models: tuple[str, ...], ylabel: str, title: str, log: bool = False) -> None:
        data, pos, cols = [], [], []
        for i, s in enumerate(SURFACES):
            for j, m in enumerate(models):
                data.append(result["surfaces"][s]["models"][m]["series"][key] or [math.nan])
                pos.append(i * (len(models) + 1) + j)
                cols.append(colors[m])
        bp = ax.boxplot(data, positions=pos, widths=0.7, patch_artist=True, showfliers=False)
        for patch, c in zip(bp["boxes"], cols):
            patch.set_facecolor(c)
            patch.set_alpha(0.6)
        ax.set_xticks([i * (len(models) + 1) + (len(models) - 1) / 2 for i in range(len(SURFACES))], SURFACES)
        ax.set(ylabel=ylabel, title=title)
        if log:
            ax.set_yscale("log")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(
            [plt.Rectangle((0, 0), 1, 1, fc=colors[m], alpha=0.6) for m in models],
            models,
            fontsize=8,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.1),
            ncol=len(models),
        )

    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    boxes(
        axes[0], "common_rmse_mm", ("quadric", "plane"), "rmse over the patch (mm)", "(d) point-fitting rmse"
    )
    boxes(
        axes[1],
        "normal_change_deg",
        (*MODELS, PAPER_ROW),
        "frame-to-frame normal change (°)",
        "(e) normal stability, static surfaces",
        log=True,
    )
    boxes(
        axes[2],
        "error_deg",
        (*MODELS, PAPER_ROW),
        "angle to the true normal (°)",
        "normal error (ground truth)",
        log=True,
    )
    fig.suptitle(f"surface models, {result['frames']} synthetic D405 frame pairs per surface")
    fig.tight_layout()
    fig.savefig(out / "surface_models_fig4.png", dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="omnitilt experiment surface-models",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", type=Path, help="write the results as JSON to this path")
    parser.add_argument("--plots", type=Path, help="write the Fig. 4d/e-style plot (PNG) into this directory")
    parser.add_argument("--frames", type=int, default=100, help="frames per surface (default 100)")
    parser.add_argument(
        "--outliers",
        type=float,
        default=0.0,
        help="fraction of depth pixels moved by up to ±2 cm along their ray (default 0)",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error(f"--frames must be at least 2 (a frame-to-frame change needs two), got {args.frames}")
    cfg = PerceptionConfig()
    sensor = syn.SensorModel(outlier_fraction=args.outliers)
    result = {
        "frames": args.frames,
        "outliers": args.outliers,
        "stride": cfg.stride,
        "patch_radius_m": cfg.fit.patch_radius_m,
        "source": "synthetic D405-like frames (backend.perception.synthetic)",
        "paper": PAPER,
        "surfaces": {
            s: _sequence(s, args.frames, sensor, cfg, args.seed + i) for i, s in enumerate(SURFACES)
        },
    }
    print("\n".join(report(result)))
    if args.plots:
        _plots(result, args.plots)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
