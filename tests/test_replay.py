"""``omnitilt replay``: a real twin recording (a lockstep run whose devices and backend core publish
onto a loopback bus as the live processes do, recorded by the real Recorder with every camera frame)
is published back through zenoh with its counts, order and timing, re-run in lockstep to the same
surface estimates and scores bit for bit, and every unusable file or option is refused by name."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backend.core import BackendCore
from backend.lockstep import Lockstep, LockstepConfig
from backend.recorder import McapRecording, Recorder, flat_metadata
from bus import keys
from bus import messages as m
from bus.session import Bus, open_session
from drivers.twin import Twin, load_scenario
from omnitilt.cli import COMMANDS
from omnitilt.recordings import RAW_ENCODING, scan
from omnitilt.replay import ReplayOptions, main, replay
from tests.conftest import poll_until

SIM_S = 1.5  # simulated seconds recorded: ≈ 45 camera pairs, 1500 robot states, 37 B-mode frames
DRIVER_KEYS = {  # what a replay publishes: the driver streams of the key table
    f"{keys.PREFIX}/{k}"
    for k in (
        "camera/left/rgbd",
        "camera/right/rgbd",
        "robot/state",
        "robot/state_low",
        "ultrasound/bmode",
        "sim/truth",
    )
}


class PublishingCore(BackendCore):
    """A backend core that publishes what it is given and what it computes, as the drivers and the
    live backend do: robot states (every 10th on state_low), camera frames, B-mode frames, surfaces,
    scores and commands; ``sent`` counts them per relative key."""

    def __init__(self, bus: Bus, **kw: Any) -> None:
        super().__init__(**kw)
        self.bus = bus
        self.sent: defaultdict[str, int] = defaultdict(int)

    def _put(self, key: keys.Key, msg: m.Message, **parts: str) -> None:
        self.bus.publish(key, msg, **parts)
        self.sent[key.expr.format(**parts)] += 1

    def on_robot_state(self, state: m.RobotState, now_s: float) -> None:
        self._put(keys.ROBOT_STATE, state)
        if state.seq % 10 == 0:
            self._put(keys.ROBOT_STATE_LOW, state)
        super().on_robot_state(state, now_s)

    def on_rgbd(self, frame: m.RgbdFrame, now_s: float) -> None:
        self._put(keys.CAMERA_RGBD, frame, camera_id=frame.camera_id)
        super().on_rgbd(frame, now_s)

    def on_bmode(self, frame: m.BmodeFrame, now_s: float) -> None:
        self._put(keys.BMODE, frame)
        super().on_bmode(frame, now_s)

    def perceive(self, now_s: float) -> m.SurfaceEstimate | None:
        est = super().perceive(now_s)
        if est is not None:
            self._put(keys.SURFACE, est)
        return est

    def score(self, now_s: float) -> m.ImageScore | None:
        sc = super().score(now_s)
        if sc is not None:
            self._put(keys.SCORE, sc)
        return sc

    def control_step(self, now_s: float) -> m.JointVelocityCommand:
        cmd = super().control_step(now_s)
        if cmd.seq % 10 == 0:
            self._put(keys.ROBOT_COMMAND, cmd)
        return cmd


def record_twin(directory: Path, endpoint: str) -> tuple[Path, dict[str, int]]:
    """A twin recording: flat scene, bench profile, seed 1, probe 10 mm above the plate, the core
    enabled and approaching for SIM_S simulated seconds; returns its path and the counts published."""
    twin = Twin(load_scenario("flat", ["seed=1"], profile="bench"))
    twin.place_probe(standoff_m=0.01)
    with open_session(endpoint) as rec_session, open_session(endpoint) as pub_session:
        bus = Bus(pub_session)
        core = PublishingCore(bus, presets_dir=directory / "presets")
        rec = Recorder(
            rec_session,
            keys.PREFIX,
            directory,
            rgbd_every=1,
            calibration=core.calibration,
            metadata={"config": flat_metadata(core.cfg)},
        )
        path = Path(rec.start("twin", scenario={"name": "flat", "profile": "bench"})["path"])
        time.sleep(0.5)  # the recorder's subscriber reaches the publisher
        ls = Lockstep(twin, core, LockstepConfig())
        for _ in range(round(0.3 / ls.dt)):
            ls.step()
        assert ls.command("enable").accepted and ls.command("approach").accepted
        for _ in range(round((SIM_S - 0.3) / ls.dt)):
            ls.step()
        total = sum(core.sent.values())
        assert poll_until(lambda: rec.info()["messages"] >= total and rec.info()["queued"] == 0, 10.0)
        info = rec.stop()
        bus.close()
    assert info["dropped"] == 0, info
    return path, dict(core.sent)


@pytest.fixture(scope="module")
def twin_recording(tmp_path_factory) -> tuple[Path, dict[str, int]]:
    from tests.conftest import free_port

    return record_twin(tmp_path_factory.mktemp("replay"), f"tcp/127.0.0.1:{free_port()}")


def driver_records(path: Path) -> tuple[dict[str, list[m.Message]], list[tuple[str, float]]]:
    """The recorded driver messages per full key, and (key, stamp) of each in file order."""
    out: dict[str, list[m.Message]] = defaultdict(list)
    order = []
    for r in scan(path).records:
        if r.message_encoding == RAW_ENCODING and r.topic in DRIVER_KEYS:
            msg = m.decode(r.data)
            out[r.topic].append(msg)
            order.append((r.topic, msg.stamp_s))
    return out, order


def test_the_recording_holds_what_was_published(twin_recording):
    path, sent = twin_recording
    topics = scan(path).topics()
    for key, n in sent.items():
        assert topics.get(f"{keys.PREFIX}/{key}") == n, (key, n, topics.get(f"{keys.PREFIX}/{key}"))
    assert sent["camera/left/rgbd"] >= 40 and sent["backend/surface"] >= 40 and sent["backend/score"] >= 30


def test_lockstep_replay_reproduces_the_surfaces_and_scores_bit_for_bit(twin_recording, capsys):
    path, sent = twin_recording
    assert COMMANDS["replay"][0] == "omnitilt.replay"
    wall = time.perf_counter()
    assert main([str(path), "--lockstep"]) == 0, capsys.readouterr()
    wall = time.perf_counter() - wall
    out = capsys.readouterr().out
    print(f"\n{out}\nlockstep replay {wall:.2f} s wall")
    n, scores = sent["backend/surface"], sent["backend/score"]
    assert f"surface estimates  {n} re-computed" in out and f"{n} identical bit for bit" in out
    assert f"B-mode scores      {scores} re-computed, {scores} identical" in out
    assert "reproduced exactly" in out


def rewrite(src: Path, dst: Path, change) -> None:
    """Copy a recording's exact bus records and metadata, each message through ``change(key, msg)``."""
    found = scan(src)
    with open(dst, "wb") as f:
        rec = McapRecording(f, prefix=keys.PREFIX, metadata=found.metadata)
        for r in found.records:
            if r.message_encoding == RAW_ENCODING:
                msg = change(r.topic, m.decode(r.data))
                rec.write(r.topic, msg.encode(), r.log_time_ns)
        rec.finish()


