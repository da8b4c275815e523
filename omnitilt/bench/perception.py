"""``omnitilt bench perception``: speed and accuracy of the surface perception pipeline.

All data are synthetic D405-like frames and patches with exact ground truth
(``backend.perception.synthetic``): the flat, abdomen and forearm scenes of the paper's Fig. 4, the
probe held at −20°, 0° and +20° of tilt, D405 depth noise and 5 % outliers along the camera rays.

1. pipeline: per-stage compute time (mask, deproject, fuse, fit) of ``Perception.process`` on pairs of
   848×480 RGB-D frames, and the whole call.
2. fit: the fit alone at N = 2k, 20k and 200k points, side by side in the same run with
   (a) numpy ``lstsq`` of eq. 4 in the base frame and eq. 5 at the tip (the paper's formulation),
   (b) Open3D ``estimate_normals`` (k-NN PCA, k = 30) read at the point nearest the tip,
   (c) CGAL ``jet_estimate_normals`` (k = 30, degree 2) read at the point nearest the tip, when the
   ``cgal`` package is installed (the table says when it is not; at N = 200k only with the full run):
   median and p95 time, and the median angular error of the normal against ground truth per scene.
   The tip lies in the probe's shadow, so point-wise normals are read at the visible point nearest it.
3. filter: delay and residual jitter of ``NormalFilter`` on a respiration-like normal motion.

Every method runs on one core: the process is pinned to one CPU, OpenCV and (when this module is
imported before numpy) OpenBLAS use one thread. Times are wall-clock medians and 95th percentiles, with
the median CPU time of the calling thread beside them; the load average is printed because other work
on the machine stretches wall-clock times.
"""

from __future__ import annotations

import os
import sys

_BLAS_SINGLE = "numpy" not in sys.modules
if _BLAS_SINGLE:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # read once, when numpy loads OpenBLAS

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from backend.perception import NormalFilter, Perception, PerceptionConfig, PerceptionError, fit_surface  # noqa: E402
from backend.perception import synthetic as syn  # noqa: E402
from bus.calibration import load_calibration  # noqa: E402

SCENES = ("flat", "abdomen", "forearm")
TILTS_RAD = (-math.radians(20.0), 0.0, math.radians(20.0))
SIZES = (2_000, 20_000, 200_000)
KNN = 30
OUTLIERS = syn.SensorModel(outlier_fraction=0.05)
TARGETS = {"pipeline_median_ms": 5.0, "speedup_20k": 10.0, "flat_deg": 0.5, "curved_deg": 1.5}


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two unit vectors, degrees."""
    return math.degrees(math.acos(max(-1.0, min(1.0, float(np.dot(a, b))))))


def _oriented(n: np.ndarray, view: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return -n if n @ view < 0 else n


def paper_normal(points_b: np.ndarray, tip_b: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Baseline (a): eq. 4 by numpy ``lstsq`` on every point in {b}, normal by eq. 5 at the tip."""
    x, y, z = points_b[:, 0], points_b[:, 1], points_b[:, 2]
    A = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    a = np.linalg.lstsq(A, z, rcond=None)[0]
    x0, y0 = tip_b[0], tip_b[1]
    n = np.array([-(a[1] + 2 * a[3] * x0 + a[4] * y0), -(a[2] + a[4] * x0 + 2 * a[5] * y0), 1.0])
    return _oriented(n, view)


def _nearest_index(points_b: np.ndarray, tip_b: np.ndarray) -> int:
    d = points_b - tip_b
    return int(np.argmin(np.einsum("ij,ij->i", d, d)))


def open3d_normal(pcd: object, points_b: np.ndarray, tip_b: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Baseline (b): Open3D k-NN PCA normals of ``pcd`` (an ``open3d.geometry.PointCloud`` of
    ``points_b``), read at the point nearest the tip."""
    import open3d as o3d

    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=KNN))  # type: ignore[attr-defined]
    return _oriented(np.asarray(pcd.normals)[_nearest_index(points_b, tip_b)], view)  # type: ignore[attr-defined]


def cgal_normal(point_set: object, points_b: np.ndarray, tip_b: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Baseline (c): CGAL jet-fitting normals (degree 2) of ``point_set`` (a ``Point_set_3`` of
    ``points_b``), read at the point nearest the tip."""
    from CGAL import CGAL_Point_set_processing_3 as psp

    point_set.add_normal_map()  # type: ignore[attr-defined]
    psp.jet_estimate_normals(point_set, KNN)
    n = point_set.normal(_nearest_index(points_b, tip_b))  # type: ignore[attr-defined]
    return _oriented(np.array([n.x(), n.y(), n.z()]), view)


def _has_cgal() -> bool:
    """Whether the optional ``cgal`` package (baseline (c)) is installed."""
    import importlib.util

    return importlib.util.find_spec("CGAL") is not None


def _open3d_cloud(points_b: np.ndarray) -> object:
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_b))


