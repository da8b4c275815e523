"""The ``omnitilt`` command: one entry point that dispatches to each process and tool.

Every subcommand lives in its own module with ``main(argv: list[str]) -> int`` and its own argparse,
imported only when it runs (so ``omnitilt --help`` stays fast and optional SDKs load lazily).
"""

from __future__ import annotations

import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": (
        "omnitilt.launcher",
        "start the simulated twin, the backend and the console (prints the console URL)",
    ),
    "backend": ("backend.service", "run the backend control process (perception, control, workflow, safety)"),
    "console": ("app.console", "run the browser operator console (viser)"),
    "driver": ("drivers.runner", "run one device driver: camera | robot | ultrasound | spacemouse | twin"),
    "status": ("omnitilt.status", "ask the running system for stream rates, ages, latencies, state, safety"),
    "command": ("omnitilt.status", "send one command to the backend and print its reply"),
    "bench": ("omnitilt.bench", "run a benchmark: perception | control | bus | twin | console"),
    "experiment": (
        "omnitilt.experiments",
        "run an experiment on the twin: surface-models | flat | phantom | respiration",
    ),
    "keys": ("omnitilt.status", "print the bus key table"),
    "calibrate": ("omnitilt.calibrate", "calibrate the wrist on the twin: stereo | hand-eye | probe"),
    "record": ("omnitilt.record", "start | stop | status a bus recording (MCAP, Foxglove channels)"),
    "replay": (
        "omnitilt.replay",
        "publish a recording's driver streams onto the bus, or re-run it in lockstep",
    ),
    "analyze": ("omnitilt.analyze", "the paper's metrics from a recording: tilt, normal, force, scores"),
}


def usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: omnitilt <command> [options]   (omnitilt <command> --help for its options)",
        "",
        "Surface-relative probe tilt control for robotic ultrasound; the default for every device",
        "is the simulated twin.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"omnitilt: unknown command {name!r}; choose one of: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    entry = getattr(module, f"main_{name}", None) or module.main
    return int(entry(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
