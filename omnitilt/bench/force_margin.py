"""``omnitilt bench force-margin``: the force loop's stability margins against loop rate and lateness,
with the nominal gains and with the gain schedule the controller applies, and the closed-loop check.

The analysis is ``backend.control.force_margin`` (the loop and its assumptions are in its docstring);
this command prints its tables, checks them in closed loop on the kinematic plant (a 5 kN/m plate,
robot states arriving late, the loop running slow), and draws the figure of ``docs/force_control.md``.

Run: ``omnitilt bench force-margin [--plots DIR] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from backend.control import ControlConfig, Controller, ControlTarget, RobotModel
from backend.control.force_margin import gain_schedule, margins
from backend.control.plant import KinematicPlant

SURFACES = {"abdomen 600 N/m": 600.0, "phantom 1.5 kN/m": 1500.0, "plate 5 kN/m": 5000.0}
LATENESS_S = (0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.2)
PERIODS_S = (0.001, 0.005, 0.02)
CLOSED_LOOP = [(0.001, 0.001), (0.001, 0.05), (0.005, 0.025), (0.02, 0.03), (0.02, 0.1)]
DT = 0.001


def margin_table(cfg: ControlConfig) -> list[dict[str, Any]]:
    """Phase margin (deg) for each surface, lateness and period, unscheduled and scheduled."""
    law_scales = dict(zip(*gain_schedule(cfg), strict=True))
    rows = []
    for name, k in SURFACES.items():
        for period in PERIODS_S:
            for late in LATENESS_S:
                d = late + 0.5 * period
                scale = float(np.interp(d, list(law_scales), list(law_scales.values())))
                nominal = margins(cfg, stiffness_n_per_m=k, delay_s=late, period_s=period)
                sched = margins(cfg, stiffness_n_per_m=k, delay_s=late, period_s=period, scale=scale)
                rows.append(
                    {
                        "surface": name,
                        "period_s": period,
                        "lateness_s": late,
                        "scale": scale,
                        "pm_nominal_deg": nominal.phase_deg,
                        "gm_nominal_db": nominal.gain_db,
                        "pm_scheduled_deg": sched.phase_deg,
                        "gm_scheduled_db": sched.gain_db,
                        "crossover_scheduled_rad_s": sched.crossover_rad_s,
                    }
                )
    return rows


def closed_loop(
    cfg: ControlConfig, period_s: float, lateness_s: float, seconds: float = 5.0
) -> dict[str, float]:
    """The plate pressed from 3 N to a 7 N setpoint with the loop every ``period_s`` on states
    ``lateness_s`` old: peak force and the force band of the last second (N)."""
    model = RobotModel()
    q0 = model.q_home
    tip = model.fk(q0)[:3, 3]
    k = SURFACES["plate 5 kN/m"]
    plant = KinematicPlant(
        model, q0, lag_s=0.015, plane_point_b=tip + np.array([0, 0, 3.0 / k]), stiffness_n_per_m=k
    )
    ctl = Controller(cfg, model)
    target = ControlTarget("track", force_n=7.0)
    history: list[Any] = []
    every, late = round(period_s / DT), round(lateness_s / DT)
    dq = np.zeros(7)
    force = []
    for i in range(round(seconds / DT)):
        history.append(plant.state())
        if i % every == 0:
            seen = history[max(0, len(history) - 1 - late)]
            dq = ctl.step(t=plant.t, state=seen, normal_b=plant.plane_normal_b, target=target).dq
        plant.step(dq, DT)
        force.append(plant.true_force_n(history[-1].T_b_p))
        del history[: max(0, len(history) - late - 2)]
    f = np.array(force)
    tail = f[-round(1.0 / DT) :]
    return {"peak_n": float(f.max()), "last_s_min_n": float(tail.min()), "last_s_max_n": float(tail.max())}


def plot(cfg: ControlConfig, out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    late = np.linspace(0.0, 0.2, 81)
    delays, scales = gain_schedule(cfg)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for (name, k), color in zip(SURFACES.items(), ("tab:green", "tab:orange", "tab:red"), strict=True):
        nominal = [margins(cfg, stiffness_n_per_m=k, delay_s=d, period_s=0.001).phase_deg for d in late]
        sched = [
            margins(
                cfg,
                stiffness_n_per_m=k,
                delay_s=d,
                period_s=0.001,
                scale=float(np.interp(d + 5e-4, delays, scales)),
            ).phase_deg
            for d in late
        ]
        ax1.plot(1e3 * late, np.clip(nominal, -180, 180), "--", color=color, label=f"{name}, nominal gains")
        ax1.plot(1e3 * late, np.clip(sched, -180, 180), "-", color=color, label=f"{name}, scheduled")
    ax1.axhline(cfg.force_phase_margin_deg, color="k", lw=0.8, ls=":")
    ax1.axhline(0.0, color="k", lw=0.8)
    ax1.set_xlabel("robot state lateness (ms), 1 kHz loop")
    ax1.set_ylabel("phase margin (deg)")
    ax1.set_ylim(-180, 120)
    ax1.set_title("force loop phase margin")
    ax1.legend(fontsize=7, loc="lower left")
    ax2.plot(1e3 * np.array(delays), scales, "o-")
    ax2.set_xlabel("lateness: state age + half the control period (ms)")
    ax2.set_ylabel("gain scale")
    ax2.set_title(
        f"gain schedule (≥ {cfg.force_phase_margin_deg:.0f}° on {cfg.force_stiffness_max_n_per_m:.0f} N/m)"
    )
    ax2.set_xscale("symlog", linthresh=10)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "force_margin.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnitilt bench force-margin", description=__doc__.splitlines()[0])
    p.add_argument("--plots", type=Path, default=None, help="write force_margin.png into this directory")
    p.add_argument("--json", type=Path, default=None, help="write the tables as JSON here")
    args = p.parse_args(argv)
    cfg = ControlConfig()
    delays, scales = gain_schedule(cfg)
    print("gain schedule (stiffest surface", f"{cfg.force_stiffness_max_n_per_m:.0f} N/m):")
    print("  " + "  ".join(f"{1e3 * d:g} ms → {g:.2f}" for d, g in zip(delays, scales, strict=True)))
    rows = margin_table(cfg)
    print(f"\n{'surface':<18} {'period':>7} {'late':>7} {'PM nominal':>11} {'PM scheduled':>13} {'scale':>6}")
    for r in rows:
        print(
            f"{r['surface']:<18} {1e3 * r['period_s']:>5.0f}ms {1e3 * r['lateness_s']:>5.0f}ms "
            f"{r['pm_nominal_deg']:>10.0f}° {r['pm_scheduled_deg']:>12.0f}° {r['scale']:>6.2f}"
        )
    print("\nclosed loop on the plate (3 N → 7 N), kinematic plant:")
    loops = []
    for period, late in CLOSED_LOOP:
        res: dict[str, Any] = {"period_s": period, "lateness_s": late}
        res["scheduled"] = closed_loop(cfg, period, late)
        res["unscheduled"] = closed_loop(ControlConfig(force_stiffness_max_n_per_m=10.0), period, late)
        loops.append(res)
        s, u = res["scheduled"], res["unscheduled"]
        print(
            f"  loop {1e3 * period:>4.0f} ms, state {1e3 * late:>4.0f} ms late: scheduled peak {s['peak_n']:5.1f} N, "
            f"last second {s['last_s_min_n']:.2f}–{s['last_s_max_n']:.2f} N | unscheduled peak {u['peak_n']:5.1f} N, "
            f"last second {u['last_s_min_n']:.2f}–{u['last_s_max_n']:.2f} N"
        )
    if args.plots:
        print(f"\nfigure: {plot(cfg, args.plots)}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        payload = {"schedule": {"lateness_s": delays, "scale": scales}, "margins": rows, "closed_loop": loops}
        args.json.write_text(
            json.dumps(payload, indent=2, default=lambda v: None if not math.isfinite(v) else v)
        )
    return 0
