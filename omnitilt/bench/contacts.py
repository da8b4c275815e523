"""``omnitilt bench contacts``: many long contacts under the whole system's load, a browser and a CPU
hog, with no fault injected; the twin's true force says whether the probe ever pressed on.

It starts ``omnitilt sim`` (each twin device, the backend and the console in their own processes),
attaches ``--browsers`` headless Chromium pages to the console and starts ``--hogs`` busy processes at
normal priority (the load of another program on the workstation), then ``--contacts`` times: enable,
approach, contact, lock ``--tilt-deg`` and track for ``--seconds``, then abort (retract) and back to
idle. A monitor on the bus (:class:`omnitilt.bench.faults.Monitor`) records the twin's ground-truth
contact force (100 Hz), the robot driver's mode, every command and every backend event. Per contact:

- ``tracked``: the contact reached tracking (else what the workflow said);
- ``peak_n``: the largest true force from the approach until the probe is back at idle;
- ``above_twice_s``: the longest stretch above twice the setpoint;
- ``reactions``: the safety reactions the backend reported (no fault is injected: the target is none),
  and ``reflex``: whether the robot driver's own reflex acted;
- ``pressing_after_stop_s``: after a reaction that stopped the arm, how long the true force stayed
  above 1 N (a stop must not leave the probe pressing);
- ``tracked_s``: seconds spent tracking in contact.

Targets (the safety issue's): true force never above the 25 N hard limit, never above twice the setpoint
for more than 0.5 s, no safety reaction with no fault injected. The figures are the twin's truth on the
profile the scenario names, on the machine the bench runs on, with the load stated in the report.

Run: ``omnitilt bench contacts [--contacts 20] [--seconds 60] [--scenario abdomen] [--browsers 1]
[--hogs 1] [--json PATH] [--markdown]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from omnitilt.bench.faults import HARD_LIMIT_N, OFF_N, TWICE_SETPOINT_MAX_S, Monitor, longest_above, recover
from omnitilt.launcher import DEFAULT_NICE

HOG_CODE = "while True: pass\n"


def pressing_after(truth: list[tuple[float, float]], t_stop: float | None) -> float:
    """Seconds after ``t_stop`` until the true force first fell below OFF_N (nan: never stopped; the
    whole rest of the record when it never fell)."""
    if t_stop is None:
        return math.nan
    after = [(t, f) for t, f in truth if t >= t_stop]
    off = next((t for t, f in after if f < OFF_N), None)
    if off is not None:
        return off - t_stop
    return after[-1][0] - t_stop if after else 0.0


def summarise(
    truth: list[tuple[float, float]],
    events: list[tuple[float, str, str]],
    modes: list[tuple[float, str]],
    setpoint_n: float,
) -> dict[str, Any]:
    """One contact's figures from what the monitor saw during it (see the module docstring)."""
    safety = [(t, text) for t, kind, text in events if kind == "safety"]
    stops = [t for t, text in safety if "stop:" in text or "retract:" in text]
    return {
        "peak_n": max((f for _, f in truth), default=math.nan),
        "above_twice_s": longest_above(truth, 2.0 * setpoint_n),
        "reactions": [text for _, text in safety],
        "reflex": any(m.startswith("reflex") for _, m in modes),
        "pressing_after_stop_s": pressing_after(truth, stops[0] if stops else None),
    }


def run_contact(
    system: Any, monitor: Monitor, tilt_deg: float, seconds: float, setpoint_n: float
) -> dict[str, Any]:
    """One contact: to tracking, hold ``seconds``, abort and back to idle."""
    from omnitilt.bench.system import bring_to_tracking, state_of

    t0 = time.monotonic()
    said = bring_to_tracking(system, tilt_deg)
    tracked = said[-1] == "state track"
    t_track = time.monotonic()
    tracked_s = 0.0
    while tracked and time.monotonic() - t_track < seconds:
        time.sleep(1.0)
        if state_of(system) == "track":
            tracked_s += 1.0
    if state_of(system) not in ("fault", "estop", "idle"):
        try:
            system.command("abort")
        except TimeoutError:
            said.append("abort: no answer in time")
    said += recover(system)
    _, truth, modes, events = monitor.since(t0)
    out = {"setup": said, "tracked": tracked, "tracked_s": tracked_s}
    out.update(summarise(truth, events, modes, setpoint_n))
    return out


def verdict(results: list[dict[str, Any]], setpoint_n: float) -> dict[str, Any]:
    """The campaign against its targets."""
    peak = max((r["peak_n"] for r in results if math.isfinite(r["peak_n"])), default=math.nan)
    twice = max((r["above_twice_s"] for r in results), default=0.0)
    reacted = sum(1 for r in results if r["reactions"])
    pressing = [r["pressing_after_stop_s"] for r in results if math.isfinite(r["pressing_after_stop_s"])]
    return {
        "contacts": len(results),
        "tracked": sum(1 for r in results if r["tracked"]),
        "peak_n": peak,
        "hard_limit_met": bool(math.isfinite(peak) and peak <= HARD_LIMIT_N),
        "longest_above_twice_setpoint_s": twice,
        "twice_setpoint_met": twice <= TWICE_SETPOINT_MAX_S,
        "contacts_with_reactions": reacted,
        "no_reaction_met": reacted == 0,
        "reflex_contacts": sum(1 for r in results if r["reflex"]),
        "longest_pressing_after_stop_s": max(pressing, default=math.nan),
        "setpoint_n": setpoint_n,
    }


