"""What the experiments share: options, seeds in parallel processes, the twin + core + lockstep assembly,
contact, metrics, tables across seeds, JSON and plots.

Every experiment accepts:

- ``--profile NAME``: the twin's error profile (``ideal``, ``bench`` — the default — or ``harsh``,
  ``static/profiles/``); the one way to choose it (``--set profile=...`` is refused);
- ``--seeds N``: run seeds S … S+N−1, each drawing every random error of the twin anew (S from
  ``--set seed=S``, else the scenario file's seed), in parallel processes (``--jobs``, default the
  machine's cores; a progress bar on stderr) or on a Dask cluster (``--scheduler ADDRESS``, the
  optional extra ``pip install 'omnitilt[dask]'``). One seed prints the experiment's full report and
  writes its JSON as before; several print one row per seed and the mean, standard deviation
  (n − 1) and 90th percentile across seeds of every headline metric, beside the paper and the target;
- ``--compare-ideal``: run the same seeds on the ``ideal`` profile too; the summary shows it on a
  second line under each metric;
- ``--json PATH`` (results as JSON), ``--plots DIR`` (PNG figures, of the first seed and across seeds),
  ``--set KEY=VALUE`` (scenario overrides, e.g. ``--set respiration.rate_bpm=18``),
  ``--backend-set KEY=VALUE`` (backend configuration, e.g. ``--backend-set control.k_orient_per_s=5``),
  ``--config TOML``, ``--render`` and ``-q``.

Each experiment module provides ``SCENE`` (the scenario whose file gives the first seed), ``METRICS``
(its headline :class:`Metric` s), ``PAPER``, ``run(args) -> dict`` (one seed: ``args.set`` holds
``seed=S``, ``args.profile`` the profile), ``report(res)`` (the full report of one seed),
``headline(res) -> {metric key: value}`` and ``plot(res, plots_dir)``; :func:`finish` does the rest.
Every table and figure names its profile, seeds and the command that reproduces it.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import importlib
import json
import math
import multiprocessing
import os
import shlex
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from backend.config import ConfigError, load_config
from backend.core import BackendCore
from backend.lockstep import RENDER_MODES, Lockstep, LockstepConfig
from bus.messages import Event, json_safe


class ExperimentError(RuntimeError):
    """An experiment that could not run to the end (no contact, a phase that timed out); says where."""


RENDER_CHOICES = ("auto", *RENDER_MODES)


def parser(
    prog: str, description: str, *, lockstep: bool = True, compare: bool = True
) -> argparse.ArgumentParser:
    """The options every experiment takes (see the module docstring); ``lockstep=False`` leaves out
    ``--render`` (an experiment that renders the twin's frames itself), ``compare=False``
    ``--compare-ideal`` (an experiment that runs the ideal profile anyway)."""
    from drivers.twin import DEFAULT_PROFILE, PROFILES

    p = argparse.ArgumentParser(
        prog=f"omnitilt experiment {prog}",
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", metavar="PATH", help="write the results as JSON to PATH")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument(
        "--profile",
        choices=PROFILES,
        default=DEFAULT_PROFILE,
        help=f"the twin's error profile (static/profiles/; default {DEFAULT_PROFILE})",
    )
    _seed_options(p, compare)
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="scenario override (repeatable)"
    )
    p.add_argument(
        "--backend-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend configuration override, e.g. control.k_orient_per_s=5 (repeatable)",
    )
    p.add_argument("--config", metavar="TOML", help="backend configuration file")
    if lockstep:
        p.add_argument(
            "--render",
            choices=RENDER_CHOICES,
            default="auto",
            help="render the cameras and the B-mode in a worker process or inline; auto: a worker "
            "process when one seed runs alone (the other core renders), inline when seeds run in parallel "
            "(every core runs a seed)",
        )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    return p


def _seed_options(p: argparse.ArgumentParser, compare: bool) -> None:
    """--seeds, --jobs, --scheduler and (with ``compare``) --compare-ideal."""
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="N",
        help="run N seeds S … S+N−1 (S from --set seed=S, else the scenario's), each with every error drawn anew",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        metavar="N",
        help="seeds run at once in parallel processes (default: the machine's cores)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the seeds on the Dask distributed scheduler at ADDRESS (pip install 'omnitilt[dask]')",
    )
    if compare:
        p.add_argument(
            "--compare-ideal",
            action="store_true",
            help="also run the same seeds on the ideal profile and show it under each metric",
        )


def parse(p: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    """Parse ``argv``; refuse ``--set profile=...`` (the profile is ``--profile``'s) and counts below
    one; ``args.command`` is the command line that reproduces the run."""
    args = p.parse_args(list(argv))
    if any(item.partition("=")[0].strip() == "profile" for item in args.set):
        p.error("choose the error profile with --profile NAME, not --set profile=...")
    if args.seeds < 1:
        p.error(f"--seeds must be at least 1, got {args.seeds}")
    if args.jobs < 1:
        p.error(f"--jobs must be at least 1, got {args.jobs}")
    args.command = shlex.join([*p.prog.split(), *argv])
    return args


class Progress:
    """One line per phase or event: simulated time, wall time and the text."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.wall0 = time.perf_counter()

    def __call__(self, sim_t: float, text: str) -> None:
        if not self.quiet:
            print(f"[sim {sim_t:7.2f} s | wall {time.perf_counter() - self.wall0:6.1f} s] {text}", flush=True)

    def event(self, ev: Event) -> None:
        if ev.kind in ("transition", "sweep_result", "safety", "safety_clear", "lock", "preset"):
            self(ev.stamp_s, f"{ev.kind}: {ev.text}")


@dataclass
class Rig:
    """A twin, a backend core and the lockstep shell that drives them. :meth:`close` (or ``with``) ends
    the shell's render worker and removes the scratch presets; dropping the rig does the same."""

    twin: Any
    core: BackendCore
    lockstep: Lockstep
    progress: Progress
    scratch: tempfile.TemporaryDirectory[str] | None = None  # presets of this run, removed with the rig

    def command(self, command: str, /, **args: Any) -> dict[str, Any]:
        """Send a command; raise :class:`ExperimentError` when it is refused."""
        reply = self.lockstep.command(command, **args)
        if not reply.accepted:
            raise ExperimentError(f"{command} {args} refused in state {reply.state!r}: {reply.reason}")
        return reply.data

    def wait(self, state: str, timeout_s: float, phase: str) -> float:
        try:
            return self.lockstep.wait_state(state, timeout_s)
        except Exception as exc:
            raise ExperimentError(f"{phase}: {exc}") from None

    def close(self) -> None:
        self.lockstep.close()
        if self.scratch is not None:
            self.scratch.cleanup()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build(
    scene: str,
    args: argparse.Namespace,
    *,
    backend_sets: Sequence[str] = (),
    presets_dir: str | Path | None = None,
) -> Rig:
    """The twin of ``scene`` (with ``args.set`` overrides), a core configured by ``backend_sets`` then
    ``args.backend_set``, and a lockstep shell reporting events to the progress printer, rendering as
    ``args.render`` says ("inline" or "process"; :func:`finish` resolves "auto"). Without
    ``presets_dir`` the run's presets go to a temporary directory removed with the rig."""
    from drivers.twin import Twin, load_scenario

    scenario = load_scenario(scene, list(args.set), profile=args.profile)
    twin = Twin(scenario)
    try:
        cfg = load_config(args.config, [*backend_sets, *args.backend_set])
    except ConfigError as exc:
        raise ExperimentError(f"backend configuration: {exc}") from None
    scratch = None
    if presets_dir is None:
        scratch = tempfile.TemporaryDirectory(prefix="omnitilt-presets-")
        presets_dir = scratch.name
    core = BackendCore(cfg, presets_dir=presets_dir)
    progress = Progress(args.quiet)
    ls = Lockstep(
        twin,
        core,
        LockstepConfig(render=args.render),
        on_event=progress.event,
    )
    return Rig(twin, core, ls, progress, scratch)


def make_contact(
    rig: Rig, *, standoff_m: float = 0.004, settle_s: float = 1.0, tilt_rad: float = 0.0
) -> float:
    """Place the probe over the scenario's target, enable, approach and settle in contact.

    Returns the simulated time at which contact was declared.
    """
    rig.twin.place_probe(tilt_rad=tilt_rad, standoff_m=standoff_m)
    rig.lockstep.run(0.2)  # first robot states and surface fits
    rig.command("enable")
    rig.command("approach")
    rig.wait("contact", 10.0, "approach")
    t_contact = rig.lockstep.t
    rig.lockstep.run(settle_s)
    return t_contact


# --------------------------------------------------------------------------------------------------
# metrics


def settling_time(t: np.ndarray, y: np.ndarray, target: float, band: float, t_cmd: float) -> float | None:
    """Time from ``t_cmd`` until ``y`` enters the band ``|y − target| ≤ band`` for good (None: it
    does not end inside the band). ``t``, ``y``: (T,) samples after ``t_cmd``."""
    inside = np.abs(y - target) <= band
    if len(inside) == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first_in = 0 if len(outside) == 0 else int(outside[-1]) + 1
    return float(t[first_in] - t_cmd)


def mean_std(x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return (float(x.mean()), float(x.std())) if len(x) else (math.nan, math.nan)


def deg(x: Any) -> Any:
    return np.degrees(x)


def normal_angles_deg(n: np.ndarray) -> np.ndarray:
    """(T, 2) inclination (deg) of unit normals (T, 3) in {b} about base x and base y:
    atan2(−n_y, n_z) and atan2(n_x, n_z)."""
    n = np.asarray(n, dtype=float)
    return np.degrees(np.stack([np.arctan2(-n[:, 1], n[:, 2]), np.arctan2(n[:, 0], n[:, 2])], axis=1))


# --------------------------------------------------------------------------------------------------
# output


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]], title: str = "") -> str:
    """A plain-text table; floats with 2 decimals, None as '-'."""

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return "nan" if not math.isfinite(v) else f"{v:.2f}"
        return str(v)

    cells = [[cell(v) for v in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    lines = [title] if title else []
    lines.append("  ".join(h.rjust(w) for h, w in zip(headers, widths)))
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in cells]
    return "\n".join(lines)


def write_json(path: str | None, results: dict[str, Any]) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(json_safe(results), indent=2) + "\n")
        print(f"results: {path}")


