"""The console in a real browser against the stand-in backend (:class:`FakeBackend`), for what the
real system cannot produce on demand: a scoring ROI and bounds the backend reports, an exact sweep
whose markers a click can hit, and the console's internals (widget ids, the audit log) in reach.

The console runs in this process (so the test can aim the browser's camera at the sweep markers);
the stand-in is a real zenoh peer on a free loopback port. Screenshots go to the artifacts directory.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import viser.transforms as vtf

from app.console import Console, ConsoleOptions
from app.roles import Tokens
from bus.session import Bus, open_session
from tests.test_console_fixture import (
    BEST_TILT_DEG,
    FakeBackend,
    field,
    hide_notifications,
    open_console,
    roi_outline_pixels,
    scene_canvas,
    sign_in_and_take_control,
    wait_until,
)

pytestmark = pytest.mark.browser

OPERATOR, SUPERVISOR = "operator-token-fixture", "supervisor-token-fixture"


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    """A stand-in backend and a console on it, at low rates: the browser renders in software on a
    shared machine, and nothing here needs more (no FR3 meshes: the system test shows the arm)."""
    from tests.conftest import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    audit = tmp_path_factory.mktemp("console") / "audit.jsonl"
    with (
        FakeBackend(
            hub,
            sweep_step_s=0.05,
            motion=False,
            robot_hz=30.0,
            status_hz=10.0,
            surface_hz=4.0,
            bmode_hz=8.0,
            cloud_points=1500,
        ) as fake,
        open_session(hub) as session,
    ):
        bus = Bus(session)
        options = ConsoleOptions(
            port=free_port(),
            tokens=Tokens(OPERATOR, SUPERVISOR),
            audit_log=audit,
            scene_hz=5.0,
            bmode_fps=5.0,
            cloud_hz=2.0,
            cloud_points=1500,
            show_robot=False,
        )
        console = Console(options, bus)
        console.start()
        try:
            yield fake, console, audit
        finally:
            console.stop()
            bus.close()


@pytest.fixture(scope="module")
def operator(system, browser):
    """The operator's page, signed in and holding the lease, kept open for the module."""
    _, console, _ = system
    page = open_console(browser, console.url)
    sign_in_and_take_control(page, OPERATOR)
    yield page
    page.close()


def _project(camera, point_b: np.ndarray) -> tuple[float, float]:
    """Pixel (x, y) of a point in {b} in the browser's view (viser's camera: OpenCV convention)."""
    R = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    p = R.T @ (point_b - np.asarray(camera.position))
    f = 0.5 * camera.image_height / math.tan(0.5 * camera.fov)
    return camera.image_width / 2 + f * p[0] / p[2], camera.image_height / 2 + f * p[1] / p[2]


