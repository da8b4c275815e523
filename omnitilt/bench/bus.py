"""``omnitilt bench bus``: round-trip latency between two processes over the default zenoh config.

A child process echoes every payload it receives; the parent measures the round trip for a small
message and for a full 848×480 RGB-D frame (encode, put, decode on the other side, echo back), and
the encode/decode cost alone.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np

from bus import messages as m
from bus.session import open_session

ECHO = textwrap.dedent(
    """
    import sys, time
    from bus.session import open_session
    with open_session(sys.argv[1]) as s:
        pub = s.declare_publisher("omnitilt/bench/pong")
        sub = s.declare_subscriber("omnitilt/bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
        print("ready", flush=True)
        sys.stdin.readline()
    """
)


def _frame() -> m.RgbdFrame:
    rng = np.random.default_rng(0)
    return m.RgbdFrame(
        camera_id="left",
        seq=0,
        stamp_s=1.0,
        depth_scale_m=1e-4,
        K=np.eye(3),
        depth=rng.integers(0, 5000, (480, 848), dtype=np.uint16),
        color=rng.integers(0, 255, (480, 848, 3), dtype=np.uint8),
    )


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e3
    return {
        "median_ms": float(np.median(a)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="omnitilt bench bus", description=__doc__)
    parser.add_argument("--bus", default="tcp/127.0.0.1:17461", help="hub endpoint for the benchmark")
    parser.add_argument("-n", type=int, default=200, help="round trips per payload")
    parser.add_argument("--json", default=None, help="write results as JSON to this path")
    args = parser.parse_args(argv)

    frame = _frame()
    small = m.TeleopTwist(seq=0, stamp_s=1.0, source="bench", v_b=np.zeros(3), w_b=np.zeros(3))
    results: dict[str, dict[str, float]] = {}
    for name, msg in (("teleop (small)", small), ("rgbd 848x480", frame)):
        enc, dec = [], []
        for _ in range(50):
            t0 = time.perf_counter()
            b = msg.encode()
            t1 = time.perf_counter()
            m.decode(b, type(msg))
            enc.append(t1 - t0)
            dec.append(time.perf_counter() - t1)
        results[f"{name} encode"] = _stats(enc)
        results[f"{name} decode"] = _stats(dec)

    child = subprocess.Popen(
        [sys.executable, "-c", ECHO, args.bus], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None and child.stdin is not None
        if child.stdout.readline().strip() != "ready":
            print("omnitilt bench bus: echo process failed to start", file=sys.stderr)
            return 1
        with open_session(args.bus) as s:
            got = threading.Event()
            box: list[bytes] = []

            def on_pong(sample) -> None:
                box.append(sample.payload.to_bytes())
                got.set()

            s.declare_subscriber("omnitilt/bench/pong", on_pong)
            pub = s.declare_publisher("omnitilt/bench/ping")
            time.sleep(0.5)
            for name, msg in (("teleop (small)", small), ("rgbd 848x480", frame)):
                rtts = []
                for i in range(args.n + 10):
                    got.clear()
                    t0 = time.perf_counter()
                    pub.put(msg.encode())
                    if not got.wait(2.0):
                        print(f"omnitilt bench bus: no echo for {name} round trip {i}", file=sys.stderr)
                        return 1
                    m.decode(box.pop(), type(msg))
                    if i >= 10:
                        rtts.append(time.perf_counter() - t0)
                results[f"{name} round trip"] = _stats(rtts)
        child.stdin.write("\n")
        child.stdin.flush()
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()

    print(f"{'measurement':<32} {'median ms':>10} {'p95 ms':>10} {'p99 ms':>10}")
    for k, v in results.items():
        print(f"{k:<32} {v['median_ms']:>10.3f} {v['p95_ms']:>10.3f} {v['p99_ms']:>10.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0
