"""`cocarry bench latency`: both clients (this process's Python trainees and the native client library)
against real `cocarry serve` subprocesses in one run; the figures are printed, never asserted on."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_latency_measures_both_clients_in_one_run() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "cocarry.commands.cli", "bench", "latency", "--trainees", "2", "--seconds", "1", "--warmup", "0.5",
         "--client", "both", "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)  # one JSON object on stdout
    runs = {r["client"]: r for r in result["runs"]}
    assert set(runs) == {"python", "native"}
    for client, run in runs.items():
        assert run["trainees"] == 2 and run["latency_ms"]["n"] > 0, (client, run)  # poses were answered
        assert run["latency_ms"]["p50"] <= run["latency_ms"]["p99"] <= run["latency_ms"]["max"], (client, run)
        assert run["poses_sent_per_s"] > 0 and run["ticks_per_s_per_session"] > 0
