"""Reading omnitilt MCAP recordings, whole or cut short (a recorder killed mid-file).

A recording holds the exact bus messages (topic = full bus key, schema = message type, encoding
``omnitilt-otm1``), Foxglove-schema channels under ``/foxglove/`` and metadata records
(:mod:`backend.recorder`). :func:`scan` reads one linearly, record by record, so a file without a
summary section (the writer never finished it) is read up to its last complete record; it says
whether the file ended early and why.
"""

from __future__ import annotations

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


def scan(path: str | Path, *, topics: set[str] | None = None) -> Scan:
    """Read every record of the MCAP file at ``path`` in order (only ``topics``' messages when given).

    A file cut short is read up to its last complete record (``finished`` False, ``stopped`` says
    where); a file that does not start with the MCAP magic raises :class:`RecordingError`.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    out = Scan()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or (topics is not None and ch.topic not in topics):
                        continue
                    sc = schemas.get(ch.schema_id)
                    out.records.append(
                        Record(
                            ch.topic,
                            sc.name if sc else "",
                            sc.encoding if sc else "",
                            ch.message_encoding,
                            rec.log_time,
                            rec.data,
                        )
                    )
                elif isinstance(rec, Metadata):
                    out.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Footer):
                    out.finished = True
        except McapError as exc:
            if not out.records and not out.metadata and not schemas:
                raise RecordingError(f"{path}: not an MCAP recording ({exc})") from None
            out.stopped = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        except (EOFError, ValueError, struct.error) as exc:  # a record cut inside its fields
            out.stopped = f"{type(exc).__name__}: {exc}"
    if not out.finished and not out.stopped:
        out.stopped = "no footer"
    return out
