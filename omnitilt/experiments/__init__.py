"""Experiments on the twin: ``omnitilt experiment <name>``; each module has ``main(argv) -> int``
with ``--json PATH`` and ``--plots DIR``."""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    from omnitilt.dispatch import run

    return run(sys.modules[__name__], "experiment", argv)
