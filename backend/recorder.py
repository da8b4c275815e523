"""Recording of the live bus to MCAP files (``record_start`` / ``record_stop`` commands).

Every message under the prefix is written with its key as the MCAP topic and its omnitilt wire bytes
as the payload (schema name = message type, encoding ``omnitilt-otm1``), so a recording decodes with
``bus.messages.decode`` and can be replayed exactly. Beside them, the writer adds Foxglove-schema
channels (:mod:`backend.foxglove_channels`: B-mode image, point clouds, frame transforms, arrows,
force / tilt / score series, events) that common robotics viewers open, and metadata records with
the backend's configuration and calibration, the recording's own settings and the scenario (the one
``record_start`` names, and the scene the twin reports on ``sim/truth``).

Camera frames are large (≈ 2 MB per pair at 848×480): by default one frame in ``rgbd_every`` of
each camera is kept (the same exposures of both, so the kept frames still make pairs); a recording
may ask for another figure (``record_start`` with ``rgbd_every``, ``omnitilt record start
--camera-every N``; 1 keeps every frame, which a lockstep replay needs).

Zenoh callbacks only enqueue; a writer thread decodes, converts and writes, and closes the current chunk and flushes the file at least every ``FLUSH_PERIOD_S``, so a process killed outright
(SIGKILL) leaves a file readable up to its last flushed chunk, and a slow disk never blocks the bus
(a queue past ``QUEUE_BYTES`` of payload is counted in ``dropped`` and reported).
"""

from __future__ import annotations

import dataclasses
import json
import queue
import re
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from backend.foxglove_channels import Converted, FoxgloveChannels, SchemaInfo
from bus.calibration import Calibration
from bus.lifecycle import compute_priority
from bus.messages import MAGIC, Message, MessageError, Truth, decode

RAW_ENCODING = "omnitilt-otm1"
CHUNK_BYTES = 256 * 1024  # a chunk closes at this size, or when the flush period ends
MAX_RGBD_EVERY = 100  # the sparsest camera subsampling a recording may ask for
#: payload bytes that may wait for the writer (≈ 15 s of the whole system at full rates, 2.2 GB a
#: minute with every camera frame): the writer stalls for a second and more at times on a loaded
#: machine (a queue of 2000 messages overflowed 3,722 times in a 10-minute full-rate recording);
#: past this the newest messages are dropped and counted
QUEUE_BYTES = 512 * 2**20
FLUSH_PERIOD_S = 0.5  # the longest a written message waits in memory before reaching the file
PROFILE = "omnitilt"


class RecorderError(RuntimeError):
    """A recording that cannot start or stop (names the state or the path)."""


