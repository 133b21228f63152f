"""cocarry playback FILE: play a recording into the instructor dashboard (1x or faster, pause, seek).

The recording appears as a read-only session "<session>-playback" (or
--session) on the Zenoh endpoint the player listens on; any dashboard attached
there shows it as a playback: a time slider, Play / Pause and a speed picker,
and none of a live session's controls (recording, gains, kick, limits).
--dashboard starts one in this process and prints its URL (with its access
token; without the token the page is a read-only view). Seek from scripts with
a Command set_parameter playback.time = <seconds from the start>.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from ..web.access import access_token, add_access_arguments, start_message


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("file", type=Path, help="an MCAP recording written by cocarry serve")
    parser.add_argument("--speed", type=float, default=1.0, help="playback speed, × real time (default 1)")
    parser.add_argument("--session", help="session name to play as (default <recorded>-playback)")
    parser.add_argument("--listen", action="append", metavar="EP", help="Zenoh endpoint to listen on (default tcp/127.0.0.1:7448)")
    parser.add_argument("--connect", action="append", metavar="EP", help="Zenoh endpoint to connect to (e.g. a router)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--dashboard", action="store_true", help="also start a dashboard on 127.0.0.1")
    parser.add_argument("--dashboard-port", type=int, default=8080, metavar="PORT", help="dashboard port (0 = any free; default 8080)")
    add_access_arguments(parser)
    parser.add_argument("--duration", type=float, help="stop after this many wall seconds (default: at Ctrl-C)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object on stdout at the end")


def run(args: argparse.Namespace) -> int:
    from ..recordings.playback import PlaybackConfig, Player

    if not args.file.exists():
        print(f"cocarry playback: {args.file} does not exist", file=sys.stderr)
        return 2
    listen = tuple(args.listen or (() if args.connect else ("tcp/127.0.0.1:7448",)))
    try:
        config = PlaybackConfig(args.file, listen, tuple(args.connect or ()), args.session, args.speed, args.loop)
        player = Player(config)
    except ValueError as exc:
        print(f"cocarry playback: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    dashboard = None
    with player:
        print(
            f"cocarry playback: {args.file} ({player.duration:.1f} s) as session {player.session!r} "
            f"on {', '.join(listen or config.connect)} at {args.speed:g}×",
            file=sys.stderr,
        )
        if args.dashboard:
            from ..web.dashboard import Dashboard

            endpoints = [e for e in (listen or config.connect)]
            try:
                dashboard = Dashboard(connect=endpoints, port=args.dashboard_port, session=player.session,
                                      access_token=access_token(args), allowed_origins=args.allow_origin).start()
            except (ValueError, RuntimeError) as exc:
                print(f"cocarry playback: cannot start the dashboard: {exc}", file=sys.stderr)
                return 1
            print(start_message(dashboard).replace("cocarry dashboard:", "cocarry playback: dashboard"), file=sys.stderr)
        stop.wait(args.duration)
        summary = {"file": str(args.file), "session": player.session, "duration_s": player.duration,
                   "position_s": player.position, "states_published": player.published}
        if dashboard is not None:
            dashboard.stop()
    print(json.dumps(summary) if args.json else f"played to t = {summary['position_s']:.2f} s, {player.published} states")
    return 0