def pyplot():
    """matplotlib.pyplot with the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, plots_dir: str, name: str, caption: str) -> str:
    """Write ``fig`` as ``plots_dir/name`` with ``caption`` (profile, seeds, command) under it."""
    out = Path(plots_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    fig.text(0.5, -0.01, caption, ha="center", va="top", fontsize=7, color="0.35", wrap=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    print(f"plot: {path}")
    return str(path)


def verdict(checks: dict[str, bool]) -> int:
    """Print each target check; 0 when all pass, 1 otherwise."""
    for name, ok in checks.items():
        print(f"  [{'pass' if ok else 'FAIL'}] {name}")
    return 0 if all(checks.values()) else 1


def fail(exc: Exception) -> int:
    print(f"experiment failed: {exc}", file=sys.stderr)
    return 2


# --------------------------------------------------------------------------------------------------
# headline metrics across seeds

STATS = ("mean", "std", "p90", "min", "max")
WIDE_METRICS = 9  # a per-seed table with more metrics than this has one row per metric
OPS: dict[str, tuple[str, Callable[[float, float], bool]]] = {
    "<=": ("≤", lambda v, b: v <= b),
    ">=": ("≥", lambda v, b: v >= b),
}


@dataclass(frozen=True)
class Goal:
    """A target on one statistic across seeds: ``stat`` (one of STATS) ``op`` ("<=" or ">=") ``bound``."""

    stat: str
    op: str
    bound: float

    def __post_init__(self) -> None:
        if self.stat not in STATS or self.op not in OPS:
            raise ValueError(f"goal {self.stat} {self.op} {self.bound}: stat in {STATS}, op in {list(OPS)}")

    def text(self, fmt: str) -> str:
        return f"{self.stat} {OPS[self.op][0]} {format(self.bound, fmt)}"

    def met(self, stats: dict[str, float]) -> bool:
        v = stats[self.stat]
        return math.isfinite(v) and OPS[self.op][1](v, self.bound)


@dataclass(frozen=True)
class Metric:
    """A headline metric of an experiment: ``key`` in ``headline(res)``, its table ``label`` (with the
    unit), its column header in the per-seed table (``short``), the number format, the paper's figure
    (text; "-" when the paper has none) and the targets."""

    key: str
    label: str
    short: str
    fmt: str = ".2f"
    paper: str = "-"
    goals: tuple[Goal, ...] = ()


CLEAN = Metric(
    "clean", "contact held, no safety trip (1 yes)", "clean", fmt=".0f", goals=(Goal("min", ">=", 1.0),)
)


def across(values: Sequence[float | None]) -> dict[str, float]:
    """mean, std (sample, n − 1; 0 for one value), p90 (linear interpolation), min and max of the
    finite ``values`` (None: a failed seed, left out); NaN when none is finite."""
    x = np.asarray([v for v in values if v is not None], dtype=float)
    x = x[np.isfinite(x)]
    if not len(x):
        return dict.fromkeys(STATS, math.nan)
    return {
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if len(x) > 1 else 0.0,
        "p90": float(np.percentile(x, 90)),
        "min": float(x.min()),
        "max": float(x.max()),
    }


def seed_label(seeds: Sequence[int]) -> str:
    """ "seed 3" or "seeds 0–7 (8)"."""
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return f"seeds {seeds[0]}–{seeds[-1]} ({len(seeds)})"


# --------------------------------------------------------------------------------------------------
# seeds in parallel


def seed_list(args: argparse.Namespace, scene: str) -> list[int]:
    """S … S+N−1: S from the last ``--set seed=S``, else the scenario file's seed; N = ``args.seeds``."""
    from drivers.twin import ScenarioError, load_scenario

    given = [item.partition("=")[2].strip() for item in args.set if item.partition("=")[0].strip() == "seed"]
    try:
        first = int(given[-1]) if given else load_scenario(scene, profile=args.profile).seed
    except (ValueError, ScenarioError) as exc:
        raise ExperimentError(f"seed: {exc}") from None
    return list(range(first, first + args.seeds))


