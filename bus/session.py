"""The zenoh session factory and a thin typed wrapper around it.

Default topology: every process is a zenoh *peer*; multicast scouting is off; every endpoint is on
loopback. Each process tries to listen on the well-known hub endpoint (the first one to start gets
it) plus an ephemeral loopback port, and connects to the hub. Zenoh peers do not forward traffic
between two other peers, so gossip over those established links (multihop off) tells the peers each
other's loopback locators and they connect directly: a full mesh with shared memory between local
peers, no multicast, and nothing listening beyond loopback. Reaching another host is an explicit
configuration (``allow_remote=True`` and a router/TLS endpoint).

Credentials (:mod:`bus.credentials`): a session opened with a credential authenticates every link
with zenoh's user/password, enforces the run's access control, listens on its own socket in the
run's private directory and carries the zenoh id the run gave its identity; a :class:`Bus` on it signs
the commands it sends (console, command line) or serves only signed ones (backend). A session opened
without one is in insecure mode: loopback only, no authentication, said so in the log.
"""

from __future__ import annotations

import fcntl
import ipaddress
import json
import logging
import os
import threading
from collections import Counter
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from bus import credentials as cred
from bus import keys
from bus.credentials import Credentials
from bus.messages import Command, CommandReply, Message, MessageError, decode

log = logging.getLogger("omnitilt.bus")

DEFAULT_HUB = "tcp/127.0.0.1:7447"
HUB_ENV = "OMNITILT_BUS"

M = TypeVar("M", bound=Message)


class BusConfigError(ValueError):
    """An endpoint or option that the bus refuses (names the value and what is allowed)."""


def hub_endpoint(hub: str | None = None) -> str:
    """The hub endpoint: the argument, else ``$OMNITILT_BUS``, else ``tcp/127.0.0.1:7447``."""
    return hub or os.environ.get(HUB_ENV) or DEFAULT_HUB


def check_endpoint(endpoint: str, *, allow_remote: bool = False) -> str:
    """Validate a zenoh endpoint; refuse non-loopback hosts unless ``allow_remote``.

    Accepted: ``tcp/<host>:<port>``, ``udp/...``, ``tls/...``, ``quic/...`` and ``unixsock-stream/<path>``.
    """
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        raise BusConfigError(f"endpoint {endpoint!r} is not '<protocol>/<address>', e.g. {DEFAULT_HUB!r}")
    if proto == "unixsock-stream":
        return endpoint
    if proto not in ("tcp", "udp", "tls", "quic"):
        raise BusConfigError(
            f"endpoint {endpoint!r}: protocol {proto!r} is not tcp, udp, tls, quic or unixsock-stream"
        )
    host, colon, port = rest.split("#", 1)[0].rpartition(":")
    if not colon or not port.isdigit() or not (0 <= int(port) <= 65535):
        raise BusConfigError(f"endpoint {endpoint!r} lacks a port 0-65535 after the host")
    host = host.strip("[]")
    if not allow_remote:
        loopback = host == "localhost"
        if not loopback:
            try:
                loopback = ipaddress.ip_address(host).is_loopback
            except ValueError:
                loopback = False
        if not loopback:
            raise BusConfigError(
                f"endpoint {endpoint!r} is not on loopback (127.0.0.0/8 or ::1); "
                "pass allow_remote=True (--allow-remote) to reach other hosts, through a router with TLS"
            )
    return endpoint


