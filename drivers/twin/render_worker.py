"""A child process that renders the twin's camera and B-mode frames from snapshots.

Rendering is a pure function of a :class:`~drivers.twin.twin.Snapshot` and of what the twin builds
from its scenario and calibration (the cameras with their noise banks and mounting errors, the
B-mode simulator and its atlas), so a second process can do it while the caller keeps stepping the
physics:

    worker = RenderWorker(twin.scenario, twin.calibration)
    request = worker.submit("camera", twin.snapshot())   # returns at once
    ...                                                   # step on
    frames = worker.result(request)                       # [left, right] RgbdFrame

The worker builds its own :class:`~drivers.twin.twin.Twin` from the same scenario and calibration and
renders the requests with ``Twin.camera_frames(at=snap)`` and ``Twin.bmode(at=snap)``, each kind in
the order it was submitted, so its frames are bit-identical to the ones the caller's twin would render
(the camera noise is drawn per (seed, camera, frame number); the B-mode simulator's generator is
sequential). Between the kinds it serves the most urgent first: each request carries the simulated
time by which the caller needs it (``due_s``: capture time plus the stream's latency), and of the
requests waiting at the head of each kind's queue the one due first renders next (ties: the one
submitted first). A camera pair due 15 ms after its capture so does not wait behind a B-mode frame
due later.

Transport: requests and small notices travel over a pipe; the frames' arrays (pickle protocol 5
out-of-band buffers) go through shared memory, a ring of ``SLOTS`` slots per kind that the worker
creates (sized by the first frame of the kind). The caller copies a frame out into freshly allocated,
writable numpy arrays when it reads the notice and hands the slot back with its next message. (A
pipe alone costs the caller about 1.3 ms of CPU per camera pair of 1.1 MB, as the two processes
take turns through the socket buffer; the copy out of shared memory about a fifth of that.)

The process is started with ``multiprocessing``'s "spawn" method (the caller may hold threads and
bus sessions that must not be forked), as a daemon. It ends on :meth:`RenderWorker.close`, when the
handle is garbage collected, when the caller's interpreter exits, and by itself when its pipe to the
caller breaks (the caller died). Every wait for it has a timeout; a failure in the worker comes back
as a :class:`RenderWorkerError` naming what it was doing.
"""

from __future__ import annotations

import collections
import math
import multiprocessing
import pickle
import time
import traceback
import weakref
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np

from bus.calibration import Calibration
from drivers.twin.errors import TwinError
from drivers.twin.scenario import Scenario
from drivers.twin.twin import Snapshot, Twin

KINDS = ("camera", "bmode")  # what a request renders: both cameras' frames, or one B-mode frame
SLOTS = 8  # shared-memory slots per kind: frames rendered and not yet taken in by the caller
ALIGN = 64  # byte alignment of each array inside a slot
CLOSE_WAIT_S = 5.0  # how long close() waits for the worker to exit before terminating it
POLL_SLICE_S = 0.2  # a blocking wait checks this often whether the worker is still alive


class RenderWorkerError(TwinError, RuntimeError):
    """The render worker failed, died, timed out or was used after closing; the message says which
    request (kind, simulated time) was affected and why."""


# --------------------------------------------------------------------------------------------------
# the child process


class _Ring:
    """``SLOTS`` equal slots of one shared-memory segment, and which of them are free."""

    def __init__(self, slot_bytes: int) -> None:
        self.slot_bytes = slot_bytes
        self.shm = SharedMemory(create=True, size=SLOTS * slot_bytes)
        self.free: collections.deque[int] = collections.deque(range(SLOTS))


