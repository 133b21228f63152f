"""`cocarry dashboard`: the Viser instructor dashboard attached to running servers.

    cocarry dashboard                                  # the embedded default tcp/127.0.0.1:7447
    cocarry dashboard --connect tcp/10.0.0.5:7447 --port 8081 --session demo
    cocarry dashboard --zenoh-config site/clients/instructor.json5   # a secured router

The page is served on 127.0.0.1 unless --host says otherwise. The first line
on stdout is the instructor's URL: it carries this start's access token
(?token=...), and only a page opened with it can act on the session. The same
URL without the token is a read-only view (scene and plots, controls off).
A fixed token can be given in the environment variable COCARRY_DASHBOARD_TOKEN
(e.g. behind a reverse proxy: docs/dashboard.md). Ctrl-C (or SIGTERM) stops it.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from ..web.access import access_token, add_access_arguments, start_message
from ..web.dashboard import DEFAULT_CONNECT, Dashboard


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of a server or router (repeatable; default {DEFAULT_CONNECT[0]}, or the --zenoh-config file's endpoints)",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 config used as is (mode, credentials, TLS), e.g. clients/instructor.json5 of `cocarry security init` "
        "for a secured router; precedence: --connect given here, then the file, then the default",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="web port (default 8080; 0 = any free port)")
    parser.add_argument("--session", default=None, help="session to show first (default: the first one found)")
    parser.add_argument("--update-hz", type=float, default=30.0, help="scene refresh rate, at most 60 (default 30)")
    add_access_arguments(parser)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        dash = Dashboard(connect=args.connect, zenoh_config=args.zenoh_config, host=args.host, port=args.port,
                         session=args.session, update_hz=args.update_hz, access_token=access_token(args),
                         allowed_origins=args.allow_origin)
    except ValueError as exc:
        print(f"cocarry dashboard: {exc}", file=sys.stderr)
        return 2
    try:
        dash.start()
    except Exception as exc:  # noqa: BLE001 - e.g. the router refuses the credentials: say so, exit non-zero
        print(f"cocarry dashboard: cannot start: {exc}", file=sys.stderr)
        return 1
    with dash:
        print(start_message(dash), flush=True)
        stop.wait()
        print("cocarry dashboard: stopping", file=sys.stderr)
    for sig, handler in previous.items():
        signal.signal(sig, handler)
    return 0
