"""The process launcher behind ``omnitilt sim``.

It starts a set of child processes, shows their readiness, forwards Ctrl-C / SIGTERM to all of them
and shuts everything down within a few seconds. A child that exits is either restarted (a child with a
:class:`RestartPolicy`: after a backoff that doubles with each restart, up to ``max_restarts`` within
``window_s``; beyond that the launcher gives up on that child and keeps the others running) or ends the
whole run (a child without one); either way the launcher names the child, how it ended and its last
error line. Children run in their own process groups (the whole group is signalled, so a child's own
children go too) and get SIGTERM from the kernel if the launcher itself dies (PR_SET_PDEATHSIG), so no
process is left behind. With ``nice`` every child starts at that niceness (``omnitilt sim --nice``,
default -10), so that another busy program on the workstation cannot starve the devices, the console or
the backend's non-real-time work; where raising the priority is not permitted the launcher says so.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class RestartPolicy:
    """How a child that exits is restarted.

    backoff_s: the delay before the first restart, doubled for each further one up to backoff_max_s.
    max_restarts: more restarts than this within window_s and the launcher gives up on the child.
    """

    backoff_s: float = 0.5
    backoff_max_s: float = 8.0
    max_restarts: int = 5
    window_s: float = 60.0

    def __post_init__(self) -> None:
        if not (0.0 < self.backoff_s <= self.backoff_max_s and self.max_restarts >= 1 and self.window_s > 0):
            raise ValueError(
                f"restart policy {self}: needs 0 < backoff_s <= backoff_max_s, max_restarts >= 1, window_s > 0"
            )

    def delay_s(self, restarts_so_far: int) -> float:
        """The backoff before restart number ``restarts_so_far + 1``."""
        return min(self.backoff_max_s, self.backoff_s * 2.0**restarts_so_far)


@dataclass
class ChildSpec:
    """One child process: its name, command line, the regex of the stdout line that means ready, its
    restart policy (None: its exit ends the whole run) and the CPUs it is pinned to."""

    name: str
    argv: list[str]
    ready: str = r"^ready:"
    env: dict[str, str] = field(default_factory=dict)
    restart: RestartPolicy | None = None
    cpus: tuple[int, ...] = ()  # pin every thread of the child to these CPUs (empty: any CPU)
    nice: int | None = None  # the child's niceness (None: the launcher's)


_ERROR_LINE = re.compile(r"error|exception|traceback|fatal|refus|fail", re.IGNORECASE)


class _Child:
    def __init__(self, spec: ChildSpec) -> None:
        self.spec = spec
        self.proc: subprocess.Popen[str] | None = None
        self.ready = threading.Event()
        self.ready_line = ""
        self.tail: collections.deque[str] = collections.deque(maxlen=40)
        self.readers: list[threading.Thread] = []
        self.restarts: list[float] = []  # monotonic times of the restarts in the policy's window
        self.restart_at: float | None = None  # a restart is due at this monotonic time
        self.given_up = False

    def last_error(self) -> str:
        """The last output line since the latest start that looks like an error (the ready line never
        counts), or a sentence saying there was none."""
        for ln in reversed(self.tail):
            if ln.strip() and ln != self.ready_line and _ERROR_LINE.search(ln):
                return ln.strip()
        return "no error in its output"


def _child_setup(nice: int, cpus: tuple[int, ...]) -> Callable[[], None]:
    """What runs in each child between fork and exec: receive SIGINT and SIGTERM (unblocked, not
    ignored, whatever the launcher's thread had), die with the launcher, take the niceness ``nice``
    and the CPU affinity ``cpus`` (every thread the child starts inherits both; what is not permitted
    stays as it is)."""

    def setup() -> None:
        # the stop signals reach the child whatever the forking thread had blocked or ignored
        signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
        for sig, default in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL)):
            if signal.getsignal(sig) == signal.SIG_IGN:
                signal.signal(sig, default)
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        except OSError:
            pass
        if nice:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, nice)
            except OSError:
                pass
        if cpus:
            try:
                os.sched_setaffinity(0, cpus)
            except OSError:
                pass

    return setup


def real_time_cpus(names: tuple[str, ...], n_cpus: int | None = None) -> dict[str, tuple[int, ...]]:
    """One CPU for each of the 1 kHz processes ``names`` (the robot driver, the backend), spread from the
    last CPU down, so that no two of them share one; {} on a machine with fewer CPUs than them.

    Why: a 1 kHz loop and the bus threads that feed it hand work to each other a thousand times a
    second; when the scheduler spreads them over the CPUs, each hand-over is a cross-CPU wake-up (on a
    virtual machine an inter-processor interrupt and a cold cache). Measured with the whole system up on
    a 2-core machine (`omnitilt bench system`): pinned, the robot twin used 0.39 of a core instead of
    0.72 and the backend 0.65 instead of 0.84, and the cameras and B-mode that starved at 6-8 Hz ran at
    their 30 and 25 Hz.

    The twin's camera and scanner processes, real-time as well (drivers/twin/live.py), are not pinned:
    put on the twin robot's CPU they filled it, and `omnitilt bench system --seconds 60 --browsers 1`
    saw 1 and 3 holds on 50 ms gaps in the robot state where unpinned it saw none in two runs (the
    kernel runs normal tasks that real-time work has starved on a CPU for up to 50 ms ahead of it)."""
    n = os.cpu_count() if n_cpus is None else n_cpus
    if not n or n < len(names):
        return {}
    return {name: (n - 1 - k,) for k, name in enumerate(names)}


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
        nice: int = 0,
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
        if not -20 <= nice <= 19:
            raise ValueError(f"nice {nice} must be within -20..19")
        self.nice = nice
        self._stop = threading.Event()
        self._signal = ""
        self._lock = threading.RLock()
        self.failure: str | None = None
        self.gave_up: list[str] = []  # children the launcher stopped restarting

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
        child.ready.clear()
        child.ready_line = ""
        child.tail.clear()
        child.readers = []
        nice = self.nice if child.spec.nice is None else child.spec.nice
        child.proc = subprocess.Popen(
            child.spec.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=env,
            start_new_session=True,
            preexec_fn=_child_setup(nice, child.spec.cpus),
        )
        if nice and os.getpriority(os.PRIO_PROCESS, child.proc.pid) != nice:
            self._say(
                f"launcher: {child.spec.name} runs at niceness {os.getpriority(os.PRIO_PROCESS, child.proc.pid)}, "
                f"not {nice}: raising a priority needs CAP_SYS_NICE (or an RLIMIT_NICE that allows it)"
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

    def _death(self, child: _Child) -> str:
        assert child.proc is not None
        for t in child.readers:
            t.join(timeout=1.0)
        code = child.proc.returncode
        how = f"signal {signal.Signals(-code).name}" if code < 0 else f"code {code}"
        return f"child '{child.spec.name}' exited with {how}; last error: {child.last_error()}"

    def _watch(self, child: _Child, now: float) -> None:
        """Restart a child whose backoff is over; notice a child that exited and apply its policy."""
        if child.given_up or child.proc is None:
            return
        if child.restart_at is not None:
            if now >= child.restart_at:
                child.restart_at = None
                self._start(child)
                n = len(child.restarts)
                self._say(f"launcher: restarted {child.spec.name} (pid {child.proc.pid}, restart {n})")
            return
        if child.proc.poll() is None:
            return
        text = self._death(child)
        policy = child.spec.restart
        if policy is None:
            self.failure = text
            self._say(f"launcher: {text}")
            return
        child.restarts = [t for t in child.restarts if now - t < policy.window_s]
        if len(child.restarts) >= policy.max_restarts:
            child.given_up = True
            self.gave_up.append(child.spec.name)
            self._say(
                f"launcher: {text}; giving up on it after {len(child.restarts)} restarts within "
                f"{policy.window_s:.0f} s (the other processes keep running)"
            )
            return
        delay = policy.delay_s(len(child.restarts))
        child.restarts.append(now)
        child.restart_at = now + delay
        self._say(f"launcher: {text}; restarting it in {delay:.1f} s")

    def _announce_ready(self, announced: set[str]) -> None:
        for c in self.children:
            if c.ready.is_set() and c.spec.name not in announced:
                announced.add(c.spec.name)
                self._say(f"launcher: ready {c.spec.name}: {c.ready_line}")

    # ---------------------------------------------------------------------------------------------
    def run(self) -> int:
        """Start all children, watch them, shut down. Returns 0 after a requested stop, 1 if a child
        without a restart policy died, one was given up on or the children were not ready in time."""
        in_main = threading.current_thread() is threading.main_thread()
        old = (
            {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if in_main else {}
        )
        try:
            for c in self.children:
                self._start(c)
                self._say(f"launcher: started {c.spec.name} (pid {c.proc.pid if c.proc else '?'})")
            start = time.monotonic()
            announced: set[str] = set()
            all_ready = False
            while not self._stop.is_set():
                now = time.monotonic()
                for c in self.children:
                    self._watch(c, now)
                if self.failure:
                    break
                self._announce_ready(announced)
                if not all_ready and all(c.ready.is_set() or c.given_up for c in self.children):
                    all_ready = True
                    self._say("launcher: all children ready (Ctrl-C stops everything)")
                    for url in (re.search(r"https?://\S+", c.ready_line) for c in self.children):
                        if url:
                            self._say(f"launcher: open {url.group(0)} in a browser")
                if not all_ready and now - start > self.ready_timeout_s:
                    names = ", ".join(c.spec.name for c in self.children if not c.ready.is_set())
                    self.failure = f"not ready after {self.ready_timeout_s:.0f} s: {names}"
                    self._say(f"launcher: {self.failure}")
                    break
                self._stop.wait(0.05)
        finally:
            if self._signal:
                self._say(f"launcher: {self._signal} received, stopping all children")
            self.shutdown()
            for s, h in old.items():
                signal.signal(s, h)
        return 1 if self.failure or self.gave_up else 0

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


#: the twin's devices, one process each (as the real drivers are): name, ``omnitilt driver`` kind
TWIN_DEVICES = (("twin-robot", "robot"), ("twin-cameras", "camera"), ("twin-ultrasound", "ultrasound"))
#: the bus identity (``bus.credentials.GRANTS``) each child of ``omnitilt sim`` runs under
IDENTITIES = {
    "twin-robot": "robot",
    "twin-cameras": "cameras",
    "twin-ultrasound": "ultrasound",
    "backend": "backend",
    "console": "console",
}
TOKENS_FILE = "console-tokens"
#: niceness of the processes ``omnitilt sim`` starts: a busy program elsewhere on the workstation (at the
#: default 0) gets about a tenth of the CPU share of each of them when both want a core
DEFAULT_NICE = -10


def sim_children(args: argparse.Namespace) -> list[ChildSpec]:
    """The child set of ``omnitilt sim``: each twin device in its own process (the robot first: the
    others follow its arm over the bus), the backend and the console, all restarted when they exit."""
    py = [sys.executable, "-m", "omnitilt.cli"]
    common = ["--bus", args.bus]
    policy = RestartPolicy(backoff_s=args.restart_backoff, max_restarts=args.restart_max)
    scene = ["--scenario", args.scenario]
    for kv in args.set:
        scene += ["--set", kv]
    pinned = real_time_cpus(("twin-robot", "backend")) if args.pin_realtime else {}
    children = [
        ChildSpec(
            name,
            [*py, "driver", kind, "--backend", "sim", *scene, *common],
            restart=policy,
            cpus=pinned.get(name, ()),
        )
        for name, kind in TWIN_DEVICES
    ]
    children.append(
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
                "--control-hz",
                str(args.control_hz),
                *(["--config", args.config] if args.config else []),
                *(["--calibration", args.calibration] if args.calibration else []),
            ],
            restart=policy,
            cpus=pinned.get("backend", ()),
        )
    )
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
        for origin in args.allowed_origin:
            console += ["--allowed-origin", origin]
        if args.calibration:  # the console draws and names the calibration the backend runs on
            console += ["--calibration", args.calibration]
        # half as far above the workstation's default as the rest: the devices whose staleness stops the
        # arm come first when the machine is short of CPU, and the operator's screen drops frames first
        children.append(
            ChildSpec("console", console, ready=r"console: http", restart=policy, nice=args.nice // 2)
        )
    return children


class HubBusyError(RuntimeError):
    """The hub endpoint is taken by another process: a run must hold it from its first moment."""


def _check_hub_free(hub: str) -> None:
    """Refuse a TCP hub that something already listens on (another run, or a process waiting for the
    run's peers to connect to it)."""
    proto, _, rest = hub.partition("/")
    if proto != "tcp":
        return
    host, _, port = rest.split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, int(port)))
        except OSError as exc:
            raise HubBusyError(
                f"the bus endpoint {hub} is already in use ({exc.strerror}): another omnitilt sim, or another "
                "program, holds it; stop it or choose another endpoint with --bus"
            ) from None


