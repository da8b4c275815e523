"""The console in a real browser on the real system: the twin's devices and the backend
(``omnitilt sim --no-console``) and ``omnitilt console`` as child processes on free loopback ports,
with headless Chromium. The console runs at reduced display rates, the twin's cameras at 15 Hz and
its B-mode at 12 Hz (the browser renders in software and everything shares two cores); the backend
runs as configured, except a wider surface-freshness margin and no automatic lock after a sweep.

- the page loads and renders the scene (the FR3 is drawn in the 3D view);
- the B-mode picture changes over time, with the scoring ROI the backend reports outlined on it;
- an operator signs in, takes control, enables, approaches, starts a sweep and locks the expert
  angle, and the backend's state follows (asked over the bus, not read off the page);
- an observer sees no command widgets (the page observes before it signs in as the operator), and
  commands crafted on an observer's own websocket (a click on the operator's "Start sweep" button
  by its id, a click on a scene node, a share-link request) command nothing: the backend's state does
  not move and the audit log shows the refusal.

Screenshots go to the artifacts directory.
"""

from __future__ import annotations

import collections
import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from backend.core import APPROACH_AGAIN
from bus import keys
from bus.credentials import CREDENTIALS_ENV, run_dir
from bus.messages import Command
from bus.session import Bus, open_session
from omnitilt.bench.console import WireClient
from tests.conftest import free_port
from tests.test_console_fixture import (
    bmode_digest,
    field,
    hide_notifications,
    open_console,
    roi_outline_pixels,
    scene_pixels,
    scroll_to_top,
    sign_in_and_take_control,
    wait_until,
)

pytestmark = pytest.mark.browser

OPERATOR = "operator-token-system"
SUPERVISOR = "supervisor-token-system"


