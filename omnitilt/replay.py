"""``omnitilt replay FILE``: a recording's driver streams back onto the bus, or its perception re-run.

Live (default): the exact bus records of an MCAP recording (message encoding ``omnitilt-otm1``,
:mod:`backend.recorder`) that a driver wrote (:data:`REPLAYED`: camera frames, robot states and their
low-rate copy, B-mode frames, the twin's truth) are published again under the bus prefix, so a backend
and a console started on that bus run on them as on live data:

- timing: records go out in the recorded order (the order the recorder received them) and each waits
  until the replay clock reaches its stamp, so every stream keeps its rate and a frame that arrived
  late after its exposure arrives as late again. The clock runs from ``--from`` (seconds after the
  recording's start: the stamp of its first driver record), ``--speed`` times as fast as the
  recording's stamps; records after ``--to`` are left out. The stamps are the drivers' clock: the wall
  clock in a live recording, the simulated clock in a lockstep one (whose log times are not physical).
- stamps: every replayed message is stamped anew on this machine's wall clock, ``wall_start + (stamp
  − stamp_start) / speed``: a backend judges staleness and places camera frames by stamps against its
  own clock and would take hour-old stamps for dead streams. At a speed other than 1 the backend sees
  a slower or faster world: at 0.5 the cameras arrive at 15 Hz and its supervisor may hold on them.
- liveliness: the replay declares each driver's token (``alive/robot``, ``alive/camera-left``, ...)
  when it publishes that driver's first message, and withdraws them at the end, so the backend's
  supervisor sees the drivers go as when they stop.
- what is not replayed: the backend's own outputs (``robot/command``, ``backend/*``: the backend on the
  bus makes its own), the operator's teleop twists and commands (commands are queries, which the
  recorder does not see). The replay never publishes a robot command.
- what the backend does with replayed robot states: it takes them for the arm's measured state. Its
  perception and scoring run as live (surface fits and scores are meaningful); its control loop runs
  and publishes ``robot/command``, which nothing executes: the recorded arm moves as it moved then,
  whatever the backend commands. A replay onto a bus with a driver of its own (a real or twin arm)
  would mix the two and let a backend command a live arm from recorded poses: the replay refuses to
  start while any of the drivers it stands for has a token on the bus.

The bus must be one this process can join: a backend and console started by hand on an insecure
loopback bus (``omnitilt backend --bus E``, ``omnitilt console --bus E``, ``omnitilt replay FILE
--bus E``); a secured ``omnitilt sim`` run has its own twin drivers.

Lockstep (``--lockstep``): the recording's inputs are fed to a fresh backend core built from the
file's ``config`` and ``calibration`` metadata records, in the recorded order, and perception and
scoring re-run where the recording has their outputs (:func:`lockstep_replay`); every re-computed
surface estimate and score is compared with the recorded one, bit for bit.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import os
import re
import struct
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bus import keys
from bus import messages as m
from bus.messages import BmodeFrame, ImageScore, Message, MessageError, RgbdFrame, SurfaceEstimate, decode
from omnitilt.recordings import (
    RAW_ENCODING,
    Record,
    RecordingError,
    RecordReader,
    calibration_from_metadata,
    config_from_metadata,
)

# the driver streams a replay publishes, each with the driver whose liveliness token vouches for it
# (the twin's robot process writes the truth: bus.credentials.GRANTS)
REPLAYED: tuple[tuple[keys.Key, str], ...] = (
    (keys.CAMERA_RGBD, "camera-{camera_id}"),
    (keys.ROBOT_STATE, "robot"),
    (keys.ROBOT_STATE_LOW, "robot"),
    (keys.BMODE, "ultrasound"),
    (keys.TRUTH, "robot"),
)
REPLAYED_DRIVERS = ("robot", "camera-left", "camera-right", "ultrasound")  # tokens a replay may declare
MAX_SPEED = 20.0  # --speed lies in (0, MAX_SPEED]
LATE_MARGIN_S = 1.0  # a record arrives at most this long after its stamp: reading stops this far past --to
SETTLE_S = 0.5  # after opening the session: links to the other peers form, their subscriptions arrive
DRIVER_QUERY_S = 1.0  # how long the replay asks the bus for the tokens of drivers already there
PROGRESS_PERIOD_S = 1.0  # wall seconds between progress lines
# driver stamps below this are a simulated clock (the lockstep shell), above it Unix time (a live
# shell): bus.messages' stamp convention; 1e8 s is 1973
LIVE_STAMP_MIN_S = 1e8


class ReplayError(ValueError):
    """An option, a file or a bus that a replay cannot use (names the value and what would be right)."""


@dataclass(frozen=True)
class ReplayOptions:
    """speed: replay clock rate over the recording's stamps, in (0, MAX_SPEED]. start_s, end_s: the
    window, s after the recording's start (None: from the first / to the last record)."""

    speed: float = 1.0
    start_s: float | None = None
    end_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0.0 < self.speed <= MAX_SPEED):
            raise ReplayError(f"--speed {self.speed} must lie in (0, {MAX_SPEED:g}]")
        for name, value in (("--from", self.start_s), ("--to", self.end_s)):
            if value is not None and not (math.isfinite(value) and value >= 0.0):
                raise ReplayError(f"{name} {value} must be a finite number of seconds >= 0")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise ReplayError(f"--to {self.end_s} must be after --from {self.start_s}")

    def contains(self, t_s: float) -> bool:
        """Whether recording time ``t_s`` (s after the start) lies in the window."""
        return (self.start_s is None or t_s >= self.start_s) and (self.end_s is None or t_s <= self.end_s)