def make_config(
    hub: str | None = None,
    *,
    listen_hub: bool = True,
    allow_remote: bool = False,
    mode: str = "peer",
    lease_ms: int = 2000,
    overrides: dict[str, Any] | None = None,
    credentials: Credentials | None = None,
) -> zenoh.Config:
    """Build the zenoh configuration described in the module docstring.

    hub: the rendezvous endpoint (see :func:`hub_endpoint`). listen_hub: also try to listen on it
    (a process that only queries, like ``omnitilt status``, passes False). lease_ms: how fast a hung
    peer is declared gone. overrides: extra ``{json5 path: value}`` insertions, applied last.
    credentials: authenticate and enforce the run's access control (None: insecure, loopback only).
    """
    if mode not in ("peer", "client"):
        raise BusConfigError(f"mode {mode!r} is not 'peer' or 'client'")
    if allow_remote and credentials is None:
        raise BusConfigError(
            "allow_remote=True needs credentials: an insecure bus stays on loopback (run under omnitilt sim "
            f"or set ${cred.CREDENTIALS_ENV})"
        )
    hub = check_endpoint(hub_endpoint(hub), allow_remote=allow_remote)
    listen = [hub] if listen_hub else []
    if credentials is not None:
        listen = [*listen, credentials.listen] if credentials.listen else []
    elif mode == "peer":
        listen.append("unixsock-stream/" + _own_socket() if hub.startswith("unixsock") else "tcp/127.0.0.1:0")
    cfg = zenoh.Config()
    values: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": mode == "peer",
        "scouting/gossip/multihop": False,
        "listen/endpoints": listen if mode == "peer" else [],
        "listen/exit_on_failure": False,
        "connect/endpoints": [hub],
        "transport/link/tx/lease": lease_ms,
    }
    if credentials is not None:
        values.update(credentials.zenoh_settings(keys.PREFIX))
    values.update(overrides or {})
    for path, value in values.items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


def _own_socket() -> str:
    return f"/tmp/omnitilt-{os.getpid()}-{threading.get_ident()}.sock"


# the credential each open session was opened with, by its zenoh id (a Bus on it signs with it)
_SESSION_CREDENTIALS: dict[str, Credentials] = {}


def resolve_credentials(hub: str | None, *, listen_hub: bool = True) -> Credentials | None:
    """The credential a process opens its session with: the file ``$OMNITILT_CREDENTIALS`` names (the
    launcher sets it for each child), else for a process that only queries (``listen_hub=False``,
    like ``omnitilt status``) the command line's credential that ``omnitilt sim`` left for this hub,
    else None (insecure mode)."""
    named = os.environ.get(cred.CREDENTIALS_ENV)
    if named:
        return cred.load(named)
    operator = None if listen_hub else cred.operator_credentials(hub_endpoint(hub))
    return cred.load(operator) if operator is not None else None


def open_session(
    hub: str | None = None, *, credentials: Credentials | None = None, **options: Any
) -> zenoh.Session:
    """Open a zenoh session with :func:`make_config`. Use it as a context manager (``with``):
    a session that is not closed can hang the interpreter at exit.

    credentials: the session's credential; when None, :func:`resolve_credentials` finds it or the
    session is insecure (loopback only, said so in the log)."""
    if credentials is None:
        credentials = resolve_credentials(hub, listen_hub=options.get("listen_hub", True))
    if credentials is None:
        where = hub_endpoint(hub)
        secured = cred.operator_credentials(where) is not None
        log.warning(
            "bus: INSECURE mode on %s: no credentials ($%s unset), no authentication, loopback only%s",
            where,
            cred.CREDENTIALS_ENV,
            "; omnitilt sim runs a secured bus there, which this process cannot join" if secured else "",
        )
    session = zenoh.open(make_config(hub, credentials=credentials, **options))
    if credentials is not None:
        _SESSION_CREDENTIALS[str(session.info.zid())] = credentials
    return session


def remove_orphaned_shm_segments(directory: str = "/dev/shm") -> list[str]:
    """Remove zenoh's shared-memory segments (``<number>.zenoh``) that no process holds any more.

    A live zenoh process keeps a shared lock on each segment it maps; a segment on which an exclusive
    lock can be taken belongs to nobody (its process exited without closing its session). Returns the
    names removed."""
    removed = []
    for name in sorted(os.listdir(directory)):
        stem, _, ext = name.partition(".")
        if ext != "zenoh" or not stem.isdigit():
            continue
        path = os.path.join(directory, name)
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:  # gone already, or not ours
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held by a live process
            continue
        else:
            os.unlink(path)
            removed.append(name)
        finally:
            os.close(fd)
    return removed