def test_lockstep_replay_finds_one_changed_bit(twin_recording, tmp_path, capsys):
    path, _ = twin_recording
    estimates = [msg for key, msg in _bus(path) if key.endswith("backend/surface") and msg.valid]
    target = estimates[len(estimates) // 2].seq

    def nudge(key: str, msg: m.Message) -> m.Message:
        if isinstance(msg, m.SurfaceEstimate) and msg.seq == target:
            n = msg.normal_b.copy()
            n[2] = np.nextafter(n[2], 2.0)  # one unit in the last place
            return dataclasses.replace(msg, normal_b=n)
        return msg

    changed = tmp_path / "changed.mcap"
    rewrite(path, changed, nudge)
    assert main([str(changed), "--lockstep"]) == 1
    out = capsys.readouterr().out
    assert f"surface seq {target} " in out and "normal_b" in out and "NOT reproduced" in out

    found = scan(path)
    md = {**found.metadata, "recording": {**found.metadata["recording"], "rgbd_every": "10"}}
    sub = tmp_path / "sub.mcap"
    with open(sub, "wb") as f:
        rec = McapRecording(f, prefix=keys.PREFIX, metadata=md)
        for r in found.records[:2000]:
            if r.message_encoding == RAW_ENCODING:
                rec.write(r.topic, r.data, r.log_time_ns)
        rec.finish()
    assert main([str(sub), "--lockstep"]) == 2
    assert "one camera frame in 10" in capsys.readouterr().err


def _bus(path: Path):
    for r in scan(path).records:
        if r.message_encoding == RAW_ENCODING:
            yield r.topic, m.decode(r.data)


def test_replay_publishes_the_driver_streams_on_their_timing(twin_recording, bus_endpoint):
    path, _ = twin_recording
    recorded, order = driver_records(path)
    start = order[0][1]  # the recording's start: its first driver record's stamp
    lo, hi, speed = 0.4, 1.4, 2.0
    expected = {key: [x for x in msgs if lo <= x.stamp_s - start <= hi] for key, msgs in recorded.items()}
    # in the recorded order, each waits for its own stamp: one that came after a later-stamped record
    # (a camera frame delivered after the robot states of its delivery latency) is that much late
    due: dict[str, list[float]] = defaultdict(list)
    newest = -math.inf
    for key, stamp in order:
        if lo <= stamp - start <= hi:
            newest = max(newest, stamp)
            due[key].append((newest - stamp) / speed)
    got: dict[str, list[tuple[float, m.Message]]] = defaultdict(list)
    alive: dict[str, bool] = {}
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        arrival = time.time()
        with lock:
            got[str(sample.key_expr)].append((arrival, m.decode(sample.payload.to_bytes())))

    with open_session(bus_endpoint) as s, open_session(bus_endpoint) as replay_session:
        bus = Bus(s)
        sub = s.declare_subscriber(f"{keys.PREFIX}/**", on_sample)
        bus.watch_alive(lambda name, up: alive.__setitem__(name, up))
        player = Bus(replay_session)
        time.sleep(0.5)  # the two sessions see each other's subscriptions
        stats = replay(path, player, ReplayOptions(speed, lo, hi))
        want = sum(map(len, expected.values()))
        assert poll_until(lambda: sum(map(len, got.values())) >= want, 10.0), (
            {
                k: (
                    len(got[k]),
                    len(v),
                    [x.seq for _, x in got[k][:1]],
                    [x.seq for _, x in got[k][-1:]],
                    v[0].seq,
                    v[-1].seq,
                )
                for k, v in expected.items()
            },
            stats.behind_s,
        )
        player.close()  # after every message has arrived: closing undeclares the publishers
        assert poll_until(lambda: alive and not any(alive.values()), 5.0), alive  # tokens withdrawn
        sub.undeclare()
        bus.close()
    behind = stats.behind_s  # the longest the replay published after a due time (a loaded machine)
    print(f"\nreplayed {stats.total} messages in {stats.wall_s:.2f} s, {behind * 1000:.0f} ms behind at most")
    assert set(alive) == {"robot", "camera-left", "camera-right", "ultrasound"}
    assert set(got) == {k for k, v in expected.items() if v}, sorted(got)  # no command, no backend/*
    assert stats.published == Counter({k: len(v) for k, v in expected.items() if v})
    for key, want in expected.items():
        have = got[key]
        assert len(have) == len(want), (key, len(have), len(want))
        assert [x.seq for _, x in have] == [x.seq for x in want], key  # every one, in order
        rec_t = np.array([x.stamp_s for x in want])
        new_t = np.array([x.stamp_s for _, x in have])
        arrival = np.array([a for a, _ in have])
        # stamped anew on the wall clock at 1/speed of the recorded spacing (µs: rounding of ≈ 1.7e9 s)
        np.testing.assert_allclose(np.diff(new_t), np.diff(rec_t) / speed, atol=2e-6)
        # arrival − stamp is the recorded lateness (scaled), plus what the replay and the bus add
        extra = arrival - new_t - np.array(due[key])
        figures = np.round(np.percentile(extra, [0, 50, 90, 100]) * 1000, 1)
        print(
            f"{key}: {len(have)} messages, arrival beyond the recorded lateness min/p50/p90/max {figures} ms"
        )
        # never before its time; after it by no more than the replay fell behind and the bus takes
        assert extra.min() > -0.002 and extra.max() < behind + 0.05, (key, figures)
        middle = len(have) // 2  # the payload is the recorded one
        fields = [f.name for f in dataclasses.fields(want[middle]) if f.name != "stamp_s"]
        assert all(_same(getattr(have[middle][1], f), getattr(want[middle], f)) for f in fields), key


def _same(a: Any, b: Any) -> bool:
    return np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b


def test_replay_refuses_a_bus_with_drivers_of_its_own(twin_recording, bus_endpoint, capsys):
    path, _ = twin_recording
    with open_session(bus_endpoint) as s:
        bus = Bus(s)
        bus.declare_alive("robot")
        assert main([str(path), "--bus", bus_endpoint]) == 1
        bus.close()
    assert "alive/robot" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--speed", "0"], "--speed 0.0 must lie in (0, 20]"),
        (["--speed", "nan"], "--speed nan"),
        (["--speed", "50"], "--speed 50.0 must lie in (0, 20]"),
        (["--from", "-1"], "--from -1.0 must be a finite number of seconds >= 0"),
        (["--from", "2", "--to", "1"], "--to 1.0 must be after --from 2.0"),
        (["--from", "100"], "no driver record lies in the window [100 s, end]"),
        (["--lockstep", "--speed", "2"], "--speed do not apply"),
    ],
)
def test_bad_options_are_refused_by_name(twin_recording, bus_endpoint, capsys, argv, says):
    path, _ = twin_recording
    assert main([str(path), "--bus", bus_endpoint, *argv]) == 2
    assert says in capsys.readouterr().err


def test_unusable_files_are_refused_by_name(tmp_path, capsys):
    missing = tmp_path / "nothing.mcap"
    assert main([str(missing)]) == 2
    assert f"{missing} does not exist" in capsys.readouterr().err

    text = tmp_path / "text.mcap"
    text.write_text("not a recording\n")
    assert main([str(text)]) == 2
    assert "not an MCAP recording" in capsys.readouterr().err

    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel(topic="/chatter", message_encoding="json", schema_id=0)
        w.add_message(ch, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    assert main([str(foreign)]) == 2
    assert f"{foreign} has no omnitilt-otm1 records" in capsys.readouterr().err

    backend_only = tmp_path / "backend.mcap"
    with open(backend_only, "wb") as f:
        rec = McapRecording(f, prefix=keys.PREFIX)
        ev = m.Event(seq=1, stamp_s=1.0, kind="transition", text="idle → approach")
        rec.write(f"{keys.PREFIX}/backend/event", ev.encode(), 1)
        rec.finish()
    assert main([str(backend_only), "--lockstep"]) == 2
    err = capsys.readouterr().err
    assert "has no driver stream" in err and "omnitilt/backend/event" in err