@dataclass(frozen=True)
class Stream:
    """One replayed record: its key table row, its key parts, the driver token and its message."""

    key: keys.Key
    parts: dict[str, str]
    driver: str
    message: Any


def _pattern(key: keys.Key) -> re.Pattern[str]:
    """A key expression such as ``camera/{camera_id}/rgbd`` as a regex with one group per part."""
    return re.compile(re.sub(r"\\\{(\w+)\\\}", r"(?P<\1>[^/]+)", re.escape(key.expr)) + "$")


_PATTERNS = [(_pattern(k), k, driver) for k, driver in REPLAYED]


def prefix_of(metadata: dict[str, dict[str, str]]) -> str:
    """The bus prefix the recording was made under (its ``recording`` record; else the default)."""
    return metadata.get("recording", {}).get("prefix", keys.PREFIX)


def driver_stream(record: Record, prefix: str) -> Stream | None:
    """The replayed stream a record belongs to, its message decoded; None for every other record.

    Raises MessageError for a driver record that does not decode."""
    if record.message_encoding != RAW_ENCODING or not record.topic.startswith(prefix + "/"):
        return None
    relative = record.topic[len(prefix) + 1 :]
    for pattern, key, driver in _PATTERNS:
        found = pattern.match(relative)
        if found:
            parts = found.groupdict()
            return Stream(key, parts, driver.format(**parts), decode(record.data, key.message))
    return None


@dataclass
class Recorded:
    """What a replay needs to know of a recording before it starts: where its driver streams start
    (the stamp of its first driver record, s) and the camera subsampling the recorder used
    (``rgbd_every``: one frame in that many kept; 1 when the file does not say)."""

    start_stamp_s: float
    rgbd_every: int


