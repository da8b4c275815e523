"""The console's own defences, each on a real viser server where one is involved: the websocket's
Origin check, the lockout after wrong tokens (every attempt audited), the refusal of events for
widgets a client does not have, the message-buffer event that other threads can set, the token file."""

from __future__ import annotations

import asyncio
import json
import stat
import threading
import time
from pathlib import Path

import pytest
import viser
import websockets.sync.client as ws_client
from websockets.exceptions import InvalidStatus
from websockets.typing import Origin, Subprotocol

from app.audit import AuditLog
from app.commands import CommandGateway
from app.errors import ConsoleConfigError
from app.roles import LOCKOUT_S, MAX_FAILURES, AccessControl, SignInLimiter, Tokens
from app.webserver import (
    ForgedEventGuard,
    LoopSafeEvent,
    check_origin,
    install_loop_safe_events,
    own_origins,
    websocket_origins,
)
from omnitilt.bench.console import WireClient
from tests.conftest import free_port, poll_until

OP, SUP = "operator-token-1234", "supervisor-token-5678"


def _connect(port: int, origin: str | None) -> None:
    ws = ws_client.connect(
        f"ws://127.0.0.1:{port}",
        origin=Origin(origin) if origin else None,
        subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
        open_timeout=10,
    )
    ws.close()


@pytest.fixture
def server():
    install_loop_safe_events()
    origins: list[str | None] = []
    with websocket_origins(origins):
        srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    origins += [*own_origins("127.0.0.1", srv.get_port()), "https://proxy.example", None]
    yield srv
    srv.stop()


def test_a_cross_origin_websocket_is_refused_and_the_own_origin_accepted(server) -> None:
    port = server.get_port()
    for evil in ("http://evil.example", f"http://127.0.0.1:{port + 1}", "null"):
        with pytest.raises(InvalidStatus) as refused:
            _connect(port, evil)
        assert refused.value.response.status_code == 403, evil
    for good in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", "https://proxy.example", None):
        _connect(port, good)


def test_origins_are_checked_when_configured() -> None:
    assert check_origin("https://Console.example:8443") == "https://console.example:8443"
    for bad in ("console.example", "https://console.example/path", "ftp://x", "https://"):
        with pytest.raises(ConsoleConfigError, match="is not an origin"):
            check_origin(bad)
    assert own_origins("127.0.0.1", 8080) == [
        "http://127.0.0.1:8080",
        "http://[::1]:8080",
        "http://localhost:8080",
    ]
    assert own_origins("10.1.2.3", 80) == ["http://10.1.2.3:80"]


def test_twenty_wrong_tokens_lock_the_client_out_for_the_stated_time_and_every_one_is_audited(
    tmp_path,
) -> None:
    now = [1000.0]
    access = AccessControl(Tokens(OP, SUP), SignInLimiter(clock=lambda: now[0]))
    audit = AuditLog(tmp_path / "audit.jsonl")
    gateway = CommandGateway(access, audit, lambda *a, **k: None)
    access.connect(7)
    access.connect(8)
    reasons = [gateway.sign_in(7, f"wrong-token-{i}").reason for i in range(20)]
    assert gateway.sign_in(7, OP).accepted is False, "a locked-out client got in with the right token"
    lines = [json.loads(ln) for ln in (tmp_path / "audit.jsonl").read_text().splitlines()]
    assert len(lines) == 21 and all(
        e["command"] == "console.sign_in" and not e["reply"]["accepted"] for e in lines
    )
    assert all(OP not in json.dumps(e) and "wrong-token" not in json.dumps(e) for e in lines), (
        "a token was logged"
    )
    assert f"locked out for {LOCKOUT_S:.0f} s" in reasons[MAX_FAILURES - 1]
    assert all("sign-in is locked for this browser" in r for r in reasons[MAX_FAILURES:])
    assert gateway.sign_in(8, OP).accepted, "another client is not locked out by this one"
    now[0] += LOCKOUT_S - 1.0
    assert not gateway.sign_in(7, OP).accepted
    now[0] += 1.0
    assert gateway.sign_in(7, SUP).accepted, "the lockout outlasted its stated time"


