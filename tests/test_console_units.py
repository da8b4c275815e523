"""The console's parts without a browser: roles and the lease, the command gateway and its audit log,
stream meters and histories, cloud decimation and colours, the quadric patch, sweep markers, the
B-mode picture, the status wording and the backend's reported bounds."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.audit import AuditLog
from app.backend_info import BackendInfo, calibration_text
from app.bmode import ROI_COLOUR, FanRoi, RoiError, render_bmode
from app.cloud import BYTES_PER_POINT, decimate, height_colors, point_budget, residual_colors
from app.commands import CommandGateway
from app.errors import ConsoleConfigError
from app.live import History, LiveState, RateMeter
from app.quadric import height_in_fit_frame, patch_mesh, to_fit_frame
from app.roles import AccessControl, Action, Role, Tokens
from app.scene import SweepMarkers, axis_at_tilt, sweep_marker_positions
from app.wording import status_html
from bus import messages as m

OP, SUP = "operator-secret-1", "supervisor-secret-1"


def access() -> AccessControl:
    a = AccessControl(Tokens(OP, SUP))
    for cid in (1, 2, 3):
        a.connect(cid)
    return a


# -- roles and the lease ---------------------------------------------------------------------------


def test_tokens_must_be_long_and_distinct() -> None:
    with pytest.raises(ConsoleConfigError, match="at least 8"):
        Tokens("short", SUP)
    with pytest.raises(ConsoleConfigError, match="differ"):
        Tokens(OP, OP)
    assert Tokens(OP, SUP).role_for(f" {SUP} ") is Role.SUPERVISOR
    assert Tokens(OP, SUP).role_for("wrong-token") is None


def test_observer_cannot_command_and_a_wrong_token_changes_nothing() -> None:
    a = access()
    assert not a.authorize(1, Action.COMMAND).allowed
    assert not a.authorize(1, Action.ESTOP).allowed
    assert not a.sign_in(1, "not-the-token").allowed
    assert a.role(1) is Role.OBSERVER
    assert not a.acquire(1).allowed


def test_one_lease_holder_hand_over_and_supervisor_take_over() -> None:
    a = access()
    changed: list[set[int]] = []
    a.on_change(changed.append)
    assert a.sign_in(1, OP).allowed and a.sign_in(2, OP).allowed and a.sign_in(3, SUP).allowed
    assert a.acquire(1).allowed
    assert a.authorize(1, Action.COMMAND).allowed
    assert not a.acquire(2).allowed, "a second operator cannot take a held lease"
    assert not a.authorize(2, Action.COMMAND).allowed
    assert a.authorize(2, Action.ESTOP).allowed, "any signed-in client may e-stop"
    assert not a.hand_over(1, 2).allowed, "hand-over only to a client that asked"
    assert a.request(2).allowed and a.requests() == [2]
    assert not a.hand_over(2, 1).allowed, "only the holder hands over"
    assert a.hand_over(1, 2).allowed and a.holder() == 2
    assert not a.authorize(1, Action.JOG).allowed
    assert not a.take_over(1).allowed, "an operator cannot take over"
    assert a.take_over(3).allowed and a.holder() == 3
    assert a.disconnect(3) and a.holder() is None
    assert changed and all(isinstance(c, set) for c in changed)


def test_sign_out_drops_the_lease() -> None:
    a = access()
    a.sign_in(1, OP)
    a.acquire(1)
    assert a.sign_out(1).allowed
    assert a.holder() is None and a.role(1) is Role.OBSERVER


# -- the command gateway and the audit log ---------------------------------------------------------


class StubBackend:
    def __init__(self, fail: Exception | None = None) -> None:
        self.sent: list[m.Command] = []
        self.fail = fail

    def __call__(self, cmd: m.Command, *, timeout_s: float) -> m.CommandReply:
        if self.fail is not None:
            raise self.fail
        self.sent.append(cmd)
        return m.CommandReply(name=cmd.name, accepted=True, state="sweep", data={"sweep_id": 1})


def test_gateway_checks_sends_and_audits(tmp_path) -> None:
    a = access()
    log_path = tmp_path / "audit.jsonl"
    audit = AuditLog(log_path)
    backend = StubBackend()
    gw = CommandGateway(a, audit, backend)
    refused = gw.send(1, "start_sweep", {"range_deg": 30.0})
    assert not refused.accepted and "observers cannot command" in refused.reason
    assert backend.sent == [], "a refused command never reaches the backend"
    a.sign_in(1, OP)
    a.acquire(1)
    ok = gw.send(1, "start_sweep", {"range_deg": 30.0, "step_deg": 1.0})
    assert ok.accepted and ok.state == "sweep"
    (cmd,) = backend.sent
    assert cmd.issuer == "console:1" and cmd.role == "operator" and cmd.args["range_deg"] == 30.0
    assert not gw.send(1, "no_such_command").accepted
    audit.close()
    lines = [json.loads(line) for line in log_path.read_text().splitlines()]
    assert [(x["command"], x["role"], x["reply"]["accepted"]) for x in lines] == [
        ("start_sweep", "observer", False),
        ("start_sweep", "operator", True),
        ("no_such_command", "operator", False),
    ]
    assert lines[1]["client"] == 1 and lines[1]["args"] == {"range_deg": 30.0, "step_deg": 1.0}
    assert lines[1]["time"].endswith("Z")


def test_gateway_reports_a_silent_backend() -> None:
    a = access()
    a.sign_in(2, SUP)
    gw = CommandGateway(a, AuditLog(None), StubBackend(fail=TimeoutError("nobody")), timeout_s=0.5)
    out = gw.send(2, "estop")
    assert not out.accepted and "no answer from the backend" in out.reason


# -- meters, histories, snapshots ------------------------------------------------------------------


def test_rate_meter_and_history() -> None:
    meter = RateMeter(window_s=2.0)
    for k in range(21):
        meter.tick(10.0 + k * 0.05)  # 20 Hz for 1 s
    assert meter.rate_hz(11.0) == pytest.approx(20.0)
    assert meter.age_s(11.5) == pytest.approx(0.5)
    assert meter.rate_hz(20.0) == 0.0 and math.isinf(RateMeter().age_s(0.0))
    h = History(("a",), capacity=3)
    for k in range(5):
        h.append((float(k),))
    assert h.array()[:, 0].tolist() == [2.0, 3.0, 4.0]


def _status(t: float, tilt: float) -> m.ControlStatus:
    return m.ControlStatus(
        seq=0,
        stamp_s=t,
        state="track",
        enabled=True,
        force_n=7.0,
        force_setpoint_n=7.5,
        tilt_rad=tilt,
        tilt_target_rad=0.3,
        inplane_rad=0.0,
        a_cur=np.array([0.0, 0.0, -1.0]),
        a_des=np.array([0.0, 0.0, -1.0]),
        normal_b=np.array([0.0, 0.0, 1.0]),
        surface_age_s=0.01,
        last_event="<script>alert(1)</script>",
    )


def test_live_state_keeps_a_window_and_the_last_sweep() -> None:
    clock = iter(np.arange(0.0, 1000.0, 0.01))
    live = LiveState(history_s=5.0, clock=lambda: float(next(clock)))
    for k in range(100):
        live.feed("status", _status(100.0 + k * 0.1, 0.01 * k))
    for k, tilt in enumerate((0.0, 0.1, 0.2)):
        live.feed(
            "score",
            m.ImageScore(
                seq=k,
                stamp_s=1.0,
                frame_stamp_s=1.0,
                tilt_rad=tilt,
                inplane_rad=0.0,
                score=0.5,
                intensity=1.0,
                sweep_id=4,
            ),
        )
    live.on_event(
        m.Event(
            seq=1, stamp_s=2.0, kind="sweep_result", text="", data={"sweep_id": 4, "tilts_deg": [0.0, 5.0]}
        )
    )
    snap = live.snapshot()
    t = snap.history[:, 0]
    assert t[-1] == pytest.approx(109.9) and t[-1] - t[0] <= 5.0 + 1e-9
    assert snap.sweep is not None and snap.sweep.sweep_id == 4
    assert snap.sweep.tilt_rad.tolist() == [0.0, 0.1, 0.2]
    assert snap.sweep.result is not None and snap.sweep.result["tilts_deg"] == [0.0, 5.0]
    assert snap.streams["status"].count == 100
    html = status_html(snap)
    assert "<script>" not in html and "&lt;script&gt;" in html, (
        "bus text is escaped before it reaches the page"
    )


def test_the_status_panel_shows_each_streams_threshold_and_a_degraded_stream() -> None:
    streams = {
        "camera-left": {
            "rate_hz": 12.0,
            "age_s": 0.05,
            "alive": True,
            "nominal_hz": 30.0,
            "stale_after_s": 0.3,
            "stale_after_periods": 9.0,
            "degraded": "camera-left 12 Hz, expected 30 Hz",
        },
        "robot": {
            "rate_hz": 1000.0,
            "age_s": 0.001,
            "alive": True,
            "nominal_hz": 1000.0,
            "stale_after_s": 0.05,
            "stale_after_periods": 50.0,
            "degraded": "",
        },
    }
    live = LiveState()
    live.feed("status", dataclasses.replace(_status(1.0, 0.1), streams=streams))
    html = status_html(live.snapshot())
    assert "300 ms (9.0 periods)" in html and "50 ms (50.0 periods)" in html, "thresholds in ms and periods"
    assert "12.0 Hz of 30 Hz" in html, "rate beside its nominal rate"
    assert "Degraded: camera-left 12 Hz, expected 30 Hz" in html, "a slow stream is named before it is stale"


# -- cloud -----------------------------------------------------------------------------------------


def test_cloud_budget_and_decimation() -> None:
    assert point_budget(900_000, 20.0, max_points=10**6) == 900_000 // (BYTES_PER_POINT * 20)
    assert point_budget(10**9, 20.0, max_points=5000) == 5000
    with pytest.raises(ValueError):
        point_budget(0, 20.0, max_points=10)
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    rgb = np.zeros((10, 3), np.uint8)
    p, c = decimate(pts, rgb, 4)
    assert len(p) == len(c) == 4 and p[0, 0] == 0 and p[-1, 0] == 27, "the subset spans the whole cloud"
    z = np.linspace(0, 1, 50)
    colours = height_colors(np.column_stack([np.zeros(50), np.zeros(50), z]).astype(np.float32))
    assert colours[0, 2] > colours[0, 0] and colours[-1, 0] > colours[-1, 2], "low is blue, high is red"


# -- geometry --------------------------------------------------------------------------------------

unit = (
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array).filter(lambda v: np.linalg.norm(v) > 0.2)
)


def _rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    x = a / np.linalg.norm(a)
    y = np.cross(x, b)
    y = y / np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


@settings(deadline=None, max_examples=25)
@given(unit, unit, st.lists(st.floats(-5, 5), min_size=6, max_size=6), st.floats(0.01, 0.08))
def test_patch_lies_on_the_quadric(a: np.ndarray, b: np.ndarray, coeffs: list[float], radius: float) -> None:
    if np.linalg.norm(np.cross(a, b)) < 0.1:
        return
    T = np.eye(4)
    T[:3, :3] = _rotation(a, b)
    T[:3, 3] = [0.4, -0.1, 0.2]
    c = np.array(coeffs) * [0.01, 0.1, 0.1, 1, 1, 1]
    verts, faces = patch_mesh(T, c, T[:3, 3], radius)
    p_l = to_fit_frame(verts.astype(np.float64), T)
    assert np.allclose(p_l[:, 2], height_in_fit_frame(c, p_l[:, 0], p_l[:, 1]), atol=1e-5)
    assert faces.max() < len(verts) and np.hypot(p_l[:, 0], p_l[:, 1]).max() <= radius + 1e-5
    residual = residual_colors(verts, T, c, scale_m=0.005)
    assert (residual[:, 2] > residual[:, 0]).all(), "points on the fit are coloured as zero residual"


@settings(deadline=None, max_examples=40)
@given(unit, unit, st.floats(-1.2, 1.2))
def test_sweep_axis_has_the_signed_tilt_about_probe_x(n: np.ndarray, x: np.ndarray, tilt: float) -> None:
    n = n / np.linalg.norm(n)
    u = x - (x @ n) * n
    if np.linalg.norm(u) < 0.2:
        return
    u = u / np.linalg.norm(u)
    a = axis_at_tilt(n, x, tilt)
    # docs/architecture.md section 3: tilt = signed angle between a and −n_s, measured about probe x.
    measured = math.atan2(float(np.cross(-n, a) @ u), float(a @ -n))
    assert measured == pytest.approx(tilt, abs=1e-9)


def test_a_click_ray_picks_the_nearest_marker() -> None:
    tilts = np.radians([0.0, 10.0, 20.0, 30.0])
    n, x, tip = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.1])
    pos = sweep_marker_positions(tip, n, x, tilts)
    markers = SweepMarkers(tilts, np.ones(4), pos)
    eye = np.array([0.5, -1.0, 0.4])
    assert markers.nearest_to_ray(eye, pos[2] - eye) == 2
    assert markers.nearest_to_ray(pos[1] + [0, 0, 1.0], [0, 0, -1.0]) == 1


# -- B-mode, ROI, bounds ---------------------------------------------------------------------------

ROI = {"apex_row_px": -20.0, "apex_col_px": 100.0, "r_min_px": 60.0, "r_max_px": 150.0, "half_angle_rad": 0.3}


def test_bmode_picture_shows_the_roi() -> None:
    pixels = np.full((200, 200), 60, np.uint8)
    fan = np.array([-20.0, 100.0, 0.6, 210.0])
    img = render_bmode(pixels, fan, np.array([3e-4, 3e-4]), roi=FanRoi.from_json(ROI), caption="score 0.5")
    assert img.shape == (222, 200, 3) and img.dtype == np.uint8
    assert (img == ROI_COLOUR).all(axis=2).sum() > 100
    plain = render_bmode(pixels, fan, np.array([3e-4, 3e-4]), roi=None, caption="x")
    assert (plain == ROI_COLOUR).all(axis=2).sum() == 0
    wide = render_bmode(
        np.zeros((100, 1280), np.uint8), fan, np.array([3e-4, 3e-4]), roi=None, caption="", max_width_px=640
    )
    assert wide.shape[1] == 640


def test_roi_and_bounds_from_the_backend() -> None:
    with pytest.raises(RoiError, match="r_max_px"):
        FanRoi.from_json({**ROI, "r_max_px": "far"})
    with pytest.raises(RoiError, match="half_angle_rad"):
        FanRoi.from_json({**ROI, "half_angle_rad": 2.0})
    info = BackendInfo()
    assert info.bounds("force_setpoint_n") is None and info.roi is None and "not reported" in info.roi_problem
    changed = info.update(
        {"limits": {"force_setpoint_n": {"min": 1.0, "max": 15.0, "value": 7.0}}, "roi": ROI}
    )
    assert changed and info.roi is not None
    b = info.bounds("force_setpoint_n")
    assert b is not None and (b.lo, b.hi, b.initial) == (1.0, 15.0, 7.0)
    assert not info.update(
        {"limits": {"force_setpoint_n": {"min": 1.0, "max": 15.0, "value": 7.0}}, "roi": ROI}
    )
    info.update({"limits": {"force_setpoint_n": {"min": 5.0, "max": 1.0}}, "roi": {"r_min_px": 1}})
    assert info.bounds("force_setpoint_n") is None, "an inverted range is not a bound"
    assert "cannot be drawn" in info.roi_problem
    info.update({"roi_error": "fan needs max_radius_px > 0"})
    assert info.roi is None and "max_radius_px > 0" in info.roi_problem


def test_plot_range_ignores_gaps() -> None:
    from app.plots import y_range

    assert y_range((np.full(5, np.nan),), min_span=1.0) is None
    lo, hi = y_range((np.array([1.0, 2.0, np.nan]), np.full(3, np.nan)), min_span=5.0)
    assert lo <= 1.0 - 1.5 and hi >= 2.0 + 1.5 and hi - lo >= 5.0
    assert y_range((np.array([1.2, 2.1]),), min_span=5.0, current=(lo, hi)) == (lo, hi), (
        "a range that fits stays"
    )
    moved = y_range((np.array([1.0, 9.0]),), min_span=5.0, current=(lo, hi))
    assert moved is not None and moved[1] >= 9.0


def test_the_robot_stream_is_decoded_when_shown_and_bad_payloads_are_counted(bus_endpoint: str) -> None:
    from bus import keys
    from bus.session import Bus, open_session

    live = LiveState()
    state = m.RobotState(
        seq=5, stamp_s=1.0, q=np.zeros(7), dq=np.zeros(7), T_b_p=np.eye(4), wrench_p=np.zeros(6)
    )
    with open_session(bus_endpoint) as s:
        bus = Bus(s)
        live.attach(bus)
        key = bus.key(keys.ROBOT_STATE_LOW)
        s.put(key, b"not a message")
        wait = 0
        while live.seq("robot") < 1 and wait < 100:
            time.sleep(0.05)
            wait += 1
        assert live.newest("robot") is None and live.dropped["robot"] == 1
        s.put(key, state.encode())
        while live.seq("robot") < 2 and wait < 200:
            time.sleep(0.05)
            wait += 1
        got = live.newest("robot")
        live.close()
        bus.close()
    assert isinstance(got, m.RobotState) and got.seq == 5


def test_the_console_line_gives_procedure_age_and_a_serial_warning() -> None:
    now = datetime(2025, 3, 1, 12, 0, tzinfo=UTC)
    prov = {
        "procedure": "hand-eye",
        "created_utc": (now - timedelta(hours=5, minutes=3)).isoformat(),
        "camera_serials": {"left": "A1", "right": "B2"},
    }
    line, warning = calibration_text(
        prov, "/x/calibration-1-hand-eye.json", now, {"left": "A1", "right": "B2"}
    )
    assert line == "Calibration calibration-1-hand-eye.json: hand-eye, 5 h old" and warning == ""
    _, warning = calibration_text(prov, "/x/c.json", now, {"left": "A1", "right": "Z9"})
    assert warning == "Cameras differ from the calibration (recalibrate): right is Z9, the file has B2"
    _, warning = calibration_text(prov, "/x/c.json", now, None)
    assert warning == ""  # unknown serials: nothing to compare
    line, _ = calibration_text({}, "/x/default.json", now, None)
    assert line == "Calibration default.json: typed in (no procedure, no date)"
    prov["created_utc"] = (now - timedelta(seconds=40)).isoformat()
    assert calibration_text(prov, "c.json", now, None)[0].endswith("40 s old")
