"""`cocarry bench capacity`: the capacity plan's model (pure), the byte counter it reads (a real socket), and the
bench at its smallest size (real routers, a real server, native trainees): one JSON object, predicted and measured
figures all finite and positive. No figure is compared with a speed."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading

from cocarry.commands import bench_capacity as bc


def test_topology_and_prediction_scale_with_the_sessions() -> None:
    small, big = bc.topology(4, 4, 2, 2), bc.topology(8, 4, 2, 2)
    assert (small["servers"], small["edge_routers"], small["routers"], small["trainees"]) == (2, 2, 3, 16)
    assert (big["servers"], big["edge_routers"], big["routers"], big["trainees"]) == (4, 4, 5, 32)
    assert big["server_of"] == [0, 1, 2, 3, 0, 1, 2, 3] and big["edge_of"] == [0, 0, 1, 1, 2, 2, 3, 3]
    p4, p8 = bc.predict(small), bc.predict(big)
    assert math.isclose(p8["core_in_B_per_s"], 2 * p4["core_in_B_per_s"])  # the core carries every trainee
    assert math.isclose(p8["edge_in_B_per_s"], p4["edge_in_B_per_s"])  # a room holds as many trainees either way
    assert math.isclose(p8["total_cpu_s_per_s"], 2 * p4["total_cpu_s_per_s"])
    assert p4["up_B_per_s_per_trainee"] == bc.PLAN["trainee_up_B_per_s"]
    assert p4["edge_fan_out"] > 1  # a room's trainees get more than the room's link brings in (the state, per trainee)


def test_tcp_bytes_counts_what_a_socket_sent_and_received() -> None:
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    got = bytearray()

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            while len(got) < 300_000:
                got.extend(conn.recv(65536))
            conn.sendall(b"y" * 7_000)
            conn.recv(1)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    with socket.create_connection(("127.0.0.1", port)) as c:
        c.sendall(b"x" * 300_000)
        back = b""
        while len(back) < 7_000:
            back += c.recv(65536)
        counts = bc.tcp_bytes()[os.getpid()]
        to_server = counts["by_peer"][port]
        assert to_server[0] >= 300_000 and to_server[1] >= 7_000, to_server  # (sent, received) of the client socket
        assert counts["sent"] >= 307_000 and counts["received"] >= 307_000  # both ends are this process
        c.sendall(b"!")
    thread.join(10)
    server.close()


def test_bench_capacity_smallest_size_prints_predicted_and_measured() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "cocarry.commands.cli", "bench", "capacity", "--sizes", "1", "--sessions-of", "2",
         "--sessions-per-server", "1", "--sessions-per-router", "1", "--seconds", "1", "--warmup", "0.5", "--json"],
        capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)  # exactly one JSON object on stdout
    assert result["bench"] == "capacity" and len(result["sizes"]) == 1
    size = result["sizes"][0]
    assert size["topology"]["trainees"] == 2 and size["topology"]["routers"] == 2 and size["topology"]["servers"] == 1
    predicted, measured = size["predicted"], size["measured"]
    assert set(bc.FIGURES) <= set(predicted) & set(measured)
    assert isinstance(predicted["fits"], bool)
    for key in bc.FIGURES:
        for name, figure in (("predicted", predicted[key]), ("measured", measured[key])):
            assert isinstance(figure, (int, float)) and math.isfinite(figure) and figure > 0, (name, key, figure)
    assert measured["real_time_fraction"] > 0 and measured["window_s"] > 0