def seed_args(args: argparse.Namespace, profile: str, seed: int, render: str) -> argparse.Namespace:
    """A copy of ``args`` for one seed: ``seed=S`` last among the overrides, the profile, the render mode
    (when the experiment has one) and quiet when the seed is one of several."""
    out = argparse.Namespace(**vars(args))
    out.set = [item for item in args.set if item.partition("=")[0].strip() != "seed"] + [f"seed={seed}"]
    out.profile = profile
    if hasattr(args, "render"):
        out.render = render
    out.quiet = args.quiet or args.seeds > 1 or getattr(args, "compare_ideal", False)
    return out


@dataclass
class SeedRun:
    """One seed's outcome: its result (None when it failed), the failure, its wall time and the CPU
    time of its process (s; on a loaded machine the wall time stretches, the CPU time does not)."""

    profile: str
    seed: int
    result: dict[str, Any] | None
    error: str
    wall_s: float
    cpu_s: float = math.nan


def run_seed(module_name: str, args: argparse.Namespace, keep_private: bool) -> SeedRun:
    """Run one seed of experiment ``module_name`` (in this process; a pool's or a Dask worker's job):
    ``args.set`` ends with ``seed=S`` (:func:`seed_args`). The result's ``_`` keys (recordings for
    plots) are kept only when ``keep_private``."""
    module = importlib.import_module(module_name)
    seed = int(args.set[-1].partition("=")[2])
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = module.run(args)
    except ExperimentError as exc:
        return SeedRun(args.profile, seed, None, str(exc), time.perf_counter() - t0, time.process_time() - c0)
    if not keep_private:
        res = {k: v for k, v in res.items() if not k.startswith("_")}
    return SeedRun(args.profile, seed, res, "", time.perf_counter() - t0, time.process_time() - c0)


