"""Process lifecycle shared by every omnitilt process: clean shutdown on SIGINT/SIGTERM and a
readiness line the launcher reads.

Usage in a process's ``main``::

    stop = shutdown_event()
    with open_session(hub) as s:
        ...declare things...
        announce_ready("backend", "control 1000 Hz")
        while not stop.wait(0.1):
            ...
"""

from __future__ import annotations

import signal
import sys
import threading

READY_PREFIX = "ready:"


def shutdown_event() -> threading.Event:
    """An event set by the first SIGINT or SIGTERM (call from the main thread). A second signal
    raises KeyboardInterrupt, so a stuck process can still be interrupted."""
    event = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        if event.is_set():
            raise KeyboardInterrupt
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event


def announce_ready(name: str, details: str = "") -> None:
    """Print the line ``ready: <name> <details>`` that tells the launcher this process is up."""
    print(f"{READY_PREFIX} {name} {details}".rstrip(), flush=True)
    sys.stderr.flush()
