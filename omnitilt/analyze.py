"""``omnitilt analyze FILE [--json OUT] [--plots DIR]``: the paper's metrics from one recording.

From the exact bus messages of any recording (live or simulated, finished or cut short):

- tilt against target: the backend's measured tilt (``backend/status``) minus the held target, over
  the samples that have a target (all of them, and those in ``track``);
- normal motion: the angle between successive valid estimated normals (``backend/surface``), per
  frame and per second;
- force against setpoint: the measured force along the probe axis (``robot/state``, else
  ``robot/state_low``; wrench_p z) minus the setpoint, while the workflow regulates a contact
  (``contact``, ``sweep``, ``recover``, ``track``; the state and setpoint held from the status);
- B-mode scores (``backend/score``): count, range, the tilt of the best score per sweep;
- phase timings: every workflow state visit from the ``transition`` events, and the time per state.

Where the recording has the twin's truth (``sim/truth``) it adds the true tilt against target, the
estimate's tilt error (measured − true), the normal's estimation error (angle to the true normal),
the true normal's own motion, the true force against setpoint and the true tilt at each sweep's best
score. Times are in s relative to the first message stamp; angles are reported in degrees, forces in N.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus.messages import json_safe
from omnitilt.recordings import RecordingError, Scan, scan

CONTACT_STATES = ("contact", "sweep", "recover", "track")  # the workflow regulates a contact force
TRUTH_MATCH_S = 0.02  # a truth sample stands for an estimate within this time (the twin's 100 Hz)


@dataclass
class Series:
    """The time series of one recording, stamps in s (message stamps), angles in rad, forces in N.

    status: t, state (str array), tilt, target, force, setpoint (NaN where the status has none).
    robot: t, force (wrench_p z in {p}). surface: t, normal (N, 3) in {b} of the valid estimates.
    scores: t (frame stamps), score, tilt, sweep. truth: t, tilt, force, normal (N, 3), in_contact
    (empty arrays when the recording has none). transitions: (t, from_state, to_state, reason).
    """

    status: dict[str, np.ndarray] = field(default_factory=dict)
    robot: dict[str, np.ndarray] = field(default_factory=dict)
    surface: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    transitions: list[tuple[float, str, str, str]] = field(default_factory=list)
    t0: float = 0.0

    @property
    def has_truth(self) -> bool:
        return len(self.truth.get("t", ())) > 0


def _arrays(
    rows: list[tuple[Any, ...]], names: tuple[str, ...], widths: dict[str, int]
) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(names):
        col = [r[i] for r in rows]
        if name == "state":
            out[name] = np.array(col, dtype=object)
        elif widths.get(name, 1) > 1:
            out[name] = np.asarray(col, dtype=np.float64).reshape(-1, widths[name])
        else:
            out[name] = np.asarray(col, dtype=np.float64).reshape(-1)
    return out


def series(found: Scan) -> Series:
    """The time series of a scanned recording (each sorted by stamp)."""
    s = Series()
    rows: list[tuple[Any, ...]] = [
        (msg.stamp_s, msg.state, msg.tilt_rad, msg.tilt_target_rad, msg.force_n, msg.force_setpoint_n)
        for _, msg in found.bus_messages("backend/status")
    ]
    s.status = _arrays(
        sorted(rows, key=lambda r: r[0]), ("t", "state", "tilt", "target", "force", "setpoint"), {}
    )
    robot_key = (
        "robot/state" if any(r.topic.endswith("robot/state") for r in found.records) else "robot/state_low"
    )
    rows = [(msg.stamp_s, float(msg.wrench_p[2])) for _, msg in found.bus_messages(robot_key)]
    s.robot = _arrays(sorted(rows), ("t", "force"), {})
    rows = [(msg.stamp_s, msg.normal_b) for _, msg in found.bus_messages("backend/surface") if msg.valid]
    s.surface = _arrays(sorted(rows, key=lambda r: r[0]), ("t", "normal"), {"normal": 3})
    rows = [
        (msg.frame_stamp_s, msg.score, msg.tilt_rad, msg.sweep_id)
        for _, msg in found.bus_messages("backend/score")
    ]
    s.scores = _arrays(sorted(rows), ("t", "score", "tilt", "sweep"), {})
    rows = [
        (msg.stamp_s, msg.tilt_rad, msg.force_n, msg.normal_b, float(msg.in_contact))
        for _, msg in found.bus_messages("sim/truth")
    ]
    s.truth = _arrays(
        sorted(rows, key=lambda r: r[0]), ("t", "tilt", "force", "normal", "in_contact"), {"normal": 3}
    )
    for _, ev in found.bus_messages("backend/event"):
        if ev.kind == "transition":
            d = ev.data
            s.transitions.append(
                (
                    ev.stamp_s,
                    str(d.get("from_state", "")),
                    str(d.get("to_state", "")),
                    str(d.get("reason", "")),
                )
            )
    s.transitions.sort(key=lambda tr: tr[0])  # stable: equal stamps keep the order they happened in
    starts = [a["t"][0] for a in (s.status, s.robot, s.surface, s.truth) if len(a["t"])]
    s.t0 = min(starts) if starts else 0.0
    return s


def hold(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Zero-order hold: for each time in ``t`` the latest ``v_src`` at or before it (NaN / None before
    the first). v_src: (N,) or (N, k) floats, or (N,) objects."""
    i = np.searchsorted(t_src, t, side="right") - 1
    if v_src.dtype == object:
        out = np.array([v_src[j] if j >= 0 else None for j in i], dtype=object)
        return out
    out = (
        v_src[np.clip(i, 0, None)].astype(np.float64)
        if len(t_src)
        else np.full((len(t), *v_src.shape[1:]), np.nan)
    )
    out[i < 0] = np.nan
    return out


