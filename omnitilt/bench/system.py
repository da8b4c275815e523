"""``omnitilt bench system``: the whole system on one machine, in contact and tracking, with browsers.

It starts ``omnitilt sim`` (each twin device, the backend and the console in their own processes),
brings the probe into contact on the scenario and locks a tilt so that it tracks, attaches ``--browsers``
headless Chromium pages to the console plus one wire-level client that counts what the console delivers,
and measures over ``--seconds``:

- at the backend: each stream's received rate against its nominal rate (from the backend's status,
  sampled every second: mean and minimum), the control loop's rate, period p50/p99 and jitter, and the
  camera → command latency p50/p99 (the loop statistics over its sliding window, sampled the same way);
- at the console: 3D (arm) updates and B-mode frames per second delivered to a client;
- per process: CPU share (cores) over the window and resident memory at its start and end, for the
  omnitilt processes and the browsers;
- the CPU time stolen by the host (``/proc/stat``), and every safety reaction the backend reported.

Run: ``omnitilt bench system [--seconds 60] [--browsers 1] [--scenario abdomen] [--json PATH]``.
``--markdown`` prints the README's table of it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import threading
import time
from pathlib import Path
from typing import Any

from backend.core import APPROACH_AGAIN

TARGETS = {
    "camera_fraction": 0.95,
    "robot_fraction": 0.95,
    "bmode_fraction": 0.95,
    "control_hz": 990.0,
    "period_p99_ms": 2.0,
    "latency_p50_ms": 50.0,
    "console_3d_hz": 20.0,
    "console_bmode_fps": 20.0,
    "omnitilt_cores": 1.4,
    "rss_growth_fraction": 0.05,
}
OMNITILT_CHILDREN = ("twin-robot", "twin-cameras", "twin-ultrasound", "backend", "console")


def cpu_steal() -> tuple[float, float]:
    """(total, steal) CPU seconds since boot from /proc/stat (all CPUs)."""
    fields = open("/proc/stat").readline().split()[1:]
    ticks = [int(x) for x in fields]
    hz = os.sysconf("SC_CLK_TCK")
    steal = ticks[7] if len(ticks) > 7 else 0
    return sum(ticks[:8]) / hz, steal / hz


def state_of(system: Any, timeout_s: float = 5.0) -> str:
    """The backend's workflow state, or "" when no answer came in time (a loaded machine can keep the
    asking process itself off the cores for seconds)."""
    try:
        return str(system.status(timeout_s=timeout_s).get("state") or "")
    except TimeoutError:
        return ""


def _command(system: Any, name: str, tries: int = 3, **args: Any) -> Any:
    """A command, asked again when no answer came in time (the last try's TimeoutError propagates)."""
    for _ in range(tries - 1):
        try:
            return system.command(name, **args)
        except TimeoutError:
            pass
    return system.command(name, **args)


def _retry(reason: str) -> bool:
    """A refusal that asks to be asked again (a driver not yet connected, no fresh camera view)."""
    return "not connected" in reason or APPROACH_AGAIN in reason


def bring_to_tracking(system: Any, tilt_deg: float, timeout_s: float = 60.0) -> list[str]:
    """Enable, approach, wait for contact, lock the tilt: the probe tracks it. Returns what was said."""
    said = []
    deadline = time.monotonic() + timeout_s
    for name in ("enable", "approach"):
        r = _command(system, name)
        while not r.accepted and _retry(r.reason) and time.monotonic() < deadline:
            time.sleep(0.5)  # a driver's liveliness can reach the backend after the launcher's ready line,
            r = _command(system, name)  # and the cameras' first views after the arm's state
        ok = r.accepted or (name == "enable" and "already enabled" in r.reason)
        said.append(f"{name}: {'accepted' if r.accepted else 'refused: ' + r.reason}")
        if not ok:
            return said
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and state_of(system) != "contact":
        time.sleep(0.2)
    for _ in range(3):  # a normal older than its limit (the cameras late on a loaded machine) refuses a lock
        r = _command(system, "lock_at", tilt_deg=tilt_deg)
        said.append(f"lock_at {tilt_deg:g}°: {'accepted' if r.accepted else 'refused: ' + r.reason}")
        if r.accepted or "no fresh surface normal" not in r.reason:
            break
        time.sleep(1.0)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and state_of(system) != "track":
        time.sleep(0.2)
    said.append(f"state {state_of(system)}")
    return said


class EventLog:
    """Every safety event the backend publishes while it is attached."""

    def __init__(self, bus: Any) -> None:
        from bus import keys

        self.safety: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        bus.subscribe(keys.EVENT, self._on_event)

    def _on_event(self, ev: Any) -> None:
        if ev.kind in ("safety", "safety_clear", "stream_degraded"):
            with self._lock:
                self.safety.append({"stamp_s": ev.stamp_s, "kind": ev.kind, "text": ev.text})

    def snapshot(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.safety)


def _processes(system: Any) -> dict[str, Any]:
    import psutil

    return {name: psutil.Process(pid) for name, pid in system.children().items() if name in OMNITILT_CHILDREN}


def _usage(procs: dict[str, Any]) -> dict[str, tuple[float, int]]:
    """Per process: (CPU seconds so far, resident bytes); a process that is gone reads (nan, 0)."""
    out = {}
    for name, p in procs.items():
        try:
            t = p.cpu_times()
            out[name] = (t.user + t.system + t.children_user + t.children_system, p.memory_info().rss)
        except Exception:  # it exited (a restart would be a safety event of its own)
            out[name] = (math.nan, 0)
    return out


def _browser_usage(browsers: list[Any]) -> tuple[float, int]:
    import psutil

    cpu, rss = 0.0, 0
    for b in browsers:
        for p in b:
            try:
                t = p.cpu_times()
                cpu += t.user + t.system
                rss += p.memory_info().rss
            except psutil.Error:
                continue
    return cpu, rss


def measure(args: argparse.Namespace) -> dict[str, Any]:
    import psutil
    from playwright.sync_api import sync_playwright

    from omnitilt.bench.console import WireClient, _rate, open_browsers
    from omnitilt.livesystem import LiveSystem

    result: dict[str, Any] = {"scenario": args.scenario, "seconds": args.seconds, "browsers": args.browsers}
    with LiveSystem(["--scenario", args.scenario]) as system:
        assert system.bus is not None
        events = EventLog(system.bus)
        result["workflow"] = bring_to_tracking(system, args.tilt_deg)
        with sync_playwright() as pw:
            browsers = open_browsers(pw, system.url, args.browsers)
            own = psutil.Process()
            chromium = [[c for c in own.children(recursive=True) if "chrom" in c.name().lower()]]
            wire = WireClient(system.url)
            time.sleep(args.warmup)
            procs = _processes(system)
            wire.reset()
            use0, b0 = _usage(procs), _browser_usage(chromium)
            total0, steal0 = cpu_steal()
            n_events0 = len(events.snapshot())
            t0 = time.monotonic()
            samples = []
            while time.monotonic() - t0 < args.seconds:
                time.sleep(1.0)
                samples.append(system.status())
            t1 = time.monotonic()
            use1, b1 = _usage(procs), _browser_usage(chromium)
            total1, steal1 = cpu_steal()
            _, counts = wire.snapshot()
            wire.close()
            for b in browsers:
                b.close()
        span = t1 - t0
        logged = events.snapshot()
        result["reactions"] = [e for e in logged[n_events0:] if e["kind"] == "safety"]
        result["before_window"] = [e for e in logged[:n_events0] if e["kind"] == "safety"]
        result["degraded"] = [e for e in logged[n_events0:] if e["kind"] == "stream_degraded"]
        result["final_state"] = samples[-1].get("state") if samples else ""
    result["window_s"] = span
    result["steal_fraction"] = (steal1 - steal0) / max(1e-9, total1 - total0)
    result["processes"] = {
        name: {
            "cores": (use1[name][0] - use0[name][0]) / span,
            "rss_start_mb": use0[name][1] / 1e6,
            "rss_end_mb": use1[name][1] / 1e6,
        }
        for name in procs
    }
    result["omnitilt_cores"] = sum(p["cores"] for p in result["processes"].values())
    result["browser_cores"] = (b1[0] - b0[0]) / span
    result["browser_rss_mb"] = b1[1] / 1e6
    result["streams"] = _streams(samples)
    result["loop"] = _loop(samples)
    result["console"] = {
        "3d_hz": _rate(counts["robot"].times, t0, t1) if "robot" in counts else 0.0,
        "bmode_fps": _rate(counts["bmode"].times, t0, t1) if "bmode" in counts else 0.0,
        "cloud_hz": _rate(counts["cloud"].times, t0, t1) if "cloud" in counts else 0.0,
    }
    return result


def _streams(samples: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    names = {n for s in samples for n in (s.get("streams") or {})}
    for name in sorted(names):
        rows = [s["streams"][name] for s in samples if name in (s.get("streams") or {})]
        rates = [float(r.get("rate_hz") or 0.0) for r in rows]
        nominal = next((r.get("nominal_hz") for r in rows if r.get("nominal_hz")), None)
        out[name] = {
            "mean_hz": statistics.fmean(rates) if rates else 0.0,
            "min_hz": min(rates) if rates else 0.0,
            "nominal_hz": float(nominal) if nominal else math.nan,
        }
    return out


def _loop(samples: list[dict[str, Any]]) -> dict[str, float]:
    loops = [s.get("loop") or {} for s in samples]
    loops = [x for x in loops if x]
    if not loops:
        return {}
    keys = ("rate_hz", "period_p50_s", "period_p99_s", "jitter_p99_s", "latency_s", "latency_p99_s")
    out: dict[str, float] = {}
    for k in keys:
        vals = [float(x[k]) for x in loops if isinstance(x.get(k), int | float)]
        if vals:
            out[k] = statistics.fmean(vals)
            out[k + "_worst"] = min(vals) if k == "rate_hz" else max(vals)
    return out


def checks(r: dict[str, Any]) -> list[tuple[str, str, str, bool]]:
    """(what, measured, target, met) for every target."""
    rows: list[tuple[str, str, str, bool]] = []
    kinds = {"camera-left": "camera", "camera-right": "camera", "robot": "robot", "ultrasound": "bmode"}
    for name, kind in kinds.items():
        s = r["streams"].get(name)
        if not s:
            rows.append((f"{name} at the backend", "missing", "", False))
            continue
        frac = TARGETS[f"{kind}_fraction"]
        want = frac * s["nominal_hz"]
        rows.append(
            (
                f"{name} at the backend",
                f"{s['mean_hz']:.1f} Hz (min {s['min_hz']:.1f})",
                f">= {want:.1f} Hz",
                s["mean_hz"] >= want,
            )
        )
    loop = r["loop"]
    rate = loop.get("rate_hz", 0.0)
    p99 = 1e3 * loop.get("period_p99_s", math.inf)
    lat = 1e3 * loop.get("latency_s", math.inf)
    rows.append(
        (
            "control loop",
            f"{rate:.0f} Hz",
            f">= {TARGETS['control_hz']:.0f} Hz",
            rate >= TARGETS["control_hz"],
        )
    )
    rows.append(
        (
            "control period p99",
            f"{p99:.2f} ms (worst {1e3 * loop.get('period_p99_s_worst', math.inf):.2f})",
            f"<= {TARGETS['period_p99_ms']:.0f} ms",
            p99 <= TARGETS["period_p99_ms"],
        )
    )
    rows.append(
        (
            "camera → command p50",
            f"{lat:.0f} ms (p99 {1e3 * loop.get('latency_p99_s', math.inf):.0f})",
            f"<= {TARGETS['latency_p50_ms']:.0f} ms",
            lat <= TARGETS["latency_p50_ms"],
        )
    )
    c = r["console"]
    rows.append(
        (
            "console 3D updates",
            f"{c['3d_hz']:.1f} Hz",
            f">= {TARGETS['console_3d_hz']:.0f} Hz",
            c["3d_hz"] >= TARGETS["console_3d_hz"],
        )
    )
    rows.append(
        (
            "console B-mode",
            f"{c['bmode_fps']:.1f} fps",
            f">= {TARGETS['console_bmode_fps']:.0f} fps",
            c["bmode_fps"] >= TARGETS["console_bmode_fps"],
        )
    )
    cores = r["omnitilt_cores"]
    rows.append(
        (
            "omnitilt processes",
            f"{cores:.2f} cores",
            f"<= {TARGETS['omnitilt_cores']} cores",
            cores <= TARGETS["omnitilt_cores"],
        )
    )
    growth = max(
        (p["rss_end_mb"] / p["rss_start_mb"] - 1.0 for p in r["processes"].values() if p["rss_start_mb"] > 0),
        default=math.nan,
    )
    rows.append(
        (
            "memory growth (worst process)",
            f"{100 * growth:.1f} %",
            f"<= {100 * TARGETS['rss_growth_fraction']:.0f} %",
            growth <= TARGETS["rss_growth_fraction"],
        )
    )
    n = len(r["reactions"]) + len(r["before_window"])
    rows.append(("safety reactions", str(n), "0", n == 0))
    return rows


def report(r: dict[str, Any]) -> str:
    lines = [
        f"whole system on the twin ({r['scenario']}, tracking), {r['window_s']:.0f} s, {r['browsers']} browser(s), "
        f"{os.cpu_count()} CPUs, {100 * r['steal_fraction']:.0f} % of CPU time stolen by the host",
        "",
        f"{'':<32} {'measured':<30} {'target':<14} met",
    ]
    lines += [f"{a:<32} {b:<30} {c:<14} {'yes' if ok else 'NO'}" for a, b, c, ok in checks(r)]
    lines += ["", f"{'process':<18} {'cores':>6} {'RSS start MB':>13} {'RSS end MB':>11}"]
    for name, p in r["processes"].items():
        lines.append(f"{name:<18} {p['cores']:>6.2f} {p['rss_start_mb']:>13.0f} {p['rss_end_mb']:>11.0f}")
    lines.append(f"{'browsers':<18} {r['browser_cores']:>6.2f} {'':>13} {r['browser_rss_mb']:>11.0f}")
    lines += ["", "workflow: " + "; ".join(r["workflow"])]
    for title, key in (("before the window", "before_window"), ("in the window", "reactions")):
        for e in r[key]:
            lines.append(f"  safety reaction {title}: {e['text']}")
    lines.append(f"  streams reported degraded in the window: {len(r['degraded'])} times")
    return "\n".join(lines)


def markdown(r: dict[str, Any]) -> str:
    rows = ["| | measured | target | met |", "|---|---|---|---|"]
    rows += [f"| {a} | {b} | {c} | {'yes' if ok else '**no**'} |" for a, b, c, ok in checks(r)]
    return "\n".join(rows)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnitilt bench system", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="measurement window (s)")
    p.add_argument("--browsers", type=int, default=1, help="headless Chromium pages on the console")
    p.add_argument("--scenario", default="abdomen", help="twin scenario")
    p.add_argument("--tilt-deg", type=float, default=20.0, help="the tilt locked and tracked while measuring")
    p.add_argument(
        "--warmup", type=float, default=8.0, help="seconds after the browsers attach before measuring"
    )
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--markdown", action="store_true", help="also print the README's table")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.browsers < 0:
        print("omnitilt bench system: --seconds must be > 0 and --browsers >= 0", flush=True)
        return 2
    r = measure(args)
    print(report(r), flush=True)
    if args.markdown:
        print()
        print(markdown(r))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"targets": TARGETS, **r}, indent=2, default=str))
    return 0