def inspect(path: Path) -> Recorded:
    """Read ``path`` up to its first driver record (the whole file when it has none).

    Raises ReplayError naming the file and what it holds when it does not exist, is not an MCAP
    recording, has no omnitilt-otm1 records or none of a driver stream."""
    if not path.is_file():
        raise ReplayError(f"{path} does not exist (an MCAP recording of omnitilt record / record_start)")
    reader = RecordReader(path)
    raw: Counter[str] = Counter()
    others: Counter[str] = Counter()
    try:
        for rec in reader:
            if rec.message_encoding != RAW_ENCODING:
                others[rec.message_encoding] += 1
                continue
            raw[rec.topic] += 1
            try:
                stream = driver_stream(rec, prefix_of(reader.metadata))
            except MessageError:
                continue
            if stream is not None:
                every = reader.metadata.get("recording", {}).get("rgbd_every", "1")
                return Recorded(start_stamp_s=float(stream.message.stamp_s), rgbd_every=int(every))
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    if not raw:
        found = ", ".join(f"{n} {enc}" for enc, n in others.items()) or "no messages"
        raise ReplayError(
            f"{path} has no {RAW_ENCODING} records (the exact bus messages a replay publishes); it holds {found}"
        )
    wanted = ", ".join(k.expr for k, _ in REPLAYED)
    raise ReplayError(
        f"{path} has no driver stream ({wanted}) under prefix {prefix_of(reader.metadata)!r}; "
        f"its {RAW_ENCODING} records are on {sorted(raw)}"
    )


@dataclass
class ReplayStats:
    """What a replay did: messages published per full key, driver records that did not decode,
    the window's first and last recording times published (s after the start), the wall time (s)
    and the longest a message went out after its due time (s)."""

    published: Counter[str] = field(default_factory=Counter)
    undecodable: int = 0
    first_s: float = math.nan
    last_s: float = math.nan
    wall_s: float = 0.0
    behind_s: float = 0.0

    @property
    def total(self) -> int:
        return sum(self.published.values())


def replay(
    path: str | Path,
    bus: Any,
    options: ReplayOptions,
    *,
    progress: Callable[[ReplayStats, float], None] | None = None,
) -> ReplayStats:
    """Publish ``path``'s driver streams on ``bus`` (a :class:`bus.session.Bus`) as the module
    docstring says, blocking until the window ends; ``progress(stats, t_s)`` is called about every
    PROGRESS_PERIOD_S with the recording time reached. Raises ReplayError when the file is unusable
    or the window holds no driver record."""
    path = Path(path)
    recorded = inspect(path)
    stats = ReplayStats()
    origin = options.start_s if options.start_s is not None else 0.0
    wall0, perf0 = time.time(), time.perf_counter()
    next_progress = perf0 + PROGRESS_PERIOD_S
    declared: set[str] = set()
    reader = RecordReader(path)
    for rec in reader:
        try:
            stream = driver_stream(rec, prefix_of(reader.metadata))
        except MessageError:
            stats.undecodable += 1
            continue
        if stream is None:
            continue
        t = float(stream.message.stamp_s) - recorded.start_stamp_s
        if not options.contains(t):
            if options.end_s is not None and t > options.end_s + LATE_MARGIN_S:
                break
            continue
        offset = (t - origin) / options.speed
        stats.behind_s = max(stats.behind_s, _wait_until(perf0 + offset))
        if stream.driver not in declared:
            bus.declare_alive(stream.driver)
            declared.add(stream.driver)
        msg = dataclasses.replace(stream.message, stamp_s=max(0.0, wall0 + offset))
        bus.publish(stream.key, msg, **stream.parts)
        stats.published[bus.key(stream.key, **stream.parts)] += 1
        stats.first_s = t if math.isnan(stats.first_s) else min(stats.first_s, t)
        stats.last_s = t if math.isnan(stats.last_s) else max(stats.last_s, t)
        if progress is not None and time.perf_counter() >= next_progress:
            next_progress += PROGRESS_PERIOD_S
            progress(stats, t)
    stats.wall_s = time.perf_counter() - perf0
    if not stats.total:
        raise ReplayError(f"{path}: no driver record lies in the window {_window(options)}")
    return stats


def _wait_until(deadline: float) -> float:
    """Sleep until ``deadline`` (s on the perf counter); returns how late it is already (s, >= 0)."""
    late = time.perf_counter() - deadline
    if late < 0.0:
        time.sleep(-late)
        return 0.0
    return late


