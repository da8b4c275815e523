"""``omnitilt bench bmode``: cost of one simulated B-mode frame per anatomy, and of the image scores.

For each scene the probe sits at the window pressed to the pivot depth, tilted to the scene's S4C tilt
where it has one (phantom, abdomen), and moves slightly every frame so no cache helps; the render time
(wall and process CPU) and the time of equation 6 and equation 11 on the frames are reported.
``--plots DIR`` writes one frame per scene and the phantom's equation-11 score against probe tilt.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from backend.scoring import fan_roi_mask, score_intensity, score_s4c
from drivers.twin.anatomy import SCENES, make_anatomy
from drivers.twin.ultrasound import BmodeSimulator


def probe_pose(tilt_rad: float, tip_body: np.ndarray) -> np.ndarray:
    """(4, 4) T_body_p: array along x_body, z_p = -z_body rotated by ``tilt_rad`` about probe x, tip at ``tip_body``."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    T = np.eye(4)
    T[:3, :3] = rot_x @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = tip_body
    return T


#: how far the tip is pressed below the skin in scenes without a pivot depth of their own (flat, forearm)
PRESS_DEPTH_M = 0.003


def _window_pose(anatomy_name: str, tilt_deg: float | None = None) -> tuple[np.ndarray, float]:
    """The bench pose at the scene's window and the tilt (deg) it uses (the S4C tilt where there is one)."""
    p = make_anatomy(anatomy_name).params
    if tilt_deg is None:
        tilt_deg = p["s4c_tilt_deg"] if "s4c_tilt_deg" in p else 0.0
    depth = p["pivot_depth_m"] if "pivot_depth_m" in p else PRESS_DEPTH_M
    tip = np.array([p["window_xy_m"][0], p["window_xy_m"][1], -depth])
    return probe_pose(math.radians(tilt_deg), tip), tilt_deg


def _stats(seconds: list[float]) -> dict[str, float]:
    a = np.asarray(seconds) * 1e3
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95))}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="omnitilt bench bmode", description=__doc__)
    parser.add_argument("-n", "--frames", type=int, default=100, help="frames per scene")
    parser.add_argument("--rows", type=int, default=None, help="image rows (default: the scanner's)")
    parser.add_argument("--cols", type=int, default=None, help="image columns (default: the scanner's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write results as JSON to this path")
    parser.add_argument("--plots", default=None, help="write PNG figures to this directory")
    args = parser.parse_args(argv)
    config = {k: v for k, v in (("rows", args.rows), ("cols", args.cols)) if v is not None}

    results: dict[str, dict] = {}
    frames = {}
    for name in SCENES:
        sim = BmodeSimulator(name, config, seed=args.seed)
        T0, tilt = _window_pose(name)
        wall, cpu, s6, s11 = [], [], [], []
        roi = fan_roi_mask(sim.shape, sim.fan)
        for i in range(args.frames + 3):
            T = T0.copy()
            T[0, 3] += 1e-4 * (i % 20)  # a slow lateral slide: every frame differs
            w0, c0 = time.perf_counter(), time.process_time()
            frame = sim.render(T, 7.0, i / 25.0)
            w1, c1 = time.perf_counter(), time.process_time()
            score_intensity(frame.pixels, roi)
            w2 = time.perf_counter()
            score_s4c(frame.pixels, roi)
            w3 = time.perf_counter()
            if i >= 3:  # the first frames warm caches
                wall.append(w1 - w0)
                cpu.append(c1 - c0)
                s6.append(w2 - w1)
                s11.append(w3 - w2)
        frames[name] = (frame.pixels, tilt)
        results[name] = {
            "shape": list(sim.shape),
            "render_wall": _stats(wall),
            "render_cpu": _stats(cpu),
            "score_eq6": _stats(s6),
            "score_eq11": _stats(s11),
        }

    head = f"{'scene':<9} {'render ms (median/p95)':>23} {'cpu ms (median)':>16} {'eq6 ms':>8} {'eq11 ms':>8}"
    print(
        f"B-mode simulator, {args.frames} frames per scene, image {tuple(next(iter(results.values()))['shape'])}"
    )
    print(head)
    print("-" * len(head))
    for name, r in results.items():
        w, c = r["render_wall"], r["render_cpu"]
        print(
            f"{name:<9} {w['median_ms']:>11.2f} / {w['p95_ms']:<9.2f} {c['median_ms']:>16.2f} "
            f"{r['score_eq6']['median_ms']:>8.3f} {r['score_eq11']['median_ms']:>8.3f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    if args.plots:
        _plots(Path(args.plots), frames, args.seed, config)
    return 0


def _plots(out: Path, frames: dict, seed: int, config: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(frames), figsize=(4 * len(frames), 3.4))
    for ax, (name, (pixels, tilt)) in zip(axes, frames.items()):
        ax.imshow(pixels, cmap="gray", vmin=0, vmax=255)
        ax.set_title(f"{name} (tilt {tilt:.0f}°, 7 N)")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "bmode_scenes.png", dpi=110)
    plt.close(fig)

    sim = BmodeSimulator("phantom", config, seed=seed)
    truth = sim.anatomy.params["s4c_tilt_deg"]
    tilts = np.arange(-5.0, 35.5, 1.0)
    roi = fan_roi_mask(sim.shape, sim.fan)
    parts = []
    for t in tilts:
        T, _ = _window_pose("phantom", float(t))
        r = score_s4c(sim.render(T, 7.2, 0.0).pixels, roi)
        parts.append((r.score, r.contrast, r.boundary))
    a = np.asarray(parts)
    fig, ax = plt.subplots(figsize=(6.4, 4))
    ax.plot(tilts, a[:, 0], "o-", label="S (eq. 11, α = 0.5)")
    ax.plot(tilts, a[:, 1], "--", label="S_contrast (Otsu / 255)")
    ax.plot(tilts, a[:, 2], ":", label="S_boundary (Sobel / 1020)")
    ax.axvline(truth, color="k", lw=0.8, label=f"phantom S4C tilt {truth:.0f}°")
    ax.set_xlabel("probe tilt about probe x, relative to the surface normal (°)")
    ax.set_ylabel("score")
    ax.set_title("Phantom: equation-11 score over an out-of-plane sweep")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "bmode_phantom_sweep.png", dpi=110)
    plt.close(fig)
