"""``omnitilt bench twin``: how fast the simulated twin runs, in lockstep and live.

Lockstep, per scene: the probe pressed on the skin and moving (a slow joint velocity sine), the arm
stepped at the robot rate with a robot state read every step, both cameras at the camera rate, B-mode
at its rate (when the scanner module is installed) and the truth at its rate. Reported: simulated
seconds per wall second, the process CPU time per simulated second and the median / p95 CPU time of
each read-out (CPU time, because wall time on a shared machine mostly measures the other processes).

Live: the live process (``python -m drivers.twin.live``) on a private loopback bus for a few seconds;
reported: the rate each stream arrived at a subscriber, against its nominal rate, and the live
process's CPU share (from its own ``stats:`` line).

    omnitilt bench twin [--seconds 20] [--scenes flat,abdomen,forearm,phantom] [--live-seconds 8]
                        [--no-live] [--json PATH]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from typing import Any

import numpy as np

from drivers.twin import Twin, load_scenario

SCENES = ("flat", "abdomen", "forearm", "phantom")


def _stats(samples: list[float]) -> dict[str, float]:
    if not samples:
        return {"median_ms": float("nan"), "p95_ms": float("nan"), "n": 0}
    a = np.array(samples) * 1e3
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "n": int(a.size)}


def lockstep(scene: str, seconds: float, overrides: list[str]) -> dict[str, Any]:
    """Run ``seconds`` of ``scene`` in lockstep and time it."""
    tw = Twin(load_scenario(scene, overrides))
    tw.place_probe(standoff_m=-0.008)
    have_bmode = importlib.util.find_spec("drivers.twin.ultrasound") is not None
    if have_bmode:
        tw.bmode_simulator()
    tw.cameras  # noqa: B018 - build the cameras outside the timed loop
    dt = 1.0 / tw.robot_hz
    steps = round(seconds * tw.robot_hz)
    cam_every = round(tw.robot_hz / tw.camera_hz)
    bmode_every = round(tw.robot_hz / tw.bmode_hz)
    truth_every = round(tw.robot_hz / tw.truth_hz)
    cost: dict[str, list[float]] = defaultdict(list)  # CPU time of each call (robust on a shared machine)
    phase = np.arange(7)
    clock, cpu_clock = time.perf_counter, time.process_time
    cpu0, wall0 = cpu_clock(), clock()
    for k in range(steps):
        dq = 0.03 * np.sin(2.0 * np.pi * 0.5 * k * dt + phase) if k % 10 == 0 else None
        c0 = cpu_clock()
        tw.step(dt, dq)
        c1 = cpu_clock()
        tw.robot_state()
        c2 = cpu_clock()
        cost["step"].append(c1 - c0)
        cost["robot_state"].append(c2 - c1)
        if k % truth_every == 0:
            tw.truth()
            cost["truth"].append(cpu_clock() - c2)
        if k % cam_every == 0:
            c3 = cpu_clock()
            tw.camera_frames()
            cost["camera_pair"].append(cpu_clock() - c3)
        if have_bmode and k % bmode_every == 0:
            c4 = cpu_clock()
            tw.bmode()
            cost["bmode"].append(cpu_clock() - c4)
    wall, cpu = clock() - wall0, cpu_clock() - cpu0
    return {
        "scene": scene,
        "sim_s": seconds,
        "wall_s": wall,
        "cpu_s": cpu,
        "sim_per_wall": seconds / wall,
        "cpu_per_sim_s": cpu / seconds,
        "camera_mode": tw.scenario.cameras.mode,
        "rates_hz": {
            "robot": tw.robot_hz,
            "camera": tw.camera_hz,
            "bmode": tw.bmode_hz if have_bmode else 0.0,
            "truth": tw.truth_hz,
        },
        "costs": {k: _stats(v) for k, v in cost.items()},
    }


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def live(seconds: float, scene: str) -> dict[str, Any]:
    """Run the live process for ``seconds`` and measure what a subscriber receives."""
    from bus import keys
    from bus.session import Bus, open_session

    have_bmode = importlib.util.find_spec("drivers.twin.ultrasound") is not None
    devices = "camera,robot,ultrasound" if have_bmode else "camera,robot"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    sc = load_scenario(scene)
    nominal = {
        "robot": sc.rates.robot_hz,
        "truth": sc.rates.truth_hz,
        "camera-left": sc.rates.camera_hz,
        "camera-right": sc.rates.camera_hz,
    }
    if have_bmode:
        nominal["ultrasound"] = sc.rates.bmode_hz
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "drivers.twin.live",
            "--scenario",
            scene,
            "--bus",
            endpoint,
            "--devices",
            devices,
            "--duration",
            str(seconds + 30),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    arrivals: dict[str, list[float]] = defaultdict(list)
    lock = threading.Lock()
    assert proc.stdout is not None and proc.stderr is not None
    try:
        ready = proc.stdout.readline()
        if not ready.startswith("ready:"):
            raise RuntimeError(f"the live twin did not start: {ready}{proc.stderr.read()}")

        def keep(name):
            def cb(_msg):
                with lock:
                    arrivals[name].append(time.monotonic())

            return cb

        with open_session(endpoint, listen_hub=False) as session:
            bus = Bus(session)
            bus.subscribe(keys.ROBOT_STATE, keep("robot"))
            bus.subscribe(keys.TRUTH, keep("truth"))
            bus.subscribe(keys.BMODE, keep("ultrasound"))
            for cam in ("left", "right"):
                bus.subscribe(keys.CAMERA_RGBD, keep(f"camera-{cam}"), camera_id=cam)
            time.sleep(1.0)  # settle: connections, first frames
            with lock:
                arrivals.clear()
            start = time.monotonic()
            time.sleep(seconds)
            end = time.monotonic()
            with lock:
                counts = {k: sum(1 for t in v if start <= t <= end) for k, v in arrivals.items()}
            bus.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    stats = {}
    for line in out.splitlines():
        if line.startswith("stats: "):
            stats = json.loads(line.removeprefix("stats: "))
    if not stats:
        raise RuntimeError(f"the live twin printed no stats line (exit {proc.returncode}): {err[-2000:]}")
    span = end - start
    return {
        "scene": scene,
        "seconds": span,
        "streams": {
            k: {"nominal_hz": hz, "received_hz": counts.get(k, 0) / span} for k, hz in nominal.items()
        },
        "process_cpu_share": stats["cpu_share"],
        "process_overruns": stats["overruns"],
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="omnitilt bench twin", description="How fast the simulated twin runs, in lockstep and live."
    )
    p.add_argument(
        "--seconds", type=float, default=20.0, help="simulated seconds per scene in lockstep (default 20)"
    )
    p.add_argument("--scenes", default=",".join(SCENES), help="comma list of scenes (default all)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="scenario override for every scene (repeatable)",
    )
    p.add_argument(
        "--live-seconds", type=float, default=8.0, help="measuring window of the live run (default 8 s)"
    )
    p.add_argument("--live-scene", default="abdomen", help="scene of the live run (default abdomen)")
    p.add_argument("--no-live", action="store_true", help="skip the live run")
    p.add_argument("--json", default=None, metavar="PATH", help="write the results as JSON")
    args = p.parse_args(argv)
    scenes = [s for s in args.scenes.split(",") if s]
    bad = [s for s in scenes if s not in SCENES]
    if bad or not scenes:
        print(f"omnitilt bench twin: unknown scene(s) {bad}; choose from {list(SCENES)}", file=sys.stderr)
        return 2
    if not args.seconds > 0 or not args.live_seconds > 0:
        print("omnitilt bench twin: --seconds and --live-seconds must be > 0", file=sys.stderr)
        return 2
    load_before = os.getloadavg()
    machine: dict[str, Any] = {"cpus": os.cpu_count(), "loadavg_at_start": list(load_before)}
    runs: list[dict[str, Any]] = []
    print(
        f"lockstep: {args.seconds:g} simulated s per scene (1 kHz robot, cameras, B-mode, truth); load average {load_before[0]:.2f}"
    )
    print(
        f"{'scene':<9} {'sim s/wall s':>12} {'cpu s/sim s':>11} {'step ms':>13} {'state ms':>13} {'cams ms':>13} {'bmode ms':>13} {'truth ms':>13}"
    )
    for scene in scenes:
        r = lockstep(scene, args.seconds, args.overrides)
        runs.append(r)
        c = r["costs"]

        def cell(name: str, c=c) -> str:
            s = c.get(name)
            return f"{s['median_ms']:6.3f}/{s['p95_ms']:6.3f}" if s and s["n"] else f"{'-':>13}"

        print(
            f"{scene:<9} {r['sim_per_wall']:12.2f} {r['cpu_per_sim_s']:11.3f} {cell('step')} {cell('robot_state')} {cell('camera_pair')} {cell('bmode')} {cell('truth')}"
        )
    print("(CPU ms per call, median/p95; cams = both cameras at", runs[0]["camera_mode"] + ")")
    for r in runs:
        if r["scene"] == "abdomen":
            print(
                f"abdomen: 60 simulated s take ≈ {60.0 / r['sim_per_wall']:.1f} s of wall time and "
                f"{60.0 * r['cpu_per_sim_s']:.1f} s of CPU time for the twin alone"
            )
    lv: dict[str, Any] | None = None
    if not args.no_live:
        lv = live(args.live_seconds, args.live_scene)
        print(
            f"\nlive: {args.live_scene}, {lv['seconds']:.1f} s window; live process CPU share {lv['process_cpu_share']:.2f} of one core, {lv['process_overruns']} overruns"
        )
        print(f"{'stream':<13} {'nominal Hz':>10} {'received Hz':>11}")
        for name, s in lv["streams"].items():
            print(f"{name:<13} {s['nominal_hz']:10.1f} {s['received_hz']:11.1f}")
    machine["loadavg_at_end"] = list(os.getloadavg())
    print(f"load average at the end {machine['loadavg_at_end'][0]:.2f} on {os.cpu_count()} cores")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"machine": machine, "lockstep": runs, "live": lv}, fh, indent=2)
    return 0
