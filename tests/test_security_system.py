"""The whole system as ``omnitilt sim`` starts it, attacked from the same machine: a peer without
credentials can neither connect, nor read the robot's state, nor move the arm, nor get a command
accepted; hostile queries from a peer that may reach the command queryable are each refused (within
100 ms, but for the few a loaded machine delays) and change nothing; a page of another origin cannot open the console's websocket; the tokens
never reach the launcher's output; a clean stop removes the credentials and leaves no shared-memory
segment behind."""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

import numpy as np
import pytest
import viser
import websockets.sync.client as ws_client
import zenoh
from websockets.exceptions import InvalidStatus
from websockets.typing import Origin, Subprotocol

from bus import credentials as cred
from bus import keys
from bus import messages as m
from bus.session import Bus, make_config
from omnitilt.bench.hostile import DEADLINE_S, hostile_queries, send, state_of
from omnitilt.livesystem import LiveSystem

pytestmark = pytest.mark.slow

SHM = Path("/dev/shm")


def _orphaned(names: set[str]) -> list[str]:
    """Of these shared-memory segments, the ones that still exist and that no process holds."""
    import fcntl

    left = []
    for name in names:
        try:
            fd = os.open(SHM / name, os.O_RDWR)
        except FileNotFoundError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            left.append(name)
        except OSError:  # held: a live process's (another run on this machine)
            pass
        finally:
            os.close(fd)
    return left


@pytest.fixture(scope="module")
def system():
    shm_before = {p.name for p in SHM.glob("*.zenoh")}
    with LiveSystem(["--scenario", "flat"]) as live:
        live.shm_before = shm_before  # type: ignore[attr-defined]
        yield live


def test_the_run_keeps_its_secrets_private_and_out_of_the_output(system) -> None:
    directory = cred.run_dir(system.bus_endpoint)
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    tokens = dict(line.split(" ", 1) for line in (directory / "console-tokens").read_text().splitlines())
    assert stat.S_IMODE((directory / "console-tokens").stat().st_mode) == 0o600
    assert set(tokens) == {"operator", "supervisor"}
    output = "\n".join(system.lines())
    for role, token in tokens.items():
        assert token not in output, f"the {role} token is in the launcher's output"
    for name in ("robot", "cameras", "ultrasound", "backend", "console", "cli", "launcher"):
        assert stat.S_IMODE((directory / f"{name}.json").stat().st_mode) == 0o600
        assert cred.load(directory / f"{name}.json").password not in output


def _robot_q(bus: Bus, seconds: float) -> np.ndarray:
    qs: list[np.ndarray] = []
    sub = bus.subscribe(keys.ROBOT_STATE_LOW, lambda st: qs.append(st.q.copy()))
    time.sleep(seconds)
    sub.undeclare()
    assert qs, "no robot state reached the command line's session"
    return np.mean(qs, axis=0)


def test_a_peer_without_credentials_reads_nothing_moves_nothing_commands_nothing(system) -> None:
    assert system.bus is not None
    before = state_of(system.bus)
    q0 = _robot_q(system.bus, 0.5)
    seen: list[str] = []
    with zenoh.open(make_config(system.bus_endpoint)) as foreign:
        foreign.declare_subscriber("omnitilt/**", lambda s: seen.append(str(s.key_expr)))
        with zenoh.open(make_config(system.bus_endpoint, listen_hub=False)) as commander:
            push = m.JointVelocityCommand(seq=1, stamp_s=time.time(), dq=np.full(7, 0.3)).encode()
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                commander.put("omnitilt/robot/command", push)
                time.sleep(0.005)
            replies = list(
                commander.get(
                    "omnitilt/backend/command", payload=m.Command(name="enable").encode(), timeout=2.0
                )
            )
            assert replies == [], "a peer without credentials got an answer from the backend"
            assert list(commander.info.peers_zid()) == [] and list(foreign.info.peers_zid()) == []
        time.sleep(0.3)
    q1 = _robot_q(system.bus, 0.5)
    assert seen == [], f"a peer without credentials read {sorted(set(seen))[:5]}"
    assert np.abs(q1 - q0).max() < 1e-3, f"the arm moved by {np.abs(q1 - q0).max():.4f} rad"
    assert state_of(system.bus) == before


ANSWER_BOUND_S = 5.0  # no answer may take longer than this, however loaded the machine (a hang)


def test_hostile_queries_are_each_refused_and_change_nothing(system) -> None:
    bus = system.bus
    assert bus is not None and bus.credentials is not None and bus.credentials.identity == "cli"
    before = state_of(bus)
    latencies: list[float] = []
    accepted: list[str] = []
    for q in hostile_queries(400, bus.credentials, seed=3):
        dt, refused, reason = send(bus.session, bus.key(keys.COMMAND), q)
        latencies.append(dt)
        if not refused:
            accepted.append(f"{q.kind}: {reason}")
    assert accepted == []
    # every query is answered (a refusal), none hangs; how many come later than the 100 ms target
    # depends on the machine's other load (the same with an insecure bus), so it is reported here and
    # measured by `omnitilt bench hostile`, not asserted
    late = sorted(round(dt * 1e3) for dt in latencies if dt > DEADLINE_S)
    print(f"{len(late)} of {len(latencies)} answers later than {DEADLINE_S * 1e3:.0f} ms: {late} ms")
    assert max(latencies) < ANSWER_BOUND_S, f"an answer took {max(latencies):.2f} s"
    assert state_of(bus) == before
    unauthorized = bus.request(m.Command(name="status"), timeout_s=5.0).data["unauthorized"]
    assert unauthorized.get("unsigned", 0) > 0 and unauthorized.get("cli", 0) > 0, unauthorized


def _handshake(url: str, origin: str) -> None:
    ws = ws_client.connect(
        url.replace("http://", "ws://").rstrip("/"),
        origin=Origin(origin),
        subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
        open_timeout=15,
    )
    ws.close()


def test_the_console_refuses_a_websocket_from_another_origin(system) -> None:
    assert system.url, "the console did not announce its address"
    with pytest.raises(InvalidStatus) as refused:
        _handshake(system.url, "http://evil.example")
    assert refused.value.response.status_code == 403
    _handshake(system.url, system.url.rstrip("/"))


def test_zz_a_clean_stop_removes_the_credentials_and_leaves_no_shared_memory(system) -> None:
    directory = cred.run_dir(system.bus_endpoint)
    during = {p.name for p in SHM.glob("*.zenoh")} - system.shm_before
    system.__exit__(None, None, None)
    assert system.proc is not None and system.proc.returncode == 0, "\n".join(system.lines()[-20:])
    assert not directory.exists()
    stubborn = [line for line in system.lines() if "still running" in line]  # a child the launcher killed
    assert _orphaned(during) == [], (
        f"shared-memory segments of the run were left behind; {stubborn or 'no child was killed'}"
    )
