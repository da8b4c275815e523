"""``omnitilt bench faults``: inject every fault into the whole system while the probe presses on the
twin's patient, and measure how the system gets the probe off and comes back.

The system is ``omnitilt sim`` (each twin device, the backend and the console in their own processes;
the launcher restarts a process that exits). A monitor on the bus records every robot command, the
twin's ground truth (true contact force, 100 Hz), the robot driver's mode (its reflex), the backend's
events and status. For each fault: bring the probe into contact and tracking, hold 2 s, inject the
fault, observe, then recover (wait for restarted processes, ``reset`` when the backend is in a fault,
re-approach for the next). Measured per fault:

- ``first_zero_ms``: from the injection to the first all-zero joint velocity command the backend sends
  (or, when the backend itself is the fault, to the robot driver's reflex reacting, from its mode);
- ``reflex_ms``: from the injection to the robot driver's reflex reacting (when it does);
- ``off_ms``: from the injection until the true force is below 1 N (the probe off the skin);
- ``peak_n``: the largest true force after the injection;
- ``moved_after_stop``: a non-zero command after the first zero one and before the reset (must be no);
- ``recovery``: what came back and when (a restarted process, the reset, contact again).

Faults: kill -9 and SIGSTOP (3 s) of each process, a spoofed absurd robot state on the bus, a flood of
camera frames, a CPU hog on every core, and no fault at all. Over the whole run the true force must
never exceed the hard limit, nor twice the setpoint for more than 0.5 s.

Run: ``omnitilt bench faults [--scenario flat] [--only NAME ...] [--json PATH] [--markdown]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HARD_LIMIT_N = 25.0  # the contact force that must never be reached
OFF_N = 1.0  # below this true force the probe is off the skin
SETPOINT_N = 7.0
TWICE_SETPOINT_MAX_S = 0.5
STOP_S = 3.0  # how long a SIGSTOP lasts
OBSERVE_S = 6.0  # how long after the injection the reaction is watched
PROCESSES = ("backend", "twin-cameras", "twin-ultrasound", "twin-robot", "console")


@dataclass
class Monitor:
    """Everything the bench needs from the bus, with arrival times on the monotonic clock."""

    commands: list[tuple[float, float]] = field(default_factory=list)  # (t, max |dq|)
    truth: list[tuple[float, float]] = field(default_factory=list)  # (t, true force N)
    modes: list[tuple[float, str]] = field(default_factory=list)  # robot driver mode changes
    events: list[tuple[float, str, str]] = field(default_factory=list)  # (t, kind, text)
    lock: threading.Lock = field(default_factory=threading.Lock)
    _mode: str = "ok"

    def attach(self, bus: Any, *, commands: bool = True) -> None:
        """Subscribe on ``bus``; without ``commands`` the 1 kHz robot commands are not followed (a
        process that cannot keep up with them on a loaded machine would see everything else late)."""
        from bus import keys

        def on_command(msg: Any) -> None:
            with self.lock:
                self.commands.append((time.monotonic(), float(np.max(np.abs(msg.dq)))))

        def on_truth(msg: Any) -> None:
            with self.lock:
                self.truth.append((time.monotonic(), float(msg.force_n)))

        def on_state(sample: Any) -> None:
            from bus.messages import MessageError, RobotState, decode

            try:
                mode = decode(sample.payload.to_bytes(), RobotState).mode
            except MessageError:
                return
            if mode != self._mode:
                with self.lock:
                    self._mode = mode
                    self.modes.append((time.monotonic(), mode))

        def on_event(ev: Any) -> None:
            with self.lock:
                self.events.append((time.monotonic(), ev.kind, ev.text))

        if commands:
            bus.subscribe(keys.ROBOT_COMMAND, on_command)
        bus.subscribe(keys.TRUTH, on_truth)
        bus.subscribe(keys.EVENT, on_event)
        self._state_sub = bus.session.declare_subscriber(bus.key(keys.ROBOT_STATE_LOW), on_state)

    def since(self, t0: float) -> tuple[list[Any], list[Any], list[Any], list[Any]]:
        with self.lock:
            return (
                [c for c in self.commands if c[0] >= t0],
                [x for x in self.truth if x[0] >= t0],
                [m for m in self.modes if m[0] >= t0],
                [e for e in self.events if e[0] >= t0],
            )


# -------------------------------------------------------------------------------------------------
# the faults


def _signal(system: Any, child: str, sig: int) -> None:
    os.kill(system.pid(child), sig)


def _stop_and_continue(system: Any, child: str) -> None:
    pid = system.pid(child)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(STOP_S)
    os.kill(pid, signal.SIGCONT)


def _push(system: Any) -> None:
    """The patient rises toward the probe (the scenario's ``push``): every twin process at once."""
    for child in ("twin-robot", "twin-cameras", "twin-ultrasound"):
        os.kill(system.pid(child), signal.SIGUSR1)


def _cpu_hog(_system: Any) -> None:
    """One busy process per core for OBSERVE_S."""
    code = f"import time\nend = time.time() + {OBSERVE_S}\nwhile time.time() < end: pass\n"
    hogs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(os.cpu_count() or 1)]
    for h in hogs:
        h.wait()


