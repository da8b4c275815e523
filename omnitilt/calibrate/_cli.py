"""What the calibration procedures share: options, the bench, thresholds, the result file and the
JSON figures.

Every procedure accepts ``--backend sim|real`` (``real`` is not available in this build: it says so),
``--profile P`` and ``--set KEY=VALUE`` (the twin's error profile and scenario overrides),
``--seed S`` (the twin's seed; the one way to set it), ``--calibration FILE`` (the calibration to
start from; default the newest in ``static/calibration/``), ``--out FILE`` (where the result goes;
default a new versioned file in ``static/calibration/``), ``--json FILE`` (the figures, every key
with its unit) and ``-q``.

A result that fails one of the procedure's thresholds is not written: the command exits with status
1 and names each failed threshold (the JSON, when asked for, is still written, with ``"accepted":
false`` and the failures).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from bus.calibration import (
    CALIBRATION_DIR,
    Calibration,
    load_calibration,
    newest_calibration_path,
    versioned_name,
)
from omnitilt.calibrate._board import BoardSpec


class CalibrationRefused(RuntimeError):
    """A solution that fails its own thresholds (the message names each) or a bench that cannot run."""


class NotAvailableError(CalibrationRefused):
    """The real-device bench is not part of this build."""


@dataclass(frozen=True)
class Threshold:
    """A figure that must not exceed ``limit`` (or, with ``at_least``, must reach it)."""

    key: str
    limit: float
    at_least: bool = False

    def failed(self, figures: dict[str, Any]) -> str | None:
        value = float(figures[self.key])
        ok = value >= self.limit if self.at_least else value <= self.limit
        if ok and np.isfinite(value):
            return None
        rel = ">=" if self.at_least else "<="
        return f"{self.key} = {value:.4g}, needs {rel} {self.limit:g}"


def parser(procedure: str, description: str, views: int) -> argparse.ArgumentParser:
    from drivers.twin import DEFAULT_PROFILE, PROFILES

    p = argparse.ArgumentParser(prog=f"omnitilt calibrate {procedure}", description=description)
    p.add_argument(
        "--backend", choices=("sim", "real"), default="sim", help="the twin (sim) or the devices (real)"
    )
    p.add_argument("--profile", choices=PROFILES, default=DEFAULT_PROFILE, help="the twin's error profile")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="scenario override (repeatable)"
    )
    p.add_argument("--seed", type=int, default=0, help="the twin's seed (every random error drawn from it)")
    p.add_argument("--views", type=int, default=views, help=f"robot poses to visit (default {views})")
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="the calibration to start from (default: the newest in static/calibration/)",
    )
    p.add_argument(
        "--out",
        metavar="FILE",
        help="write the result here (default: a new versioned file in static/calibration/)",
    )
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON (units in the key names)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    return p


def parse(p: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    args = p.parse_args(list(argv))
    for item in args.set:
        key = item.partition("=")[0].strip()
        if key in ("seed", "profile"):
            p.error(f"set the {key} with --{key}, not --set {key}=...")
    if args.views < 3:
        p.error(f"--views must be at least 3, got {args.views}")
    args.command = shlex.join(["omnitilt", "calibrate", p.prog.split()[-1], *argv])
    return args


def base_calibration(args: argparse.Namespace) -> Calibration:
    return load_calibration(args.calibration if args.calibration else newest_calibration_path())


def bench(args: argparse.Namespace, spec: BoardSpec, base: Calibration):
    """The bench of ``--backend``: the twin (:class:`omnitilt.calibrate._twin.TwinBench`)."""
    if args.backend == "real":
        raise NotAvailableError(
            "omnitilt calibrate --backend real is not available here: this build drives only the twin "
            "(--backend sim); the solvers in omnitilt.calibrate take board views and flange poses from any source"
        )
    from omnitilt.calibrate._twin import TwinBench

    return TwinBench(args.profile, list(args.set), args.seed, spec, base)


class Log:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.wall0 = time.perf_counter()

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.wall0

    def __call__(self, sim_t: float, text: str) -> None:
        if not self.quiet:
            print(f"[sim {sim_t:6.2f} s | wall {self.wall_s:6.1f} s] {text}", flush=True)


@dataclass(frozen=True)
class Run:
    """What every procedure starts from: its options, log, board, base calibration and bench."""

    args: argparse.Namespace
    log: Log
    spec: BoardSpec
    base: Calibration
    bench: Any


def open_run(procedure: str, doc: str, views: int, argv: Sequence[str]) -> Run | None:
    """Parse ``argv`` for ``procedure`` (its help from the first line of ``doc``, ``views`` poses by
    default) and set up its bench; None when the bench cannot run (said on stderr)."""
    args = parse(parser(procedure, doc.splitlines()[0], views), argv)
    spec = BoardSpec()
    try:
        base = base_calibration(args)
        return Run(args, Log(args.quiet), spec, base, bench(args, spec, base))
    except CalibrationRefused as exc:
        print(f"omnitilt calibrate {procedure}: {exc}", file=sys.stderr)
        return None


def result_document(
    base: Calibration, procedure: str, updates: dict[str, np.ndarray], provenance: dict[str, Any]
) -> dict[str, Any]:
    """The calibration file's content: ``base`` with ``updates`` (T_f_p, T_p_cl and/or T_cl_cr (4, 4))
    and a provenance section."""
    T = {"T_f_p": base.T_f_p, "T_p_cl": base.T_p_cl, "T_cl_cr": base.T_cl_cr, **updates}
    return {
        "schema": 1,
        "description": f"Wrist calibration written by omnitilt calibrate {procedure}; T_a_b maps {{b}} to {{a}}; metres.",
        "robot_flange_link": base.flange_link,
        **{k: np.asarray(v).tolist() for k, v in T.items()},
        "cameras": base.cameras,
        "probe": base.probe,
        "R_p_normal_correction": base.R_p_normal_correction.tolist(),
        "provenance": provenance,
    }


def write_result(path: str | None, procedure: str, document: dict[str, Any]) -> Path:
    """Write the calibration to ``path`` or a new versioned file in ``static/calibration/``; check that
    it loads."""
    out = Path(path) if path else CALIBRATION_DIR / versioned_name(datetime.now(UTC), procedure)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(document, indent=2) + "\n")
    load_calibration(out)
    return out


def provenance(
    procedure: str,
    args: argparse.Namespace,
    base: Calibration,
    spec: BoardSpec | None,
    figures: dict[str, Any],
) -> dict[str, Any]:
    return {
        "procedure": procedure,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "backend": args.backend,
        "profile": args.profile if args.backend == "sim" else None,
        "seed": args.seed if args.backend == "sim" else None,
        "base": base.source,
        "board": spec.to_dict() if spec is not None else None,
        "camera_serials": {cid: cam.get("serial") for cid, cam in base.cameras.items()},
        "figures": {k: v for k, v in figures.items() if not k.startswith("truth_")},
        "command": args.command,
    }


def finish(
    procedure: str,
    args: argparse.Namespace,
    log: Log,
    figures: dict[str, Any],
    thresholds: Sequence[Threshold],
    document: Any,
) -> int:
    """Check the thresholds, write the JSON and (when accepted) the calibration; 0 accepted, 1 refused.

    document: a callable (figures) -> the calibration file's content, called only when accepted."""
    failures = [f for t in thresholds if (f := t.failed(figures)) is not None]
    figures["accepted"] = not failures
    figures["failures"] = failures
    figures["wall_s"] = round(log.wall_s, 2)
    if not failures:
        out = write_result(args.out, procedure, document(figures))
        figures["written"] = str(out)
        log(figures.get("sim_s", 0.0), f"accepted; written {out}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(_plain(figures), indent=2) + "\n")
    if not args.quiet:
        for key, value in figures.items():
            if not isinstance(value, list | dict):
                print(f"  {key}: {value}")
    if failures:
        print(
            f"omnitilt calibrate {procedure}: refused, nothing written: " + "; ".join(failures),
            file=sys.stderr,
        )
        return 1
    return 0


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.floating | np.integer):
        return v.item()
    return v
