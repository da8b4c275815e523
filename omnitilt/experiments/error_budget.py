"""``omnitilt experiment error-budget``: how much of the tilt and force error each error source of the
twin's profile causes, on the flat-plate and the respiration protocols, and what each backend
mitigation buys.

The 29 error sources of ``drivers.twin.ERROR_SOURCES`` are grouped into the families of ``FAMILIES``
(a family's sources act on the same stage: e.g. every camera timing error moves the pose a frame is
placed with). For each family the protocols run

- one on: the ``ideal`` profile with that family's keys set to the profile's (``--profile``, default
  ``bench``) values;
- all but one: the profile with that family's keys set back to ``ideal``'s (for most sources zero; for
  the few the earlier twin had, its level: per-camera mounting 0.5 mm / 0.2°, holes 1 %, a 0.6 N wrench
  bias, wrench noise);

plus ``ideal`` and the profile itself, and the profile with each backend mitigation switched off by its
key (``MITIGATIONS``) and with all of them off, and with each mitigation that is off by default switched
on (``OPTIONAL``: the normal filter, whose lag a 30 Hz camera makes 84 ms). Every run is one seed of one protocol in its own process.

Protocols (shortened, so that the budget runs in minutes):

- flat: the flat plate, tilt targets −30° and +30° (``FLAT_TARGETS_DEG``), held 2 s each (the last
  0.5 s scored), 1 s near normal between; tilt error: the RMS over the targets of the true steady tilt
  minus the target; force error: the RMS of the true force minus the setpoint over the holds;
- respiration: the breathing abdomen at 7.5 N, the expert jogs to 40° and locks half a second after
  arriving, the robot then holds the locked view for ``RESP_HOLD_S`` (two breaths; the full experiment
  also returns to normal and reloads the preset); tilt error: the standard deviation of the true tilt
  over the hold (how much the view moves while it is held: a constant bias of the estimated normal is
  in the lock too and cancels, and the offset against one instant's tilt at the lock would add that
  instant's breathing phase to every row); force error: the RMS of the true force minus the setpoint
  over the hold.

A family's share of an error is its share of the error's variance between ``ideal`` and the profile:
one on ``(e_on² − e_ideal²) / (e_profile² − e_ideal²)``, all but one
``(e_profile² − e_without²) / (e_profile² − e_ideal²)``, each e² the mean over seeds. Errors that
add independently add in variance, so the shares of independent families sum to about 100 %; they do
not where families interact (a negative share: the family's errors partly cancel others'). Where the
profile adds less than ``MIN_SPAN`` of the ideal error's variance (the respiration force error, which
the breathing itself makes), the shares are noise and not reported.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from omnitilt.experiments import _common as c

SCENE = "flat"  # the scenario whose file gives the first seed
FAMILIES: dict[str, tuple[str, ...]] = {
    "depth noise and scale": ("depth_noise", "depth_scale"),
    "holes, flying pixels": ("holes", "flying_pixels"),
    "gel holes, false depth": ("gel_holes", "gel_false_depth"),
    "probe in its holder": ("probe_mounting_translation", "probe_mounting_rotation"),
    "camera-pair mounting": ("pair_mounting_translation", "pair_mounting_rotation"),
    "per-camera mounting": ("camera_mounting_translation", "camera_mounting_rotation"),
    "camera timing, latency": (
        "exposure_lag",
        "exposure_jitter",
        "camera_phase",
        "camera_latency",
        "robot_state_latency",
    ),
    "arm kinematics": ("joint_offsets", "link_lengths"),
    "wrench bias": ("wrench_pose_bias", "wrench_bias_force", "wrench_bias_torque", "wrench_payload"),
    "wrench friction, noise": ("wrench_friction", "wrench_noise_force", "wrench_noise_torque"),
    "dimple": ("dimple",),
    "relaxation": ("relaxation",),
    "breathing deformation": ("breathing_deformation",),
}
#: backend mitigation → the override that switches it off
MITIGATIONS: dict[str, str] = {
    "indentation refit": "perception.indentation.enabled=false",
    "stamp lag estimate": "core.estimate_stamp_lag=false",
}
#: a mitigation that is off by default → the override that switches it on (measured as a row of its own)
OPTIONAL: dict[str, str] = {
    # lag at 30 Hz: 84 ms for a steady turn, 84 ms at 0.25 Hz breathing (backend.perception.temporal)
    "normal filter τ = 0.1 s": "core.normal_filter_tau_s=0.1",
}
#: the mitigation that waits for the calibration self-check (not measurable yet), and the family it removes
AWAITING = ("normal correction from the calibration file (identity today)", "camera-pair mounting")
PROTOCOLS = ("flat", "respiration")
FLAT_TARGETS_DEG = (-30.0, 30.0)
FLAT_HOLD_S = 2.0  # the last 0.5 s are scored: the ±30° steps have settled by 1.5 s
RESP_HOLD_S = 8.0
ERRORS = ("tilt", "force")
MIN_SPAN = 0.1  # shares need e_profile² − e_ideal² ≥ MIN_SPAN · e_ideal²


def source_overrides(family: str, profile: str) -> list[str]:
    """The scenario overrides that set every key of ``family``'s sources to ``profile``'s values."""
    from drivers.twin import ERROR_SOURCES
    from drivers.twin.profiles import read_profile

    tree = read_profile(profile)
    keys = sorted({k for src in FAMILIES[family] for k in ERROR_SOURCES[src]})
    out = []
    for key in keys:
        section, name = key.split(".")
        out.append(f"{key}={json.dumps(tree[section][name])}")
    return out


def configurations(profile: str) -> dict[str, tuple[str, list[str], list[str]]]:
    """Row name → (the profile to start from, scenario overrides, backend overrides)."""
    rows: dict[str, tuple[str, list[str], list[str]]] = {
        "ideal": ("ideal", [], []),
        profile: (profile, [], []),
    }
    for fam in FAMILIES:
        rows[f"+ {fam}"] = ("ideal", source_overrides(fam, profile), [])
        rows[f"− {fam}"] = (profile, source_overrides(fam, "ideal"), [])
    for mit, off in MITIGATIONS.items():
        rows[f"{profile}, {mit} off"] = (profile, [], [off])
    rows[f"{profile}, all mitigations off"] = (profile, [], list(MITIGATIONS.values()))
    for mit, on in OPTIONAL.items():
        rows[f"{profile}, {mit} on"] = (profile, [], [on])
    return rows


def _flat(args: argparse.Namespace) -> dict[str, float]:
    from omnitilt.experiments import flat

    ns = argparse.Namespace(**vars(args))
    ns.targets, ns.hold_s, ns.steady_s, ns.return_s, ns.force = (
        list(FLAT_TARGETS_DEG),
        FLAT_HOLD_S,
        0.5,
        1.0,
        None,
    )
    res = flat.run(ns)
    errs = np.array([t["truth"]["mean_deg"] - t["target_deg"] for t in res["trials"]])
    rec, trials = res["_recording"], res["_trials"]
    hold = np.zeros(len(rec["t"]), dtype=bool)
    for _, t0, t1 in trials:
        hold |= rec.window(t0, t1)
    force = rec["truth_force"][hold] - rec["force_setpoint"][hold]
    return {"tilt": float(np.sqrt(np.mean(errs**2))), "force": float(np.sqrt(np.mean(force**2)))}


def _respiration(args: argparse.Namespace) -> dict[str, float]:
    from omnitilt.experiments import respiration as resp

    ns = argparse.Namespace(**vars(args))
    force = 7.5
    rig = c.build("abdomen", ns, backend_sets=[*resp.SOFT_TISSUE_GAINS, f"workflow.force_setpoint_n={force}"])
    with rig:
        ls = rig.lockstep
        c.make_contact(rig, settle_s=0.5)
        rig.command("set_target_tilt", degrees=40.0)
        rig.wait("track", 20.0, "expert positioning")
        ls.run(0.5)
        rig.command("lock_expert")
        rig.wait("track", 20.0, "expert lock")
        t0 = ls.t
        ls.run(RESP_HOLD_S)
        rec = ls.recording()
    w = rec.window(t0, ls.t)
    f = rec["truth_force"][w] - force
    return {"tilt": float(np.degrees(np.std(rec["truth_tilt"][w]))), "force": float(np.sqrt(np.mean(f**2)))}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """One seed of one protocol (``args.protocol``) in one configuration (``args.row``): its errors."""
    return {
        "row": args.row,
        "protocol": args.protocol,
        **(_flat if args.protocol == "flat" else _respiration)(args),
    }


def _jobs(args: argparse.Namespace, seeds: list[int]) -> list[tuple[str, argparse.Namespace, bool]]:
    jobs = []
    for row, (profile, sets, backend) in configurations(args.profile).items():
        for protocol in args.protocols:
            for seed in seeds:
                ns = argparse.Namespace(**vars(args))
                ns.set = [
                    *(x for x in args.set if x.partition("=")[0].strip() != "seed"),
                    *sets,
                    f"seed={seed}",
                ]
                ns.backend_set = [*args.backend_set, *backend]
                ns.profile, ns.row, ns.protocol, ns.quiet, ns.render = profile, row, protocol, True, "inline"
                jobs.append((__name__, ns, False))
    return jobs


def _shares(
    e2: dict[str, dict[tuple[str, str], float]], profile: str, protocol: str, err: str
) -> dict[str, dict[str, float]]:
    """Family → {"on": share %, "without": share %} of the variance of ``err`` on ``protocol``."""
    ideal, full = e2["ideal"][(protocol, err)], e2[profile][(protocol, err)]
    span = full - ideal if full - ideal >= MIN_SPAN * ideal else 0.0
    out = {}
    for fam in FAMILIES:
        on, without = e2[f"+ {fam}"][(protocol, err)], e2[f"− {fam}"][(protocol, err)]
        out[fam] = {
            "on": 100.0 * (on - ideal) / span if span > 0 else math.nan,
            "without": 100.0 * (full - without) / span if span > 0 else math.nan,
        }
    return out


def summarize(runs: list[c.SeedRun], profile: str, protocols: tuple[str, ...]) -> dict[str, Any]:
    """Per row and (protocol, error): the RMS error over seeds (sqrt of the mean of the squares), the
    seeds' values, and the families' shares."""
    values: dict[str, dict[tuple[str, str], list[float]]] = {}
    failed = []
    for r in runs:
        if r.result is None:
            failed.append({"seed": r.seed, "error": r.error})
            continue
        for err in ERRORS:
            values.setdefault(r.result["row"], {}).setdefault((r.result["protocol"], err), []).append(
                r.result[err]
            )
    e2 = {row: {k: float(np.mean(np.square(v))) for k, v in d.items()} for row, d in values.items()}
    complete = all(len(e2.get(row, {})) == len(protocols) * len(ERRORS) for row in configurations(profile))
    shares = {f"{p}/{e}": _shares(e2, profile, p, e) for p in protocols for e in ERRORS} if complete else {}
    rms = {row: {f"{p}/{e}": math.sqrt(v) for (p, e), v in d.items()} for row, d in e2.items()}
    return {
        "rms": rms,
        "seed_values": {row: {f"{p}/{e}": v for (p, e), v in d.items()} for row, d in values.items()},
        "shares": shares,
        "failed": failed,
    }


def report(res: dict[str, Any]) -> None:
    """The RMS errors of every configuration, then each family's shares, then the mitigations."""
    profile, protocols = res["run"]["profile"], res["run"]["protocols"]
    cols = [f"{p}/{e}" for p in protocols for e in ERRORS]
    head = [f"{p} {e} {'°' if e == 'tilt' else 'N'}" for p in protocols for e in ERRORS]
    rms = res["rms"]
    rows = [[row, *(rms.get(row, {}).get(k) for k in cols)] for row in configurations(profile)]
    print(c.table(["configuration", *head], rows, f"RMS error over {len(res['run']['seeds'])} seeds"))
    for f in res["failed"]:
        print(f"  failed: seed {f['seed']}: {f['error']}")
    if not res["shares"]:
        print("(shares need every configuration: some failed)")
        return
    print()
    share_rows = []
    for fam, sources in FAMILIES.items():
        cells = []
        for k in cols:
            sh = res["shares"][k][fam]
            ok = math.isfinite(sh["on"])
            cells.append(f"{sh['on']:+.0f} / {sh['without']:+.0f}" if ok else "- (span < 10 %)")
        share_rows.append([fam, *cells, ", ".join(sources)])
    print(
        c.table(
            ["family", *head, "sources"],
            share_rows,
            f"share of the error variance between ideal and {profile}, % (one on from ideal / all but one from "
            f"{profile})",
        )
    )
    print()
    mit_rows = []
    for mit in [*MITIGATIONS, "all mitigations"]:
        row = f"{profile}, {mit} off"
        mit_rows.append([mit, *(f"{rms[row][k]:.2f} (with {rms[profile][k]:.2f})" for k in cols)])
    for mit in OPTIONAL:
        row = f"{profile}, {mit} on"
        mit_rows.append(
            [f"({mit}: switched on)", *(f"{rms[row][k]:.2f} (off {rms[profile][k]:.2f})" for k in cols)]
        )
    print(c.table(["mitigation switched off", *head], mit_rows, f"mitigations: {profile} without each"))
    print(
        f"not measurable yet: {AWAITING[0]}; it will remove the '{AWAITING[1]}' line's rotation part "
        "(the common camera-pair rotation tilts the normal in the probe frame)"
    )