def flat_metadata(value: Any, prefix: str = "") -> dict[str, str]:
    """A dataclass tree or mapping as an MCAP metadata map: dotted keys; a string value as it is, any
    other value as JSON text (numpy arrays as nested lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        out: dict[str, str] = {}
        for k, v in value.items():
            out.update(flat_metadata(v, f"{prefix}{k}."))
        return out
    if isinstance(value, np.ndarray):
        value = value.tolist()
    return {prefix.rstrip("."): value if isinstance(value, str) else json.dumps(value, default=str)}


def calibration_metadata(cal: Calibration) -> dict[str, str]:
    """The calibration as metadata: its file, the transforms ``T_f_p``, ``T_p_cl``, ``T_cl_cr`` (4×4,
    m, JSON row lists), the normal correction (3×3), the flange link, camera and probe settings."""
    return flat_metadata(
        {
            "source": cal.source,
            "flange_link": cal.flange_link,
            "T_f_p": cal.T_f_p,
            "T_p_cl": cal.T_p_cl,
            "T_cl_cr": cal.T_cl_cr,
            "R_p_normal_correction": cal.R_p_normal_correction,
            "cameras": cal.cameras,
            "probe": cal.probe,
        }
    )


class McapRecording:
    """One MCAP file being written: the exact bus records, their Foxglove views and metadata.

    stream: a seekable binary file open for writing. prefix: the bus prefix (topics are full keys;
    the Foxglove conversion sees them relative to it). calibration: for the frame tree (None: no
    flange and camera frames). metadata: {record name: {key: value}} written first.

    Attributes: messages (bus records written), foxglove (Foxglove messages written), skipped
    (bus records without a Foxglove view because they did not decode or convert) and last_skip
    (why the last one was skipped).
    """

    def __init__(
        self,
        stream: IO[bytes],
        *,
        prefix: str,
        calibration: Calibration | None = None,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self._stream = stream
        self._prefix = prefix.rstrip("/") + "/"
        self._writer = Writer(stream, chunk_size=CHUNK_BYTES, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library="omnitilt")
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._foxglove = FoxgloveChannels(calibration)
        self._scene_seen = False
        self.messages = 0
        self.foxglove = 0
        self.skipped = 0
        self.last_skip = ""
        for name, values in (metadata or {}).items():
            self.add_metadata(name, values)

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """One metadata record (string keys and values)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})

    def _channel(self, topic: str, schema: SchemaInfo) -> int:
        channel = self._channels.get((topic, schema.name))  # a key whose payloads change type: one each
        if channel is None:
            key = (schema.name, schema.encoding)
            sid = self._schemas.get(key)
            if sid is None:
                sid = self._schemas[key] = self._writer.register_schema(
                    name=schema.name, encoding=schema.encoding, data=schema.data
                )
            channel = self._channels[topic, schema.name] = self._writer.register_channel(
                topic=topic, message_encoding=schema.message_encoding, schema_id=sid
            )
        return channel

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        """One bus message (full key, wire bytes, arrival time in ns since the epoch), then its
        Foxglove views with the same log time."""
        mtype = message_type(payload)
        raw = SchemaInfo(mtype, RAW_ENCODING, b"", RAW_ENCODING)
        self._writer.add_message(
            channel_id=self._channel(key, raw), log_time=t_ns, data=payload, publish_time=t_ns
        )
        self.messages += 1
        relative = key[len(self._prefix) :] if key.startswith(self._prefix) else key
        if mtype == "raw" or not self._foxglove.wants(relative):
            return
        try:
            msg: Message = decode(payload)
            views: list[Converted] = self._foxglove.convert(msg, relative)
        except (MessageError, ValueError) as exc:
            self.skipped += 1
            self.last_skip = f"{key}: {exc}"
            return
        for view in views:
            self._writer.add_message(
                channel_id=self._channel(view.topic, view.schema),
                log_time=t_ns,
                data=view.data,
                publish_time=t_ns,
            )
        self.foxglove += len(views)
        if isinstance(msg, Truth) and not self._scene_seen:
            self._scene_seen = True
            self.add_metadata("scenario_observed", {"scene": msg.scene, "source": relative})

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the file (readable after a crash)."""
        self._writer.flush()

    def finish(self) -> None:
        """Write the summary section (indexes, statistics) and the footer."""
        self._writer.finish()


class Recorder:
    """Records the bus under ``prefix`` into ``directory`` (see the module docstring).

    calibration: the backend's calibration (frame tree and a metadata record). metadata: records
    written into every file, e.g. ``{"config": flat_metadata(cfg)}``.
    """

    def __init__(
        self,
        session: Any,
        prefix: str,
        directory: str | Path,
        *,
        rgbd_every: int = 10,
        queue_bytes: int = QUEUE_BYTES,
        calibration: Calibration | None = None,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        self.session = session
        self.prefix = prefix
        self.directory = Path(directory)
        self.rgbd_every = max(1, int(rgbd_every))
        self.calibration = calibration
        self.metadata = {k: dict(v) for k, v in (metadata or {}).items()}
        if calibration is not None:
            self.metadata.setdefault("calibration", calibration_metadata(calibration))
        self.queue_bytes = int(queue_bytes)
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue()
        self._queued_bytes = 0  # payload bytes waiting for the writer (bounded by queue_bytes)
        self._bytes_lock = threading.Lock()
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self._file: McapRecording | None = None
        self._path: Path | None = None
        self._dropped = 0
        self._rgbd_seen: dict[str, int] = {}  # camera frames seen per key in this recording
        self._rgbd_keep = self.rgbd_every  # this recording's figure
        self._started = 0.0
        self._error = ""
        self._lock = threading.Lock()

    def info(self) -> dict[str, Any]:
        """Whether a recording runs, its file, bus messages written, Foxglove messages written, bus
        messages without a Foxglove view, drops, the writer's error (if it stopped on one) and the
        duration (s)."""
        with self._lock:
            f = self._file
            return {
                "recording": self._thread is not None,
                "path": str(self._path) if self._path else "",
                "messages": f.messages if f else 0,
                "foxglove": f.foxglove if f else 0,
                "skipped": f.skipped if f else 0,
                "dropped": self._dropped,
                "queued": self._queue.qsize(),
                "error": self._error,
                "duration_s": time.time() - self._started if self._thread is not None else 0.0,
            }

    def start(
        self, name: str = "", scenario: Mapping[str, Any] | None = None, rgbd_every: int | None = None
    ) -> dict[str, Any]:
        """Start a recording ``<name or session>-<date>-<time>.mcap``. scenario: what the launcher or
        the operator says runs (name, profile, parameters), written as the ``scenario`` record.
        rgbd_every: keep one frame in that many of each camera, 1–MAX_RGBD_EVERY (None: the
        recorder's own figure)."""
        every = self.rgbd_every if rgbd_every is None else rgbd_every
        if isinstance(every, bool) or not isinstance(every, int) or not 1 <= every <= MAX_RGBD_EVERY:
            raise RecorderError(
                f"rgbd_every {rgbd_every!r} must be a whole number of frames, 1–{MAX_RGBD_EVERY} "
                "(1 keeps every camera frame)"
            )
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
            metadata = dict(self.metadata)
            metadata["recording"] = {
                "prefix": self.prefix,
                "rgbd_every": str(every),
                "started_unix_s": f"{time.time():.6f}",
                "raw_encoding": RAW_ENCODING,
            }
            if scenario:
                metadata["scenario"] = flat_metadata(dict(scenario))
            stream = open(path, "wb")  # the writer thread closes it
            try:
                self._file = McapRecording(
                    stream, prefix=self.prefix, calibration=self.calibration, metadata=metadata
                )
                self._file.flush()  # header and metadata on disk before the first message
            except Exception:
                stream.close()
                raise
            self._path, self._dropped, self._rgbd_seen, self._error = path, 0, {}, ""
            self._queued_bytes = 0
            self._rgbd_keep = every
            self._started = time.time()
            self._thread = threading.Thread(
                target=self._write, args=(self._file, stream), name="recorder", daemon=True
            )
            self._thread.start()
            self._sub = self.session.declare_subscriber(f"{self.prefix}/**", self._on_sample)
        return self.info()

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key.endswith("/rgbd"):
            seen = self._rgbd_seen.get(key, 0)
            self._rgbd_seen[key] = seen + 1
            if seen % self._rgbd_keep:
                return
        payload = sample.payload.to_bytes()
        with self._bytes_lock:
            if self._queued_bytes + len(payload) > self.queue_bytes:
                self._dropped += 1
                return
            self._queued_bytes += len(payload)
        self._queue.put_nowait((key, payload, time.time_ns()))

    def _write(self, recording: McapRecording, stream: IO[bytes]) -> None:
        """The writer thread: write queued messages, flush every FLUSH_PERIOD_S, finish on None.

        Started from a command handler, it would inherit a real-time backend's bus priority (above
        the control loop's inputs): it drops to the compute threads' priority first."""
        compute_priority()
        try:
            last_flush = time.monotonic()
            while True:
                try:
                    item = self._queue.get(timeout=FLUSH_PERIOD_S / 4)
                except queue.Empty:
                    item = ("", b"", 0)
                if item is None:
                    break
                key, payload, t_ns = item
                if key:
                    with self._bytes_lock:
                        self._queued_bytes -= len(payload)
                    with self._lock:
                        recording.write(key, payload, t_ns)
                if time.monotonic() - last_flush >= FLUSH_PERIOD_S:
                    recording.flush()
                    last_flush = time.monotonic()
            recording.finish()
        except Exception as exc:  # a full disk, a closed file: say so in info(), keep the bus running
            with self._lock:
                self._error = f"{type(exc).__name__}: {exc}"
            while self._queue.get() is not None:  # drain until stop() arrives
                pass
        finally:
            stream.close()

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


def message_type(payload: bytes) -> str:
    """The omnitilt message type named in a payload's header (or "raw" for foreign bytes)."""
    if payload[:4] != MAGIC:
        return "raw"
    m = re.search(rb'"type":"([a-z_]+)"', payload[8:200])
    return m.group(1).decode() if m else "raw"
