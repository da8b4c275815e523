"""``omnitilt record start|stop|status``: record the running system's bus to MCAP.

``start``, ``stop`` and ``status`` send the backend's ``record_start`` / ``record_stop`` / ``status``
commands as ``omnitilt command`` does (signed with the command line's credential where the bus has
one). ``start --scenario NAME [--profile P] [--set K=V]`` also names what runs: the scenario is
loaded here with the twin's own reader (so a wrong name or key is refused before anything records)
and its parameters go into the file's ``scenario`` metadata record; the scene the twin reports on
``sim/truth`` is recorded beside it by the recorder itself.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bus.messages import Command


def _scenario_args(args: argparse.Namespace) -> dict[str, Any] | None:
    """What ``start`` says runs: {"name", "profile", "overrides", "parameters"}; None if nothing given."""
    if args.scenario is None:
        if args.set:
            raise ValueError("--set needs --scenario")
        return {"profile": args.profile} if args.profile else None
    from drivers.twin import DEFAULT_PROFILE, load_scenario

    profile = args.profile or DEFAULT_PROFILE
    scenario = load_scenario(args.scenario, list(args.set), profile=profile)
    return {
        "name": scenario.name,
        "profile": scenario.profile,
        "overrides": list(args.set),
        "parameters": scenario.to_dict(),
    }


def _send(args: argparse.Namespace, cmd: Command) -> int:
    from omnitilt.status import _request

    try:
        reply, _ = _request(args, cmd.validate())
    except (TimeoutError, ValueError) as exc:
        print(f"omnitilt record: {exc}", file=sys.stderr)
        return 2
    if not reply.accepted:
        print(f"omnitilt record {args.action}: refused: {reply.reason}", file=sys.stderr)
        return 1
    info = reply.data.get("recording", {}) if cmd.name == "status" else reply.data
    print(render_info(info))
    return 0


def render_info(info: dict[str, Any]) -> str:
    """The recorder's ``info()`` as lines for people."""
    if not info:
        return "recorder: no information"
    state = "recording" if info.get("recording") else "not recording"
    lines = [f"{state}   {info.get('path') or '—'}"]
    lines.append(
        f"messages {info.get('messages', 0)}   foxglove {info.get('foxglove', 0)}   "
        f"dropped {info.get('dropped', 0)}   queued {info.get('queued', 0)}   "
        f"duration {float(info.get('duration_s', 0.0)):.1f} s"
    )
    if info.get("skipped"):
        lines.append(f"without a Foxglove view: {info['skipped']}")
    if info.get("error"):
        lines.append(f"writer stopped: {info['error']}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="omnitilt record", description="Start, stop or ask about a recording of the bus (MCAP)."
    )
    sub = parser.add_subparsers(dest="action", required=True)
    start = sub.add_parser("start", help="start recording (the backend writes the file)")
    start.add_argument("--name", default="", help="file name stem (letters, digits, _ . -)")
    start.add_argument(
        "--scenario", default=None, help="the twin's scenario that runs (recorded with the file)"
    )
    start.add_argument("--profile", default=None, help="the twin's error profile: ideal, bench or harsh")
    start.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="scenario override")
    start.add_argument(
        "--camera-every",
        type=int,
        default=None,
        metavar="N",
        help="keep one frame in N of each camera (default: the backend's, 10; 1 keeps every frame, "
        "as a lockstep replay needs: 1.5-2.2 GB a minute of the whole twin system, omnitilt bench record --live)",
    )
    sub.add_parser("stop", help="stop recording and finish the file")
    sub.add_parser("status", help="whether a recording runs, its file, counts and drops")
    for p in (start, sub.choices["stop"], sub.choices["status"]):
        p.add_argument("--bus", default=None, help="zenoh hub endpoint (default $OMNITILT_BUS)")
        p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the backend")
    args = parser.parse_args(argv)
    if args.action == "start":
        try:
            scenario = _scenario_args(args)
        except ValueError as exc:
            print(f"omnitilt record start: {exc}", file=sys.stderr)
            return 2
        cmd_args: dict[str, Any] = {"name": args.name}
        if scenario is not None:
            cmd_args["scenario"] = scenario
        if args.camera_every is not None:
            cmd_args["rgbd_every"] = args.camera_every
        return _send(args, Command(name="record_start", args=cmd_args, issuer="cli", role="cli"))
    name = "record_stop" if args.action == "stop" else "status"
    return _send(args, Command(name=name, issuer="cli", role="cli"))
