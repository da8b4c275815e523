"""The process launcher behind ``omnitilt sim``.

It starts a set of child processes, shows their readiness, forwards Ctrl-C / SIGTERM to all of them,
shuts everything down within a few seconds, and exits non-zero naming the child that died and its
last error line. Children run in their own process groups (the whole group is signalled, so a child's
own children go too) and get SIGTERM from the kernel if the launcher itself dies (PR_SET_PDEATHSIG),
so no process is left behind.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TextIO

PR_SET_PDEATHSIG = 1


@dataclass
class ChildSpec:
    """One child process: its name, command line, and the regex of the stdout line that means ready."""

    name: str
    argv: list[str]
    ready: str = r"^ready:"
    env: dict[str, str] = field(default_factory=dict)


class _Child:
    def __init__(self, spec: ChildSpec) -> None:
        self.spec = spec
        self.proc: subprocess.Popen[str] | None = None
        self.ready = threading.Event()
        self.ready_line = ""
        self.tail: collections.deque[str] = collections.deque(maxlen=40)
        self.readers: list[threading.Thread] = []

    def last_error(self) -> str:
        """The most telling recent output line: the last one that looks like an error, else the last."""
        lines = [ln for ln in self.tail if ln.strip()]
        for ln in reversed(lines):
            if re.search(r"error|exception|traceback|fatal|refus|fail", ln, re.IGNORECASE):
                return ln.strip()
        return lines[-1].strip() if lines else "(no output)"


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


class Launcher:
    """Run children until Ctrl-C/SIGTERM or until one of them exits.

    ready_timeout_s: how long a child may take to print its ready line. grace_s: how long children get
    after SIGINT before SIGTERM, and again before SIGKILL.
    """

    def __init__(
        self,
        children: list[ChildSpec],
        *,
        ready_timeout_s: float = 90.0,
        grace_s: float = 3.0,
        out: TextIO | None = None,
        echo: bool = True,
    ) -> None:
        if not children:
            raise ValueError("the launcher needs at least one child")
        names = [c.name for c in children]
        if len(set(names)) != len(names):
            raise ValueError(f"child names must be unique, got {names}")
        self.children = [_Child(c) for c in children]
        self.ready_timeout_s = ready_timeout_s
        self.grace_s = grace_s
        self.out = out or sys.stdout
        self.echo = echo
        self._stop = threading.Event()
        self._signal = ""
        self._lock = threading.RLock()
        self.failure: str | None = None

    # ---------------------------------------------------------------------------------------------
    def _say(self, text: str) -> None:
        with self._lock:
            print(text, file=self.out, flush=True)

    def _read(self, child: _Child, stream: TextIO, label: str) -> None:
        pattern = re.compile(child.spec.ready)
        for line in stream:
            line = line.rstrip("\n")
            child.tail.append(line)
            if label == "out" and not child.ready.is_set() and pattern.search(line):
                child.ready_line = line
                child.ready.set()
            if self.echo:
                self._say(f"[{child.spec.name}] {line}")
        stream.close()

    def _start(self, child: _Child) -> None:
        env = dict(os.environ)
        # one BLAS thread per process: several processes share two cores, and threaded BLAS on small
        # matrices is much slower under that contention
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("OMP_NUM_THREADS", "1")
        env.update(child.spec.env)
        env["PYTHONUNBUFFERED"] = "1"
        child.proc = subprocess.Popen(
            child.spec.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=env,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        for stream, label in ((child.proc.stdout, "out"), (child.proc.stderr, "err")):
            t = threading.Thread(target=self._read, args=(child, stream, label), daemon=True)
            t.start()
            child.readers.append(t)

    def _on_signal(self, signum: int, _frame: object) -> None:
        # runs between two bytecodes of the main thread, possibly inside _say: take no lock here
        if not self._stop.is_set():
            self._signal = signal.Signals(signum).name
            self._stop.set()

    def stop(self) -> None:
        """Ask :meth:`run` to shut everything down (what Ctrl-C does)."""
        self._stop.set()

    def _dead(self) -> _Child | None:
        for c in self.children:
            if c.proc is not None and c.proc.poll() is not None:
                return c
        return None

    def _report_death(self, child: _Child) -> None:
        assert child.proc is not None
        for t in child.readers:
            t.join(timeout=1.0)
        code = child.proc.returncode
        how = f"signal {signal.Signals(-code).name}" if code < 0 else f"code {code}"
        self.failure = f"child '{child.spec.name}' exited with {how}; last error: {child.last_error()}"
        self._say(f"launcher: {self.failure}")

    # ---------------------------------------------------------------------------------------------
    def run(self) -> int:
        """Start all children, wait, shut down. Returns 0 after a requested stop, 1 if a child died."""
        in_main = threading.current_thread() is threading.main_thread()
        old = (
            {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
        )
        try:
            for c in self.children:
                self._start(c)
                self._say(f"launcher: started {c.spec.name} (pid {c.proc.pid if c.proc else '?'})")
            start = time.monotonic()
            pending = list(self.children)
            while pending and not self._stop.is_set():
                dead = self._dead()
                if dead is not None:
                    self._report_death(dead)
                    break
                for c in [c for c in pending if c.ready.is_set()]:
                    pending.remove(c)
                    self._say(f"launcher: ready {c.spec.name}: {c.ready_line}")
                if pending and time.monotonic() - start > self.ready_timeout_s:
                    names = ", ".join(c.spec.name for c in pending)
                    self.failure = f"not ready after {self.ready_timeout_s:.0f} s: {names}"
                    self._say(f"launcher: {self.failure}")
                    break
                time.sleep(0.05)
            if not self.failure and not self._stop.is_set():
                self._say("launcher: all children ready (Ctrl-C stops everything)")
                for url in (re.search(r"https?://\S+", c.ready_line) for c in self.children):
                    if url:
                        self._say(f"launcher: open {url.group(0)} in a browser")
                while not self._stop.is_set():
                    dead = self._dead()
                    if dead is not None:
                        self._report_death(dead)
                        break
                    self._stop.wait(0.1)
        finally:
            if self._signal:
                self._say(f"launcher: {self._signal} received, stopping all children")
            self.shutdown()
            for s, h in old.items():
                signal.signal(s, h)
        return 1 if self.failure else 0

    def shutdown(self) -> None:
        """SIGINT to every live child (reverse start order), then SIGTERM, then SIGKILL, each after
        ``grace_s``; finally make sure no process of any child's group is left."""
        live = [c for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None]
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if not live:
                break
            for c in live:
                assert c.proc is not None
                try:
                    os.killpg(c.proc.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.grace_s
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in live if c.proc):
                time.sleep(0.02)
            still = [c for c in live if c.proc is not None and c.proc.poll() is None]
            if still and sig != signal.SIGKILL:
                nxt = "SIGTERM" if sig == signal.SIGINT else "SIGKILL"
                self._say(f"launcher: {', '.join(c.spec.name for c in still)} still running, sending {nxt}")
            live = still
        for c in self.children:
            if c.proc is None:
                continue
            try:  # grandchildren that outlived their parent
                os.killpg(c.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            c.proc.wait()
            for t in c.readers:
                t.join(timeout=1.0)
        self._say("launcher: all children stopped")


# -------------------------------------------------------------------------------------------------
# omnitilt sim


def sim_children(args: argparse.Namespace) -> list[ChildSpec]:
    """The child set of ``omnitilt sim``: the twin serving every device, the backend, the console."""
    py = [sys.executable, "-m", "omnitilt.cli"]
    common = ["--bus", args.bus]
    twin = [*py, "driver", "twin", "--scenario", args.scenario, *common]
    for kv in args.set:
        twin += ["--set", kv]
    children = [
        ChildSpec("twin", twin),
        ChildSpec(
            "backend",
            [
                *py,
                "backend",
                *common,
                "--record-dir",
                args.runs_dir,
                "--rt-priority",
                str(args.rt_priority),
                *(["--config", args.config] if args.config else []),
            ],
        ),
    ]
    if not args.no_console:
        audit = os.path.join(args.runs_dir, "console-audit.jsonl")
        console = [
            *py,
            "console",
            *common,
            "--host",
            args.host,
            "--port",
            str(args.port),
            "--audit-log",
            audit,
        ]
        if args.operator_token:
            console += ["--operator-token", args.operator_token]
        children.append(ChildSpec("console", console, ready=r"console: http"))
    return children


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="omnitilt sim",
        description="Run the whole system on the simulated twin: twin devices, backend and console.",
    )
    parser.add_argument(
        "--scenario", default="abdomen", help="scenario name in static/scenarios or a .toml path"
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="scenario override")
    parser.add_argument("--config", default=None, help="backend configuration TOML file")
    parser.add_argument(
        "--bus", default=os.environ.get("OMNITILT_BUS", "tcp/127.0.0.1:7447"), help="zenoh hub endpoint"
    )
    parser.add_argument("--host", default="127.0.0.1", help="console bind address (loopback by default)")
    parser.add_argument("--port", type=int, default=8080, help="console port")
    parser.add_argument(
        "--operator-token", default=None, help="console operator token (generated if omitted)"
    )
    parser.add_argument("--no-console", action="store_true", help="run twin and backend only")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="SCHED_FIFO priority of the backend's control loop (1-99; 0 = normal scheduling)",
    )
    parser.add_argument(
        "--runs-dir",
        default="runs",
        help="where recordings (record_start) and the console's audit log (console-audit.jsonl) are written",
    )
    args = parser.parse_args(argv)
    launcher = Launcher(sim_children(args))
    code = launcher.run()
    if launcher.failure:
        print(f"omnitilt sim: {launcher.failure}", file=sys.stderr)
    return code