class RunSecrets:
    """What ``omnitilt sim`` hands out for one run: the console tokens and, unless the bus is insecure,
    a credential per child, in a private run directory that :meth:`close` removes. It holds the hub
    with a session of its own for the whole run, so no other process can take it, and cleans zenoh's
    shared-memory segments left by children that did not close their sessions.
    """

    def __init__(self, hub: str, tokens: Any, *, secure: bool) -> None:
        from bus import credentials as cred

        _check_hub_free(hub)
        self.hub = hub
        self.tokens = tokens
        self.secure = secure
        self.directory: Path = cred.make_run_dir(hub)
        self.session: Any = None
        try:
            cred.write_private(
                self.directory / TOKENS_FILE, f"operator {tokens.operator}\nsupervisor {tokens.supervisor}\n"
            )
            if secure:
                self._hold_hub()
        except BaseException:
            self.close()
            raise

    def _hold_hub(self) -> None:
        import zenoh

        from bus import credentials as cred
        from bus.session import make_config

        cred.write_credentials(self.directory, ("launcher", *IDENTITIES.values()))
        config = make_config(
            self.hub,
            credentials=cred.load(self.directory / "launcher.json"),
            overrides={"listen/exit_on_failure": True},
        )
        try:
            self.session = zenoh.open(config)
        except Exception as exc:  # zenoh could not listen on the hub
            raise HubBusyError(f"cannot hold the bus endpoint {self.hub}: {exc}") from None

    def hand_out(self, children: list[ChildSpec]) -> None:
        """Give each child its credential (``$OMNITILT_CREDENTIALS``) and the console its tokens
        (environment, never the command line that every local user can list)."""
        from bus.credentials import CREDENTIALS_ENV

        for child in children:
            if self.secure:
                child.env[CREDENTIALS_ENV] = str(self.directory / f"{IDENTITIES[child.name]}.json")
            if child.name == "console":
                child.env["OMNITILT_OPERATOR_TOKEN"] = self.tokens.operator
                child.env["OMNITILT_SUPERVISOR_TOKEN"] = self.tokens.supervisor

    def announce(self, out: TextIO) -> None:
        """Tell the operator, once, where the run's secrets are; the tokens themselves only on a terminal."""
        tokens = self.directory / TOKENS_FILE
        if self.secure:
            print(
                f"launcher: bus secured: one credential per process in {self.directory} (removed on stop); "
                "omnitilt status and omnitilt command use the operator's from there",
                file=out,
                flush=True,
            )
        else:
            print(
                "launcher: INSECURE bus (--insecure-bus): no authentication, any local process can read and "
                "command it",
                file=out,
                flush=True,
            )
        if out.isatty():
            print(f"launcher: console operator token: {self.tokens.operator}", file=out, flush=True)
            print(f"launcher: console supervisor token: {self.tokens.supervisor}", file=out, flush=True)
        print(f"launcher: console tokens in {tokens} (readable by this user only)", file=out, flush=True)

    def close(self) -> list[str]:
        """Let go of the hub, remove the run directory, remove orphaned shared-memory segments
        (returns their names)."""
        from bus import credentials as cred
        from bus.session import remove_orphaned_shm_segments

        if self.session is not None:
            self.session.close()
            self.session = None
        if self.directory.exists():
            cred.remove_run(self.directory)
        return remove_orphaned_shm_segments()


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
        "--calibration",
        default=None,
        metavar="FILE",
        help="the backend's wrist calibration (default: the newest in static/calibration/); the twin's "
        "true mounting is drawn around default.json regardless",
    )
    parser.add_argument(
        "--bus", default=os.environ.get("OMNITILT_BUS", "tcp/127.0.0.1:7447"), help="zenoh hub endpoint"
    )
    parser.add_argument("--host", default="127.0.0.1", help="console bind address (loopback by default)")
    parser.add_argument("--port", type=int, default=8080, help="console port")
    parser.add_argument(
        "--operator-token", default=None, help="console operator token (generated if omitted)"
    )
    parser.add_argument(
        "--allowed-origin",
        action="append",
        default=[],
        metavar="URL",
        help="another origin the console's browsers may come from (a reverse proxy: https://host)",
    )
    parser.add_argument(
        "--insecure-bus",
        action="store_true",
        help="no bus credentials: any local process may read and publish (fault-injection benches only)",
    )
    parser.add_argument("--no-console", action="store_true", help="run twin and backend only")
    parser.add_argument(
        "--control-hz", type=float, default=1000.0, help="the backend's control loop rate (Hz, 50-2000)"
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="SCHED_FIFO priority of the backend's control loop (1-99; 0 = normal scheduling)",
    )
    parser.add_argument(
        "--nice",
        type=int,
        default=DEFAULT_NICE,
        help="niceness of every process the launcher starts (-20..19; 0 = leave it): above the "
        "workstation's other programs, so that they cannot starve the devices, the backend's "
        "non-real-time work or the console (the real-time loops are above all of them anyway)",
    )
    parser.add_argument(
        "--pin-realtime",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="pin the robot driver and the backend, the two 1 kHz processes, each to a CPU of its own "
        "(on a machine with at least two; the others run on any CPU)",
    )
    parser.add_argument(
        "--restart-max",
        type=int,
        default=RestartPolicy.max_restarts,
        help="restarts of one process within a minute before the launcher gives up on it",
    )
    parser.add_argument(
        "--restart-backoff",
        type=float,
        default=RestartPolicy.backoff_s,
        help="seconds before the first restart of a process that exited (doubled each time, up to 8 s)",
    )
    parser.add_argument(
        "--runs-dir",
        default="runs",
        help="where recordings (record_start) and the console's audit log (console-audit.jsonl) are written",
    )
    args = parser.parse_args(argv)
    from app.roles import Tokens, generate_token
    from bus.credentials import CredentialsError

    try:
        children = sim_children(args)
        tokens = Tokens(args.operator_token or generate_token(), generate_token())
        secrets = RunSecrets(args.bus, tokens, secure=not args.insecure_bus)
    except (ValueError, HubBusyError) as exc:  # CredentialsError and the console's errors included
        print(f"omnitilt sim: {exc}", file=sys.stderr)
        return 2
    try:
        secrets.hand_out(children)
        secrets.announce(sys.stdout)
        launcher = Launcher(children, nice=args.nice)
        code = launcher.run()
    finally:
        try:
            leftover = secrets.close()
        except CredentialsError as exc:
            print(f"omnitilt sim: {exc}", file=sys.stderr)
            leftover = []
    if leftover:
        print(f"launcher: removed {len(leftover)} orphaned shared-memory segment(s): {', '.join(leftover)}")
    if launcher.failure:
        print(f"omnitilt sim: {launcher.failure}", file=sys.stderr)
    return code
