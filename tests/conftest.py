"""Shared test fixtures: free loopback ports and bus endpoints, artifact directory."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

# one BLAS thread: the suite shares two cores with the processes it starts
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

ARTIFACTS = Path(
    os.environ.get("OMNITILT_TEST_ARTIFACTS", Path(__file__).resolve().parent.parent / "artifacts")
)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def bus_endpoint() -> str:
    """A fresh loopback hub endpoint, so each test has a bus of its own."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def artifacts_dir() -> Path:
    """Where tests leave screenshots, plots and logs for people to look at."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(scope="module")
def browser():
    """Debian's headless chromium through playwright, one per test module (the browser tests)."""
    from playwright.sync_api import sync_playwright

    from tests.test_console_fixture import launch_chromium

    with sync_playwright() as pw:
        b = launch_chromium(pw)
        yield b
        b.close()


def poll_until(pred, timeout_s: float = 5.0) -> bool:
    """Whether ``pred()`` holds within ``timeout_s`` (polled every 20 ms; tested once more at the end)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.fixture(autouse=True)
def normal_scheduling_after_each_test():
    """Give the test process back its normal scheduling after a test that made it real-time (libfranka
    raises the thread that drives the FR3, here franky-sim driven in-process, to SCHED_FIFO): every
    process and zenoh thread a later test starts would inherit it and starve the rest of the machine."""
    yield
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):  # not permitted, or no such call here
        pass