def _cgal_set(points_b: np.ndarray) -> object:
    from CGAL.CGAL_Kernel import Point_3
    from CGAL.CGAL_Point_set_3 import Point_set_3

    ps = Point_set_3()
    ps.reserve(len(points_b))
    for x, y, z in points_b.tolist():
        ps.insert(Point_3(x, y, z))
    return ps


def _stats_ms(seconds: list[float], cpu_seconds: list[float] | None = None) -> dict[str, float]:
    a = np.asarray(seconds) * 1e3
    out = {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "runs": len(a)}
    if cpu_seconds is not None:
        out["cpu_median_ms"] = float(np.median(cpu_seconds) * 1e3)
    return out


def _scene(name: str, tilt: float) -> syn.Scene:
    surface, where = syn.named_surface(name)
    return syn.Scene(surface, syn.probe_on_surface(surface, tilt_rad=tilt, **where))


# --------------------------------------------------------------------------------------------------


def bench_pipeline(repeats: int, seed: int) -> dict:
    """Per-stage times of Perception.process on 848×480 frame pairs, and its normal error."""
    cal = load_calibration()
    per = Perception(PerceptionConfig(), cal)
    rng = np.random.default_rng(seed)
    stages: dict[str, list[float]] = {s: [] for s in ("mask", "deproject", "fuse", "fit")}
    total: list[float] = []
    total_cpu: list[float] = []
    errors: dict[str, list[float]] = {}
    for name in SCENES:
        errors[name] = []
        for tilt in TILTS_RAD:
            scene = _scene(name, tilt)
            views = {cid: syn.render_view(scene, cid, 848, 480) for cid in ("left", "right")}
            pairs = [{cid: syn.sensor_frame(v, rng, OUTLIERS) for cid, v in views.items()} for _ in range(2)]
            for i in range(repeats):
                frames = pairs[i % len(pairs)]
                c0, t0 = time.thread_time(), time.perf_counter()
                res = per.process(frames, scene.T_b_p)
                total.append(time.perf_counter() - t0)
                total_cpu.append(time.thread_time() - c0)
                for s in stages:
                    stages[s].append(res.timings[s])
                if i < len(pairs):
                    if res.fit is None:
                        raise SystemExit(f"pipeline refused a {name} frame pair: {res.error}")
                    errors[name].append(angle_deg(res.fit.normal, scene.true_normal_b))
    return {
        "frames": "pairs of 848x480 uint16 depth + RGB, stride 4",
        "stages": {s: _stats_ms(v) for s, v in stages.items()},
        "total": _stats_ms(total, total_cpu),
        "normal_error_deg_median": {k: float(np.median(v)) for k, v in errors.items()},
    }


