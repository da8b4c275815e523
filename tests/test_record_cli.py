"""``omnitilt record start|status|stop`` against a running backend service on a loopback bus: the
backend writes the file, with its configuration, calibration and the scenario the command names."""

from __future__ import annotations

import json
import threading
import time

from backend.core import BackendCore
from backend.service import BackendService
from bus.session import Bus, open_session
from omnitilt.cli import COMMANDS
from omnitilt.record import main
from omnitilt.recordings import scan


def test_record_start_status_stop_through_the_backend(tmp_path, bus_endpoint, capsys):
    assert COMMANDS["record"][0] == "omnitilt.record"
    core = BackendCore(presets_dir=tmp_path / "presets")
    with open_session(bus_endpoint) as s:
        bus = Bus(s)
        service = BackendService(core, bus, control_hz=50.0, record_dir=str(tmp_path / "runs"))
        service.start_workers()
        stop = threading.Event()
        loop = threading.Thread(target=service.run, args=(stop,), kwargs={"rt_priority": None}, daemon=True)
        loop.start()
        try:
            common = ["--bus", bus_endpoint, "--timeout", "5"]
            assert main(["start", "--camera-every", "0", *common]) == 1
            assert "rgbd_every 0 must be a whole number of frames, 1–100" in capsys.readouterr().err
            start = ["start", "--name", "cli", "--scenario", "flat", "--profile", "harsh", "--set", "seed=3"]
            assert main([*start, "--camera-every", "1", *common]) == 0
            started = capsys.readouterr().out
            assert started.startswith("recording") and "cli-" in started
            assert main(["start", *common]) == 1  # one recording at a time
            assert "already recording" in capsys.readouterr().err
            time.sleep(1.0)  # the backend's own status and commands are recorded
            assert main(["status", *common]) == 0
            assert capsys.readouterr().out.startswith("recording")
            assert main(["stop", *common]) == 0
            stopped = capsys.readouterr().out
            assert stopped.startswith("not recording")
            assert main(["stop", *common]) == 1 and "not recording" in capsys.readouterr().err
            assert main(["start", "--scenario", "no-such-scene", *common]) == 2
            assert "no-such-scene" in capsys.readouterr().err
        finally:
            stop.set()
            loop.join(10.0)
            bus.close()
    (path,) = (tmp_path / "runs").glob("cli-*.mcap")
    found = scan(path)
    assert found.finished
    topics = found.topics()
    assert topics["omnitilt/backend/status"] >= 10 and topics["omnitilt/robot/command"] >= 25
    assert topics["/foxglove/series/control"] == topics["omnitilt/backend/status"]
    md = found.metadata
    assert json.loads(md["config"]["control.contact_threshold_n"]) == core.cfg.control.contact_threshold_n
    assert md["calibration"]["source"] == core.calibration.source
    assert md["scenario"]["name"] == "flat" and md["scenario"]["profile"] == "harsh"
    assert md["recording"]["rgbd_every"] == "1"
    assert json.loads(md["scenario"]["parameters.seed"]) == 3
    assert json.loads(md["scenario"]["overrides"]) == ["seed=3"]
