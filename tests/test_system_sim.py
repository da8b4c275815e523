"""The whole system on the twin, as a user starts it: ``omnitilt sim`` brings up the twin, the backend
and the console; ``omnitilt status --json`` sees every stream flowing and every driver alive; the
console answers over HTTP; ``omnitilt command record_start`` / ``record_stop`` leave a recording in the
runs directory that decodes message by message, beside the console's audit log; Ctrl-C stops everything
and leaves no process behind."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import urllib.request

import psutil
import pytest

from tests.conftest import free_port

pytestmark = pytest.mark.slow


def _status(bus: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "omnitilt.cli", "status", "--json", "--bus", bus, "--timeout", "10"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _command(bus: str, *words: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "omnitilt.cli", "command", *words, "--bus", bus],
        capture_output=True,
        text=True,
        timeout=60,
    )


def _recorded_types(path) -> dict[str, int]:
    from mcap.reader import make_reader

    from backend.recorder import RAW_ENCODING
    from bus.messages import decode

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != RAW_ENCODING:  # a Foxglove view beside the bus message
                counts["foxglove"] = counts.get("foxglove", 0) + 1
                continue
            name = type(decode(message.data)).__name__
            counts[name] = counts.get(name, 0) + 1
    return counts


def test_omnitilt_sim_runs_streams_and_stops_cleanly(tmp_path) -> None:
    bus = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "omnitilt.cli",
            "sim",
            "--bus",
            bus,
            "--port",
            str(port),
            "--scenario",
            "flat",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=tmp_path,
    )
    log: list[str] = []
    reader = threading.Thread(target=lambda: log.extend(proc.stdout or []), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while (
            not any("in a browser" in ln or "exited with" in ln for ln in log) and time.monotonic() < deadline
        ):
            time.sleep(0.1)
        assert any("all children ready" in ln for ln in log), "".join(log[-30:])
        url = next(ln for ln in log if "in a browser" in ln).split("open ", 1)[1].split()[0]
        assert url == f"http://127.0.0.1:{port}/"
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200

        children = [p.pid for p in psutil.Process(proc.pid).children(recursive=True)]
        assert len(children) >= 3
        deadline = time.monotonic() + 60
        while True:
            report = _status(bus)
            streams = report["status"]["streams"]
            flowing = {n for n, s in streams.items() if (s.get("rate_hz") or 0) > 0}
            loop_reported = "rate_hz" in report["status"]["loop"]  # summarised twice a second
            if (
                {"robot", "camera-left", "camera-right", "ultrasound"} <= flowing and loop_reported
            ) or time.monotonic() > deadline:
                break
            time.sleep(1.0)
        assert {"robot", "camera-left", "camera-right", "ultrasound"} <= flowing, streams
        for name in ("robot", "camera-left", "camera-right", "ultrasound"):
            assert report["liveliness"].get(name) is True, report["liveliness"]
        assert report["status"]["state"] == "idle"
        assert report["status"]["loop"]["rate_hz"] > 0
        assert report["status"]["safety"] == [] or all("text" in r for r in report["status"]["safety"])

        started = _command(bus, "record_start", "name=smoke")
        assert started.returncode == 0, started.stdout + started.stderr
        time.sleep(2.0)
        stopped = _command(bus, "record_stop")
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr
        recordings = list((tmp_path / "runs").glob("*.mcap"))
        assert len(recordings) == 1, recordings
        counts = _recorded_types(recordings[0])
        assert counts.get("RobotState", 0) > 100 and counts.get("BmodeFrame", 0) > 5, counts
        assert counts.get("foxglove", 0) > 5, counts  # B-mode images, clouds, frames, series
        assert (tmp_path / "runs" / "console-audit.jsonl").exists()

        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
        gone = time.monotonic() + 10
        while any(
            psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE for p in children
        ):
            assert time.monotonic() < gone, "a child of omnitilt sim outlived it"
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