def bench_fit(sizes: tuple[int, ...], patches_per_scene: int, with_cgal_200k: bool, seed: int) -> dict:
    """Fit alone at each N against the baselines: times and normal errors on the same patches."""
    rng = np.random.default_rng(seed)
    out: dict[str, dict] = {}
    for N in sizes:
        patches = []
        for name in SCENES:
            for k in range(patches_per_scene):
                scene = _scene(name, TILTS_RAD[k % len(TILTS_RAD)])
                P = syn.sample_patch(scene, N, rng, OUTLIERS)
                patches.append((name, P, scene.tip_b, -scene.T_b_p[:3, 2], scene.true_normal_b))
        reps_fast = 30 if N <= 20_000 else 8
        methods: dict[str, tuple[Callable, Callable | None, int, int]] = {
            # name: (normal(prepared, P, tip, view), prepare(P) or None, timing runs per patch, patches used)
            "quadric (ours)": (
                lambda _, P, t, v: fit_surface(P, t, "quadric", v).normal,
                None,
                reps_fast,
                99,
            ),
            "plane (ours)": (lambda _, P, t, v: fit_surface(P, t, "plane", v).normal, None, reps_fast, 99),
            "nearest (paper baseline)": (
                lambda _, P, t, v: fit_surface(P, t, "nearest", v).normal,
                None,
                3,
                99,
            ),
            "(a) lstsq eq.4 in {b}": (
                lambda _, P, t, v: paper_normal(P, t, v),
                None,
                20 if N <= 20_000 else 3,
                99,
            ),
            "(b) Open3D estimate_normals": (open3d_normal, _open3d_cloud, 5 if N <= 20_000 else 1, 99),
        }
        if _has_cgal() and (N < 200_000 or with_cgal_200k):
            methods["(c) CGAL jet_estimate_normals"] = (cgal_normal, _cgal_set, 1, 99 if N <= 20_000 else 1)
        rows: dict[str, dict] = {}
        for label, (normal_of, prepare, runs, max_patches) in methods.items():
            times: list[float] = []
            cpu_times: list[float] = []
            prep_times: list[float] = []
            errs: dict[str, list[float]] = {s: [] for s in SCENES}
            refused = 0
            used: dict[str, int] = dict.fromkeys(SCENES, 0)
            for name, P, tip, view, truth in patches:
                if used[name] >= max_patches:
                    continue
                used[name] += 1
                for r in range(runs):
                    t0 = time.perf_counter()
                    prepared = prepare(P) if prepare is not None else None
                    c1, t1 = time.thread_time(), time.perf_counter()
                    try:
                        n = normal_of(prepared, P, tip, view)
                    except PerceptionError:
                        n = None
                    t2 = time.perf_counter()
                    cpu_times.append(time.thread_time() - c1)
                    times.append(t2 - t1)
                    prep_times.append(t1 - t0)
                    if r == 0:
                        if n is None:
                            refused += 1
                        else:
                            errs[name].append(angle_deg(n, truth))
            row: dict[str, Any] = dict(_stats_ms(times, cpu_times))
            if prepare is not None:
                row["prep_median_ms"] = float(np.median(prep_times) * 1e3)
            row["error_deg_median"] = {s: float(np.median(e)) if e else None for s, e in errs.items()}
            row["error_deg_p95"] = {s: float(np.percentile(e, 95)) if e else None for s, e in errs.items()}
            row["refused"] = refused
            rows[label] = row
        out[str(N)] = rows
    return out


def bench_filter(seed: int) -> dict:
    """NormalFilter on a 0.25 Hz ±5° respiration-like normal motion sampled at 30 Hz with 0.15° noise."""
    rng = np.random.default_rng(seed)
    f_hz, amp, fs, noise = 0.25, math.radians(5.0), 30.0, math.radians(0.15)
    t = np.arange(0, 40.0, 1 / fs)
    truth = amp * np.sin(2 * math.pi * f_hz * t)
    meas = truth + rng.standard_normal(t.size) * noise

    def normal(a: float) -> np.ndarray:
        return np.array([0.0, -math.sin(a), math.cos(a)])

    rows = []
    for tau in (0.0, 0.05, 0.1, 0.2, 0.5):
        flt = NormalFilter(tau)
        out = np.array(
            [math.atan2(-n[1], n[2]) for n in (flt.update(normal(a), ti) for a, ti in zip(meas, t))]
        )
        keep = t > 5.0  # after the start-up transient
        # measured delay: the lag that best aligns the output with the truth (least squares over a grid)
        lags = np.arange(0.0, 0.6, 0.002)
        res = [
            np.mean((out[keep] - amp * np.sin(2 * math.pi * f_hz * (t[keep] - lag)) * _gain(f_hz, tau)) ** 2)
            for lag in lags
        ]
        lag = float(lags[int(np.argmin(res))])
        jitter = out[keep] - amp * _gain(f_hz, tau) * np.sin(2 * math.pi * f_hz * (t[keep] - lag))
        rows.append(
            {
                "tau_s": tau,
                "measured_delay_ms": lag * 1e3,
                "predicted_delay_ms": flt.phase_lag_s(f_hz, 1 / fs) * 1e3,
                "gain": _gain(f_hz, tau),
                "jitter_deg": math.degrees(float(np.std(jitter))),
                "error_vs_truth_deg_rms": math.degrees(
                    float(np.sqrt(np.mean((out[keep] - truth[keep]) ** 2)))
                ),
            }
        )
    return {"motion": "0.25 Hz, ±5°, 30 Hz samples, 0.15° noise", "rows": rows}


