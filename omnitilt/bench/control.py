"""``omnitilt bench control``: the control core's step time and the safety supervisor's reaction times.

1. core step: ``Controller.step`` + ``SafetySupervisor.check`` in closed loop on the kinematic FR3 plant
   (15 ms joint velocity lag, 600 N/m tissue, 0.1 N force noise) tracking a tilt that steps between
   −30°, 0°, +20° and +40° every 2 s at 7 N, ≥ 20 000 steps at 1 kHz simulated time. Wall time
   (``perf_counter``) and CPU time of the thread (``thread_time``), median / p99 / max, for the controller,
   the supervisor and both. Wall time includes preemption by other work on the machine; the load
   average is printed with the table.
2. reactions: control periods from an injected fault to its effect (zero commanded joint velocity, or
   for excessive force the first step that no longer presses), on the same loop.
3. live loop (``--live-seconds``): the whole system (twin, backend, console) running; the backend's
   control loop period, jitter, work time and camera-to-command latency, and the real-time priority
   its thread was granted (0: normal scheduling).

``--profile N`` prints the N functions of the closed loop with the most own time (cProfile), to see
where a control step spends it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from backend.control import ControlConfig, Controller, ControlOutput, ControlTarget, RobotModel
from backend.control.plant import KinematicPlant
from backend.safety import SafetyConfig, SafetyDecision, SafetyInputs, SafetySupervisor

DT = 0.001
UP = np.array([0.0, 0.0, 1.0])
TILTS_DEG = (-30.0, 0.0, 20.0, 40.0)
FRESH = {"camera-left": 0.01, "camera-right": 0.01, "robot": 0.001, "ultrasound": 0.02}


class Loop:
    """Controller + supervisor + kinematic plant, stepped at DT on a simulated clock."""

    def __init__(self, model: RobotModel, *, stiffness_n_per_m: float = 600.0, seed: int = 0) -> None:
        self.model = model
        q0 = model.q_home
        tip = model.fk(q0)[:3, 3]
        self.plant = KinematicPlant(
            RobotModel(),  # its own model: the plant's forward kinematics must not be the controller's
            q0,
            lag_s=0.015,
            plane_point_b=tip + UP * 7.0 / stiffness_n_per_m,
            stiffness_n_per_m=stiffness_n_per_m,
            force_noise_n=0.1,
            seed=seed,
        )
        self.ctl = Controller(ControlConfig(), model)
        self.safety_cfg = SafetyConfig()
        self.sup = SafetySupervisor(self.safety_cfg, model)
        self.alive = dict.fromkeys(self.safety_cfg.required_alive, True)
        self.i = 0

    def target(self) -> ControlTarget:
        k = int(self.i * DT / 2.0) % len(TILTS_DEG)
        return ControlTarget("track", tilt_rad=math.radians(TILTS_DEG[k]), force_n=7.0)

    def step(
        self,
        *,
        estop: bool = False,
        alive: dict[str, bool] | None = None,
        proposal: Callable[[ControlOutput], ControlOutput] | None = None,
        times: list[tuple[float, float, float, float]] | None = None,
    ) -> SafetyDecision:
        t = self.i * DT
        s = self.plant.state()
        target = self.target()
        w0, c0 = time.perf_counter(), time.thread_time()
        out = self.ctl.step(t=t, state=s, normal_b=UP, target=target)
        w1, c1 = time.perf_counter(), time.thread_time()
        if proposal is not None:
            out = proposal(out)
        inputs = SafetyInputs(
            t=t,
            force_n=float(np.linalg.norm(s.wrench_p[:3])),
            q=s.q,
            T_b_p=s.T_b_p,
            stream_age_s=dict(FRESH),
            alive=self.alive if alive is None else alive,
            estop=estop,
        )
        w2, c2 = time.perf_counter(), time.thread_time()
        d = self.sup.check(inputs, out, target)
        w3, c3 = time.perf_counter(), time.thread_time()
        if times is not None:
            times.append((w1 - w0, w3 - w2, c1 - c0, c3 - c2))
        self.plant.step(d.dq, DT)
        self.i += 1
        return d


def stats_us(x: np.ndarray) -> dict[str, float]:
    return {
        "median_us": float(np.median(x) * 1e6),
        "p99_us": float(np.percentile(x, 99) * 1e6),
        "max_us": float(np.max(x) * 1e6),
    }


def core_step_times(model: RobotModel, steps: int) -> dict[str, dict[str, float]]:
    loop = Loop(model)
    times: list[tuple[float, float, float, float]] = []
    for _ in range(steps):
        d = loop.step(times=times)
        if d.action != "none":
            raise RuntimeError(f"the benchmark loop tripped the supervisor: {[r.text for r in d.reasons]}")
    arr = np.array(times)
    return {
        "controller_wall": stats_us(arr[:, 0]),
        "supervisor_wall": stats_us(arr[:, 1]),
        "core_wall": stats_us(arr[:, 0] + arr[:, 1]),
        "controller_cpu": stats_us(arr[:, 2]),
        "supervisor_cpu": stats_us(arr[:, 3]),
        "core_cpu": stats_us(arr[:, 2] + arr[:, 3]),
    }


def _periods_to(decisions: list[SafetyDecision], done: Callable[[SafetyDecision], bool]) -> int:
    for k, d in enumerate(decisions):
        if done(d):
            return k
    raise RuntimeError("the reaction never happened")


def reactions(model: RobotModel) -> dict[str, dict[str, object]]:
    """Control periods from a fault injected at 2.5 s, mid-way through the turn from -30° to 0°, to its effect."""
    out: dict[str, dict[str, object]] = {}

    def run(
        fault: Callable[[Loop], list[SafetyDecision]],
        done: Callable[[Loop, SafetyDecision], bool],
        what: str,
        stiffness: float = 600.0,
    ) -> dict[str, object]:
        loop = Loop(model, stiffness_n_per_m=stiffness)
        for _ in range(2500):
            loop.step()
        decisions = fault(loop)
        k = _periods_to(decisions, lambda d: done(loop, d))
        return {"periods": k, "ms": k * DT * 1e3, "effect": what, "action": decisions[k].action}

    zero = lambda _loop, d: not np.any(d.dq)  # noqa: E731
    out["estop"] = run(lambda lp: [lp.step(estop=True) for _ in range(5)], zero, "zero joint velocity")
    out["liveliness_lost"] = run(
        lambda lp: [lp.step(alive={**lp.alive, "robot": False}) for _ in range(5)],
        zero,
        "zero joint velocity",
    )
    out["non_finite"] = run(
        lambda lp: [lp.step(proposal=lambda o: replace(o, dq=np.full(7, math.nan))) for _ in range(5)],
        zero,
        "zero joint velocity",
    )

    def overforce(lp: Loop) -> list[SafetyDecision]:
        lp.plant.plane_point_b = lp.plant.plane_point_b + UP * 0.005  # the patient pushes 5 mm into the probe
        return [lp.step() for _ in range(3000)]

    def not_pressing(lp: Loop, d: SafetyDecision) -> bool:
        q = lp.plant.q
        J = lp.model.jacobian(q)
        return float((J[:3] @ d.dq) @ lp.model.fk(q)[:3, 2]) <= 0.0

    out["force_limit"] = run(overforce, not_pressing, "no velocity into the body", stiffness=5000.0)
    out["force_limit_stop"] = run(overforce, zero, "retracted, then zero joint velocity", stiffness=5000.0)
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="omnitilt bench control", description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="closed-loop steps to time (>= 20000)")
    parser.add_argument("--json", type=Path, help="write the results as JSON to this path")
    parser.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="N",
        help="print the N closed-loop functions with most own time",
    )
    parser.add_argument(
        "--live-seconds",
        type=float,
        default=20.0,
        help="also run the whole live system (twin, backend, console) this long and report its control loop (0 = skip)",
    )
    args = parser.parse_args(argv)
    if args.steps < 20_000:
        print(
            f"omnitilt bench control: --steps {args.steps} is below the 20000 the statistics need",
            file=sys.stderr,
        )
        return 2
    model = RobotModel()
    load = os.getloadavg()
    step = core_step_times(model, args.steps)
    if args.profile > 0:
        profile_loop(model, args.steps, args.profile)
    react = reactions(model)

    print(
        f"control core step, {args.steps} closed-loop steps, load average {load[0]:.2f} on {os.cpu_count()} CPUs"
    )
    print(f"{'part':<12} {'clock':<5} {'median µs':>10} {'p99 µs':>10} {'max µs':>10}")
    for part in ("controller", "supervisor", "core"):
        for clock in ("wall", "cpu"):
            s = step[f"{part}_{clock}"]
            print(f"{part:<12} {clock:<5} {s['median_us']:>10.1f} {s['p99_us']:>10.1f} {s['max_us']:>10.1f}")
    print()
    print("safety reaction from the step the fault is seen (1 period = 1 ms)")
    print(f"{'fault':<18} {'periods':>7} {'ms':>8}  effect")
    for name, r in react.items():
        print(f"{name:<18} {r['periods']:>7} {r['ms']:>8.1f}  {r['effect']} ({r['action']})")
    live = live_loop(args.live_seconds) if args.live_seconds > 0 else {}
    if live:
        print()
        print(
            f"live control loop with twin, backend and console running ({args.live_seconds:.0f} s, last 4 s window)"
        )
        print(f"{'statistic':<22} {'value':>12}")
        for key, scale, unit in (
            ("rate_hz", 1.0, "Hz"),
            ("period_p50_s", 1e3, "ms"),
            ("period_p99_s", 1e3, "ms"),
            ("period_max_s", 1e3, "ms"),
            ("jitter_p99_s", 1e3, "ms"),
            ("work_p50_s", 1e6, "µs"),
            ("work_p99_s", 1e6, "µs"),
            ("latency_s", 1e3, "ms"),
            ("latency_p99_s", 1e3, "ms"),
            ("rt_priority", 1.0, ""),
        ):
            if key in live:
                print(f"{key:<22} {live[key] * scale:>9.2f} {unit}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "steps": args.steps,
                    "load_average": load[0],
                    "core_step": step,
                    "reactions": react,
                    "live_loop": live,
                },
                indent=2,
            )
        )
    return 0


def profile_loop(model: RobotModel, steps: int, top: int) -> None:
    """Print the ``top`` functions with the most own time over ``steps`` closed-loop steps (cProfile)."""
    import cProfile
    import pstats

    loop = Loop(model)
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(steps):
        loop.step()
    profiler.disable()
    print(f"profile of {steps} closed-loop steps (controller, supervisor and the kinematic plant)")
    pstats.Stats(profiler, stream=sys.stdout).sort_stats("tottime").print_stats(top)


def live_loop(seconds: float) -> dict[str, float]:
    """Run ``omnitilt sim`` for ``seconds`` and return the backend's loop statistics at the end
    (period, jitter, work time and camera-to-command latency over the loop's sliding window)."""
    from omnitilt.livesystem import LiveSystem

    with LiveSystem(["--scenario", "flat"]) as system:
        time.sleep(seconds)
        return dict(system.status().get("loop") or {})
