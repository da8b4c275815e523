"""Start the whole live system (``omnitilt sim``) as a child process on its own loopback ports, for
benchmarks that measure it running. Used as a context manager; always stops what it started."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from bus.messages import Command
from bus.session import Bus, open_session


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveSystem:
    """``omnitilt sim`` on a fresh bus endpoint and console port.

    extra: more ``omnitilt sim`` arguments (``--scenario``, ``--no-console``, ...). Recordings and the
    console's audit log go to a temporary directory (``runs_dir``), removed on exit.
    """

    def __init__(self, extra: list[str] | None = None, *, ready_timeout_s: float = 120.0) -> None:
        self.bus_endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.port = free_port()
        self.extra = list(extra or [])
        self.ready_timeout_s = ready_timeout_s
        self.log: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""
        self._runs = tempfile.TemporaryDirectory(prefix="omnitilt-runs-")
        self.runs_dir = self._runs.name

    def __enter__(self) -> LiveSystem:
        argv = [
            sys.executable,
            "-m",
            "omnitilt.cli",
            "sim",
            "--bus",
            self.bus_endpoint,
            "--port",
            str(self.port),
            "--runs-dir",
            self.runs_dir,
        ]
        self.proc = subprocess.Popen(
            [*argv, *self.extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        threading.Thread(target=lambda: self.log.extend(self.proc.stdout or []), daemon=True).start()  # type: ignore[union-attr]
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if any("all children ready" in ln for ln in self.log):
                break
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        else:
            self.__exit__(None, None, None)
            raise TimeoutError(f"omnitilt sim was not ready within {self.ready_timeout_s:.0f} s")
        if self.proc.poll() is not None:
            tail = "".join(self.log[-20:])
            raise RuntimeError(f"omnitilt sim exited with code {self.proc.returncode}:\n{tail}")
        for ln in self.log:
            if "in a browser" in ln:
                self.url = ln.split("open ", 1)[1].split()[0]
        return self

    def status(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """The backend's status dict (ControlStatus fields plus ``dropped`` and ``recording``)."""
        with open_session(self.bus_endpoint, listen_hub=False) as s:
            bus = Bus(s)
            time.sleep(0.2)
            reply = bus.request(Command(name="status"), timeout_s=timeout_s)
            bus.close()
        return dict(reply.data)

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._runs.cleanup()