class Bus:
    """Typed publish / subscribe / query on one zenoh session, under one key prefix.

    Malformed payloads are counted per key in :attr:`dropped` and logged with their reason; the
    receiver's callback never sees them and nothing raises into zenoh's threads. On a session opened
    with a credential, :attr:`credentials` is that credential: commands sent are signed with it, and
    a command queryable served with one that verifies commands answers only signed ones.
    """

    def __init__(self, session: zenoh.Session, prefix: str = keys.PREFIX) -> None:
        self.session = session
        self.prefix = prefix
        self.credentials = _SESSION_CREDENTIALS.get(str(session.info.zid()))
        self.dropped: Counter[str] = Counter()
        self.unauthorized: Counter[str] = Counter()  # commands refused for their signature or role, by signer
        self.last_error: dict[str, str] = {}
        self._publishers: dict[str, Any] = {}
        self._handles: list[Any] = []
        self._lock = threading.Lock()

    def key(self, key: keys.Key, **parts: str) -> str:
        return key.full(self.prefix, **parts)

    def publish(self, key: keys.Key, msg: Message, **parts: str) -> None:
        """Encode and put ``msg`` on ``key`` (the message type must match the key table)."""
        if key.kind != "pub" or not isinstance(msg, key.message):
            raise TypeError(
                f"{type(msg).__name__} cannot be published on {key.expr} ({key.message.__name__})"
            )
        expr = self.key(key, **parts)
        pub = self._publishers.get(expr)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(expr)
                if pub is None:
                    pub = self.session.declare_publisher(expr)
                    self._publishers[expr] = pub
        pub.put(msg.encode())

    def _drop(self, expr: str, err: Exception) -> None:
        self.dropped[expr] += 1
        self.last_error[expr] = str(err)
        if self.dropped[expr] in (1, 10, 100) or self.dropped[expr] % 1000 == 0:
            log.warning("dropped %d malformed message(s) on %s: %s", self.dropped[expr], expr, err)

    def subscribe(self, key: keys.Key, callback: Callable[[Any], None], **parts: str) -> Any:
        """Call ``callback(message)`` for every valid message on ``key`` (wildcards allowed in parts).

        The callback runs on a zenoh thread: keep it short (store the newest message, set an event).
        """
        expr = self.key(key, **parts)
        cls = key.message

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except MessageError as err:
                self._drop(str(sample.key_expr), err)
                return
            try:
                callback(msg)
            except Exception:
                log.exception("subscriber callback on %s failed", sample.key_expr)

        sub = self.session.declare_subscriber(expr, on_sample)
        self._handles.append(sub)
        return sub

    def serve(self, key: keys.Key, handler: Callable[[Command], CommandReply]) -> Any:
        """Serve a command queryable: every query gets exactly one CommandReply.

        A malformed payload is refused (counted in :attr:`dropped`, one log line, no traceback); a
        handler that raises or returns something that does not encode is refused with "internal error"
        and logged with its traceback; nothing raises into zenoh's thread. With a credential that
        verifies commands, a command without a valid signature, or with a role its signer may not
        claim, is refused before the handler sees it (counted in :attr:`unauthorized`).
        """
        expr = self.key(key)
        verify_keys = self.credentials.verify_keys if self.credentials is not None else {}
        reason_chars = 1024  # of an exception's text kept in a refusal (CommandReply.reason holds 2048)

        def refusal(name: str, why: str) -> bytes:
            text = why.encode("ascii", "backslashreplace").decode()  # always valid reply text
            return CommandReply(name=name, accepted=False, reason=text[:reason_chars]).encode()

        # sent when not even a refusal can be built: encoded now, while nothing can be wrong yet
        last_resort = refusal("?", "internal error: no reply could be built")

        def answer(payload: zenoh.ZBytes | None, attachment: zenoh.ZBytes | None) -> bytes:
            try:
                if payload is None:
                    raise MessageError("command", "", "query carries no payload")
                raw = payload.to_bytes()
                cmd = decode(raw, Command)
            except MessageError as err:
                self._drop(expr, err)
                return refusal("?", f"malformed command: {err}")
            if verify_keys:
                why = self._unauthorized(cmd, raw, attachment, verify_keys)
                if why:
                    return refusal(cmd.name, why)
            try:
                reply = handler(cmd)
                if not isinstance(reply, CommandReply):
                    raise TypeError(f"the handler returned {type(reply).__name__}, not a CommandReply")
                return reply.encode()
            except Exception as exc:  # a handler bug, or a reply that does not validate: a refusal
                log.exception("command %s: the handler failed or its reply does not encode", cmd.name)
                return refusal(cmd.name, f"internal error: {type(exc).__name__}: {exc}")

        def reply_to(payload: zenoh.ZBytes | None, attachment: zenoh.ZBytes | None) -> bytes:
            try:
                return answer(payload, attachment)
            except Exception:  # building even the refusal failed: a bug here, never silence
                log.exception("no reply could be built for a query on %s", expr)
                return last_resort

        def on_query(query: zenoh.Query) -> None:
            payload_out = reply_to(query.payload, query.attachment)
            try:
                query.reply(query.key_expr, payload_out)
            except Exception as exc:  # the querier or the session is gone: nobody left to tell
                log.warning("could not send the reply on %s: %s", expr, str(exc))
            # zenoh ends a query when the last reference to it goes; a traceback that a log handler
            # keeps holds this frame, which must not keep the querier waiting until its timeout
            del query

        q = self.session.declare_queryable(expr, on_query)
        self._handles.append(q)
        return q

    def _unauthorized(
        self, cmd: Command, raw: bytes, attachment: zenoh.ZBytes | None, verify_keys: dict[str, str]
    ) -> str:
        """Why a command may not be served ("" when it may): its signature, or a role its signer
        may not claim."""
        signer = cred.signer_of(None if attachment is None else attachment.to_bytes(), raw, verify_keys)
        if signer is None:
            why = "unauthorized: the command carries no valid signature of the console or the command line"
        elif cmd.role not in cred.ROLES[signer]:
            claims = ", ".join(cred.ROLES[signer])
            why = f"unauthorized: role {cmd.role!r} is not accepted from the {signer} (it may claim {claims})"
        else:
            return ""
        who = signer or "unsigned"
        self.unauthorized[who] += 1
        n = self.unauthorized[who]
        if n in (1, 10, 100) or n % 1000 == 0:
            log.warning("refused %d command(s) from %s on %s: %s", n, who, self.key(keys.COMMAND), why)
        return why

    def request(self, cmd: Command, *, timeout_s: float = 2.0) -> CommandReply:
        """Send a command to the backend and wait for its reply (signed with this Bus's credential
        when it carries a signing key).

        Raises TimeoutError naming the key when no backend answers within ``timeout_s``.
        """
        expr = self.key(keys.COMMAND)
        payload = cmd.encode()
        signer = self.credentials if self.credentials is not None and self.credentials.signing_key else None
        attachment = signer.sign(payload) if signer is not None else None
        replies = self.session.get(expr, payload=payload, attachment=attachment, timeout=timeout_s)
        for r in replies:
            if r.ok is not None:
                return decode(r.ok.payload.to_bytes(), CommandReply)
            err = r.err.payload.to_string() if r.err is not None else "unknown error"
            if err == "Timeout":  # zenoh's own reply when the backend's queryable did not answer in time
                raise TimeoutError(f"the backend on {expr} did not answer within {timeout_s:.1f} s")
            raise RuntimeError(f"{expr}: {err}")
        raise TimeoutError(
            f"no backend answered on {expr} within {timeout_s:.1f} s (is `omnitilt backend` running?)"
        )

    def declare_alive(self, name: str) -> Any:
        """Declare this process's liveliness token ``<prefix>/alive/<name>``."""
        tok = self.session.liveliness().declare_token(self.key(keys.ALIVE, name=name))
        self._handles.append(tok)
        return tok

    def watch_alive(self, callback: Callable[[str, bool], None]) -> Any:
        """Call ``callback(name, alive)`` for every liveliness token appearing or vanishing
        (existing ones are reported at once)."""
        base = self.key(keys.ALIVE, name="")

        def on_sample(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr)[len(base) :]
            callback(name, sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(base + "*", on_sample, history=True)
        self._handles.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare everything this wrapper declared (the session itself is the caller's to close)."""
        for h in reversed(self._handles + list(self._publishers.values())):
            try:
                h.undeclare()
            except Exception:  # already gone with the session
                pass
        self._handles.clear()
        self._publishers.clear()