def nearest(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray, tol_s: float) -> np.ndarray:
    """For each time in ``t`` the ``v_src`` sample nearest to it, NaN when none lies within ``tol_s``."""
    if not len(t_src):
        return np.full((len(t), *v_src.shape[1:]), np.nan)
    j = np.clip(np.searchsorted(t_src, t), 1, len(t_src) - 1) if len(t_src) > 1 else np.zeros(len(t), int)
    if len(t_src) > 1:
        j = np.where(np.abs(t_src[j - 1] - t) <= np.abs(t_src[j] - t), j - 1, j)
    out = v_src[j].astype(np.float64)
    out[np.abs(t_src[j] - t) > tol_s] = np.nan
    return out


def stats(x: np.ndarray) -> dict[str, float | int]:
    """n, mean, std, rms, p90 of |x|, max |x| of the finite values (NaN for an empty set)."""
    x = x[np.isfinite(x)]
    if not len(x):
        return {
            "n": 0,
            "mean": math.nan,
            "std": math.nan,
            "rms": math.nan,
            "p90_abs": math.nan,
            "max_abs": math.nan,
        }
    a = np.abs(x)
    return {
        "n": len(x),
        "mean": float(x.mean()),
        "std": float(x.std()),
        "rms": float(np.sqrt(np.mean(x * x))),
        "p90_abs": float(np.percentile(a, 90)),
        "max_abs": float(a.max()),
    }


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (rad) between rows of (N, 3) unit vectors a and b (NaN where either is NaN)."""
    dot = np.clip(np.sum(a * b, axis=1), -1.0, 1.0)
    return np.arccos(dot)


def _deg_stats(x_rad: np.ndarray) -> dict[str, float | int]:
    return {k: (v if k == "n" else math.degrees(v)) for k, v in stats(x_rad).items()}


def tilt_metrics(s: Series) -> dict[str, Any]:
    """Tilt minus target (degrees) over the status samples with a target, in all states and in track;
    with truth also the true tilt minus target and the measured minus the true tilt."""
    st = s.status
    has_target = np.isfinite(st["target"]) & np.isfinite(st["tilt"])
    track = has_target & (st["state"] == "track")
    out: dict[str, Any] = {
        "measured_minus_target_deg": _deg_stats((st["tilt"] - st["target"])[has_target]),
        "measured_minus_target_track_deg": _deg_stats((st["tilt"] - st["target"])[track]),
    }
    if s.has_truth:
        tr = s.truth
        target = hold(st["t"], st["target"], tr["t"])
        out["true_minus_target_deg"] = _deg_stats(tr["tilt"] - target)
        true_at_status = nearest(tr["t"], tr["tilt"], st["t"], TRUTH_MATCH_S)
        out["measured_minus_true_deg"] = _deg_stats((st["tilt"] - true_at_status)[np.isfinite(st["tilt"])])
    return out


def normal_metrics(s: Series) -> dict[str, Any]:
    """Frame-to-frame change of the estimated normal (degrees per frame and degrees per second); with
    truth the true normal's change over the same frames and the estimate's angle to the true normal."""
    t, n = s.surface["t"], s.surface["normal"]
    out: dict[str, Any] = {"frames": len(t)}
    if len(t) >= 2:
        step = angle_between(n[1:], n[:-1])
        dt = np.diff(t)
        out["change_per_frame_deg"] = _deg_stats(step)
        out["change_rate_deg_s"] = _deg_stats(np.where(dt > 0, step / np.where(dt > 0, dt, 1.0), np.nan))
    if s.has_truth and len(t):
        true_n = nearest(s.truth["t"], s.truth["normal"], t, TRUTH_MATCH_S)
        ok = np.isfinite(true_n).all(axis=1)
        out["error_to_truth_deg"] = _deg_stats(angle_between(n[ok], true_n[ok]))
        if ok.sum() >= 2:
            tn = true_n[ok]
            out["true_change_per_frame_deg"] = _deg_stats(angle_between(tn[1:], tn[:-1]))
    return out


def force_metrics(s: Series) -> dict[str, Any]:
    """Measured force minus setpoint (N) while a contact is regulated; with truth the true force too."""
    st = s.status
    out: dict[str, Any] = {}
    for name, t, f in (
        ("measured", s.robot["t"], s.robot["force"]),
        ("true", s.truth.get("t"), s.truth.get("force")),
    ):
        if t is None or f is None or not len(t) or not len(st["t"]):
            continue
        state = hold(st["t"], st["state"], t)
        setpoint = hold(st["t"], st["setpoint"], t)
        regulated = np.isin(state, CONTACT_STATES)
        out[f"{name}_minus_setpoint_n"] = stats((f - setpoint)[regulated])
    return out


def score_metrics(s: Series) -> dict[str, Any]:
    """Scores: count, min, max, and per sweep the best score and the tilt it was taken at (degrees),
    with truth the true tilt at that frame."""
    sc = s.scores
    out: dict[str, Any] = {"frames": len(sc["t"])}
    if not len(sc["t"]):
        return out
    out["score_min"], out["score_max"] = float(sc["score"].min()), float(sc["score"].max())
    sweeps = []
    for sweep in sorted(set(sc["sweep"].astype(int).tolist()) - {0}):
        idx = np.flatnonzero(sc["sweep"] == sweep)
        best = idx[int(np.argmax(sc["score"][idx]))]
        row: dict[str, Any] = {
            "sweep": sweep,
            "frames": len(idx),
            "best_score": float(sc["score"][best]),
            "best_tilt_deg": math.degrees(sc["tilt"][best]),
        }
        if s.has_truth:
            true = nearest(s.truth["t"], s.truth["tilt"], sc["t"][best : best + 1], TRUTH_MATCH_S)[0]
            row["best_true_tilt_deg"] = math.degrees(true)
        sweeps.append(row)
    out["sweeps"] = sweeps
    return out


def phase_metrics(s: Series, t_end: float) -> dict[str, Any]:
    """Every state visit (state, start s, duration s) from the transitions, and seconds per state."""
    visits: list[dict[str, Any]] = []
    for i, (t, _, to_state, reason) in enumerate(s.transitions):
        end = s.transitions[i + 1][0] if i + 1 < len(s.transitions) else t_end
        visits.append({"state": to_state, "start_s": t - s.t0, "duration_s": end - t, "reason": reason})
    per_state: dict[str, float] = {}
    for v in visits:
        per_state[v["state"]] = per_state.get(v["state"], 0.0) + v["duration_s"]
    return {"visits": visits, "seconds_per_state": per_state}


def analyze(path: str | Path) -> tuple[dict[str, Any], Series]:
    """The metrics of the recording at ``path`` (see the module docstring) and its series."""
    found = scan(path)
    s = series(found)
    ends = [a["t"][-1] for a in (s.status, s.robot, s.surface, s.truth) if len(a["t"])]
    t_end = max(ends) if ends else s.t0
    metrics: dict[str, Any] = {
        "file": str(path),
        "finished": found.finished,
        "stopped": found.stopped,
        "duration_s": t_end - s.t0,
        "messages": found.topics(),
        "truth": s.has_truth,
        "scenario": {**found.metadata.get("scenario", {}), **found.metadata.get("scenario_observed", {})},
        "tilt": tilt_metrics(s),
        "normal": normal_metrics(s),
        "force": force_metrics(s),
        "scores": score_metrics(s),
        "phases": phase_metrics(s, t_end),
    }
    return metrics, s


def _row(name: str, st: dict[str, Any] | None, unit: str) -> str:
    if not st or not st.get("n"):
        return f"  {name:<34} —"
    return (
        f"  {name:<34} n {st['n']:>6}  mean {st['mean']:8.3f}  std {st['std']:7.3f}  "
        f"rms {st['rms']:7.3f}  p90|·| {st['p90_abs']:7.3f}  max|·| {st['max_abs']:7.3f} {unit}"
    )


def render(metrics: dict[str, Any]) -> str:
    """The metrics as a printed table."""
    lines = [
        f"{metrics['file']}: {metrics['duration_s']:.2f} s"
        + ("" if metrics["finished"] else f" (cut short: {metrics['stopped']})")
        + ("   with the twin's truth" if metrics["truth"] else "   no truth"),
    ]
    if metrics["scenario"]:
        lines.append(
            "scenario   "
            + ", ".join(f"{k}={v}" for k, v in sorted(metrics["scenario"].items()) if "." not in k)
        )
    t, n, f = metrics["tilt"], metrics["normal"], metrics["force"]
    lines.append("tilt against target")
    lines.append(_row("measured − target", t.get("measured_minus_target_deg"), "°"))
    lines.append(_row("measured − target (track)", t.get("measured_minus_target_track_deg"), "°"))
    lines.append(_row("true − target", t.get("true_minus_target_deg"), "°"))
    lines.append(_row("measured − true", t.get("measured_minus_true_deg"), "°"))
    lines.append(f"normal motion ({n['frames']} valid surface frames)")
    lines.append(_row("change per frame", n.get("change_per_frame_deg"), "°"))
    lines.append(_row("change rate", n.get("change_rate_deg_s"), "°/s"))
    lines.append(_row("true change per frame", n.get("true_change_per_frame_deg"), "°"))
    lines.append(_row("estimate − true normal", n.get("error_to_truth_deg"), "°"))
    lines.append("force against setpoint (contact regulated)")
    lines.append(_row("measured − setpoint", f.get("measured_minus_setpoint_n"), "N"))
    lines.append(_row("true − setpoint", f.get("true_minus_setpoint_n"), "N"))
    sc = metrics["scores"]
    lines.append(
        f"B-mode scores: {sc['frames']} frames"
        + (f", {sc['score_min']:.3f} … {sc['score_max']:.3f}" if sc["frames"] else "")
    )
    for row in sc.get("sweeps", []):
        true = f", true {row['best_true_tilt_deg']:.2f}°" if "best_true_tilt_deg" in row else ""
        lines.append(
            f"  sweep {row['sweep']}: best {row['best_score']:.3f} at {row['best_tilt_deg']:.2f}°{true} ({row['frames']} frames)"
        )
    lines.append("phases")
    for v in metrics["phases"]["visits"]:
        lines.append(f"  {v['start_s']:8.3f} s  {v['state']:<8} {v['duration_s']:8.3f} s  {v['reason']}")
    return "\n".join(lines)


def plot(s: Series, metrics: dict[str, Any], directory: str | Path) -> list[Path]:
    """Tilt, force, normal motion and score figures as PNG files in ``directory``; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    t0, deg = s.t0, math.degrees(1.0)
    paths = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        fig.savefig(d / name, dpi=110)
        plt.close(fig)
        paths.append(d / name)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    st = s.status
    ax.plot(st["t"] - t0, st["tilt"] * deg, label="measured tilt")
    ax.step(st["t"] - t0, st["target"] * deg, where="post", label="target", color="tab:orange")
    if s.has_truth:
        ax.plot(s.truth["t"] - t0, s.truth["tilt"] * deg, label="true tilt", color="tab:green", alpha=0.7)
    ax.set(xlabel="t (s)", ylabel="tilt (°)", title="tilt against target")
    ax.legend()
    save(fig, "tilt.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(s.robot["t"] - t0, s.robot["force"], label="measured force", lw=0.8)
    ax.step(st["t"] - t0, st["setpoint"], where="post", label="setpoint", color="tab:orange")
    if s.has_truth:
        ax.plot(s.truth["t"] - t0, s.truth["force"], label="true force", color="tab:green", alpha=0.7)
    ax.set(xlabel="t (s)", ylabel="force (N)", title="force against setpoint")
    ax.legend()
    save(fig, "force.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    t, n = s.surface["t"], s.surface["normal"]
    if len(t) >= 2:
        ax.plot(t[1:] - t0, angle_between(n[1:], n[:-1]) * deg, label="estimated normal, per frame")
    if s.has_truth and len(t):
        true_n = nearest(s.truth["t"], s.truth["normal"], t, TRUTH_MATCH_S)
        ax.plot(t - t0, angle_between(n, true_n) * deg, label="estimate − true normal", color="tab:green")
    ax.set(xlabel="t (s)", ylabel="angle (°)", title="normal motion")
    ax.legend()
    save(fig, "normal.png")

    fig, ax = plt.subplots(figsize=(5, 4))
    sc = s.scores
    if len(sc["t"]):
        ax.scatter(sc["tilt"] * deg, sc["score"], c=sc["sweep"], s=8)
    ax.set(xlabel="tilt (°)", ylabel="score", title="B-mode score against tilt")
    save(fig, "scores.png")
    return paths


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="omnitilt analyze", description="The paper's metrics from a recording (MCAP), real or simulated."
    )
    parser.add_argument("file", help="an MCAP recording (omnitilt record / record_start)")
    parser.add_argument("--json", default=None, metavar="OUT", help="write the metrics as JSON to OUT")
    parser.add_argument(
        "--plots", default=None, metavar="DIR", help="write tilt, force, normal and score plots"
    )
    args = parser.parse_args(argv)
    try:
        metrics, s = analyze(args.file)
    except (OSError, RecordingError) as exc:
        print(f"omnitilt analyze: {exc}", file=sys.stderr)
        return 2
    print(render(metrics))
    if args.json:
        Path(args.json).write_text(json.dumps(json_safe(metrics), indent=2))
    if args.plots:
        for p in plot(s, metrics, args.plots):
            print(f"plot: {p}")
    return 0