class SeedBar:
    """A plain-text progress bar of finished runs (one seed each) on stderr (one line per run when
    stderr is not a terminal)."""

    WIDTH = 24

    def __init__(self, total: int, workers: int, where: str) -> None:
        self.total, self.done, self.failed = total, 0, 0
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        print(f"{total} runs (one seed each) on {where}, {workers} at once", file=sys.stderr, flush=True)
        self._draw("")

    def _draw(self, last: str) -> None:
        elapsed = time.perf_counter() - self.t0
        left = elapsed / self.done * (self.total - self.done) if self.done else math.nan
        fill = round(self.WIDTH * self.done / self.total)
        eta = f", about {left:.0f} s left" if math.isfinite(left) and self.done < self.total else ""
        failed = f", {self.failed} failed" if self.failed else ""
        line = (
            f"[{'#' * fill}{'.' * (self.WIDTH - fill)}] {self.done}/{self.total} runs{failed}, "
            f"{elapsed:.0f} s{eta}{last}"
        )
        if self.tty:
            print("\r" + line, end="\n" if self.done == self.total else "", file=sys.stderr, flush=True)
        elif self.done:
            print(line, file=sys.stderr, flush=True)

    def update(self, run: SeedRun) -> None:
        self.done += 1
        self.failed += run.result is None
        self._draw(f" (last: {run.profile} seed {run.seed}, {run.wall_s:.0f} s)")


