"""`cocarry bench latency`: both clients (this process's Python trainees and the native client library)
against real `cocarry serve` subprocesses in one run; the figures are printed, never asserted on."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_latency_measures_both_clients_in_one_run() -> None:
    """Both clients, every trainee's Join asking for 20 periodic WrenchOuts a second (granted every 50 ticks)."""
    done = subprocess.run(
        [sys.executable, "-m", "cocarry.commands.cli", "bench", "latency", "--trainees", "2", "--seconds", "1", "--warmup", "0.5",
         "--client", "both", "--wrench-rate-hz", "20", "--json"],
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
        assert run["wrench_rate_hz_asked"] == 20.0 and run["wrench_every_ticks_granted"] == 50, (client, run)
        assert run["wrench_outs_received_per_s_per_trainee"] > 0, (client, run)


def test_split_sessions() -> None:
    from cocarry.commands.bench_latency import split_sessions

    assert split_sessions(64, 4) == [4] * 16
    assert split_sessions(8, 4) == [4, 4]
    assert split_sessions(5, 2) == [2, 2, 1]
    assert split_sessions(3, 0) == [3]  # no --sessions-of: one session
    assert split_sessions(3, 8) == [3]


def test_sessions_of_spreads_the_trainees_and_reports_client_and_server_cpu() -> None:
    """--sessions-of 2 with 5 trainees: 3 sessions on one server, the native clients one process per session;
    both clients' runs carry the server's and the clients' CPU (figures, not speeds: only that they were read)."""
    import math

    done = subprocess.run(
        [sys.executable, "-m", "cocarry.commands.cli", "bench", "latency", "--trainees", "5", "--sessions-of", "2",
         "--seconds", "1", "--warmup", "0.5", "--client", "both", "--workers", "1", "--json"],
        capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)
    assert result["sessions_of"] == 2
    runs = {r["client"]: r for r in result["runs"]}
    assert set(runs) == {"python", "native"}
    for client, run in runs.items():
        assert run["trainees"] == 5 and run["sessions"] == 3 and run["trainees_per_session"] == 2, (client, run)
        assert run["ticks_per_s_per_session"] > 0 and run["latency_ms"]["n"] > 0, (client, run)  # every session ticked, poses answered
        cpu = run["cpu"]
        for key in ("server_s_per_s", "clients_s_per_s", "machine_s_per_s", "window_s"):
            assert math.isfinite(cpu[key]) and cpu[key] > 0, (client, key, cpu)
        assert cpu["processes"]["server"] == run["server_processes"] == 1, (client, cpu)  # --workers 1: the serve process alone
    assert runs["native"]["cpu"]["processes"]["clients"] == 3  # one native client process per session
    assert runs["python"]["cpu"]["processes"]["clients"] == 1  # this bench process
    # the native trainees of all three sessions were answered
    assert runs["native"]["latency_ms"]["p50"] <= runs["native"]["latency_ms"]["p99"]
