"""A recording whose process is killed outright (SIGKILL, no chance to finish the file) is readable
with mcap's reader up to its last flushed chunk, and that chunk is at most a second old."""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from bus import keys
from bus import messages as m
from bus.session import Bus, open_session
from omnitilt.analyze import analyze
from omnitilt.recordings import scan

RECORDING_PROCESS = textwrap.dedent(
    """
    import sys, time
    from backend.recorder import Recorder
    from bus import keys
    from bus.calibration import load_calibration
    from bus.session import open_session
    hub, directory = sys.argv[1], sys.argv[2]
    with open_session(hub) as s:
        rec = Recorder(s, keys.PREFIX, directory, rgbd_every=1, calibration=load_calibration())
        print(rec.start("killed")["path"], flush=True)
        while True:
            time.sleep(1.0)
    """
)
LOSS_BUDGET_S = 1.0  # the target: at most the last second is lost


def test_sigkilled_recording_reads_to_its_last_flushed_chunk(tmp_path, bus_endpoint):
    child = subprocess.Popen(
        [sys.executable, "-c", RECORDING_PROCESS, bus_endpoint, str(tmp_path)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    try:
        assert child.stdout is not None
        path = child.stdout.readline().strip()
        assert path.endswith(".mcap"), path
        with open_session(bus_endpoint) as s:
            bus = Bus(s)
            time.sleep(0.5)  # the child's subscriber reaches this publisher
            T = np.eye(4)
            pixels = np.zeros((48, 64), np.uint8)
            seq, start = 0, time.time()
            while time.time() - start < 2.5:  # 100 Hz robot states and 25 Hz B-mode for 2.5 s
                now = time.time()
                bus.publish(
                    keys.ROBOT_STATE_LOW,
                    m.RobotState(
                        seq=seq, stamp_s=now, q=np.zeros(7), dq=np.zeros(7), T_b_p=T, wrench_p=np.zeros(6)
                    ),
                )
                if seq % 4 == 0:
                    bus.publish(
                        keys.BMODE,
                        m.BmodeFrame(
                            seq=seq,
                            stamp_s=now,
                            pixels=pixels,
                            pixel_spacing_m=np.array([2e-4, 2e-4]),
                            fan=np.array([0.0, 80.0, 0.5, 100.0]),
                        ),
                    )
                seq += 1
                time.sleep(0.01)
            killed_at = time.time()
            child.send_signal(signal.SIGKILL)
            assert child.wait(10) == -signal.SIGKILL
            bus.close()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()

    found = scan(path)
    assert not found.finished and found.stopped  # no footer: the writer never finished it
    states = [msg for _, msg in found.bus_messages("robot/state_low")]
    assert states, "nothing readable"
    seqs = [s.seq for s in states]
    assert seqs == list(range(len(seqs)))  # everything up to the cut, in order, nothing missing
    lost_s = killed_at - states[-1].stamp_s
    print(f"\nSIGKILL after {seq} states: {len(seqs)} readable, the last {lost_s:.2f} s lost")
    assert lost_s <= LOSS_BUDGET_S
    topics = found.topics()
    # the Foxglove views are written with their message: the same cut
    assert topics["/foxglove/tf"] == len(seqs)
    assert topics["/foxglove/bmode"] in (math.ceil(len(seqs) / 4) - 1, math.ceil(len(seqs) / 4))
    assert "recording" in found.metadata
    metrics, _ = analyze(path)  # the analysis reads the cut file as it is
    assert not metrics["finished"] and metrics["messages"]["omnitilt/robot/state_low"] == len(seqs)

    # mcap's own non-seeking reader reads the same messages before it meets the cut
    got = 0
    with open(path, "rb") as f:
        try:
            for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                got += channel.topic.endswith("robot/state_low")
        except (McapError, struct.error):  # the cut: the reader stops there
            pass
    assert got == len(seqs)