def _window(options: ReplayOptions) -> str:
    lo = "start" if options.start_s is None else f"{options.start_s:g} s"
    hi = "end" if options.end_s is None else f"{options.end_s:g} s"
    return f"[{lo}, {hi}]"


def drivers_on_bus(session: Any, prefix: str, timeout_s: float = DRIVER_QUERY_S) -> list[str]:
    """The drivers of :data:`REPLAYED_DRIVERS` whose liveliness token is on the bus now."""
    base = f"{prefix}/alive/"
    found = []
    for reply in session.liveliness().get(base + "*", timeout=timeout_s):
        if reply.ok is not None:
            name = str(reply.ok.key_expr)[len(base) :]
            if name in REPLAYED_DRIVERS:
                found.append(name)
    return sorted(set(found))


# ---------------------------------------------------------------------------------------------------
# lockstep


@dataclass
class Comparison:
    """Re-computed outputs of one kind against the recorded ones: how many were compared, how many
    are identical, the first difference (or "")."""

    what: str
    compared: int = 0
    identical: int = 0
    valid: int = 0
    first_difference: str = ""

    def add(self, difference: str) -> None:
        self.compared += 1
        if not difference:
            self.identical += 1
        elif not self.first_difference:
            self.first_difference = difference

    @property
    def ok(self) -> bool:
        return self.compared > 0 and self.identical == self.compared


@dataclass
class LockstepReport:
    """A lockstep replay's comparisons: ``surfaces`` (every field of each SurfaceEstimate but
    ``compute_s``, the measured perception time, and ``seq`` up to a constant offset) and ``scores``
    (score, intensity and frame stamp of each ImageScore; the tilt it carries comes from the control
    loop, which a lockstep replay does not re-run)."""

    surfaces: Comparison
    scores: Comparison
    inputs: Counter[str]
    native: bool = False

    @property
    def ok(self) -> bool:
        return self.surfaces.ok and (self.scores.compared == 0 or self.scores.ok)


def _bits(value: Any) -> bytes:
    """A field value as bytes, for a bit-for-bit comparison (arrays with their dtype and shape)."""
    if isinstance(value, np.ndarray):
        return f"{value.dtype.str}{value.shape}".encode() + np.ascontiguousarray(value).tobytes()
    if isinstance(value, float):
        return struct.pack("<d", value)
    return repr(value).encode()


def field_difference(new: Message, old: Message, names: tuple[str, ...]) -> str:
    """The first of ``names`` whose value differs between two messages, bit for bit, with both
    values (cut short); "" when every one is identical."""
    for name in names:
        a, b = getattr(new, name), getattr(old, name)
        if _bits(a) != _bits(b):
            show = np.array2string if isinstance(a, np.ndarray) else repr
            return f"{name}: {_short(show(a))} re-computed, {_short(show(b))} recorded"
    return ""


def _short(text: str, n: int = 120) -> str:
    text = " ".join(text.split())
    return text if len(text) <= n else text[: n - 3] + "..."


SURFACE_FIELDS = tuple(
    f.name for f in dataclasses.fields(SurfaceEstimate) if f.name not in ("seq", "compute_s")
)
SCORE_FIELDS = ("frame_stamp_s", "score", "intensity")


def owned(msg: Any) -> Any:
    """``msg`` (a message) with each array an owned, aligned copy instead of a view into its payload."""
    arrays = {
        f.name: np.array(getattr(msg, f.name))
        for f in dataclasses.fields(msg)
        if isinstance(getattr(msg, f.name), np.ndarray)
    }
    return dataclasses.replace(msg, **arrays)


