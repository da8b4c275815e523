"""Dispatch ``omnitilt bench NAME`` / ``omnitilt experiment NAME`` to the module of that name."""

from __future__ import annotations

import importlib
import pkgutil
import sys
from types import ModuleType


def available(package: ModuleType) -> list[str]:
    """Names of the runnable modules in ``package`` (module ``surface_models`` is ``surface-models``)."""
    return sorted(
        m.name.replace("_", "-") for m in pkgutil.iter_modules(package.__path__) if not m.name.startswith("_")
    )


def run(package: ModuleType, what: str, argv: list[str]) -> int:
    names = available(package)
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: omnitilt {what} <name> [options]   (omnitilt {what} <name> --help)")
        print(f"{what}s: {', '.join(names) if names else '(none installed)'}")
        return 0
    name = argv[0]
    if name not in names:
        print(f"omnitilt {what}: unknown {what} {name!r}; choose one of: {', '.join(names)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"{package.__name__}.{name.replace('-', '_')}")
    return int(module.main(argv[1:]) or 0)