def test_sweep_markers_choose_a_tilt_and_the_roi_is_drawn(system, operator, artifacts_dir) -> None:
    fake, console, audit = system
    page = operator
    (cid,) = [c for c, role in console.access.clients().items() if role.value == "operator"]
    # the sliders are bounded as the backend reported
    wait_until(
        lambda: console.backend_info.bounds("force_setpoint_n") is not None, 20, "the backend's bounds"
    )
    # the panel names the wrist calibration the console runs with
    name = Path(console.calibration.source).name
    page.locator("[data-testid=calibration]", has_text=f"Calibration {name}:").wait_for()
    page.get_by_role("button", name="Enable").click()
    page.locator("[data-testid=reply]", has_text="enable: accepted").wait_for()
    page.get_by_role("button", name="Approach the skin").click()
    wait_until(lambda: fake.state == "contact", 30, "contact")
    field(page, "Range (°)").fill("30")
    page.get_by_role("button", name="Start sweep").click()
    wait_until(lambda: fake.state == "track", 30, "the sweep and its lock")
    wait_until(
        lambda: console.scene.markers is not None and len(console.scene.markers.tilt_rad) == 31, 30, "markers"
    )

    # aim this browser's camera at the markers, then click the one at the best score
    client = console.server.get_clients()[cid]
    markers = console.scene.markers
    best = int(np.argmax(markers.score))
    target = markers.positions_b[best]
    eye = target + np.array([0.0, -0.25, 0.12])
    with client.atomic():  # position first: setting it moves the look-at point along
        client.camera.position = eye
        client.camera.look_at = target
    wait_until(lambda: np.allclose(client.camera.position, eye, atol=1e-3), 30, "the camera to move")
    hide_notifications(page)  # the command replies' toasts lie over the middle of the scene
    canvas = scene_canvas(page)
    box = canvas.bounding_box()
    x, y = _project(client.camera, console.scene.markers.positions_b[best])
    page.mouse.click(
        box["x"] + x * box["width"] / client.camera.image_width,
        box["y"] + y * box["height"] / client.camera.image_height,
    )
    chosen = field(page, "Chosen tilt (°)")
    wait_until(
        lambda: abs(float(chosen.input_value() or "nan") - BEST_TILT_DEG) <= 2.0, 30, "the chosen tilt"
    )
    page.get_by_role("button", name="Lock at chosen tilt").click()
    wait_until(lambda: any(c.name == "lock_at" for c in fake.commands), 30, "lock_at")
    (lock,) = [c for c in fake.commands if c.name == "lock_at"]
    assert abs(lock.args["tilt_deg"] - BEST_TILT_DEG) <= 2.0
    assert lock.issuer == f"console:{cid}" and lock.role == "operator"

    # the ROI the backend reported is outlined in orange on the B-mode picture
    wait_until(lambda: roi_outline_pixels(page) > 200, 30, "the ROI outline on the B-mode picture")
    hide_notifications(page)
    page.screenshot(path=str(artifacts_dir / "console_sweep_markers.png"))
    entries = [json.loads(line) for line in audit.read_text().splitlines()]
    chosen_entries = [e for e in entries if e["command"] == "console.choose_tilt" and e["client"] == cid]
    assert chosen_entries and chosen_entries[-1]["reply"]["accepted"]


def test_a_supervisor_takes_over_jogs_and_stops(system, browser, operator, artifacts_dir) -> None:
    fake, console, audit = system
    supervisor = open_console(browser, console.url)
    field(supervisor, "Token").fill(SUPERVISOR)
    supervisor.get_by_role("button", name="Sign in").click()
    supervisor.get_by_role("button", name="Take over (supervisor)").wait_for()
    supervisor.get_by_text("Jog (hold to move)").click()
    jog = supervisor.get_by_role("button", name="along the array ▶")
    assert jog.is_disabled(), "without the lease the jog is disabled (and refused server-side)"
    before = len(fake.teleop)
    supervisor.get_by_role("button", name="Take over (supervisor)").click()
    supervisor.locator("[data-testid=holder]", has_text="you").wait_for()
    operator.locator("[data-testid=holder]", has_text="client").wait_for()  # the operator sees it went
    jog.hover()
    supervisor.mouse.down()
    wait_until(lambda: len(fake.teleop) >= before + 3, 30, "teleop twists while the button is held")
    supervisor.mouse.up()
    wait_until(lambda: np.linalg.norm(fake.teleop[-1].v_b) == 0.0, 30, "a zero twist on release")
    twists = fake.teleop[before:]
    assert all(t.source == "console" for t in twists)
    moving = [t for t in twists if np.linalg.norm(t.v_b) > 0]
    assert moving and all(np.linalg.norm(t.v_b) == pytest.approx(0.005) for t in moving)
    # the operator lost the lease but keeps the e-stop, which works without it
    operator.get_by_role("button", name="STOP", exact=True).click()
    wait_until(lambda: fake.state == "estop", 30, "the e-stop")
    operator.locator("[data-testid=state-name]", has_text="estop").wait_for()
    hide_notifications(supervisor)
    supervisor.screenshot(path=str(artifacts_dir / "console_supervisor.png"))
    entries = [json.loads(line) for line in audit.read_text().splitlines()]
    assert {"console.take_over_supervisor", "estop", "console.jog"} <= {e["command"] for e in entries}
    supervisor.close()