def _pool(jobs: list[tuple[str, argparse.Namespace, bool]], workers: int) -> Iterator[SeedRun]:
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(run_seed, *job) for job in jobs]
        for fut in concurrent.futures.as_completed(futures):
            yield fut.result()


def _dask(jobs: list[tuple[str, argparse.Namespace, bool]], address: str) -> Iterator[SeedRun]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ExperimentError(
            f"--scheduler {address}: the Dask client is not installed; pip install 'omnitilt[dask]'"
        ) from None
    with Client(address) as client:
        futures = [client.submit(run_seed, *job, pure=False) for job in jobs]
        for fut in as_completed(futures):
            yield fut.result()


def run_jobs(
    jobs: list[tuple[str, argparse.Namespace, bool]], workers: int, scheduler: str | None
) -> list[SeedRun]:
    """Run each job (:func:`run_seed`'s arguments): one alone in this process, several in ``workers``
    parallel processes or on the Dask ``scheduler``, with a progress bar; in the order they finish."""
    if len(jobs) == 1:
        return [run_seed(*jobs[0])]
    where = f"the Dask scheduler {scheduler}" if scheduler else "this machine"
    at_once = len(jobs) if scheduler else min(workers, len(jobs))
    bar = SeedBar(len(jobs), at_once, where)
    runs = []
    for run in _dask(jobs, scheduler) if scheduler else _pool(jobs, at_once):
        bar.update(run)
        runs.append(run)
    return runs


def render_mode(args: argparse.Namespace, runs: int) -> str:
    """``args.render`` with "auto" resolved: a worker process when one run has the machine to itself
    (the other core renders), inline when runs share the cores (each core already runs a seed)."""
    render = getattr(args, "render", "inline")
    if render != "auto":
        return render
    alone = runs == 1 or (args.scheduler is None and args.jobs == 1)
    return "process" if alone and args.scheduler is None else "inline"


def run_seeds(module: ModuleType, args: argparse.Namespace, seeds: list[int]) -> dict[str, list[SeedRun]]:
    """Every (profile, seed) of the run (:func:`run_jobs`). Returns profile → its runs in seed order."""
    profiles = [args.profile]
    if getattr(args, "compare_ideal", False) and args.profile != "ideal":
        profiles.append("ideal")
    pairs = [(prof, seed) for prof in profiles for seed in seeds]
    render = render_mode(args, len(pairs))
    jobs = [
        (module.__name__, seed_args(args, prof, seed, render), (prof, seed) == pairs[0])
        for prof, seed in pairs
    ]
    runs = run_jobs(jobs, args.jobs, args.scheduler)
    return {prof: sorted((r for r in runs if r.profile == prof), key=lambda r: r.seed) for prof in profiles}


