"""The live backend shell: the :class:`~backend.core.BackendCore` driven by zenoh and the wall clock.

Threads (one process):

- zenoh callbacks hand each message to the core (``on_*``) with its arrival time and wake workers;
- a perception worker runs ``core.perceive`` on each new camera pair and publishes the surface;
- a scoring worker runs ``core.score`` on each new B-mode frame and publishes the score;
- a status worker publishes ``ControlStatus`` (20 Hz) and the core's events, and summarises the loop
  statistics at 2 Hz (they are incremental histograms: adding a period costs a few µs);
- the main thread runs the fixed-rate control loop (default 1 kHz): ``core.control_step`` → publish
  the joint-velocity command, and measures its own period, jitter and camera-to-command latency.

The interpreter's thread switch interval is shortened so the control thread gets the GIL back
within a fraction of a control period while perception computes.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from typing import Any

import numpy as np

from backend.console_info import console_entries
from backend.core import BackendCore
from backend.loopstats import LoopStats
from backend.recorder import Recorder, RecorderError, flat_metadata
from bus import keys
from bus.lifecycle import announce_ready, compute_priority, request_realtime, shutdown_event
from bus.messages import Command, CommandReply, to_dict
from bus.session import Bus, open_session

log = logging.getLogger("omnitilt.backend")

STATUS_HZ = 20.0
LOOP_STATS_EVERY = 10  # status ticks per loop-statistics summary (2 Hz)
SPIN_MARGIN_S = 1e-4  # the control loop spins (instead of sleeping) this long before each deadline
MAX_LAG_PERIODS = 10  # further behind than this, the control loop drops the missed periods
CONTROL_RT_PRIORITY = 50  # SCHED_FIFO priority of the control loop thread (kernel IRQ threads run at 50)


MIN_YIELD_S = 5e-5  # a real-time loop sleeps at least this long every period, even when late


def _sleep_until(deadline: float, clock: Any, spin_s: float = SPIN_MARGIN_S) -> None:
    """Return at ``deadline`` (s on ``clock``): sleep until ``spin_s`` before it, spin the rest."""
    rest = deadline - clock() - spin_s
    if rest > 0.0:
        time.sleep(rest)
    while clock() < deadline:
        pass


def _yield_until(deadline: float, clock: Any) -> None:
    """Sleep until ``deadline`` (s on ``clock``) and at least ``MIN_YIELD_S``: a real-time thread that is
    late must still give the core (and the interpreter lock) away once a period, or it would starve the
    perception and bus threads it depends on."""
    time.sleep(max(deadline - clock(), MIN_YIELD_S))


class BackendService:
    """Wires a BackendCore to a Bus. ``run(stop)`` blocks in the control loop until ``stop`` is set."""

    def __init__(
        self, core: BackendCore, bus: Bus, *, control_hz: float = 1000.0, record_dir: str = "runs"
    ) -> None:
        if not 50.0 <= control_hz <= 2000.0:
            raise ValueError(f"control rate {control_hz} Hz is outside 50–2000 Hz")
        self.core = core
        self.bus = bus
        self.period = 1.0 / control_hz
        self.stats = LoopStats(self.period)
        self.recorder = Recorder(
            bus.session,
            bus.prefix,
            record_dir,
            calibration=core.calibration,
            metadata={"config": flat_metadata(core.cfg)},
        )
        self._camera_new = threading.Event()
        self._bmode_new = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # inputs ------------------------------------------------------------------------------------
    def _wire(self) -> None:
        core, bus = self.core, self.bus

        def on_rgbd(msg: Any) -> None:
            core.on_rgbd(msg, time.time())
            self._camera_new.set()

        def on_bmode(msg: Any) -> None:
            core.on_bmode(msg, time.time())
            self._bmode_new.set()

        bus.subscribe(keys.CAMERA_RGBD, on_rgbd, camera_id="*")
        bus.subscribe(keys.ROBOT_STATE, lambda m: core.on_robot_state(m, time.time()))
        bus.subscribe(keys.BMODE, on_bmode)
        bus.subscribe(keys.TELEOP, lambda m: core.on_teleop(m, time.time()))
        bus.watch_alive(lambda name, up: core.on_liveliness(name, up, time.time()))
        bus.serve(keys.COMMAND, self.handle_command)
        bus.declare_alive("backend")

    def handle_command(self, cmd: Command) -> CommandReply:
        now = time.time()
        if cmd.name == "status":
            data = to_dict(self.core.status(now, reply=True))
            data["dropped"] = dict(self.bus.dropped)
            data["unauthorized"] = dict(self.bus.unauthorized)
            data["recording"] = self.recorder.info()
            bmode = self.core.bmode_frame
            data.update(console_entries(self.core.cfg, None if bmode is None else bmode.fan))
            return CommandReply(name="status", accepted=True, state=str(data.get("state", "")), data=data)
        if cmd.name in ("record_start", "record_stop"):
            scenario = cmd.args.get("scenario")
            if scenario is not None and not isinstance(scenario, dict):
                return CommandReply(
                    name=cmd.name, accepted=False, reason=f"scenario must be an object, got {scenario!r}"
                )
            try:
                info = (
                    self.recorder.start(
                        str(cmd.args.get("name", "")),
                        scenario=scenario,
                        rgbd_every=cmd.args.get("rgbd_every"),
                    )
                    if cmd.name == "record_start"
                    else self.recorder.stop()
                )
            except RecorderError as exc:
                return CommandReply(name=cmd.name, accepted=False, reason=str(exc))
            return CommandReply(name=cmd.name, accepted=True, data=info)
        return self.core.command(cmd, now)

    # workers -----------------------------------------------------------------------------------
    def _worker(self, name: str, wake: threading.Event, work: Any) -> None:
        compute_priority()  # below the control loop and the bus threads, above the rest of the machine
        while not self._stop.is_set():
            if not wake.wait(0.1):
                continue
            wake.clear()
            try:
                work()
            except Exception:
                log.exception("%s worker step failed", name)

    def _perceive(self) -> None:
        est = self.core.perceive(time.time())
        if est is not None:
            self.bus.publish(keys.SURFACE, est)

    def _score(self) -> None:
        sc = self.core.score(time.time())
        if sc is not None:
            self.bus.publish(keys.SCORE, sc)

    def _status_loop(self) -> None:
        compute_priority()
        next_t = time.monotonic()
        tick = 0
        while not self._stop.is_set():
            next_t += 1.0 / STATUS_HZ
            try:
                if tick % LOOP_STATS_EVERY == 0:
                    self.core.set_loop_stats(self.stats.summary())
                tick += 1
                self.bus.publish(keys.STATUS, self.core.status(time.time()))
                for ev in self.core.drain_events():
                    self.bus.publish(keys.EVENT, ev)
                    log.info("event %s: %s", ev.kind, ev.text)
            except Exception:
                log.exception("status publication failed")
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start_workers(self) -> None:
        self._wire()
        for name, target in (
            ("perception", lambda: self._worker("perception", self._camera_new, self._perceive)),
            ("scoring", lambda: self._worker("scoring", self._bmode_new, self._score)),
            ("status", self._status_loop),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    # control loop ------------------------------------------------------------------------------
    def run(self, stop: threading.Event, *, rt_priority: int | None = CONTROL_RT_PRIORITY) -> None:
        """Fixed-rate control loop in the calling thread until ``stop`` is set, then a final zero command.

        Pacing: each period ends at a deadline on the monotonic clock; the loop sleeps until
        ``SPIN_MARGIN_S`` before it and spins the rest (a timer wake-up lands tens of µs late), and a loop
        more than ``MAX_LAG_PERIODS`` behind (a stalled machine) restarts its deadlines from now instead
        of running the missed periods back to back. With ``rt_priority`` the calling thread asks for
        real-time scheduling (SCHED_FIFO at that priority, 1–99) so that the rest of the machine cannot
        delay its wake-ups; a real-time thread wakes on time (no timer slack), so it does not spin (a
        spin holds the GIL that perception needs), and it sleeps at least ``MIN_YIELD_S`` every period
        even when late, so it can never monopolise a core. Where real-time scheduling is not permitted the loop
        says so in the log and in the loop statistics (``rt_priority`` 0), runs at normal priority and
        spins.
        """
        self.stats.rt_priority = request_realtime(rt_priority, "the control loop") if rt_priority else 0
        period = self.period
        clock = time.perf_counter
        core, publish, stats = self.core, self.bus.publish, self.stats
        next_t = last = clock()
        while not stop.is_set():
            start = clock()
            now = time.time()
            cmd = core.control_step(now)
            publish(keys.ROBOT_COMMAND, cmd)
            done = clock()
            stats.add(
                start - last, done - start, now - cmd.source_stamp_s if cmd.source_stamp_s > 0 else None
            )
            last = start
            next_t += period
            if done - next_t > MAX_LAG_PERIODS * period:
                next_t = done  # fell far behind (machine stalled): do not try to catch up
            if self.stats.rt_priority:
                _yield_until(next_t, clock)
            else:
                _sleep_until(next_t, clock)
        self._stop.set()
        final = self.core.control_step(time.time())
        self.bus.publish(
            keys.ROBOT_COMMAND, type(final)(seq=final.seq, stamp_s=final.stamp_s, dq=np.zeros(7))
        )
        for t in self._threads:
            t.join(timeout=2.0)
        self.recorder.stop_if_running()


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="omnitilt backend", description="Run the backend control process.")
    parser.add_argument("--bus", default=os.environ.get("OMNITILT_BUS"), help="zenoh hub endpoint")
    parser.add_argument("--config", default=None, help="backend configuration TOML file")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="configuration override"
    )
    parser.add_argument("--control-hz", type=float, default=1000.0, help="control loop rate (Hz)")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=CONTROL_RT_PRIORITY,
        help="SCHED_FIFO priority of the control loop (1-99; 0 = normal scheduling)",
    )
    parser.add_argument("--record-dir", default="runs", help="where record_start writes recordings")
    parser.add_argument("--presets-dir", default=None, help="where view presets are saved")
    parser.add_argument(
        "--calibration",
        default=None,
        metavar="FILE",
        help="wrist calibration file (default: the newest versioned file in static/calibration/, else default.json)",
    )
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    from backend.config import load_config

    try:
        cfg = load_config(args.config, args.set)
        if not 0 <= args.rt_priority <= 99:
            raise ValueError(f"--rt-priority must be 0 (normal scheduling) or 1-99, got {args.rt_priority}")
    except ValueError as exc:
        print(f"omnitilt backend: {exc}", file=sys.stderr)
        return 2
    sys.setswitchinterval(2e-4)
    stop = shutdown_event()
    from bus.calibration import CalibrationError, load_calibration, newest_calibration_path

    try:
        calibration = load_calibration(args.calibration or newest_calibration_path())
    except CalibrationError as exc:
        print(f"omnitilt backend: {exc}", file=sys.stderr)
        return 2
    logging.getLogger("omnitilt.backend").info("calibration %s", calibration.source)
    core = BackendCore(cfg, presets_dir=args.presets_dir, calibration=calibration)
    if args.rt_priority:  # before the session: zenoh's threads, which deliver the inputs, inherit it
        request_realtime(args.rt_priority, "the backend's control loop and bus threads")
    try:
        session = open_session(args.bus)
    except ValueError as exc:  # an endpoint or a credential file refused
        print(f"omnitilt backend: {exc}", file=sys.stderr)
        return 2
    with session:
        bus = Bus(session)
        if bus.credentials is not None:
            log.info("commands: only those signed by the console or the command line are served")
        service = BackendService(core, bus, control_hz=args.control_hz, record_dir=args.record_dir)
        service.start_workers()
        announce_ready("backend", f"control {args.control_hz:.0f} Hz on {bus.prefix}/robot/command")
        try:
            service.run(stop, rt_priority=args.rt_priority or None)
        finally:
            bus.close()
    return 0
