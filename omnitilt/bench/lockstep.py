"""``omnitilt bench lockstep``: where the lockstep shell's time goes, rendering inline or in a worker.

For each render mode the same run: the scene's twin with the probe placed over the target, the
backend core enabled, approaching, in contact and tracking a 20° tilt; then ``--seconds`` simulated
seconds are timed. Reported per mode: wall seconds and main-process CPU seconds per simulated second,
the wall time of each part of the step (``Lockstep.timings``, per 10 simulated s), the render
worker's own render and CPU time and its start-up. Finally whether the two modes recorded the same
run (every recorded array, score and surface; the eq. 11 score to float32 precision).

    omnitilt bench lockstep [--scene abdomen] [--seconds 10] [--modes inline,process] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from typing import Any

import numpy as np

from backend.core import BackendCore
from backend.lockstep import CHANNELS, RENDER_MODES, Lockstep, LockstepConfig, Recording
from drivers.twin import Twin, load_scenario

TILT_DEG = 20.0


def run_mode(
    scene: str, seconds: float, render: str, overrides: list[str]
) -> tuple[dict[str, Any], Recording]:
    """Set up a tracking run of ``scene`` rendering ``render`` and time ``seconds`` simulated s of it."""
    wall0 = time.perf_counter()
    twin = Twin(load_scenario(scene, overrides))
    twin.place_probe(standoff_m=0.004)
    with tempfile.TemporaryDirectory(prefix="omnitilt-bench-") as presets:
        with Lockstep(twin, BackendCore(presets_dir=presets), LockstepConfig(render=render)) as ls:
            ls.run(0.2)
            for command, args in (
                ("enable", {}),
                ("approach", {}),
                ("set_target_tilt", {"degrees": TILT_DEG}),
            ):
                if command == "set_target_tilt":
                    ls.wait_state("contact", 10.0)
                reply = ls.command(command, **args)
                if not reply.accepted:
                    raise RuntimeError(f"{command} refused in state {reply.state!r}: {reply.reason}")
            setup_wall = time.perf_counter() - wall0
            before = dict(ls.timings)
            worker_cpu0 = ls.worker.cpu_s if ls.worker is not None else 0.0
            cpu0, w0, t0 = time.process_time(), time.perf_counter(), ls.t
            ls.run(seconds)
            wall, cpu, sim = time.perf_counter() - w0, time.process_time() - cpu0, ls.t - t0
            parts = {k: (v - before[k]) * 10.0 / sim for k, v in ls.timings.items()}
            out: dict[str, Any] = {
                "render": render,
                "sim_s": sim,
                "wall_s": wall,
                "wall_per_sim_s": wall / sim,
                "main_cpu_per_sim_s": cpu / sim,
                "setup_wall_s": setup_wall,
                "parts_wall_s_per_10_sim_s": parts,
                "state": ls.core.workflow.state,
            }
            if ls.worker is not None:
                out["worker_cpu_per_sim_s"] = (ls.worker.cpu_s - worker_cpu0) / sim
                out["worker_startup_s"] = ls.worker.startup_s
                out["worker_build_s"] = ls.worker.build_s
            rec = ls.recording()
    return out, rec


def same_run(a: Recording, b: Recording) -> dict[str, bool]:
    """Which parts of two recordings agree exactly (the surfaces without their compute times)."""
    return {
        "arrays": all(np.array_equal(a[k], b[k], equal_nan=True) for k in CHANNELS),
        "scores": np.array_equal(a.scores, b.scores, equal_nan=True),
        "surfaces": np.array_equal(a.surfaces[:, :4], b.surfaces[:, :4]),
        "events": [(e.kind, e.text) for e in a.events] == [(e.kind, e.text) for e in b.events],
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="omnitilt bench lockstep",
        description="Where the lockstep shell's time goes, rendering inline or in a worker process.",
    )
    p.add_argument("--scene", default="abdomen", help="scenario (default abdomen)")
    p.add_argument(
        "--seconds", type=float, default=10.0, help="simulated seconds timed per mode (default 10)"
    )
    p.add_argument(
        "--modes", default=",".join(RENDER_MODES), help="comma list of render modes (default both)"
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", default=None, metavar="PATH", help="write the results as JSON")
    args = p.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in RENDER_MODES]
    if bad or not modes or not args.seconds > 0:
        print(f"omnitilt bench lockstep: --modes from {list(RENDER_MODES)}, --seconds > 0", file=sys.stderr)
        return 2
    load = os.getloadavg()[0]
    print(
        f"lockstep: {args.scene}, tracking {TILT_DEG:g}°, {args.seconds:g} simulated s per mode; load {load:.2f}"
    )
    results, recordings = [], {}
    for mode in modes:
        res, rec = run_mode(args.scene, args.seconds, mode, args.overrides)
        results.append(res)
        recordings[mode] = rec
    names = list(dict.fromkeys(k for r in results for k in r["parts_wall_s_per_10_sim_s"]))
    print(f"{'':<34}" + "".join(f"{r['render']:>10}" for r in results))

    def row(label: str, values: list[Any]) -> None:
        print(
            f"{label:<34}" + "".join(f"{v:10.3f}" if isinstance(v, float) else f"{'-':>10}" for v in values)
        )

    row("wall s per simulated s", [r["wall_per_sim_s"] for r in results])
    row("main-process CPU s per simulated s", [r["main_cpu_per_sim_s"] for r in results])
    row("worker CPU s per simulated s", [r.get("worker_cpu_per_sim_s") for r in results])
    print("wall s per 10 simulated s:")
    for name in names:
        row(f"  {name}", [r["parts_wall_s_per_10_sim_s"].get(name) for r in results])
    row("worker start-up s (spawn to ready)", [r.get("worker_startup_s") for r in results])
    row("  of which its twin, cameras, atlas", [r.get("worker_build_s") for r in results])
    row("set-up wall s (to tracking)", [r["setup_wall_s"] for r in results])
    print("(worker_* parts run in the worker, on the other core, not in the main process's wall time)")
    same = None
    if len(recordings) == 2:
        same = same_run(*recordings.values())
        print(
            "same recording in both modes: "
            + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in same.items())
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"loadavg": load, "runs": results, "same_recording": same}, fh, indent=2)
    return 0 if same is None or all(same.values()) else 1