# --------------------------------------------------------------------------------------------------
# the summary across seeds


def _cell(v: float | None, fmt: str) -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, fmt)


def summarize(module: ModuleType, runs: list[SeedRun]) -> dict[str, Any]:
    """Per metric: the seeds' values (None for a failed seed) and their statistics (:func:`across`)."""
    heads = [module.headline(r.result) if r.result is not None else None for r in runs]
    out: dict[str, Any] = {}
    for m in module.METRICS:
        values = [h[m.key] if h is not None else None for h in heads]
        out[m.key] = {"values": values, **across(values)}
    return out


def checks(module: ModuleType, summary: dict[str, Any], runs: list[SeedRun]) -> dict[str, bool]:
    """The targets of ``module.METRICS`` on the summary, and that every seed ran to the end."""
    out = {f"every seed ran to the end ({len(runs)})": all(r.result is not None for r in runs)}
    for m in module.METRICS:
        for g in m.goals:
            out[f"{m.label}: {g.text(m.fmt)}"] = g.met(summary[m.key])
    return out


def print_summary(
    module: ModuleType, name: str, summaries: dict[str, dict[str, Any]], runs: dict[str, list[SeedRun]]
) -> None:
    """The per-seed table of each profile, then mean, std and p90 across seeds beside the paper and the
    target (a second line per metric for each further profile)."""
    metrics = module.METRICS
    for prof, rs in runs.items():
        title = f"{name}, profile {prof}: per seed"
        if len(metrics) > WIDE_METRICS:  # one row per metric, one column per seed
            rows = [
                [m.label, *(_cell(summaries[prof][m.key]["values"][i], m.fmt) for i in range(len(rs)))]
                for m in metrics
            ]
            print(table(["metric", *(f"seed {r.seed}" for r in rs)], rows, title))
        else:
            rows = [
                [r.seed, *(_cell(summaries[prof][m.key]["values"][i], m.fmt) for m in metrics)]
                for i, r in enumerate(rs)
            ]
            print(table(["seed", *(m.short for m in metrics)], rows, title))
        for r in rs:
            if r.result is None:
                print(f"  seed {r.seed} failed: {r.error}")
        print()
    rows = []
    for m in metrics:
        for k, (prof, summary) in enumerate(summaries.items()):
            st = summary[m.key]
            rows.append(
                [
                    m.label if k == 0 else "",
                    prof,
                    _cell(st["mean"], m.fmt),
                    _cell(st["std"], m.fmt),
                    _cell(st["p90"], m.fmt),
                    m.paper if k == 0 else "",
                    "; ".join(g.text(m.fmt) for g in m.goals) if k == 0 and m.goals else "",
                ]
            )
    n = len(next(iter(runs.values())))
    print(
        table(
            ["metric", "profile", "mean", "std", "p90", "paper", "target"], rows, f"{name}: across {n} seeds"
        )
    )


def plot_seeds(
    module: ModuleType, summaries: dict[str, dict[str, Any]], plots_dir: str, name: str, caption: str
):
    """One panel per headline metric: each seed's value per profile, the mean, and the targets."""
    plt = pyplot()
    metrics = module.METRICS
    cols = min(4, len(metrics))
    rows = math.ceil(len(metrics) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.6 * rows), squeeze=False)
    for ax, m in zip(axes.flat, metrics):
        for k, summary in enumerate(summaries.values()):
            st = summary[m.key]
            v = np.array([math.nan if x is None else x for x in st["values"]], dtype=float)
            ax.plot(np.full(len(v), k) + np.linspace(-0.15, 0.15, len(v)), v, "o", ms=4, alpha=0.7)
            ax.hlines(st["mean"], k - 0.25, k + 0.25, color="k", lw=1.5)
        for g in m.goals:
            ax.axhline(g.bound, color="tab:red", ls="--", lw=0.9)
        ax.set_xticks(range(len(summaries)), list(summaries))
        ax.set_title(m.label, fontsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(metrics) :]:
        ax.axis("off")
    fig.suptitle(f"{name}: headline metrics per seed (bars: mean; dashed: targets)")
    fig.tight_layout()
    save_figure(fig, plots_dir, f"{name}_seeds.png", caption)
    plt.close(fig)