class LockstepReplay:
    """Feeds a recording's inputs to a backend core and re-runs perception and scoring (see
    :func:`lockstep_replay`). ``metadata``: the file's metadata records read so far. ``native``: the
    recorded core got the inputs as arrays of their own (the lockstep shell), not as views decoded
    from the bus (the live shell); see :func:`lockstep_replay`."""

    def __init__(self, path: Path, metadata: dict[str, dict[str, str]], *, native: bool) -> None:
        from backend.core import BackendCore

        for name in ("config", "calibration"):
            if name not in metadata:
                raise ReplayError(
                    f"{path} has no {name!r} metadata record: a lockstep replay builds the backend core "
                    "from the configuration and calibration the recording ran with"
                )
        every = metadata.get("recording", {}).get("rgbd_every", "1")
        if every != "1":
            raise ReplayError(
                f"{path} kept one camera frame in {every} (the recorder's rgbd_every): perception cannot "
                "be re-run on frames that were not recorded; a lockstep replay needs rgbd_every=1"
            )
        try:
            cfg = config_from_metadata(metadata["config"])
            calibration = calibration_from_metadata(metadata["calibration"])
        except RecordingError as exc:
            raise ReplayError(f"{path}: {exc}") from None
        self._presets = tempfile.TemporaryDirectory(prefix="omnitilt-replay-")
        self.core = BackendCore(cfg, calibration=calibration, presets_dir=self._presets.name)
        self.report = LockstepReport(
            Comparison("surface estimates"), Comparison("B-mode scores"), Counter(), native=native
        )
        self._frames: collections.deque[RgbdFrame] = collections.deque()
        self._bmodes: collections.deque[BmodeFrame] = collections.deque()
        self._seq_offset: int | None = None

    def close(self) -> None:
        self._presets.cleanup()

    def feed(self, relative: str, msg: Any) -> None:
        """One exact bus record (key relative to the prefix, decoded message), in recorded order."""
        core = self.core
        if self.report.native and isinstance(msg, m.RobotState | RgbdFrame | BmodeFrame):
            msg = owned(msg)
        if relative == keys.ROBOT_STATE.expr:
            self.report.inputs[relative] += 1
            core.on_robot_state(msg, msg.stamp_s)
        elif isinstance(msg, RgbdFrame):
            self.report.inputs["camera/*/rgbd"] += 1
            self._frames.append(msg)
        elif isinstance(msg, BmodeFrame):
            self.report.inputs[relative] += 1
            self._bmodes.append(msg)
        elif isinstance(msg, SurfaceEstimate):
            self._surface(msg)
        elif isinstance(msg, ImageScore):
            self._score(msg)

    def _surface(self, recorded: SurfaceEstimate) -> None:
        """Re-run perception on the camera frames up to the recorded estimate's stamp (the newer frame
        of its pair); frames stamped later wait for a later estimate."""
        while self._frames and self._frames[0].stamp_s <= recorded.stamp_s:
            frame = self._frames.popleft()
            self.core.on_rgbd(frame, frame.stamp_s)
        est = self.core.perceive(recorded.stamp_s)
        report = self.report.surfaces
        where = f"surface seq {recorded.seq} (stamp {recorded.stamp_s:.6f} s)"
        if est is None:
            report.add(f"{where}: no new camera pair to fit")
            return
        report.valid += int(est.valid)
        if self._seq_offset is None:
            self._seq_offset = recorded.seq - est.seq
        difference = field_difference(est, recorded, SURFACE_FIELDS)
        if not difference and recorded.seq - est.seq != self._seq_offset:
            difference = f"seq {est.seq} re-computed: an estimate is missing from the recording before it"
        report.add(f"{where}: {difference}" if difference else "")

    def _score(self, recorded: ImageScore) -> None:
        """Re-score the B-mode frame the recorded score was taken on (the newest up to its stamp)."""
        while self._bmodes and self._bmodes[0].stamp_s <= recorded.frame_stamp_s:
            frame = self._bmodes.popleft()
            self.core.on_bmode(frame, frame.stamp_s)
        sc = self.core.score(recorded.stamp_s)
        where = f"score seq {recorded.seq} (frame stamp {recorded.frame_stamp_s:.6f} s)"
        if sc is None:
            self.report.scores.add(f"{where}: no new B-mode frame to score")
            return
        difference = field_difference(sc, recorded, SCORE_FIELDS)
        self.report.scores.add(f"{where}: {difference}" if difference else "")


