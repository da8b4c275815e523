"""The launcher starts and stops a child set cleanly, forwards Ctrl-C, reports a crashing child,
and leaves no process behind, even when it is killed itself."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time

import psutil
import pytest

from omnitilt.launcher import ChildSpec, Launcher, real_time_cpus

CHILD = textwrap.dedent(
    """
    import os, signal, sys, time
    name, mode = sys.argv[1], sys.argv[2]
    print(f"{name} starts with SIGINT {signal.getsignal(signal.SIGINT)}, blocked "
          f"{sorted(signal.pthread_sigmask(signal.SIG_BLOCK, []))}", flush=True)
    pidfile = sys.argv[3]
    open(pidfile, "a").write(f"{os.getpid()}\\n")
    if mode == "grandchild":
        import subprocess
        g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        open(pidfile, "a").write(f"{g.pid}\\n")
    if mode == "stubborn":
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print(f"ready: {name}", flush=True)
    if mode == "crash":
        time.sleep(0.5)
        print("RuntimeError: camera cable unplugged", file=sys.stderr, flush=True)
        sys.exit(3)
    try:
        while True:
            time.sleep(0.05)
    except KeyboardInterrupt:
        print(f"{name} stopping", flush=True)
    """
)


#: the grace a child gets after SIGINT (and again after SIGTERM): a Python child on a loaded 2-core
#: machine can take more than a second to run its handler
GRACE_S = 3.0


def _spec(name: str, mode: str, pidfile: str) -> ChildSpec:
    return ChildSpec(name, [sys.executable, "-c", CHILD, name, mode, pidfile])


def _pids(pidfile: str) -> list[int]:
    with open(pidfile) as f:
        return [int(x) for x in f.read().split()]


def _gone(pids: list[int], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        alive = [
            p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE
        ]
        if not alive:
            return True
        time.sleep(0.05)
    return False


def _run_in_thread_and_stop(launcher: Launcher, after_s: float) -> int:
    import threading

    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(launcher.run()))
    t.start()
    time.sleep(after_s)
    launcher.stop()
    t.join(20)
    return result[0]


def test_crashing_child_is_named_with_its_last_error(tmp_path) -> None:
    pidfile = str(tmp_path / "pids")
    out = io.StringIO()
    launcher = Launcher(
        [
            _spec("camera", "crash", pidfile),
            _spec("backend", "run", pidfile),
            _spec("console", "grandchild", pidfile),
        ],
        out=out,
        grace_s=2.0,
    )
    t0 = time.monotonic()
    code = launcher.run()
    assert code == 1
    assert launcher.failure is not None
    assert "child 'camera' exited with code 3" in launcher.failure
    assert "camera cable unplugged" in launcher.failure
    assert time.monotonic() - t0 < 15
    assert _gone(_pids(pidfile)), "a child or grandchild outlived the launcher"
    assert "all children stopped" in out.getvalue()


REPORT = textwrap.dedent(
    """
    import os, sys, threading
    seen = []
    t = threading.Thread(target=lambda: seen.append((sorted(os.sched_getaffinity(0)), os.getpriority(os.PRIO_PROCESS, 0))))
    t.start(); t.join()
    print(f"ready: {sorted(os.sched_getaffinity(0))} {os.getpriority(os.PRIO_PROCESS, 0)} thread {seen[0]}", flush=True)
    """
)


def test_children_start_with_the_niceness_and_the_cpus_asked_for_in_every_thread() -> None:
    cpu = max(os.sched_getaffinity(0))
    out = io.StringIO()
    launcher = Launcher(
        [ChildSpec("pinned", [sys.executable, "-c", REPORT], cpus=(cpu,))], out=out, grace_s=1.0, nice=5
    )
    launcher.run()  # the child exits after its ready line, which ends the run
    text = out.getvalue()
    assert f"ready: [{cpu}] 5 thread ([{cpu}], 5)" in text, text
    with pytest.raises(ValueError, match="nice"):
        Launcher([ChildSpec("x", ["true"])], nice=-30)


def test_the_real_time_processes_get_a_cpu_each_where_there_are_enough() -> None:
    assert real_time_cpus(("robot", "backend"), 2) == {"robot": (1,), "backend": (0,)}
    assert real_time_cpus(("robot", "backend"), 8) == {"robot": (7,), "backend": (6,)}
    assert real_time_cpus(("robot", "backend"), 1) == {}
    children = {c.name: c for c in _sim_children("tcp/127.0.0.1:7447")}
    if (os.cpu_count() or 1) >= 2:
        assert children["twin-robot"].cpus and children["backend"].cpus
        assert children["twin-robot"].cpus != children["backend"].cpus
    assert children["console"].cpus == () and children["twin-cameras"].cpus == ()
    assert children["console"].nice == -5 and children["backend"].nice is None  # the launcher's -10


def test_clean_stop_reaches_every_child_including_stubborn_ones(tmp_path) -> None:
    pidfile = str(tmp_path / "pids")
    out = io.StringIO()
    launcher = Launcher(
        [_spec("a", "run", pidfile), _spec("b", "stubborn", pidfile), _spec("c", "grandchild", pidfile)],
        out=out,
        grace_s=GRACE_S,
    )
    t0 = time.monotonic()
    assert _run_in_thread_and_stop(launcher, 2.0) == 0
    assert time.monotonic() - t0 < 2.0 + 3 * GRACE_S + 3.0
    log = out.getvalue()
    assert "ready a" in log and "ready b" in log and "all children ready" in log
    assert "[a] a stopping" in log
    assert "b still running, sending SIGTERM" in log
    assert _gone(_pids(pidfile))


def test_ctrl_c_on_a_real_launcher_process_stops_everything(tmp_path) -> None:
    pidfile = str(tmp_path / "pids")
    script = textwrap.dedent(
        f"""
        import sys
        from omnitilt.launcher import ChildSpec, Launcher, real_time_cpus
        child = {CHILD!r}
        specs = [ChildSpec(n, [sys.executable, "-c", child, n, m, {pidfile!r}]) for n, m in
                 (("twin", "run"), ("backend", "grandchild"))]
        sys.exit(Launcher(specs, grace_s=1.0).run())
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        if "all children ready" in line:
            break
    proc.send_signal(signal.SIGINT)
    assert proc.wait(15) == 0
    assert _gone(_pids(pidfile))