def _gain(f_hz: float, tau: float) -> float:
    return 1.0 / math.sqrt(1.0 + (2 * math.pi * f_hz * tau) ** 2)


# --------------------------------------------------------------------------------------------------


def _fmt(v: float | None, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def report(result: dict) -> list[str]:
    lines = [f"machine: {result['cpu']}; load average {result['load_average']}", ""]
    p = result["pipeline"]
    lines.append(f"1. pipeline, {p['frames']} (ms per pair)")
    lines.append(f"   {'stage':<10} {'median':>8} {'p95':>8}")
    for s, st in p["stages"].items():
        lines.append(f"   {s:<10} {st['median_ms']:>8.3f} {st['p95_ms']:>8.3f}")
    lines.append(
        f"   {'process()':<10} {p['total']['median_ms']:>8.3f} {p['total']['p95_ms']:>8.3f}   "
        f"(cpu median {p['total']['cpu_median_ms']:.3f}; {p['total']['runs']} runs)"
    )
    errs = ", ".join(f"{k} {v:.3f}°" for k, v in p["normal_error_deg_median"].items())
    lines.append(f"   normal error (median): {errs}")
    lines.append("")
    lines.append("2. fit alone (time in ms; normal error against ground truth in degrees, median per scene)")
    head = f"   {'N':>7} {'method':<30} {'median':>9} {'p95':>9} {'cpu':>8} {'prep':>8} " + " ".join(
        f"{s:>8}" for s in SCENES
    )
    lines.append(head)
    for N, rows in result["fit"].items():
        for label, r in rows.items():
            e = r["error_deg_median"]
            prep = _fmt(r.get("prep_median_ms"), ".2f")
            lines.append(
                f"   {N:>7} {label:<30} {r['median_ms']:>9.3f} {r['p95_ms']:>9.3f} {r['cpu_median_ms']:>8.3f} {prep:>8} "
                + " ".join(f"{_fmt(e[s]):>8}" for s in SCENES)
                + (f"  refused {r['refused']}" if r["refused"] else "")
            )
    if not result["cgal_installed"]:
        lines.append("   (c) CGAL: not run, the cgal package is not installed")
    lines.append("   cpu: median CPU time of the calling thread; prep: converting the numpy points into the")
    lines.append("   library's cloud (not in median/p95)")
    lines.append("")
    lines.append(f"3. normal filter, {result['filter']['motion']}")
    lines.append(
        f"   {'tau_s':>6} {'delay ms':>9} {'predicted':>10} {'gain':>6} {'jitter °':>9} {'rms err °':>10}"
    )
    for r in result["filter"]["rows"]:
        lines.append(
            f"   {r['tau_s']:>6.2f} {r['measured_delay_ms']:>9.0f} {r['predicted_delay_ms']:>10.0f} {r['gain']:>6.3f} "
            f"{r['jitter_deg']:>9.3f} {r['error_vs_truth_deg_rms']:>10.3f}"
        )
    lines.append("")
    lines.append("targets")
    for name, (ok, text) in result["targets"].items():
        lines.append(f"   [{'pass' if ok else 'FAIL'}] {name}: {text}")
    return lines


def _targets(result: dict) -> dict[str, tuple[bool, str]]:
    """Pass/fail of the issue's targets. Speed is judged on CPU time of the calling thread (the work done
    on the one core), because wall time on a shared machine also counts other processes' turns."""
    t: dict[str, tuple[bool, str]] = {}
    tot = result["pipeline"]["total"]
    cpu = tot["cpu_median_ms"]
    t["pipeline"] = (
        cpu <= TARGETS["pipeline_median_ms"],
        f"process() median {cpu:.2f} ms CPU (wall {tot['median_ms']:.2f} ms) <= 5 ms",
    )
    if "20000" in result["fit"]:
        rows = result["fit"]["20000"]
        ours, base = rows["quadric (ours)"], rows["(a) lstsq eq.4 in {b}"]
        ratio = base["cpu_median_ms"] / ours["cpu_median_ms"]
        t["speed at N=20k"] = (
            ratio >= TARGETS["speedup_20k"],
            f"median CPU {ours['cpu_median_ms']:.3f} ms vs (a) {base['cpu_median_ms']:.3f} ms: {ratio:.1f}x "
            f"faster (wall {base['median_ms'] / ours['median_ms']:.1f}x), >= 10x",
        )
    for N, rows in result["fit"].items():
        ours = rows["quadric (ours)"]["error_deg_median"]
        for s in SCENES:
            limit = TARGETS["flat_deg"] if s == "flat" else TARGETS["curved_deg"]
            others = [r["error_deg_median"][s] for k, r in rows.items() if k[:3] in ("(a)", "(b)", "(c)")]
            others = [o for o in others if o is not None]
            ok = ours[s] is not None and ours[s] <= limit and all(ours[s] < o for o in others)
            best = min(others) if others else math.nan
            t[f"accuracy {s} N={N}"] = (
                ok,
                f"{_fmt(ours[s])}° <= {limit}° and below the best baseline {best:.3f}°",
            )
    return t


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="omnitilt bench perception",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", type=Path, help="write the results as JSON to this path")
    parser.add_argument(
        "--plots", type=Path, help="write time-vs-N and error plots (PNG) into this directory"
    )
    parser.add_argument(
        "--repeats", type=int, default=30, help="process() calls per scene and tilt (default 30)"
    )
    parser.add_argument(
        "--patches", type=int, default=6, help="patches per scene and N for the fit (default 6)"
    )
    parser.add_argument("--quick", action="store_true", help="N = 2k and 20k only, 3 patches, 10 repeats")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[0]})
    cv2.setNumThreads(1)
    sizes = SIZES[:2] if args.quick else SIZES
    patches = 3 if args.quick else args.patches
    repeats = 10 if args.quick else args.repeats
    blas = "1 thread" if _BLAS_SINGLE else "default threads (numpy was loaded before this module)"
    result: dict = {
        "cpu": f"pinned to CPU {cpus[0]} of {len(cpus)}, OpenCV threads {cv2.getNumThreads()}, OpenBLAS {blas}",
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "cgal_installed": _has_cgal(),
        "pipeline": bench_pipeline(repeats, args.seed),
        "fit": bench_fit(sizes, patches, not args.quick, args.seed + 1),
        "filter": bench_filter(args.seed + 2),
    }
    result["targets"] = _targets(result)
    print("\n".join(report(result)))
    if args.plots:
        _plots(result, args.plots)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0