def _bus_records(path: Path) -> Iterator[tuple[RecordReader, str, Any]]:
    """(reader, key relative to the prefix, decoded message) of every exact bus record that decodes."""
    reader = RecordReader(path)
    for rec in reader:
        prefix = prefix_of(reader.metadata) + "/"
        if rec.message_encoding != RAW_ENCODING or not rec.topic.startswith(prefix):
            continue
        try:
            msg: Message = decode(rec.data)
        except MessageError:
            continue
        yield reader, rec.topic[len(prefix) :], msg


def lockstep_replay(path: str | Path) -> LockstepReport:
    """Re-run perception and scoring on a recording's inputs, deterministically, and compare.

    A fresh backend core, built from the file's ``config`` and ``calibration`` records, gets every
    recorded robot state in the recorded order; at each recorded surface estimate it is handed the
    camera frames stamped up to that estimate's stamp and fits the newest pair, at each recorded
    score the B-mode frames up to its frame stamp and scores the newest; each result is compared
    with the recorded one (:class:`LockstepReport`). Identical results need the recording to hold
    every camera frame (``rgbd_every`` 1) and to start with the backend: a backend recorded from
    mid-session carries state from before the file (its online camera stamp-lag estimate, its
    normal filter), which a fresh core does not have.

    The inputs reach the core in the form the recorded backend had them: a decoded message's arrays
    are views into its payload, some of them not aligned to their element size (it depends on the
    header's length), and numpy computes with unaligned arrays on another path (no BLAS), whose sums
    differ in the last bit. A recording on a simulated clock (driver stamps below LIVE_STAMP_MIN_S)
    comes from the lockstep shell, whose core got the twin's own arrays: the replay gives it owned,
    aligned copies. One on Unix time comes from the live shell, which decodes from the bus: the
    replay gives it the decoded views of the same payload bytes.

    Raises ReplayError for a file without the records this needs (names what is missing).
    """
    path = Path(path)
    native = inspect(path).start_stamp_s < LIVE_STAMP_MIN_S
    replayer: LockstepReplay | None = None
    try:
        for reader, relative, msg in _bus_records(path):
            if replayer is None:
                replayer = LockstepReplay(path, reader.metadata, native=native)
            replayer.feed(relative, msg)
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    finally:
        if replayer is not None:
            replayer.close()
    assert replayer is not None  # inspect() found a driver record
    if not replayer.report.surfaces.compared:
        raise ReplayError(
            f"{path} has no backend/surface records: there is no recorded estimate to reproduce"
        )
    return replayer.report


def render_report(path: Path, report: LockstepReport) -> str:
    """The comparison summary for people."""
    s, c = report.surfaces, report.scores
    inputs = ", ".join(f"{k} {n}" for k, n in sorted(report.inputs.items()))
    origin = "the lockstep shell's own arrays" if report.native else "views decoded from the bus, as live"
    lines = [
        f"lockstep replay of {path}: a backend core with the recording's configuration and calibration",
        f"inputs as          {origin}",
        f"inputs fed         {inputs}",
        f"surface estimates  {s.compared} re-computed ({s.valid} valid), {s.identical} identical bit for bit "
        "(every field but compute_s)",
        f"B-mode scores      {c.compared} re-computed, {c.identical} identical bit for bit "
        "(score, intensity, frame stamp)",
    ]
    for comp in (s, c):
        if comp.first_difference:
            lines.append(f"first difference in the {comp.what}: {comp.first_difference}")
    lines.append("reproduced exactly" if report.ok else "NOT reproduced")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# command line