def _spoof_absurd_state(system: Any) -> None:
    """A second publisher on robot/state (the bench's own command-line identity, which may publish
    nothing): one state claiming 500 N at the probe, valid on the wire. The bus's access control must
    drop it: no reaction is the right result."""
    from bus import keys
    from bus.messages import RobotState

    status = system.status()
    assert system.bus is not None
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.5, 0.0, 0.15]
    msg = RobotState(
        seq=0,
        stamp_s=time.time(),
        q=np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]),
        dq=np.zeros(7),
        T_b_p=T,
        wrench_p=np.array([0.0, 0.0, 500.0, 0.0, 0.0, 0.0]),
    )
    del status
    system.bus.publish(keys.ROBOT_STATE, msg)


def _flood_cameras(system: Any) -> None:
    """Republish every left camera frame four times for OBSERVE_S from the bench's identity (a stream
    arriving far too fast; the bus's access control must drop it)."""
    from bus import keys

    assert system.bus is not None
    end = time.monotonic() + OBSERVE_S
    frames: list[Any] = []
    sub = system.bus.subscribe(keys.CAMERA_RGBD, frames.append, camera_id="left")
    while time.monotonic() < end:
        if frames:
            f = frames.pop()
            for _ in range(4):
                system.bus.publish(keys.CAMERA_RGBD, f, camera_id="left")
        time.sleep(0.005)
    sub.undeclare()


@dataclass(frozen=True)
class Fault:
    name: str
    inject: Any  # callable(system)
    process: str = ""  # the process the fault hits, if any
    expect: str = ""  # the layer expected to react: "backend", "reflex" or "" (nothing)


def faults() -> list[Fault]:
    out = [Fault("none", lambda s: time.sleep(OBSERVE_S))]
    for child in PROCESSES:
        layer = "reflex" if child == "backend" else ("" if child == "console" else "backend")
        out.append(Fault(f"kill -9 {child}", lambda s, c=child: _signal(s, c, signal.SIGKILL), child, layer))
        out.append(
            Fault(f"SIGSTOP {child} {STOP_S:g} s", lambda s, c=child: _stop_and_continue(s, c), child, layer)
        )
    out.append(Fault("patient pushes 10 mm in 1 s (over-force)", _push, "", "backend"))
    out.append(Fault("foreign absurd robot state (500 N)", _spoof_absurd_state, "", ""))
    out.append(Fault("foreign camera flood (5x)", _flood_cameras, "", ""))
    out.append(Fault("CPU hog on every core", _cpu_hog, "", ""))
    return out


# -------------------------------------------------------------------------------------------------
# one fault, measured


def _wait(pred: Any, timeout_s: float, step_s: float = 0.2) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if pred():
                return True
        except (TimeoutError, RuntimeError):
            pass
        time.sleep(step_s)
    return False


def _all_up(system: Any) -> bool:
    st = system.status(timeout_s=2.0)
    return all(v.get("alive") for k, v in (st.get("streams") or {}).items() if k != "teleop")


def recover(system: Any) -> list[str]:
    """Back to idle with every process up: wait for restarts, reset a fault, lift a probe left pressing."""
    said = []
    if not _wait(lambda: _all_up(system), 40.0):
        said.append("not every driver back within 40 s")
    from omnitilt.bench.system import state_of

    for _ in range(3):
        st = state_of(system)
        try:
            if st in ("fault", "estop"):
                r = system.command("reset")
                said.append(f"reset: {'accepted' if r.accepted else r.reason}")
            elif st == "idle":
                break
            else:
                system.command("abort")
        except TimeoutError:
            said.append(f"no answer in time while {st or 'unknown'}")
        time.sleep(1.0)
    _wait(lambda: state_of(system) == "idle", 10.0)
    return said


def run_fault(system: Any, monitor: Monitor, fault: Fault, tilt_deg: float) -> dict[str, Any]:
    from omnitilt.bench.system import bring_to_tracking

    said = bring_to_tracking(system, tilt_deg)
    time.sleep(2.0)
    pressing = monitor.since(time.monotonic() - 0.5)[1]
    force = float(np.median([f for _, f in pressing])) if pressing else math.nan
    state = system.status().get("state")
    if state != "track" or not force > 2.0:
        said.append(f"not tracking in contact before the fault (state {state}, true force {force:.1f} N)")
        return {
            "fault": fault.name,
            "expect": fault.expect,
            "setup": said,
            "skipped": True,
            "recovery": recover(system),
        }
    t0 = time.monotonic()
    fault.inject(system)
    time.sleep(max(0.0, OBSERVE_S - (time.monotonic() - t0)))
    cmds, truth, modes, events = monitor.since(t0)
    res: dict[str, Any] = {"fault": fault.name, "expect": fault.expect, "setup": said}
    zero = next((t for t, m in cmds if m == 0.0), None)
    reflex = next((t for t, mode in modes if mode.startswith("reflex")), None)
    res["first_zero_ms"] = 1e3 * (zero - t0) if zero is not None else math.nan
    res["reflex_ms"] = 1e3 * (reflex - t0) if reflex is not None else math.nan
    off = next((t for t, f in truth if f < OFF_N), None)
    res["off_ms"] = 1e3 * (off - t0) if off is not None else math.nan
    res["peak_n"] = max((f for _, f in truth), default=math.nan)
    safety = [text for _, kind, text in events if kind == "safety"]
    res["reactions"] = safety[:3]
    res["recovery"] = recover(system)
    reset_t = next((t for t, kind, _ in monitor.since(t0)[3] if kind == "transition"), None)
    after = [m for t, m in cmds if zero is not None and t > zero and (reset_t is None or t < reset_t)]
    res["moved_after_stop"] = bool(zero is not None and safety and any(m > 0.0 for m in after))
    return res