def plot(res: dict[str, Any], plots_dir: str, caption: str) -> None:
    """Horizontal bars per family: its share (one on, all but one) of each protocol's tilt and force
    error."""
    plt = c.pyplot()
    protocols = res["run"]["protocols"]
    keys = [f"{p}/{e}" for p in protocols for e in ERRORS]
    fams = list(FAMILIES)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 0.42 * len(fams) + 1.8), sharey=True)
    y = np.arange(len(fams))
    for ax, k in zip(np.atleast_1d(axes), keys):
        sh = res["shares"][k]
        ax.barh(y - 0.2, [sh[f]["on"] for f in fams], 0.4, label="one on (from ideal)", color="tab:blue")
        ax.barh(y + 0.2, [sh[f]["without"] for f in fams], 0.4, label="all but one", color="tab:orange")
        ax.axvline(0, color="k", lw=0.8)
        p, e = k.split("/")
        ideal, full = res["rms"]["ideal"][k], res["rms"][res["run"]["profile"]][k]
        unit = "°" if e == "tilt" else "N"
        ax.set_title(f"{p}, {e} error\nRMS {ideal:.2f} {unit} (ideal) → {full:.2f} {unit}", fontsize=9)
        ax.set_xlabel("share of the error variance (%)")
        ax.grid(alpha=0.3, axis="x")
    ax0 = np.atleast_1d(axes)[0]
    ax0.set_yticks(y, fams)
    ax0.invert_yaxis()
    ax0.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"error budget: ideal → {res['run']['profile']}, by error family")
    fig.tight_layout()
    c.save_figure(fig, plots_dir, "error_budget.png", caption)
    plt.close(fig)