def _plots(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    Ns = sorted(int(n) for n in result["fit"])
    labels = list(result["fit"][str(Ns[0])])
    fig, axes = plt.subplots(1, 1 + len(SCENES), figsize=(16, 4.2))
    for label in labels:
        xs = [n for n in Ns if label in result["fit"][str(n)]]
        axes[0].loglog(xs, [result["fit"][str(n)][label]["cpu_median_ms"] for n in xs], "o-", label=label)
        for ax, s in zip(axes[1:], SCENES):
            ys = [result["fit"][str(n)][label]["error_deg_median"][s] for n in xs]
            ax.semilogx(xs, [math.nan if y is None else y for y in ys], "o-", label=label)
    axes[0].set(xlabel="points N", ylabel="median CPU time (ms)", title="fit time (one core, one thread)")
    axes[0].grid(True, which="both", alpha=0.3)
    for ax, s in zip(axes[1:], SCENES):
        ax.set(xlabel="points N", ylabel="median normal error (deg)", title=f"{s}, 5 % outliers")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "perception_fit.png", dpi=110)
    plt.close(fig)
    stages = result["pipeline"]["stages"]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    med = [v["median_ms"] for v in stages.values()]
    up = [v["p95_ms"] - v["median_ms"] for v in stages.values()]
    ax.bar(list(stages), med, yerr=[np.zeros(len(med)), up], capsize=4)
    ax.axhline(TARGETS["pipeline_median_ms"], color="r", ls="--", label="5 ms target (whole pair)")
    tot = result["pipeline"]["total"]
    ax.axhline(tot["median_ms"], color="k", ls=":", label=f"whole pair: median {tot['median_ms']:.2f} ms")
    ax.set(ylabel="wall ms per 848×480 pair (median, bar to p95)", title="pipeline stages")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "perception_stages.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
