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

import gc
import logging
import os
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
    """Print the line ``ready: <name> <details>`` that tells the launcher this process is up, and
    freeze the heap built so far (:func:`freeze_heap`)."""
    freeze_heap()
    print(f"{READY_PREFIX} {name} {details}".rstrip(), flush=True)
    sys.stderr.flush()


def freeze_heap() -> None:
    """Collect once, then move every object alive now out of the garbage collector's reach
    (``gc.freeze``). A long-running process builds a large heap while it starts (numpy, numba, zenoh,
    the twin: ≈ 130,000 objects); a full collection over it takes ≈ 55 ms on an idle core of this
    2-core machine and several times that under load, with the interpreter stopped, which the 1 kHz
    loops and the robot's command watchdog (100 ms) cannot afford. Frozen, the collector scans only
    what the process allocates afterwards. Call it when start-up is done."""
    gc.collect()
    gc.freeze()


def request_realtime(priority: int, what: str) -> int:
    """Ask for SCHED_FIFO at ``priority`` (1–99) for the calling thread; returns the priority granted
    (0: refused, e.g. without root or CAP_SYS_NICE, and said so in the log naming ``what``).

    A thread that gets it must sleep every period: it preempts every normal thread on its core. Threads
    it starts afterwards inherit the policy: a process that asks before opening its zenoh session gets
    zenoh's I/O threads (which run the bus callbacks) real-time too, so a loaded machine cannot delay
    its inputs; its compute threads call :func:`compute_priority` first thing."""
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority {priority} is outside 1–99")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # no permission, or no SCHED_FIFO on this OS
        logging.getLogger("omnitilt").warning(
            "%s runs at normal priority: SCHED_FIFO %d refused (%s)", what, priority, exc
        )
        return 0
    return priority


COMPUTE_RT_PRIORITY = 1  # SCHED_FIFO priority of a real-time process's compute threads (the lowest)
BACKGROUND_NICE = -20  # niceness of a background compute thread: first among the normal threads


def compute_priority() -> None:
    """For a compute thread (perception, scoring, status) of a process whose loop is real-time: the
    lowest real-time priority when the calling thread is real-time, else nothing.

    Below the loop and the bus threads, but above every normal thread of the machine: the compute
    threads share the loop's interpreter lock, and a normal thread that holds it can be kept off the
    cores by the rest of a loaded machine for 100 ms and more while the loop waits for the lock (a
    priority inversion the 1 kHz loop and the robot's 100 ms command watchdog cannot afford). Bounded
    work per frame keeps them from monopolising a core; see :func:`background_priority` for the work
    that must stay out of the real-time class."""
    try:
        if os.sched_getscheduler(0) not in (os.SCHED_FIFO, os.SCHED_RR):
            return
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(COMPUTE_RT_PRIORITY))
    except (OSError, AttributeError):  # no permission, or no such policy here
        pass


def background_priority() -> None:
    """For a compute thread that must not add to the machine's real-time work (the twin's rendering,
    which on the bench is the cameras' and the scanner's own silicon): normal scheduling at niceness
    ``BACKGROUND_NICE``, the first of the normal threads (where permitted; else the process's).

    Why: Linux keeps normal threads from starving by its fair server, which, once normal work has
    waited about 0.95 s on a CPU that real-time threads keep busy, runs that normal work for 50 ms
    ahead of *every* real-time thread of the CPU, the 1 kHz loops included. With the twin's rendering
    real-time as well, the real-time work filled a CPU under a CPU hog and the robot's state stopped
    for 50 ms (2 of 5 contacts of 30 s with ``omnitilt bench contacts --hogs 1``; with this 0 of 5,
    and 2 of 20 contacts of 60 s against 19 of 20 before).
    Shown on one CPU by a SCHED_FIFO 60 thread at 1 kHz beside a SCHED_FIFO 1 busy thread and a normal
    busy thread: 5 gaps of 53–55 ms in 5 s, none without the normal one."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICE)
    except (OSError, AttributeError):  # no permission, or no such policy here
        pass
