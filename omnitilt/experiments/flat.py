"""``omnitilt experiment flat``: the paper's flat-surface tilt protocol (sections III.A, IV.A, Fig. 5).

The probe contacts the twin's rigid plate near normal; the controller is then commanded, one target at a
time, to hold each out-of-plane tilt of −40, −30, −20, −10, 10, 20, 30 and 40° relative to the surface
normal (the probe returns near normal between targets). Per target: steady-state mean tilt, absolute
error, RMSE and standard deviation over the last part of the hold, and the settling time into a 2° band,
scored by the twin's true tilt (the paper's motion capture) and by the estimated normal the controller
used. Contact force and safety reactions are checked throughout.

Headline across seeds (``--seeds N``): the mean |tilt error| by the twin's truth, the targets that do not
settle within 1.5 s, the largest steady-state std, the slowest settling time, the error against the
estimated normal and the true force.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

from backend.lockstep import SAFETY_ACTIONS
from omnitilt.experiments import _common as c

SCENE = "flat"
TARGETS_DEG = (-40.0, -30.0, -20.0, -10.0, 10.0, 20.0, 30.0, 40.0)
BAND_DEG = 2.0
SETTLE_GOAL_S = 1.5  # the target: every target settles within this
PAPER: dict[str, Any] = {
    "mae_deg": "1.06 ± 0.66",
    "max_std_deg": 0.13,
    "settled": "7 of 8",
    "settling_s": "1.57–5.66",
    "note": "+30° ended at 27.51° (not settled)",
}
METRICS = (
    c.Metric(
        "mae_deg",
        "mean |tilt error| ° (truth)",
        "|err| °",
        paper=PAPER["mae_deg"],
        goals=(c.Goal("mean", "<=", 0.5), c.Goal("p90", "<=", 0.8)),
    ),
    c.Metric(
        "unsettled",
        f"targets not settled in {SETTLE_GOAL_S} s",
        "unsettled",
        fmt=".0f",
        paper="1 of 8 (not in 5.66 s)",
        goals=(c.Goal("mean", "<=", 0.0),),
    ),
    c.Metric("slowest_settle_s", "slowest settling s", "slowest s", paper=PAPER["settling_s"]),
    c.Metric(
        "max_std_deg",
        "max steady-state std °",
        "max std °",
        fmt=".3f",
        paper="0.13",
        goals=(c.Goal("mean", "<=", 0.1),),
    ),
    c.Metric("mae_estimated_deg", "mean |error| vs estimated normal °", "est |err| °", fmt=".3f"),
    c.Metric("truth_force_n", "true force N (mean)", "force N"),
    c.CLEAN,
)


def _score(t: np.ndarray, y: np.ndarray, target: float, t_cmd: float, steady: np.ndarray) -> dict[str, Any]:
    err = y[steady] - target
    return {
        "mean_deg": float(np.mean(y[steady])),
        "abs_error_deg": float(abs(np.mean(err))),
        "rmse_deg": float(np.sqrt(np.mean(err**2))),
        "std_deg": float(np.std(y[steady])),
        "settling_s": c.settling_time(t, y, target, BAND_DEG, t_cmd),
    }


def run(args: Any) -> dict[str, Any]:
    rig = c.build("flat", args)
    ls = rig.lockstep
    rig.progress(ls.t, "placing the probe over the plate and approaching")
    c.make_contact(rig, settle_s=1.0)
    if args.force is not None:
        rig.command("set_force", newtons=args.force)
    trials = []
    for i, target in enumerate(args.targets):
        if i > 0 or abs(math.degrees(rig.core.status(ls.t).tilt_rad)) > 1.0:
            rig.command("set_target_tilt", degrees=0.0)
            ls.run(args.return_s)
        t_cmd = ls.t
        rig.command("set_target_tilt", degrees=target)
        ls.run(args.hold_s)
        trials.append((target, t_cmd, ls.t))
        rig.progress(ls.t, f"target {target:+.0f}° held for {args.hold_s:.1f} s")
    rec = ls.recording()
    t = rec["t"]
    results = []
    for target, t0, t1 in trials:
        hold = rec.window(t0, t1)
        steady = rec.window(t1 - args.steady_s, t1)[hold]
        th = t[hold]
        truth = _score(th, c.deg(rec["truth_tilt"][hold]), target, t0, steady)
        est = _score(th, c.deg(rec["est_tilt"][hold]), target, t0, steady)
        f_mean, f_std = c.mean_std(rec["force"][hold])
        ft_mean, ft_std = c.mean_std(rec["truth_force"][hold])
        results.append(
            {
                "target_deg": target,
                "t_command_s": t0,
                "truth": truth,
                "estimated": est,
                "force_n": [f_mean, f_std],
                "truth_force_n": [ft_mean, ft_std],
                "truth_force_min_n": float(np.min(rec["truth_force"][hold])),
                "in_contact": bool(np.all(rec["in_contact"][hold] > 0.5)),
                "safety_actions": sorted({SAFETY_ACTIONS[int(a)] for a in rec["safety"][hold]} - {"none"}),
            }
        )
    all_run = rec.window(trials[0][1], trials[-1][2])
    errors = np.array([r["truth"]["abs_error_deg"] for r in results])
    settle = [r["truth"]["settling_s"] for r in results]
    summary = {
        "mae_deg": [float(errors.mean()), float(errors.std())],
        "mae_estimated_deg": float(np.mean([r["estimated"]["abs_error_deg"] for r in results])),
        "max_std_deg": float(max(r["truth"]["std_deg"] for r in results)),
        "settled": int(sum(s is not None for s in settle)),
        "targets": len(results),
        "settling_s": [
            min((s for s in settle if s is not None), default=None),
            max((s for s in settle if s is not None), default=None),
        ],
        "force_n": list(c.mean_std(rec["force"][all_run])),
        "truth_force_n": list(c.mean_std(rec["truth_force"][all_run])),
        "contact_held": bool(np.all(rec["in_contact"][all_run] > 0.5)),
        "safety_trips": sorted({SAFETY_ACTIONS[int(a)] for a in rec["safety"][all_run]} - {"none"}),
        "sim_s": ls.t,
        "wall_s": ls.wall_s,
        "camera_stamp_lag_s": rig.core.camera_stamp_lag_s,
    }
    return {
        "trials": results,
        "summary": summary,
        "paper": PAPER,
        "config": {
            "hold_s": args.hold_s,
            "steady_s": args.steady_s,
            "return_s": args.return_s,
            "band_deg": BAND_DEG,
            "scenario_overrides": list(args.set),
            "backend_overrides": list(args.backend_set),
        },
        "_recording": rec,
        "_trials": trials,
    }


def headline(res: dict[str, Any]) -> dict[str, float]:
    """The METRICS of one seed's result."""
    s = res["summary"]
    settle = [t["truth"]["settling_s"] for t in res["trials"]]
    return {
        "mae_deg": s["mae_deg"][0],
        "unsettled": float(sum(x is None or x > SETTLE_GOAL_S for x in settle)),
        "slowest_settle_s": max((math.inf if x is None else x) for x in settle),
        "max_std_deg": s["max_std_deg"],
        "mae_estimated_deg": s["mae_estimated_deg"],
        "truth_force_n": s["truth_force_n"][0],
        "clean": float(s["contact_held"] and not s["safety_trips"]),
    }


