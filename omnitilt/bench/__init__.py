"""Benchmarks: ``omnitilt bench <name>``; each module has ``main(argv) -> int`` and ``--json PATH``."""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    from omnitilt.dispatch import run

    return run(sys.modules[__name__], "bench", argv)