def _results_json(
    module: ModuleType,
    run_info: dict[str, Any],
    main: list[SeedRun],
    summaries: dict[str, dict[str, Any]],
    checked: dict[str, bool],
    single: bool,
) -> dict[str, Any]:
    """The JSON of a run: one seed's result as the experiment writes it (plus ``run`` and ``checks``),
    or the per-seed results, the statistics across seeds (and of the compared profiles), the metrics,
    the paper and the checks."""
    profile = run_info["profile"]
    if single:
        result = main[0].result
        assert result is not None, "a single-seed run writes its JSON only when the seed ran"
        return {
            **{k: v for k, v in result.items() if not k.startswith("_")},
            "run": run_info,
            "checks": checked,
        }
    return {
        "run": run_info,
        "per_seed": [
            {
                "seed": r.seed,
                "wall_s": r.wall_s,
                "cpu_s": r.cpu_s,
                "error": r.error,
                "result": None
                if r.result is None
                else {k: v for k, v in r.result.items() if not k.startswith("_")},
            }
            for r in main
        ],
        "across_seeds": summaries[profile],
        "compare": {prof: s for prof, s in summaries.items() if prof != profile},
        "metrics": [dataclasses.asdict(m) for m in module.METRICS],
        "paper": module.PAPER,
        "checks": checked,
    }


def finish(args: argparse.Namespace, module: ModuleType, name: str) -> int:
    """Run the experiment's seeds, print its report (one seed: the full report, then the headline
    targets; several: per-seed rows and the statistics across seeds), write its plots and JSON; the
    verdict's exit code (0 all targets met, 1 some missed, 2 the experiment failed)."""
    try:
        seeds = seed_list(args, module.SCENE)
        t0 = time.perf_counter()
        runs = run_seeds(module, args, seeds)
    except ExperimentError as exc:
        return fail(exc)
    wall_s = time.perf_counter() - t0
    main = runs[args.profile]
    caption = f"profile {args.profile}, {seed_label(seeds)}: {args.command}"
    summaries = {prof: summarize(module, rs) for prof, rs in runs.items()}
    single = len(seeds) == 1 and len(runs) == 1
    if single and main[0].result is None:
        return fail(ExperimentError(main[0].error))
    print(f"\n{name} on the twin, profile {args.profile}, {seed_label(seeds)}: {args.command}")
    if single:
        module.report(main[0].result)
        print()
    print_summary(module, name, summaries, runs)
    cpu = sum(r.cpu_s for rs in runs.values() for r in rs)
    print(
        f"{len(seeds) * len(runs)} seed run(s) in {wall_s:.1f} s of wall time ({cpu:.0f} CPU-s in the seeds' "
        f"processes; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)"
    )
    checked = checks(module, summaries[args.profile], main)
    code = verdict(checked)
    if args.plots:
        first = main[0].result
        if first is not None:
            module.plot(first, args.plots, f"profile {args.profile}, seed {main[0].seed}: {args.command}")
        if not single:
            plot_seeds(module, summaries, args.plots, name, caption)
    run_info = {
        "experiment": name,
        "profile": args.profile,
        "seeds": seeds,
        "command": args.command,
        "wall_s": wall_s,
        "cpu_s": cpu,
        "load_average": os.getloadavg()[0],
    }
    out = _results_json(module, run_info, runs[args.profile], summaries, checked, single)
    write_json(args.json, out)
    return code