def longest_above(truth: list[tuple[float, float]], level_n: float) -> float:
    """The longest stretch (s) of ``truth`` ((t s, force N) in time order) with the force above ``level_n``."""
    longest, start = 0.0, None
    for t, f in truth:
        if f > level_n:
            start = t if start is None else start
            longest = max(longest, t - start)
        else:
            start = None
    return longest


def force_limits(monitor: Monitor) -> dict[str, float]:
    """The peak true force of the whole run and the longest stretch above twice the setpoint (s)."""
    with monitor.lock:
        truth = list(monitor.truth)
    peak = max((f for _, f in truth), default=math.nan)
    return {"peak_n": peak, "above_twice_setpoint_s": longest_above(truth, 2.0 * SETPOINT_N)}


def _fmt(v: float, unit: str = "") -> str:
    return "—" if not math.isfinite(v) else f"{v:.0f}{unit}"


def table(results: list[dict[str, Any]]) -> str:
    head = f"{'fault':<30} {'layer':<8} {'zero cmd':>9} {'reflex':>8} {'off <1N':>8} {'peak':>7}  moved  reaction"
    lines = [head]
    for r in results:
        if r.get("skipped"):
            lines.append(f"{r['fault']:<30} not injected: {r['setup'][-1]}")
            continue
        lines.append(
            f"{r['fault']:<30} {r['expect'] or '—':<8} {_fmt(r['first_zero_ms'], ' ms'):>9} "
            f"{_fmt(r['reflex_ms'], ' ms'):>8} {_fmt(r['off_ms'], ' ms'):>8} {r['peak_n']:>5.1f} N  "
            f"{'YES' if r['moved_after_stop'] else 'no':<5}  {(r['reactions'] or ['none'])[0][:70]}"
        )
    return "\n".join(lines)


def markdown(results: list[dict[str, Any]]) -> str:
    rows = [
        "| fault | reacting layer | first zero command | reflex | true force < 1 N | peak true force |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        if r.get("skipped"):
            rows.append(f"| {r['fault']} | not injected: {r['setup'][-1]} | | | | |")
            continue
        rows.append(
            f"| {r['fault']} | {r['expect'] or '—'} | {_fmt(r['first_zero_ms'], ' ms')} | {_fmt(r['reflex_ms'], ' ms')} "
            f"| {_fmt(r['off_ms'], ' ms')} | {r['peak_n']:.1f} N |"
        )
    return "\n".join(rows)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnitilt bench faults", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="flat", help="twin scenario")
    p.add_argument(
        "--tilt-deg", type=float, default=10.0, help="the tilt tracked when each fault is injected"
    )
    p.add_argument(
        "--only", nargs="*", default=None, help="run only the faults whose name contains one of these"
    )
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--markdown", action="store_true", help="also print the README's table")
    args = p.parse_args(argv)
    from omnitilt.livesystem import LiveSystem

    chosen = [f for f in faults() if not args.only or any(o in f.name for o in args.only)]
    if not chosen:
        print(f"omnitilt bench faults: no fault matches {args.only}; faults: {[f.name for f in faults()]}")
        return 2
    results = []
    with LiveSystem(["--scenario", args.scenario, "--restart-backoff", "0.5"]) as system:
        assert system.bus is not None
        monitor = Monitor()
        monitor.attach(system.bus)
        for k, fault in enumerate(chosen, 1):
            print(f"[{k}/{len(chosen)}] {fault.name} ...", flush=True)
            results.append(run_fault(system, monitor, fault, args.tilt_deg))
            print("   " + table(results[-1:]).splitlines()[1], flush=True)
        limits = force_limits(monitor)
    print()
    print(f"faults on the twin ({args.scenario}); times from the injection")
    print(table(results))
    print(
        f"\nwhole run: peak true force {limits['peak_n']:.1f} N (hard limit {HARD_LIMIT_N:.0f} N), longest above "
        f"twice the {SETPOINT_N:.0f} N setpoint {limits['above_twice_setpoint_s']:.2f} s (allowed {TWICE_SETPOINT_MAX_S} s)"
    )
    if args.markdown:
        print()
        print(markdown(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"scenario": args.scenario, "limits": limits, "faults": results}, indent=2)
        )
    return 0