def _layout(sizes: list[int]) -> tuple[list[int], int]:
    """Offsets (bytes, each a multiple of ``ALIGN``) of arrays of ``sizes`` bytes in one slot, and the
    slot size they need."""
    offsets, end = [], 0
    for n in sizes:
        offsets.append(end)
        end += -(-n // ALIGN) * ALIGN
    return offsets, max(end, ALIGN)


def _report(conn: Connection, doing: str, exc: BaseException) -> None:
    text = "".join(traceback.format_exception_only(type(exc), exc)).strip()
    detail = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    try:
        conn.send(("error", doing, text, detail))
    except OSError:
        pass  # the caller is gone: nobody to tell


class _Closed(Exception):
    """The caller asked the worker to close, or its end of the pipe is gone."""


class _Server:
    """The worker's state: its twin, the requests read but not yet rendered (per kind: (due time s,
    request id, snapshot), in submission order), the shared-memory rings."""

    def __init__(self, conn: Connection, twin: Twin) -> None:
        self.conn = conn
        self.renderers: dict[str, Callable[[Snapshot], Any]] = {
            "camera": lambda snap: twin.camera_frames(at=snap),
            "bmode": lambda snap: twin.bmode(at=snap),
        }
        self.queues: dict[str, collections.deque[tuple[float, int, Snapshot]]] = {
            kind: collections.deque() for kind in KINDS
        }
        self.rings: dict[str, _Ring] = {}  # the ring in use per kind
        self.by_name: dict[str, _Ring] = {}  # every ring made (a bigger frame makes a new one)

    def read(self) -> None:
        """Wait for one message from the caller and act on it."""
        try:
            msg = self.conn.recv()
        except (EOFError, OSError):
            raise _Closed from None
        if msg[0] == "close":
            raise _Closed
        for name, slot in msg[-1]:  # the slots the caller has taken its frames out of
            self.by_name[name].free.append(slot)
        if msg[0] == "render":
            _, kind, request, snap, due_s, _ = msg
            self.queues[kind].append((due_s, request, snap))

    def next_request(self) -> tuple[str, int, Snapshot]:
        """Take in every message already sent, then pop the request to render next: of the kinds'
        oldest requests, the one due first (ties: the one submitted first). Waits for one if none."""
        while self.conn.poll(0) or not any(self.queues.values()):
            self.read()
        kind = min((q[0][:2], k) for k, q in self.queues.items() if q)[1]
        _, request, snap = self.queues[kind].popleft()
        return kind, request, snap

    def serve(self) -> None:
        while True:
            kind, request, snap = self.next_request()
            try:
                w = time.perf_counter()
                value = self.renderers[kind](snap)
                render_s = time.perf_counter() - w
            except Exception as exc:
                _report(self.conn, f"rendering {kind} request {request} at t = {snap.t:.6f} s", exc)
                return
            try:
                self.deliver(kind, request, render_s, value)
            except _Closed:
                raise
            except Exception as exc:  # shared memory that cannot be made, a frame that cannot pickle
                _report(self.conn, f"delivering {kind} request {request} at t = {snap.t:.6f} s", exc)
                return

    def deliver(self, kind: str, request: int, render_s: float, value: Any) -> None:
        """Put ``value``'s arrays into a free slot of the kind's ring and send the notice."""
        buffers: list[pickle.PickleBuffer] = []
        head = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
        views = [b.raw() for b in buffers]
        offsets, need = _layout([v.nbytes for v in views])
        ring = self.rings.get(kind)
        if ring is None or need > ring.slot_bytes:
            ring = self.rings[kind] = _Ring(need)
            self.by_name[ring.shm.name] = ring
        while not ring.free:  # every slot still holds a frame the caller has not taken in
            self.read()
        slot = ring.free.popleft()
        base = slot * ring.slot_bytes
        buf = ring.shm.buf
        assert buf is not None  # an open segment has its buffer
        for view, offset in zip(views, offsets):
            buf[base + offset : base + offset + view.nbytes] = view
        layout = [(base + offset, view.nbytes) for view, offset in zip(views, offsets)]
        try:
            self.conn.send(
                ("done", request, render_s, time.process_time(), ring.shm.name, slot, layout, head)
            )
        except OSError:
            raise _Closed from None

    def release(self) -> None:
        for ring in self.by_name.values():
            ring.shm.close()
            ring.shm.unlink()


def _serve(conn: Connection, scenario: Scenario, calibration: Calibration, stamp_offset_s: float) -> None:
    """The worker's main: build the twin and its renderers, then answer requests until told to close
    or the pipe breaks."""
    start = time.perf_counter()
    try:
        twin = Twin(scenario, calibration=calibration)
        twin.stamp_offset_s = stamp_offset_s
        twin.cameras  # noqa: B018  (builds the cameras' noise banks now, not at the first frame)
        twin.bmode_simulator()
    except Exception as exc:
        _report(conn, f"building the twin of scenario {scenario.name!r}", exc)
        return
    server = _Server(conn, twin)
    try:
        conn.send(("ready", time.perf_counter() - start, time.process_time()))
        server.serve()
    except (_Closed, BrokenPipeError, ConnectionError):
        pass  # closed, or the caller is gone
    finally:
        server.release()


# --------------------------------------------------------------------------------------------------
# the caller's handle


def _shutdown(
    process: multiprocessing.process.BaseProcess, conn: Connection, maps: dict[str, SharedMemory]
) -> None:
    """Tell the worker to close, terminate it if it has not exited within ``CLOSE_WAIT_S``, and let go
    of its shared memory (removing what a worker that did not end cleanly left behind)."""
    try:
        conn.send(("close",))
    except OSError:
        pass  # already gone
    process.join(CLOSE_WAIT_S)
    if process.is_alive():
        process.terminate()
        process.join(CLOSE_WAIT_S)
    conn.close()
    for shm in maps.values():
        shm.close()
        if process.exitcode != 0:
            try:
                shm.unlink()
            except FileNotFoundError:
                pass
    maps.clear()


class RenderWorker:
    """The caller's handle on one render worker process (see the module docstring).

    Args:
        scenario, calibration: what the worker builds its twin from (the caller twin's own).
        stamp_offset_s: the caller twin's ``stamp_offset_s`` (frames are stamped ``t + offset``).
        timeout_s: the longest wait (s) for one result, the worker's start-up included.

    Attributes:
        render_s: worker-side wall time (s) spent rendering, per kind (of the results received).
        build_s: the worker's own start-up (twin, cameras and B-mode atlas), s; None until it is ready.
        startup_s: wall time (s) from starting the process until its ready message was received
            (spawn, imports and ``build_s``); None until then.
        cpu_s: the worker's CPU time (s) as of its latest message.
    """

    def __init__(
        self,
        scenario: Scenario,
        calibration: Calibration,
        *,
        stamp_offset_s: float = 0.0,
        timeout_s: float = 30.0,
    ) -> None:
        if not timeout_s > 0.0:
            raise RenderWorkerError(f"timeout_s {timeout_s!r} must be > 0 s")
        self.timeout_s = float(timeout_s)
        self.render_s: dict[str, float] = dict.fromkeys(KINDS, 0.0)
        self.build_s: float | None = None
        self.startup_s: float | None = None
        self.cpu_s = 0.0
        self._requests: dict[int, tuple[str, float]] = {}  # request -> (kind, snapshot time), unanswered
        self._results: dict[int, Any] = {}
        self._maps: dict[str, SharedMemory] = {}  # the worker's rings, attached by name
        self._freed: list[tuple[str, int]] = []  # slots taken out of, not yet handed back
        self._next = 0
        self._closed = False
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._process = ctx.Process(
            target=_serve,
            args=(child, scenario, calibration, float(stamp_offset_s)),
            name=f"omnitilt-render-{scenario.name}",
            daemon=True,
        )
        self._started = time.perf_counter()
        self._process.start()
        child.close()  # the worker holds the only other end: its death shows here as end of file
        self._finalizer = weakref.finalize(self, _shutdown, self._process, self._conn, self._maps)

    @property
    def pid(self) -> int | None:
        return self._process.pid

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def submit(self, kind: str, snap: Snapshot, *, due_s: float | None = None) -> int:
        """Queue a render of ``kind`` ("camera": both cameras, "bmode") at ``snap``; returns its id.

        due_s: the simulated time (s, >= ``snap.t``) by which the caller will need the frame (capture
        time plus the stream's latency); the worker renders the request due first among the kinds'
        oldest (see the module docstring). None: ``snap.t`` (the capture order)."""
        if kind not in KINDS:
            raise RenderWorkerError(f"kind {kind!r} is not one of {list(KINDS)}")
        due = snap.t if due_s is None else float(due_s)
        if not (math.isfinite(due) and due >= snap.t):
            raise RenderWorkerError(
                f"due_s {due_s!r} for the {kind} request must be a finite time >= its capture time "
                f"{snap.t:.6f} s"
            )
        self._check_open()
        request = self._next
        self._send(
            ("render", kind, request, snap, due, self._freed), f"the {kind} request at t = {snap.t:.6f} s"
        )
        self._freed = []
        self._next += 1
        self._requests[request] = (kind, snap.t)
        return request

    def result(self, request: int) -> Any:
        """The rendered value of ``request`` (a list of ``RgbdFrame`` or one ``BmodeFrame``), waiting for
        it at most ``timeout_s``. Raises :class:`RenderWorkerError` on a timeout or a failed worker."""
        if request in self._results:
            return self._results.pop(request)
        if request not in self._requests:
            raise RenderWorkerError(
                f"request {request} is unknown or already collected (next id {self._next})"
            )
        self._check_open()
        kind, t = self._requests[request]
        deadline = time.perf_counter() + self.timeout_s
        while request not in self._results:
            if self._freed:  # the worker may be waiting for a slot to put this very frame in
                self._send(("free", self._freed), f"freed slots while waiting for the {kind} frame")
                self._freed = []
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0:
                ready = "ready" if self.startup_s is not None else "still starting"
                raise RenderWorkerError(
                    f"no {kind} frame for t = {t:.6f} s within {self.timeout_s:g} s (worker pid "
                    f"{self.pid}, {ready}); raise the timeout if the machine is that loaded"
                )
            if self._conn.poll(min(POLL_SLICE_S, remaining)):
                self._receive()
            elif not self._process.is_alive():
                raise RenderWorkerError(
                    f"the render worker exited (code {self._process.exitcode}) before the {kind} frame "
                    f"for t = {t:.6f} s"
                )
        return self._results.pop(request)

    def close(self) -> None:
        """End the worker (waits up to a few seconds, then terminates it). Idempotent."""
        self._closed = True
        self._finalizer()

    def __enter__(self) -> RenderWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RenderWorkerError("the render worker is closed")

    def _dead_reason(self, exc: BaseException) -> str:
        self._process.join(0.5)
        return f"the render worker is gone (exit code {self._process.exitcode}, {type(exc).__name__})"

    def _send(self, msg: tuple[Any, ...], what: str) -> None:
        try:
            self._conn.send(msg)
        except OSError as exc:
            raise RenderWorkerError(f"cannot send {what}: {self._dead_reason(exc)}") from None

    def _take(self, name: str, layout: list[tuple[int, int]]) -> list[np.ndarray]:
        """Copies of a frame's arrays (as bytes) out of the worker's shared memory."""
        shm = self._maps.get(name)
        if shm is None:
            shm = self._maps[name] = SharedMemory(name=name)
        out = []
        assert shm.buf is not None  # an open segment has its buffer
        for offset, nbytes in layout:
            buf = np.empty(nbytes, dtype=np.uint8)
            buf[:] = np.frombuffer(shm.buf, dtype=np.uint8, count=nbytes, offset=offset)
            out.append(buf)
        return out

    def _receive(self) -> None:
        """Read one message the worker sent (the pipe is readable)."""
        try:
            msg = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise RenderWorkerError(self._dead_reason(exc)) from None
        tag = msg[0]
        if tag == "ready":
            _, build_s, self.cpu_s = msg
            self.build_s = float(build_s)
            self.startup_s = time.perf_counter() - self._started
        elif tag == "done":
            _, request, render_s, self.cpu_s, name, slot, layout, head = msg
            buffers = self._take(name, layout)
            self._freed.append((name, slot))
            kind, _ = self._requests.pop(request)
            self._results[request] = pickle.loads(head, buffers=buffers)
            self.render_s[kind] += float(render_s)
        elif tag == "error":
            _, doing, text, detail = msg
            self._process.join(CLOSE_WAIT_S)
            raise RenderWorkerError(f"the render worker failed {doing}: {text}\n{detail}")
        else:
            raise RenderWorkerError(f"the render worker sent an unknown message {tag!r}")
