"""Reading omnitilt MCAP recordings, whole or cut short (a recorder killed mid-file).

A recording holds the exact bus messages (topic = full bus key, schema = message type, encoding
``omnitilt-otm1``), Foxglove-schema channels under ``/foxglove/`` and metadata records
(:mod:`backend.recorder`). :func:`scan` reads one linearly, record by record, so a file without a
summary section (the writer never finished it) is read up to its last complete record; it says
whether the file ended early and why.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.messages import MessageError, decode

RAW_ENCODING = "omnitilt-otm1"


class RecordingError(ValueError):
    """A file that is not an MCAP recording (names the file and what was found)."""


@dataclass(frozen=True)
class Record:
    """One message: topic, schema name and encoding, message encoding, log time (ns), payload."""

    topic: str
    schema: str
    schema_encoding: str
    message_encoding: str
    log_time_ns: int
    data: bytes


@dataclass
class Scan:
    """What :func:`scan` found: messages (in file order), metadata {name: {key: value}} (a name seen
    twice keeps the later record), whether the file was finished (has its footer) and, when not, why
    reading stopped."""

    records: list[Record] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    finished: bool = False
    stopped: str = ""

    def topics(self) -> dict[str, int]:
        """Messages per topic."""
        out: dict[str, int] = {}
        for r in self.records:
            out[r.topic] = out.get(r.topic, 0) + 1
        return out

    def bus_messages(self, suffix: str) -> Iterator[tuple[int, Any]]:
        """(log time ns, decoded message) of the exact bus records whose key ends with ``suffix``
        (e.g. ``"robot/state"``); records that do not decode are skipped."""
        for r in self.records:
            if r.message_encoding == RAW_ENCODING and r.topic.endswith(suffix):
                try:
                    yield r.log_time_ns, decode(r.data)
                except MessageError:
                    continue


class RecordReader:
    """The messages of an MCAP recording in file order, read as they are iterated (a file of any size
    in bounded memory), whole or cut short.

    Iterating yields each :class:`Record` (only ``topics``' messages when given). While and after
    iterating: ``metadata`` holds the metadata records read so far ({name: {key: value}}, a name seen
    twice keeps the later record; the recorder writes its first records before any message),
    ``finished`` whether the footer was reached and ``stopped`` why reading ended early ("" while
    reading, or for a finished file). A file that does not start with the MCAP magic raises
    :class:`RecordingError` on iteration.
    """

    def __init__(self, path: str | Path, *, topics: set[str] | None = None) -> None:
        self.path = Path(path)
        self.topics = topics
        self.metadata: dict[str, dict[str, str]] = {}
        self.finished = False
        self.stopped = ""

    def __iter__(self) -> Iterator[Record]:
        from mcap.exceptions import McapError
        from mcap.records import Channel, Footer, Message, Metadata, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        read_any = False
        with open(self.path, "rb") as f:
            reader = StreamReader(f, skip_magic=False)
            try:
                for rec in reader.records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = channels.get(rec.channel_id)
                        if ch is None or (self.topics is not None and ch.topic not in self.topics):
                            continue
                        sc = schemas.get(ch.schema_id)
                        read_any = True
                        yield Record(
                            ch.topic,
                            sc.name if sc else "",
                            sc.encoding if sc else "",
                            ch.message_encoding,
                            rec.log_time,
                            rec.data,
                        )
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Footer):
                        self.finished = True
            except McapError as exc:
                if not read_any and not self.metadata and not schemas:
                    raise RecordingError(f"{self.path}: not an MCAP recording ({exc})") from None
                self.stopped = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            except (EOFError, ValueError, struct.error) as exc:  # a record cut inside its fields
                self.stopped = f"{type(exc).__name__}: {exc}"
        if not self.finished and not self.stopped:
            self.stopped = "no footer"


def scan(path: str | Path, *, topics: set[str] | None = None) -> Scan:
    """Read every record of the MCAP file at ``path`` in order (only ``topics``' messages when given).

    A file cut short is read up to its last complete record (``finished`` False, ``stopped`` says
    where); a file that does not start with the MCAP magic raises :class:`RecordingError`.
    """
    reader = RecordReader(path, topics=topics)
    records = list(reader)
    return Scan(records=records, metadata=reader.metadata, finished=reader.finished, stopped=reader.stopped)


def _metadata_value(text: str) -> Any:
    """A metadata value as the recorder wrote it (:func:`backend.recorder.flat_metadata`): JSON text,
    or a string as it is."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def _nested(values: dict[str, Any]) -> dict[str, Any]:
    """Dotted keys ``{"a.b": 1}`` as nested tables ``{"a": {"b": 1}}``."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def config_from_metadata(values: dict[str, str]) -> Any:
    """The :class:`backend.config.BackendConfig` a recording's ``config`` metadata record holds.

    Each value is JSON text, or a string as it is where the configuration field is a string (e.g.
    ``perception.model``). The result is checked by writing it back: a record that does not give
    back every one of its own values raises :class:`RecordingError` naming the keys that differ.
    """
    from backend.config import BackendConfig, ConfigError, apply
    from backend.recorder import flat_metadata

    strings = {k for k, v in flat_metadata(BackendConfig()).items() if not _is_json(v)}
    parsed = {k: v if k in strings else _metadata_value(v) for k, v in values.items()}
    try:
        cfg = apply(BackendConfig(), _nested(parsed))
    except ConfigError as exc:
        raise RecordingError(f"the recording's config record does not make a configuration: {exc}") from None
    back = flat_metadata(cfg)
    differ = sorted(k for k in set(back) | set(values) if back.get(k) != values.get(k))
    if differ:
        raise RecordingError(f"the recording's config record does not round-trip at {differ[:5]}")
    return cfg


def _is_json(text: str) -> bool:
    try:
        json.loads(text)
    except ValueError:
        return False
    return True


def calibration_from_metadata(values: dict[str, str]) -> Any:
    """The :class:`bus.calibration.Calibration` a recording's ``calibration`` metadata record holds
    (:func:`backend.recorder.calibration_metadata`: the 4×4 transforms ``T_f_p``, ``T_p_cl``,
    ``T_cl_cr`` in m, the 3×3 ``R_p_normal_correction``, the flange link, camera and probe settings;
    the file's provenance is not recorded). Raises :class:`RecordingError` naming a missing field."""
    import numpy as np

    from bus.calibration import Calibration

    data = _nested({k: _metadata_value(v) for k, v in values.items()})
    missing = [k for k in ("T_f_p", "T_p_cl", "T_cl_cr", "flange_link") if k not in data]
    if missing:
        raise RecordingError(f"the recording's calibration record lacks {missing}")
    return Calibration(
        T_f_p=np.asarray(data["T_f_p"], dtype=np.float64),
        T_p_cl=np.asarray(data["T_p_cl"], dtype=np.float64),
        T_cl_cr=np.asarray(data["T_cl_cr"], dtype=np.float64),
        flange_link=str(data["flange_link"]),
        cameras=dict(data.get("cameras", {})),
        probe=dict(data.get("probe", {})),
        source=str(data.get("source", "")),
        R_p_normal_correction=np.asarray(data.get("R_p_normal_correction", np.eye(3)), dtype=np.float64),
    )