def report(res: dict[str, Any]) -> None:
    rows = []
    for r in res["trials"]:
        tr, es = r["truth"], r["estimated"]
        rows.append(
            [
                f"{r['target_deg']:+.0f}",
                tr["mean_deg"],
                tr["abs_error_deg"],
                tr["rmse_deg"],
                tr["std_deg"],
                tr["settling_s"],
                es["mean_deg"],
                es["abs_error_deg"],
                es["settling_s"],
                f"{r['force_n'][0]:.2f} ± {r['force_n'][1]:.2f}",
                r["in_contact"],
                ",".join(r["safety_actions"]) or "none",
            ]
        )
    print(
        c.table(
            [
                "target°",
                "mean°",
                "|err|°",
                "rmse°",
                "std°",
                "settle s",
                "est mean°",
                "est |err|°",
                "est settle s",
                "force N",
                "contact",
                "safety",
            ],
            rows,
            "per target (truth = the twin's true tilt; est = relative to the estimated normal)",
        )
    )
    s = res["summary"]
    settle = s["settling_s"]
    settle_txt = "-" if settle[0] is None else f"{settle[0]:.2f}–{settle[1]:.2f}"
    print()
    print(
        c.table(
            ["metric", "omnitilt (twin truth)", "paper (motion capture)"],
            [
                ["mean |error| °", f"{s['mae_deg'][0]:.2f} ± {s['mae_deg'][1]:.2f}", PAPER["mae_deg"]],
                ["max steady-state std °", f"{s['max_std_deg']:.3f}", f"{PAPER['max_std_deg']:.2f}"],
                ["targets settled (2° band)", f"{s['settled']} of {s['targets']}", PAPER["settled"]],
                ["settling time s", settle_txt, PAPER["settling_s"]],
                ["force N (measured)", f"{s['force_n'][0]:.2f} ± {s['force_n'][1]:.2f}", "-"],
                ["force N (true)", f"{s['truth_force_n'][0]:.2f} ± {s['truth_force_n'][1]:.2f}", "-"],
            ],
            "summary",
        )
    )
    print(f"simulated {s['sim_s']:.1f} s in {s['wall_s']:.1f} s of wall time")


