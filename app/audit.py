"""The audit log: one JSON line per command a console client issued, with who, when and the reply.

Line format (UTF-8, one object per line)::

    {"time": "2026-01-02T03:04:05.678Z", "stamp_s": 1767323045.678, "client": 3, "role": "operator",
     "command": "start_sweep", "args": {"range_deg": 30.0}, "reply": {"accepted": true, "reason": "",
     "state": "sweep"}}

Console-side actions that are not backend commands (sign-in, lease changes, jog) are logged the same
way with names prefixed ``console.``. The newest entries are also kept in memory for the status panel.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from app.errors import ConsoleConfigError


@dataclass(frozen=True)
class AuditEntry:
    stamp_s: float
    client: int
    role: str
    command: str
    args: dict[str, Any]
    accepted: bool
    reason: str
    state: str

    def to_json(self) -> dict[str, Any]:
        when = datetime.fromtimestamp(self.stamp_s, UTC).isoformat(timespec="milliseconds")
        return {
            "time": when.replace("+00:00", "Z"),
            "stamp_s": self.stamp_s,
            "client": self.client,
            "role": self.role,
            "command": self.command,
            "args": self.args,
            "reply": {"accepted": self.accepted, "reason": self.reason, "state": self.state},
        }


class AuditLog:
    """Append-only audit log (file optional) plus the newest ``keep`` entries in memory. Thread-safe."""

    def __init__(self, path: str | Path | None = None, *, keep: int = 200) -> None:
        self.path = Path(path) if path is not None else None
        self._recent: collections.deque[AuditEntry] = collections.deque(maxlen=keep)
        self._lock = threading.Lock()
        self._file: TextIO | None = None
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._file = self.path.open("a", encoding="utf-8")
            except OSError as exc:
                raise ConsoleConfigError(f"cannot open the audit log {str(self.path)!r}: {exc}") from None

    def record(
        self,
        *,
        client: int,
        role: str,
        command: str,
        args: dict[str, Any],
        accepted: bool,
        reason: str = "",
        state: str = "",
    ) -> AuditEntry:
        entry = AuditEntry(time.time(), client, role, command, dict(args), accepted, reason, state)
        line = json.dumps(entry.to_json(), ensure_ascii=False, default=str)
        with self._lock:
            self._recent.append(entry)
            if self._file is not None:
                self._file.write(line + "\n")
                self._file.flush()
        return entry

    def recent(self, n: int = 10) -> list[AuditEntry]:
        """The newest ``n`` entries, newest last."""
        with self._lock:
            return list(self._recent)[-n:]

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