def table(results: list[dict[str, Any]]) -> str:
    lines = [
        f"{'#':>3} {'tracked':>8} {'peak':>7} {'>2×set':>7} {'reflex':>6} {'press after stop':>16}  first reaction"
    ]
    for k, r in enumerate(results, 1):
        tr = f"{r['tracked_s']:.0f} s" if r["tracked"] else "no"
        pa = r["pressing_after_stop_s"]
        lines.append(
            f"{k:>3} {tr:>8} {r['peak_n']:>5.1f} N {r['above_twice_s']:>5.2f} s {'yes' if r['reflex'] else 'no':>6} "
            f"{('—' if not math.isfinite(pa) else f'{pa:.2f} s'):>16}  {(r['reactions'] or ['none'])[0][:90]}"
        )
    return "\n".join(lines)


def report(v: dict[str, Any], load: str) -> str:
    ok = {True: "met", False: "NOT met"}
    pa = v["longest_pressing_after_stop_s"]
    return "\n".join(
        [
            f"{v['contacts']} contacts, {v['tracked']} reached tracking; load: {load}",
            f"peak true force {v['peak_n']:.1f} N (hard limit {HARD_LIMIT_N:.0f} N): {ok[v['hard_limit_met']]}",
            f"longest above twice the {v['setpoint_n']:.1f} N setpoint {v['longest_above_twice_setpoint_s']:.2f} s "
            f"(allowed {TWICE_SETPOINT_MAX_S} s): {ok[v['twice_setpoint_met']]}",
            f"contacts with a safety reaction (no fault injected): {v['contacts_with_reactions']} of {v['contacts']}: "
            f"{ok[v['no_reaction_met']]}; the robot's own reflex acted in {v['reflex_contacts']}",
            "longest the probe pressed (> 1 N) after a stop: "
            + ("—" if not math.isfinite(pa) else f"{pa:.2f} s"),
        ]
    )


def markdown(v: dict[str, Any], load: str) -> str:
    pa = v["longest_pressing_after_stop_s"]
    return "\n".join(
        [
            "| contacts (tracked) | load | peak true force | longest > 2× setpoint | contacts with a reaction | reflex | pressing after a stop |",
            "|---|---|---|---|---|---|---|",
            f"| {v['contacts']} ({v['tracked']}) | {load} | {v['peak_n']:.1f} N | {v['longest_above_twice_setpoint_s']:.2f} s "
            f"| {v['contacts_with_reactions']} | {v['reflex_contacts']} | {'—' if not math.isfinite(pa) else f'{pa:.2f} s'} |",
        ]
    )


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnitilt bench contacts", description=__doc__.splitlines()[0])
    p.add_argument("--contacts", type=int, default=20, help="contacts in the campaign")
    p.add_argument("--seconds", type=float, default=60.0, help="tracking time of each contact (s)")
    p.add_argument("--scenario", default="abdomen", help="twin scenario")
    p.add_argument("--tilt-deg", type=float, default=15.0, help="the tilt locked and tracked")
    p.add_argument("--browsers", type=int, default=1, help="headless Chromium pages on the console")
    p.add_argument("--hogs", type=int, default=1, help="busy processes at normal priority")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    p.add_argument("--markdown", action="store_true", help="also print the README's table")
    args = p.parse_args(argv)
    if args.contacts < 1 or not args.seconds > 0 or args.browsers < 0 or args.hogs < 0:
        print(
            "omnitilt bench contacts: --contacts ≥ 1, --seconds > 0, --browsers ≥ 0 and --hogs ≥ 0",
            file=sys.stderr,
        )
        return 2
    from playwright.sync_api import sync_playwright

    from omnitilt.bench.console import open_browsers
    from omnitilt.livesystem import LiveSystem

    load = f"whole system, {args.browsers} browser(s), {args.hogs} CPU hog(s), {args.scenario}"
    results: list[dict[str, Any]] = []
    hogs: list[subprocess.Popen[bytes]] = []
    with LiveSystem(["--scenario", args.scenario]) as system, sync_playwright() as pw:
        assert system.bus is not None
        monitor = Monitor()
        monitor.attach(system.bus, commands=False)
        setpoint = float(system.status().get("force_setpoint_n") or 7.0)
        browsers: list[Any] = []
        try:
            browsers = open_browsers(pw, system.url, args.browsers)
            hogs = [subprocess.Popen([sys.executable, "-c", HOG_CODE]) for _ in range(args.hogs)]
            # the bench stands in for the operator's console: it takes the niceness the launcher gives
            # the console (browsers and hogs, started before, stay at the workstation's default)
            try:
                os.setpriority(os.PRIO_PROCESS, 0, DEFAULT_NICE)
            except OSError:
                print(
                    f"omnitilt bench contacts: could not take niceness {DEFAULT_NICE}; the bench may answer late"
                )
            for k in range(1, args.contacts + 1):
                print(f"[{k}/{args.contacts}] contact ...", flush=True)
                results.append(run_contact(system, monitor, args.tilt_deg, args.seconds, setpoint))
                print("   " + table(results[-1:]).splitlines()[1], flush=True)
        finally:
            for h in hogs:
                h.kill()
                h.wait()
            for b in browsers:
                b.close()
    v = verdict(results, setpoint)
    print()
    print(table(results))
    print()
    print(report(v, load))
    if args.markdown:
        print()
        print(markdown(v, load))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"load": load, "seconds": args.seconds, "verdict": v, "contacts": results}, indent=2)
        )
    return 0
