"""``cocarry bench dashboard``: the server's tick figures with 0 and with N browsers on the dashboard.

Starts ``cocarry demo`` (server, two scripted trainees in antagonism, the
dashboard) on free loopback ports, samples the session's Status over a window
with no browser, then opens N headless Chromium pages (Debian's
/usr/bin/chromium, driven by Playwright) on the dashboard and samples again.
The browsers run on this machine too, so on a small machine their rendering
competes with the server for CPU; the figures say how much.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from typing import Any

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def configure_dashboard_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--browsers", type=int, default=3, help="browsers to connect (default 3)")
    p.add_argument("--window", type=float, default=10.0, help="seconds per sample window (default 10)")


def _sample(client: Any, seconds: float) -> dict[str, float]:
    a = client.query_status()
    t0 = time.monotonic()
    time.sleep(seconds)
    b = client.query_status()
    dt = time.monotonic() - t0
    return {"ticks_per_s": (b.tick - a.tick) / dt, "overruns_per_s": (b.tick_overruns - a.tick_overruns) / dt}


def _connect_when_ticking(endpoint: str, demo: subprocess.Popen) -> Any:
    """An instructor client of the demo session, once its server answers Status (≤ 60 s)."""
    from ..clients.sdk import TraineeClient
    from ..protocol import cocarry_pb2 as pb

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and demo.poll() is None:
        client = TraineeClient("demo", "bench-observer", connect=[endpoint], role=pb.ROLE_INSTRUCTOR)
        try:
            client.__enter__()
        except Exception:  # the demo's server is not listening yet
            time.sleep(0.5)
            continue
        try:
            client.query_status(timeout=1.0)
            return client
        except Exception:  # listening, but the session is not up yet
            client.__exit__(None, None, None)
            time.sleep(0.5)
    raise RuntimeError("the demo server did not come up within 60 s")


def run_dashboard_bench(args: argparse.Namespace) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    zenoh_port, web_port = _free_port(), _free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    duration = 3 * args.window + 40
    demo = subprocess.Popen(
        [sys.executable, "-m", "cocarry.commands.cli", "demo", "--listen", endpoint, "--duration", str(duration),
         "--no-record", "--dashboard-port", str(web_port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        client = _connect_when_ticking(endpoint, demo)
        with client:
            time.sleep(2.0)
            alone = _sample(client, args.window)
            with sync_playwright() as p:
                browsers = [p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
                            for _ in range(args.browsers)]
                for b in browsers:
                    # The page without the token: a read-only viewer, which gets the same scene and plots
                    # (the load measured) and whose inputs the dashboard refuses.
                    b.new_page().goto(f"http://127.0.0.1:{web_port}", timeout=60_000)
                time.sleep(3.0)
                watched = _sample(client, args.window)
                for b in browsers:
                    b.close()
    finally:
        demo.terminate()
        demo.wait(30)
    return {
        "bench": "dashboard",
        "cpus": os.cpu_count(),
        "browsers": args.browsers,
        "window_s": args.window,
        "no_browser": alone,
        "with_browsers": watched,
        "tick_rate_ratio": watched["ticks_per_s"] / alone["ticks_per_s"],
        "_text": (
            f"server ticks/s: {alone['ticks_per_s']:.1f} with no browser, {watched['ticks_per_s']:.1f} with "
            f"{args.browsers} (ratio {watched['ticks_per_s'] / alone['ticks_per_s']:.3f}); overruns/s: "
            f"{alone['overruns_per_s']:.1f} → {watched['overruns_per_s']:.1f} (browsers share this machine's "
            f"{os.cpu_count()} CPUs)"
        ),
    }