def test_wrong_tokens_from_many_clients_close_sign_in_for_all_until_the_time_is_over() -> None:
    now = [0.0]
    limiter = SignInLimiter(clock=lambda: now[0], all_max_failures=12)
    access = AccessControl(Tokens(OP, SUP), limiter)
    for cid in range(6):  # a reconnecting client: a new id each time
        access.connect(cid)
        for _ in range(2):
            assert not access.sign_in(cid, "guess-guess").allowed
    access.connect(99)
    decision = access.sign_in(99, OP)
    assert not decision.allowed and "every browser" in decision.reason
    now[0] += LOCKOUT_S
    assert access.sign_in(99, OP).allowed


def test_an_event_for_a_widget_of_another_client_is_refused_and_reported(server) -> None:
    from viser import _messages as vm

    clients: dict[int, viser.ClientHandle] = {}
    buttons: dict[int, str] = {}
    clicked: list[int] = []
    forged: list[tuple[int, str, str]] = []

    removed: dict[int, str] = {}

    def gui_of(cid: int):
        return clients[cid].gui if cid in clients else None

    guard = ForgedEventGuard(server, gui_of, lambda cid, kind, uuid, notice: forged.append((cid, kind, uuid)))

    @server.on_client_connect
    def _(client: viser.ClientHandle) -> None:
        guard.track(client.gui)
        gone = client.gui.add_button("Take control")  # removed by a rebuild before the browser's click
        removed[client.client_id] = gone._impl.uuid
        gone.remove()
        button = client.gui.add_button("Enable")
        button.on_click(lambda event: clicked.append(event.client_id))
        buttons[client.client_id] = button._impl.uuid
        clients[client.client_id] = client

    url = f"http://127.0.0.1:{server.get_port()}/"
    operator, observer = WireClient(url), WireClient(url)
    try:
        assert poll_until(lambda: len(buttons) == 2, 20.0)
        (a, b) = sorted(buttons)
        observer_id = b  # connected second
        observer.send(vm.GuiUpdateMessage(uuid=buttons[a], updates={"value": True}))
        observer.send(vm.GuiButtonHoldMessage(uuid=buttons[a], frequency=10.0))
        operator.send(vm.GuiUpdateMessage(uuid=removed[a], updates={"value": True}))  # stale, not forged
        operator.send(vm.GuiUpdateMessage(uuid=buttons[a], updates={"value": True}))
        assert poll_until(lambda: len(forged) == 2 and clicked == [a], 20.0)
        time.sleep(0.2)
        assert forged == [
            (observer_id, "widget update", buttons[a]),
            (observer_id, "button hold", buttons[a]),
        ]
    finally:
        operator.close()
        observer.close()


def test_the_buffer_event_set_from_another_thread_wakes_the_loop_without_touching_its_waiters() -> None:
    loop = asyncio.new_event_loop()
    event = LoopSafeEvent(loop)
    woke = threading.Event()

    async def waiters() -> None:
        for _ in range(200):  # waiters come and go while another thread keeps setting the event
            await event.wait()
            event.clear()
        woke.set()

    thread = threading.Thread(target=loop.run_until_complete, args=(waiters(),))
    thread.start()
    try:
        while not woke.is_set():
            event.set()
            time.sleep(0.0005)
    finally:
        thread.join(10)
        loop.close()
    assert woke.is_set()


def test_generated_tokens_go_to_a_private_file_only(tmp_path: Path) -> None:
    from app.console import write_tokens

    path = tmp_path / "runs" / "console-tokens"
    write_tokens(path, Tokens(OP, SUP), ["operator", "supervisor"])
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text() == f"operator {OP}\nsupervisor {SUP}\n"