def main(argv: list[str]) -> int:
    p = c.parser("error-budget", __doc__, compare=False)
    p.add_argument(
        "--protocols",
        nargs="+",
        choices=PROTOCOLS,
        default=list(PROTOCOLS),
        help="the protocols to budget (default both)",
    )
    p.set_defaults(seeds=2)
    args = c.parse(p, argv)
    if args.profile == "ideal":
        p.error("--profile ideal has no errors to budget against ideal; choose bench or harsh")
    try:
        seeds = c.seed_list(args, SCENE)
    except c.ExperimentError as exc:
        return c.fail(exc)
    args.protocols = tuple(args.protocols)
    t0 = time.perf_counter()
    runs = c.run_jobs(_jobs(args, seeds), args.jobs, args.scheduler)
    wall_s = time.perf_counter() - t0
    res = summarize(runs, args.profile, args.protocols)
    res["run"] = {
        "experiment": "error-budget",
        "profile": args.profile,
        "seeds": seeds,
        "protocols": list(args.protocols),
        "command": args.command,
        "wall_s": wall_s,
        "cpu_s": sum(r.cpu_s for r in runs),
        "families": {f: list(s) for f, s in FAMILIES.items()},
        "mitigations": MITIGATIONS,
    }
    caption = f"profile {args.profile}, {c.seed_label(seeds)}: {args.command}"
    print(f"\nerror budget on the twin, ideal → {caption}")
    report(res)
    cpu = sum(r.cpu_s for r in runs)
    print(f"{len(runs)} runs in {wall_s:.1f} s of wall time ({cpu:.0f} CPU-s in the runs' processes)")
    if args.plots and res["shares"]:
        plot(res, args.plots, caption)
    c.write_json(args.json, res)
    return 0 if not res["failed"] and res["shares"] else 1