def plot(res: dict[str, Any], plots_dir: str, caption: str) -> None:
    plt = c.pyplot()
    rec, trials = res["_recording"], res["_trials"]
    n = len(trials)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False, sharex=True)
    steady_s = res["config"]["steady_s"]
    for ax, (target, t0, t1), r in zip(axes.flat, trials, res["trials"]):
        w = rec.window(t0 - 0.5, t1)
        t = rec["t"][w] - t0
        ax.axvspan(t1 - t0 - steady_s, t1 - t0, color="tab:green", alpha=0.15, label="steady-state window")
        ax.axhspan(target - BAND_DEG, target + BAND_DEG, color="tab:orange", alpha=0.08)
        ax.plot(t, c.deg(rec["truth_tilt"][w]), color="tab:blue", lw=1.4, label="true tilt (twin)")
        ax.plot(t, c.deg(rec["est_tilt"][w]), color="0.45", lw=0.8, ls=":", label="tilt vs estimated normal")
        ax.axhline(target, color="tab:orange", ls="--", lw=1.2, label="commanded")
        settle = r["truth"]["settling_s"]
        ax.set_title(
            f"{target:+.0f}°: {r['truth']['mean_deg']:+.2f}°, settle "
            + ("-" if settle is None else f"{settle:.2f} s"),
            fontsize=9,
        )
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time since command (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("tilt (deg)")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle("Flat plate: normal-relative tilt responses (cf. paper Fig. 5)", y=1.02)
    c.save_figure(fig, plots_dir, "flat_tilt_responses.png", caption)
    plt.close(fig)

    fig, ax = plt.subplots(2, 1, figsize=(10, 4.5), sharex=True)
    t = rec["t"]
    ax[0].plot(t, c.deg(rec["truth_tilt"]), lw=1, label="true tilt")
    ax[0].plot(t, c.deg(rec["target_tilt"]), ls="--", lw=1, label="target")
    ax[0].set_ylabel("tilt (deg)")
    ax[0].legend(fontsize=8)
    ax[1].plot(t, rec["force"], lw=0.6, label="measured (wrench estimate)")
    ax[1].plot(t, rec["truth_force"], lw=0.8, label="true")
    ax[1].plot(t, rec["force_setpoint"], ls="--", lw=1, label="setpoint")
    ax[1].set_ylabel("force (N)")
    ax[1].set_xlabel("simulated time (s)")
    ax[1].legend(fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle("Flat plate: whole run")
    c.save_figure(fig, plots_dir, "flat_run.png", caption)
    plt.close(fig)


def main(argv: list[str]) -> int:
    p = c.parser("flat", __doc__.splitlines()[0])
    p.add_argument("--targets", type=float, nargs="+", default=list(TARGETS_DEG), help="tilt targets (deg)")
    p.add_argument("--hold-s", type=float, default=5.0, help="how long each target is held (s)")
    p.add_argument(
        "--steady-s", type=float, default=2.0, help="steady-state window at the end of each hold (s)"
    )
    p.add_argument("--return-s", type=float, default=2.0, help="time near normal between targets (s)")
    p.add_argument(
        "--force", type=float, default=None, help="contact force setpoint (N); default the backend's"
    )
    return c.finish(c.parse(p, argv), sys.modules[__name__], "flat")