def test_killed_launcher_leaves_no_orphans(tmp_path) -> None:
    pidfile = str(tmp_path / "pids")
    script = textwrap.dedent(
        f"""
        import sys
        from omnitilt.launcher import ChildSpec, Launcher, real_time_cpus
        child = {CHILD!r}
        sys.exit(Launcher([ChildSpec("twin", [sys.executable, "-c", child, "twin", "run", {pidfile!r}])]).run())
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        if "all children ready" in line:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5)
    assert _gone(_pids(pidfile))


def test_child_that_never_gets_ready_is_reported(tmp_path) -> None:
    launcher = Launcher(
        [ChildSpec("slow", [sys.executable, "-c", "import time; time.sleep(30)"])],
        ready_timeout_s=1.0,
        grace_s=1.0,
        out=io.StringIO(),
    )
    assert launcher.run() == 1
    assert launcher.failure == "not ready after 1 s: slow"


def test_bad_child_sets_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one child"):
        Launcher([])
    with pytest.raises(ValueError, match="unique"):
        Launcher([ChildSpec("a", ["true"]), ChildSpec("a", ["true"])])


# -- the run's secrets (omnitilt sim) --------------------------------------------------------------


def _sim_children(hub: str) -> list[ChildSpec]:
    import argparse

    from omnitilt.launcher import sim_children

    args = argparse.Namespace(
        bus=hub,
        restart_backoff=0.5,
        restart_max=5,
        scenario="flat",
        set=[],
        runs_dir="runs",
        rt_priority=0,
        control_hz=1000.0,
        config=None,
        no_console=False,
        host="127.0.0.1",
        port=8080,
        allowed_origin=["https://proxy.example"],
        pin_realtime=True,
        nice=-10,
        calibration=None,
    )
    return sim_children(args)


def test_each_child_gets_its_own_credential_and_the_console_its_tokens_off_the_command_line(bus_endpoint):
    import stat

    from app.roles import Tokens
    from bus.credentials import CREDENTIALS_ENV, load
    from omnitilt.launcher import IDENTITIES, RunSecrets

    tokens = Tokens("operator-token-abc", "supervisor-token-xyz")
    children = _sim_children(bus_endpoint)
    secrets = RunSecrets(bus_endpoint, tokens, secure=True)
    try:
        secrets.hand_out(children)
        for child in children:
            assert load(child.env[CREDENTIALS_ENV]).identity == IDENTITIES[child.name]
            assert tokens.operator not in " ".join(child.argv) and tokens.supervisor not in " ".join(
                child.argv
            )
        console = next(c for c in children if c.name == "console")
        assert console.env["OMNITILT_SUPERVISOR_TOKEN"] == tokens.supervisor
        assert "https://proxy.example" in console.argv
        tokens_file = secrets.directory / "console-tokens"
        assert stat.S_IMODE(tokens_file.stat().st_mode) == 0o600
        quiet = io.StringIO()  # not a terminal: a log
        secrets.announce(quiet)
        assert tokens.operator not in quiet.getvalue() and str(tokens_file) in quiet.getvalue()

        class Terminal(io.StringIO):
            def isatty(self) -> bool:
                return True

        shown = Terminal()
        secrets.announce(shown)
        assert shown.getvalue().count(tokens.supervisor) == 1
    finally:
        secrets.close()
    assert not secrets.directory.exists()


def test_a_hub_endpoint_taken_by_another_process_is_refused(bus_endpoint):
    import socket

    from app.roles import Tokens
    from bus.credentials import run_dir
    from omnitilt.launcher import HubBusyError, RunSecrets

    host, port = bus_endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as squatter:
        squatter.bind((host, int(port)))
        squatter.listen()
        with pytest.raises(HubBusyError, match="already in use"):
            RunSecrets(bus_endpoint, Tokens("operator-token-abc", "supervisor-token-xyz"), secure=True)
    assert not run_dir(bus_endpoint).exists()