class Child:
    """``omnitilt ARGS...`` as a child process, its output kept; ``stop()`` ends it by its pid."""

    def __init__(self, args: list[str], ready: str, env: dict[str, str] | None = None) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "omnitilt.cli", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        self.lines: collections.deque[str] = collections.deque(maxlen=2000)
        self._ready_re = re.compile(ready)
        self.ready: re.Match[str] | None = None
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if self.ready is None:
                self.ready = self._ready_re.search(line)

    def wait_ready(self, timeout_s: float) -> re.Match[str]:
        def ready() -> bool:
            if self.ready is None and self.proc.poll() is not None:
                raise RuntimeError(
                    f"exited with {self.proc.returncode}:\n" + "\n".join(list(self.lines)[-20:])
                )
            return self.ready is not None

        wait_until(ready, timeout_s, f"{self.proc.args[3]} ready", lambda: "\n".join(list(self.lines)[-20:]))
        assert self.ready is not None
        return self.ready

    def said(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(
                signal.SIGINT
            )  # both stop cleanly on SIGINT (the launcher its children too)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._thread.join(timeout=2.0)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    work = tmp_path_factory.mktemp("console-system")
    audit = work / "audit.jsonl"
    # The console is under test, not perception's speed: on a loaded two-core machine with software
    # rendering the surface normal can lag past the workflow's default 0.25 s freshness, and the
    # backend (rightly) refuses to sweep. Give it a wider margin. Without the automatic lock at the
    # best score the only lock is the operator's expert lock, however slowly the page clicks.
    config = work / "backend.toml"
    config.write_text("[workflow]\nsurface_max_age_s = 1.5\nauto_lock = false\n")
    hub = f"tcp/127.0.0.1:{free_port()}"
    sim_args = ["sim", "--no-console", "--bus", hub, "--scenario", "phantom", "--config", str(config)]
    sim_args += ["--control-hz", "500"]
    sim = Child(
        # the twin's devices and the control loop at half their rates: the two-core machine also runs
        # Chromium's software rendering for these pages (the full rates: omnitilt bench system)
        [
            *sim_args,
            *("--set", "rates.camera_hz=15", "--set", "rates.bmode_hz=12", "--set", "rates.robot_hz=500"),
        ],
        ready=r"launcher: all children ready",
    )
    # the console runs by hand beside the launcher's run, under the console credential the run made
    credential = run_dir(hub) / "console.json"
    try:
        wait_until(lambda: credential.exists() or sim.proc.poll() is not None, 60, "the run's credentials")
    except BaseException:
        sim.stop()
        raise
    console = Child(
        [
            "console",
            "--bus",
            hub,
            "--port",
            str(free_port()),
            "--operator-token",
            OPERATOR,
            "--supervisor-token",
            SUPERVISOR,
            "--audit-log",
            str(audit),
            "--scene-hz",
            "5",
            "--bmode-fps",
            "6",
            "--cloud-hz",
            "2",
            "--cloud-points",
            "3000",
        ],
        ready=r"console: (http://\S+)",
        env={CREDENTIALS_ENV: str(credential)},
    )
    try:
        sim.wait_ready(120.0)
        url = console.wait_ready(120.0).group(1)
        with open_session(hub, listen_hub=False) as session:
            bus = Bus(session)
            seen: dict[str, list] = {"scores": [], "events": []}
            bus.subscribe(keys.SCORE, lambda sc: seen["scores"].append(sc) if sc.sweep_id > 0 else None)
            bus.subscribe(keys.EVENT, seen["events"].append)
            yield console, url, bus, audit, seen
            bus.close()
    finally:
        console.stop()
        sim.stop()


@pytest.fixture(scope="module")
def page(system, browser):
    """One page for the module: it observes first, then signs in as the operator (one software-rendered
    page at a time is what a shared two-core machine affords)."""
    p = open_console(browser, system[1])
    yield p
    p.close()


def audit_entries(audit: Path) -> list[dict]:
    return [json.loads(line) for line in audit.read_text().splitlines()] if audit.exists() else []


def explain(bus: Bus, audit: Path):
    """What the backend and the audit log say, for a failure message."""

    def text() -> str:
        st = bus.request(Command(name="status", issuer="test"), timeout_s=10.0).data
        tail = audit_entries(audit)[-4:]
        replies = [(e["command"], e["reply"]["accepted"], e["reply"]["reason"]) for e in tail]
        return f"state {st.get('state')}, last event {st.get('last_event')!r}, safety {st.get('safety')}, replies {replies}"

    return text


def backend_state(bus: Bus) -> str:
    return str(bus.request(Command(name="status", issuer="test"), timeout_s=10.0).data.get("state"))


def test_an_observer_sees_the_scene_the_bmode_and_its_roi_and_no_command_widgets(page, artifacts_dir) -> None:
    observer = page

    def arm_drawn() -> bool:
        px = scene_pixels(observer).astype(np.int32)
        bright = (px.min(axis=2) > 150).mean()  # the FR3's white links on the dark background
        return bright > 0.005

    wait_until(arm_drawn, 60, "the FR3 in the 3D view")
    wait_until(lambda: bmode_digest(observer) != "", 30, "a B-mode picture on the page")
    first = bmode_digest(observer)
    wait_until(lambda: bmode_digest(observer) not in ("", first), 30, "the B-mode picture to change")
    # the backend reports its scoring ROI for the twin's fan: the console outlines it, with no complaint
    wait_until(lambda: roi_outline_pixels(observer) > 200, 30, "the ROI outline on the B-mode picture")
    observer.get_by_text("Orange: the region the image score is computed in.").wait_for()
    assert observer.get_by_text("has not reported its scoring ROI").count() == 0
    for label in ("STOP", "Start sweep", "Enable", "Lock expert angle", "Take control"):
        assert observer.get_by_role("button", name=label, exact=True).count() == 0, (
            f"an observer sees {label!r}"
        )
    hide_notifications(observer)
    observer.screenshot(path=str(artifacts_dir / "console_system_observer.png"))


def entered(seen: dict[str, list], state: str) -> bool:
    """Did the backend publish a transition into ``state``?"""
    return any(e.kind == "transition" and e.data.get("to_state") == state for e in seen["events"])


#: how often the operator resets and approaches again after a safety stop that the load of this
#: two-core machine caused (a late stream or a late command: the system stops, as it must); every such
#: stop is printed, and the rates themselves are measured by ``omnitilt bench system``
LOAD_STOPS_TOLERATED = 4


def approach(operator, audit: Path, why) -> None:
    """Click Approach until the backend answers with anything but "wait for the cameras' view and
    approach again" (a force reading the arm's rest offset could explain, with no fresh view of the
    skin on this loaded machine)."""
    for _ in range(20):
        n = sum(e["command"] == "approach" for e in audit_entries(audit))
        operator.get_by_role("button", name="Approach the skin").click()
        wait_until(
            lambda n=n: sum(e["command"] == "approach" for e in audit_entries(audit)) > n,
            30,
            "the reply",
            why,
        )
        reply = [e for e in audit_entries(audit) if e["command"] == "approach"][-1]["reply"]
        if APPROACH_AGAIN not in str(reply.get("reason", "")):
            return
        operator.wait_for_timeout(500)


def reach_contact(operator, bus: Bus, audit: Path, why, stops: list[str]) -> None:
    """Sign-in done: reset if stopped, enable, approach, until the backend is in contact; a safety stop
    on the way (state fault) is noted in ``stops`` and the operator tries again."""
    for _ in range(LOAD_STOPS_TOLERATED + 1):
        if backend_state(bus) in ("estop", "fault"):
            operator.get_by_role("button", name="Reset after a stop").click()
            wait_until(lambda: backend_state(bus) == "idle", 30, "idle after the reset", why)
        operator.get_by_role("button", name="Enable").click()
        operator.locator("[data-testid=reply]", has_text="enable: accepted").last.wait_for()
        approach(operator, audit, why)
        wait_until(lambda: backend_state(bus) in ("contact", "fault"), 60, "contact", why)
        if backend_state(bus) == "contact":
            return
        stops.append(why())
        print(f"safety stop on the way to contact (load): {stops[-1]}")
    raise AssertionError(f"no contact after {len(stops)} safety stops: {stops}")


def test_operator_sweeps_and_locks_the_expert_angle(system, page, artifacts_dir) -> None:
    _, _, bus, audit, seen = system
    operator = page
    sign_in_and_take_control(operator, OPERATOR)
    why = explain(bus, audit)
    stops: list[str] = []
    reach_contact(operator, bus, audit, why, stops)
    field(operator, "Range (°)").fill("4")
    field(operator, "Step (°)").fill("1")

    def sweeps() -> list[dict]:
        return [e for e in audit_entries(audit) if e["command"] == "start_sweep"]

    def sweep_started() -> bool:  # the backend refuses while its surface normal is not fresh: try again
        if entered(seen, "sweep"):
            return True
        if backend_state(bus) == "fault" and len(stops) < LOAD_STOPS_TOLERATED:
            stops.append(why())
            print(f"safety stop before the sweep (load): {stops[-1]}")
            reach_contact(operator, bus, audit, why, stops)
        n = len(sweeps())
        operator.get_by_role("button", name="Start sweep").click()
        wait_until(lambda: len(sweeps()) > n, 30, "the start_sweep reply", why)
        return sweeps()[-1]["reply"]["accepted"]

    wait_until(sweep_started, 300, "the sweep to start", why)
    wait_until(lambda: seen["scores"] or backend_state(bus) != "sweep", 60, "a scored sweep step", why)
    operator.get_by_role("button", name="Lock expert angle").click()
    wait_until(lambda: any(e.kind == "lock" for e in seen["events"]), 30, "the lock", why)
    wait_until(lambda: backend_state(bus) in ("recover", "track"), 30, "recover / track after the lock", why)
    (lock,) = [e for e in seen["events"] if e.kind == "lock"][-1:]
    assert "expert" in lock.text, lock.text
    operator.locator("[data-testid=reply]", has_text="lock_expert: accepted").wait_for()
    hide_notifications(operator)
    scroll_to_top(operator)
    widths = "() => [...document.querySelectorAll('.uplot')].map(u => u.getBoundingClientRect().width)"
    wait_until(lambda: min(operator.evaluate(widths) or [0]) > 100, 30, "every chart laid out")
    operator.screenshot(path=str(artifacts_dir / "console_system_operator.png"))
    accepted = {
        e["command"] for e in audit_entries(audit) if e["reply"]["accepted"] and e["role"] == "operator"
    }
    assert {"enable", "approach", "start_sweep", "lock_expert"} <= accepted


def test_commands_crafted_by_an_observer_are_refused(system, page) -> None:
    console, url, bus, audit, _ = system
    operator = page
    if backend_state(bus) not in ("recover", "track", "contact"):  # a load-caused stop since the last test
        reach_contact(operator, bus, audit, explain(bus, audit), [])
    before = backend_state(bus)
    assert before in ("recover", "track", "contact"), before
    sweeps_before = [e for e in audit_entries(audit) if e["command"] == "start_sweep"]
    start_sweep_id = operator.get_by_role("button", name="Start sweep").get_attribute("id")
    assert start_sweep_id
    from viser import _messages as vm

    crafted = WireClient(url)
    try:
        wait_until(
            lambda: "/sweep/markers" in crafted.scene_nodes, 90, "the sweep markers reaching the client"
        )
        crafted.send(vm.GuiUpdateMessage(uuid=start_sweep_id, updates={"value": True}))
        crafted.send(vm.GuiButtonHoldMessage(uuid=start_sweep_id, frequency=10.0))
        crafted.send(
            vm.SceneNodeClickMessage(
                name="/sweep/markers",
                instance_index=None,
                ray_origin=(1.0, -1.0, 1.0),
                ray_direction=(-0.5, 0.5, -0.5),
                screen_pos=(0.5, 0.5),
                modifier=None,
            )
        )
        crafted.send(vm.ShareUrlRequest())
        # sent after the button messages on the same websocket: once both are handled, so were those
        wait_until(
            lambda: any(e["command"] == "console.choose_tilt" for e in audit_entries(audit)),
            30,
            "the scene click checked",
        )
        wait_until(lambda: console.said("public share link; refused"), 30, "the share-link refusal")
    finally:
        crafted.close()
    assert backend_state(bus) != "sweep", "a crafted click on the operator's button started a sweep"
    sweeps_after = [e for e in audit_entries(audit) if e["command"] == "start_sweep"]
    assert sweeps_after == sweeps_before, "the crafted click reached the operator's button"
    observers = [e for e in audit_entries(audit) if e["role"] == "observer"]
    assert not any(e["reply"]["accepted"] for e in observers), "nothing an observer sent was accepted"
    forged = [e for e in observers if e["command"] == "console.forged_event"]
    assert {e["args"]["widget"] for e in forged} == {start_sweep_id}, forged  # the click and the hold
    assert {e["args"]["kind"] for e in forged} == {"widget update", "button hold"}, forged
    assert any(e["command"] == "console.choose_tilt" for e in observers)