def _progress(stats: ReplayStats, t_s: float) -> None:
    print(
        f"omnitilt replay: at {t_s:7.2f} s of the recording, {stats.total} messages published"
        f" ({stats.behind_s * 1000:.0f} ms behind at most)",
        file=sys.stderr,
        flush=True,
    )


def _summary(stats: ReplayStats) -> str:
    per_key = ", ".join(f"{k} {n}" for k, n in sorted(stats.published.items()))
    lines = [
        f"omnitilt replay: done: {stats.total} messages from {stats.first_s:.2f} to {stats.last_s:.2f} s "
        f"of the recording in {stats.wall_s:.2f} s ({stats.behind_s * 1000:.0f} ms behind at most)",
        f"  {per_key}",
    ]
    if stats.undecodable:
        lines.append(f"  {stats.undecodable} driver records did not decode and were left out")
    return "\n".join(lines)


def run_live(path: Path, options: ReplayOptions, hub: str | None) -> int:
    """Replay onto the bus at ``hub``; returns the exit code (errors on stderr)."""
    from bus.session import Bus, open_session

    recorded = inspect(path)
    if recorded.rgbd_every != 1:
        print(
            f"omnitilt replay: {path} kept one camera frame in {recorded.rgbd_every}: a backend gets "
            f"the cameras at 1/{recorded.rgbd_every} of their rate and will hold on a stale view",
            file=sys.stderr,
        )
    with open_session(hub) as session:
        bus = Bus(session)
        try:
            time.sleep(SETTLE_S)
            busy = drivers_on_bus(session, bus.prefix)
            if busy:
                tokens = ", ".join(f"alive/{n}" for n in busy)
                print(
                    f"omnitilt replay: drivers are on this bus already ({tokens}): replayed streams would "
                    "mix with theirs, and a backend would command a live arm from recorded states; stop "
                    "them or replay onto another --bus",
                    file=sys.stderr,
                )
                return 1
            print(
                f"omnitilt replay: {path} from {_window(options)} at speed {options.speed:g} on {bus.prefix}/",
                file=sys.stderr,
                flush=True,
            )
            stats = replay(path, bus, options, progress=_progress)
        finally:
            bus.close()
    print(_summary(stats), file=sys.stderr)
    return 0


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="omnitilt replay",
        description="Publish a recording's driver streams back onto the bus on their recorded timing, "
        "or (--lockstep) re-run perception and scoring on them and compare with the recorded outputs.",
    )
    parser.add_argument("file", help="an MCAP recording (omnitilt record / record_start)")
    parser.add_argument(
        "--speed", type=float, default=1.0, help=f"replay rate, (0, {MAX_SPEED:g}] (default 1)"
    )
    parser.add_argument(
        "--from",
        dest="start",
        type=float,
        default=None,
        metavar="S",
        help="start, s after the recording's start",
    )
    parser.add_argument(
        "--to", dest="end", type=float, default=None, metavar="S", help="end, s after the recording's start"
    )
    parser.add_argument("--bus", default=os.environ.get("OMNITILT_BUS"), help="zenoh hub endpoint")
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="re-run perception and scoring on the recorded inputs (no bus) and compare, bit for bit",
    )
    args = parser.parse_args(argv)
    path = Path(args.file)
    try:
        if args.lockstep:
            flags = (
                ("--speed", args.speed != 1.0),
                ("--from", args.start is not None),
                ("--to", args.end is not None),
            )
            given = [name for name, set_ in flags if set_]
            if given:
                raise ReplayError(f"--lockstep re-runs the whole file; {', '.join(given)} do not apply to it")
            report = lockstep_replay(path)
            print(render_report(path, report))
            return 0 if report.ok else 1
        return run_live(path, ReplayOptions(args.speed, args.start, args.end), args.bus)
    except ReplayError as exc:
        print(f"omnitilt replay: {exc}", file=sys.stderr)
        return 2
