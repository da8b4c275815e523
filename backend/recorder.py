"""Recording of the live bus to MCAP files (``record_start`` / ``record_stop`` commands).

Every message under the prefix is written with its key as the MCAP topic and its omnitilt wire bytes
as the payload (schema name = message type, encoding ``omnitilt-otm1``), so a recording decodes with
``bus.messages.decode``. Camera frames are large (≈ 2 MB per pair at 848×480): by default one camera
frame in ``rgbd_every`` is kept. Zenoh callbacks only enqueue; a writer thread writes, flushing to
disk at least once per second, so a crash loses at most the last second and a slow disk never blocks
the bus (a full queue is counted in ``dropped`` and reported).
"""

from __future__ import annotations

import queue
import re
import threading
import time
from pathlib import Path
from typing import Any

from bus.messages import MAGIC


class RecorderError(RuntimeError):
    """A recording that cannot start or stop (names the state or the path)."""


class Recorder:
    def __init__(
        self,
        session: Any,
        prefix: str,
        directory: str | Path,
        *,
        rgbd_every: int = 10,
        queue_size: int = 2000,
    ) -> None:
        self.session = session
        self.prefix = prefix
        self.directory = Path(directory)
        self.rgbd_every = max(1, int(rgbd_every))
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=queue_size)
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self._path: Path | None = None
        self._count = 0
        self._dropped = 0
        self._rgbd_seen = 0
        self._started = 0.0
        self._lock = threading.Lock()

    def info(self) -> dict[str, Any]:
        """Whether a recording runs, its file, message count, drops and duration (s)."""
        with self._lock:
            return {
                "recording": self._thread is not None,
                "path": str(self._path) if self._path else "",
                "messages": self._count,
                "dropped": self._dropped,
                "duration_s": time.time() - self._started if self._thread is not None else 0.0,
            }

    def start(self, name: str = "") -> dict[str, Any]:
        with self._lock:
            if self._thread is not None:
                raise RecorderError(f"already recording to {self._path}; stop it first")
            if name and not re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", name):
                raise RecorderError(f"recording name {name!r} may use letters, digits, '_', '.', '-' (1–64)")
            self.directory.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%d-%H%M%S")
            path = self.directory / f"{name or 'session'}-{stamp}.mcap"
            if path.exists():
                raise RecorderError(f"{path} exists already")
            self._path, self._count, self._dropped, self._rgbd_seen = path, 0, 0, 0
            self._started = time.time()
            self._thread = threading.Thread(target=self._write, args=(path,), name="recorder", daemon=True)
            self._thread.start()
            self._sub = self.session.declare_subscriber(f"{self.prefix}/**", self._on_sample)
        return self.info()

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key.endswith("/rgbd"):
            self._rgbd_seen += 1
            if self._rgbd_seen % self.rgbd_every:
                return
        try:
            self._queue.put_nowait((key, sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self._dropped += 1

    def _write(self, path: Path) -> None:
        from mcap.writer import CompressionType, Writer

        with open(path, "wb") as f:
            w = Writer(f, chunk_size=256 * 1024, compression=CompressionType.NONE)
            w.start(profile="omnitilt", library="omnitilt")
            schemas: dict[str, int] = {}
            channels: dict[str, int] = {}
            last_flush = time.monotonic()
            while True:
                try:
                    item = self._queue.get(timeout=0.2)
                except queue.Empty:
                    item = ("", b"", 0)
                if item is None:
                    break
                key, payload, t_ns = item
                if key:
                    mtype = _message_type(payload)
                    if mtype not in schemas:
                        schemas[mtype] = w.register_schema(name=mtype, encoding="omnitilt-otm1", data=b"")
                    if key not in channels:
                        channels[key] = w.register_channel(
                            topic=key, message_encoding="omnitilt-otm1", schema_id=schemas[mtype]
                        )
                    w.add_message(channel_id=channels[key], log_time=t_ns, data=payload, publish_time=t_ns)
                    with self._lock:
                        self._count += 1
                if time.monotonic() - last_flush > 1.0:
                    f.flush()
                    last_flush = time.monotonic()
            w.finish()

    def stop(self) -> dict[str, Any]:
        with self._lock:
            if self._thread is None:
                raise RecorderError("not recording")
            sub, thread = self._sub, self._thread
        sub.undeclare()
        self._queue.put(None)
        thread.join(timeout=10.0)
        with self._lock:
            self._thread, self._sub = None, None
        return self.info()

    def stop_if_running(self) -> None:
        if self._thread is not None:
            self.stop()


def _message_type(payload: bytes) -> str:
    """The omnitilt message type named in a payload's header (or "raw" for foreign bytes)."""
    if payload[:4] != MAGIC:
        return "raw"
    m = re.search(rb'"type":"([a-z_]+)"', payload[8:200])
    return m.group(1).decode() if m else "raw"
