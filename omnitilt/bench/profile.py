"""``omnitilt bench profile``: where the time goes in each process of the running system.

It starts ``omnitilt sim`` (the scenario tracking a locked tilt, as ``omnitilt bench system`` does),
optionally attaches headless Chromium pages to the console, and then, over the same window, for every
omnitilt process:

- the CPU each of its threads used (from ``/proc/<pid>/task/*/stat``; zenoh's own threads are named
  ``rx-*``, ``tx-*``, ``net-*``, ``acc-*``);
- a py-spy sampling profile (``py-spy record --threads --nonblocking``; py-spy is in the ``dev``
  extra), summarised as the functions with the most samples of their own (leaf) and in total.

This is the method behind the rate work: profile with the whole system up, on the machine it ships
on, before optimising. Run: ``omnitilt bench profile [--seconds 10] [--browsers 0] [--scenario abdomen]
[--top 15] [--out DIR]`` (``--out`` keeps the raw profiles).
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from omnitilt.bench.system import OMNITILT_CHILDREN, bring_to_tracking


def thread_cpu(pid: int) -> dict[str, float]:
    """Thread name → CPU seconds so far (threads of the same name summed)."""
    out: collections.defaultdict[str, float] = collections.defaultdict(float)
    hz = os.sysconf("SC_CLK_TCK")
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
        except OSError:  # the thread ended
            continue
        fields = stat.rsplit(")", 1)[1].split()
        out[name] += (int(fields[11]) + int(fields[12])) / hz
    return dict(out)


def summarise(raw: Path, top: int) -> tuple[int, list[tuple[int, str]], list[tuple[int, str]]]:
    """(samples, top leaf functions, top inclusive functions) of a py-spy ``--format raw`` file."""
    leaf: collections.Counter[str] = collections.Counter()
    incl: collections.Counter[str] = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        count = int(n)
        total += count
        frames = stack.split(";")
        leaf[frames[-1]] += count
        for f in set(frames[1:]):
            incl[f] += count
    return total, [(v, k) for k, v in leaf.most_common(top)], [(v, k) for k, v in incl.most_common(top)]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnitilt bench profile", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="profile window (s)")
    p.add_argument("--browsers", type=int, default=0, help="headless Chromium pages on the console")
    p.add_argument("--scenario", default="abdomen", help="twin scenario")
    p.add_argument("--top", type=int, default=15, help="functions listed per process")
    p.add_argument("--out", type=Path, default=None, help="keep the raw py-spy profiles here")
    args = p.parse_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        print("omnitilt bench profile: py-spy is not installed; pip install 'omnitilt[dev]'")
        return 2
    from playwright.sync_api import sync_playwright

    from omnitilt.bench.console import open_browsers
    from omnitilt.livesystem import LiveSystem

    out_dir = args.out or Path(tempfile.mkdtemp(prefix="omnitilt-profile-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    with LiveSystem(["--scenario", args.scenario]) as system, sync_playwright() as pw:
        said = bring_to_tracking(system, 20.0)
        browsers = open_browsers(pw, system.url, args.browsers)
        time.sleep(3.0 if not browsers else 8.0)
        pids = {n: pid for n, pid in system.children().items() if n in OMNITILT_CHILDREN}
        cpu0 = {n: thread_cpu(pid) for n, pid in pids.items()}
        record = [spy, "record", "--duration", str(int(args.seconds)), "--format", "raw", "--threads"]
        spies = {
            n: subprocess.Popen(
                [*record, "--nonblocking", "--pid", str(pid), "--output", str(out_dir / f"{n}.raw")],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for n, pid in pids.items()
        }
        t0 = time.monotonic()
        for s in spies.values():
            try:
                s.wait(timeout=max(1.0, args.seconds + 60 - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:  # a starved py-spy never finishes: keep what the others have
                s.kill()
                s.wait()
        span = time.monotonic() - t0
        cpu1 = {n: thread_cpu(pid) for n, pid in pids.items()}
        for b in browsers:
            b.close()
    print(
        f"profile of the whole system ({args.scenario}, tracking; {'; '.join(said)}), {span:.0f} s, {args.browsers} browser(s)"
    )
    for name in pids:
        threads = {t: (cpu1[name].get(t, 0.0) - cpu0[name].get(t, 0.0)) / span for t in cpu1[name]}
        busy = sorted(((c, t) for t, c in threads.items() if c >= 0.005), reverse=True)
        print(
            f"\n== {name}: {sum(threads.values()):.2f} cores — " + ", ".join(f"{t} {c:.2f}" for c, t in busy)
        )
        raw = out_dir / f"{name}.raw"
        if not raw.exists():
            print("   (no py-spy profile: it could not attach)")
            continue
        total, leaf, incl = summarise(raw, args.top)
        print(f"   {total} samples; own time:")
        print("\n".join(f"   {n:>6}  {f}" for n, f in leaf))
        print("   in total:")
        print("\n".join(f"   {n:>6}  {f}" for n, f in incl))
    print(f"\nraw profiles: {out_dir}")
    return 0
