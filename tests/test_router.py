"""Scale-out through Zenoh routers, for real: `cocarry router` and `cocarry serve` subprocesses on free loopback ports.

* a router, a second "site" router connected to it, two `cocarry serve`
  processes (one session each) connected to the first router, and trainee
  clients that connect only to a router: both sessions answer at once;
* a second server for an already-served session is refused (exit 3, clear message);
* a client keeps working after its router is killed and restarted on the same port;
* the traffic of one trainee at the default rates, measured on the wire by a
  byte-counting TCP relay between the trainee and its router, and as
  serialized message bytes (docs/deployment.md quotes these figures).
  Run ``python tests/test_router.py --seconds 10`` to print the measurement.

Never port 7447; never a non-loopback address.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cocarry.clients.scripted import make_handle_pose, offset_pose
from cocarry.clients.sdk import TraineeClient
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys

from test_runtime import endpoint, free_port, wait_until

REPO = Path(__file__).resolve().parents[1]
COCARRY = [sys.executable, "-m", "cocarry.commands.cli"]
START_TIMEOUT_S = 30.0  # a loaded 2-core box takes seconds to import pinocchio


class Proc:
    """A cocarry subprocess whose stderr goes to a file (read it in failure messages)."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.args = args
        self.log = log
        self._log_file = open(log, "w")
        self.popen = subprocess.Popen(COCARRY + args, stdout=subprocess.PIPE, stderr=self._log_file, text=True, cwd=REPO)

    def stderr(self) -> str:
        if not self._log_file.closed:
            self._log_file.flush()
        return self.log.read_text()

    def readline(self, timeout: float = START_TIMEOUT_S) -> str:
        """One stdout line (the router prints one when it listens)."""
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.append(self.popen.stdout.readline()), daemon=True)  # type: ignore[union-attr]
        reader.start()
        reader.join(timeout)
        assert out and out[0], f"{self.args[0]} printed nothing within {timeout} s (rc={self.popen.poll()}): {self.stderr()}"
        return out[0]

    def stop(self, sig: int = signal.SIGTERM, expect_rc: int | None = 0) -> int | None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            rc = self.popen.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            rc = self.popen.wait()
            raise AssertionError(f"{self.args[0]} did not stop on {signal.Signals(sig).name}: {self.stderr()}")
        finally:
            self._log_file.close()
        if expect_rc is not None:
            assert rc == expect_rc, f"{self.args[0]} exited {rc} (wanted {expect_rc}): {self.stderr()}"
        return rc


def start_router(tmp: Path, port: int, *extra: str, name: str = "router") -> tuple[Proc, str]:
    """`cocarry router` on ``port``; returns it and its printed line once it listens."""
    proc = Proc(["router", "--listen", endpoint(port), *extra], tmp / f"{name}-{port}-{time.monotonic_ns()}.log")
    line = proc.readline()
    return proc, line


def start_serve(tmp: Path, router_port: int, session: str, server_id: str, *extra: str) -> Proc:
    """`cocarry serve` owning ``session``, connected in client mode to the router on ``router_port``.

    Client mode, not peer: measured here, a peer server attached to a router
    never gets an answer to its liveliness query for the other servers' tokens
    (so a duplicate would not be refused), a client does.
    """
    args = ["serve", "--mode", "client", "--connect", endpoint(router_port), "--session", session,
            "--server-id", server_id, "--no-record", "--no-unknown-session-reports", *extra]
    return Proc(args, tmp / f"serve-{server_id}.log")


def zenoh_client(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def server_tokens(z: zenoh.Session, session: str) -> list[str]:
    return [str(r.ok.key_expr) for r in z.liveliness().get(keys.servers_of(session), timeout=1.0) if r.ok is not None]


def wait_served(port: int, session: str, server: Proc, timeout: float = START_TIMEOUT_S) -> str:
    """Wait until a server's liveliness token for ``session`` is visible through the router on ``port``."""
    with zenoh_client(port) as z:
        def ready() -> list[str]:
            assert server.popen.poll() is None, f"cocarry serve exited early: {server.stderr()}"
            return server_tokens(z, session)

        return wait_until(ready, timeout, f"a server token for session {session!r}")[0]


def pose_round_trip(client: TraineeClient, timeout: float = 10.0) -> pb.WrenchOut:
    """Publish the trainee's current proxy pose and wait for the WrenchOut answering it."""
    state = client.wait_for_state(timeout=timeout)
    mine = client.my_state(state)
    assert mine is not None, f"{client.trainee} missing from the session state"
    sent = client.publish_pose(frames.pose_to_matrix(mine.proxy))
    return client.wait_for_wrench(timeout=timeout, answering_seq=sent.seq)


# ---- a two-server, two-router fabric shared by the tests of this module ---------------------
@dataclass
class Fabric:
    router_port: int
    site_port: int  # second router ("remote site") connected to the first
    servers: dict[str, Proc] = field(default_factory=dict)  # session -> its server
    tmp: Path = Path(".")


@pytest.fixture(scope="module")
def fabric(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fabric]:
    tmp = tmp_path_factory.mktemp("fabric")
    port, site_port = free_port(), free_port()
    router, _ = start_router(tmp, port)
    site, line = start_router(tmp, site_port, "--connect", endpoint(port), name="site")
    assert endpoint(site_port) in line and endpoint(port) in line, line
    fab = Fabric(port, site_port, tmp=tmp)
    try:
        fab.servers["alpha"] = start_serve(tmp, port, "alpha", "srv-a")
        fab.servers["beta"] = start_serve(tmp, port, "beta", "srv-b")
        for session, proc in fab.servers.items():
            wait_served(port, session, proc)
        yield fab
    finally:
        for proc in fab.servers.values():
            proc.stop()
        site.stop()
        router.stop()


def test_two_servers_behind_routers_serve_their_sessions_at_once(fabric: Fabric) -> None:
    # alpha's trainee is in the "centre" (main router); beta's at the "remote site" router.
    with TraineeClient("alpha", "trainee1", [endpoint(fabric.router_port)]) as a, \
         TraineeClient("beta", "trainee1", [endpoint(fabric.site_port)]) as b:
        assert a.join(timeout=5.0).accepted and b.join(timeout=5.0).accepted
        # both sessions answer poses while both clients are connected
        for _round in range(3):
            wa, wb = pose_round_trip(a), pose_round_trip(b)
            assert (wa.session, wb.session) == ("alpha", "beta")
            assert np.all(np.isfinite(frames.msg_to_wrench(wa.wrench)))
        sa, sb = a.query_status(timeout=3.0), b.query_status(timeout=3.0)
        assert (sa.server_id, sb.server_id) == ("srv-a", "srv-b")
        assert next(t for t in sa.trainees if t.trainee == "trainee1").accepted >= 3
        assert next(t for t in sb.trainees if t.trainee == "trainee1").accepted >= 3
    with zenoh_client(fabric.site_port) as z:  # discovery through the site router sees both servers
        assert server_tokens(z, "alpha") == [keys.server_token_key("srv-a", "alpha")]
        assert server_tokens(z, "beta") == [keys.server_token_key("srv-b", "beta")]


def test_second_server_for_a_served_session_is_refused(fabric: Fabric) -> None:
    dup = start_serve(fabric.tmp, fabric.router_port, "alpha", "srv-dup")
    try:
        rc = dup.popen.wait(timeout=START_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        rc = None  # it is serving alpha too: stop it before failing so it cannot disturb the other tests
    text = dup.stderr()
    dup.stop(expect_rc=None)
    assert rc == 3, f"a second server for session alpha was not refused (rc={rc}): {text}"
    assert "session 'alpha' is already served by another server" in text and "srv-a" in text, text
    with zenoh_client(fabric.router_port) as z:  # the first owner is untouched
        assert server_tokens(z, "alpha") == [keys.server_token_key("srv-a", "alpha")]
    with TraineeClient("alpha", "trainee2", [endpoint(fabric.router_port)]) as c:
        assert pose_round_trip(c).session == "alpha"


def test_client_reconnects_after_the_router_restarts(tmp_path: Path) -> None:
    port = free_port()
    router, _ = start_router(tmp_path, port)
    server = start_serve(tmp_path, port, "gamma", "srv-g")
    try:
        wait_served(port, "gamma", server)
        with TraineeClient("gamma", "trainee1", [endpoint(port)]) as c:
            pose_round_trip(c)
            router.stop(signal.SIGKILL, expect_rc=None)  # a crash, not a clean stop
            before = c.wrenches_received
            time.sleep(0.5)
            assert c.wrenches_received - before <= 2, "wrenches kept arriving with the router dead"
            router, line = start_router(tmp_path, port)
            assert endpoint(port) in line
            # Zenoh clients and peers retry their connect endpoints: the same TraineeClient works again
            state = wait_until(lambda: c.states_received > 0 and c.latest_state(), 20.0, "state after the restart")
            mine = c.my_state(state)
            assert mine is not None

            def answered() -> bool:
                sent = c.publish_pose(frames.pose_to_matrix(mine.proxy))
                w = c.latest_wrench()
                return w is not None and c.wrenches_received > before and w.answers_seq >= sent.seq - 5

            wait_until(answered, 20.0, "a wrench answering a pose after the router restart", interval=0.1)
            assert c.query_status(timeout=3.0).server_id == "srv-g"
    finally:
        server.stop()
        router.stop()


def test_router_cli_json_port_in_use_and_sigint(tmp_path: Path) -> None:
    port = free_port()
    proc = Proc(["router", "--listen", endpoint(port), "--json"], tmp_path / "r.log")
    info = json.loads(proc.readline())
    assert info["listen"] == [endpoint(port)] and info["mode"] == "router" and len(info["zid"]) >= 16
    assert not (info["usrpwd"] or info["access_control"] or info["tls"])
    busy = subprocess.run(COCARRY + ["router", "--listen", endpoint(port), "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert busy.returncode == 2 and "Address already in use" in busy.stderr, busy.stderr
    bad = subprocess.run(COCARRY + ["router", "--config", str(tmp_path / "missing.json5")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "missing.json5" in bad.stderr, bad.stderr
    proc.stop(signal.SIGINT)
    assert "stopped" in proc.stderr()


# ---- traffic per trainee --------------------------------------------------------------------
def tcp_bytes(local: str, remote: str) -> tuple[int, int]:
    """Kernel TCP counters (bytes_sent, bytes_received) of the loopback connection ``local`` -> ``remote`` (``ss -ti``).

    These are the bytes of the Zenoh link itself (Zenoh framing, batching,
    keep-alives and declarations included), with nothing in the path.
    """
    lport, rport = local.rsplit(":", 1)[1], remote.rsplit(":", 1)[1]
    out = subprocess.run(["ss", "-tinH", "state", "established", f"( sport = :{lport} and dport = :{rport} )"],
                         capture_output=True, text=True, check=True).stdout
    sent = [int(x) for x in re.findall(r"bytes_sent:(\d+)", out)]
    received = [int(x) for x in re.findall(r"bytes_received:(\d+)", out)]
    assert len(sent) == 1 and len(received) <= 1, f"expected one TCP connection {local} -> {remote}, ss said: {out!r}"
    return sent[0], (received[0] if received else 0)


def measure_trainee_traffic(router_port: int, session: str, trainee: str, seconds: float, pose_hz: float = 90.0) -> dict:
    """Run one VR trainee (90 Hz sine poses) against the router on ``router_port`` for ``seconds``; bytes/s both ways.

    ``payload_*``: serialized protobuf bytes counted by the trainee;
    ``wire_*``: the kernel's byte counters of the trainee's TCP link to its
    router (:func:`tcp_bytes`).
    """
    counts = {"wrench": [0, 0], "state": [0, 0], "error": [0, 0]}  # messages, payload bytes
    sent = [0, 0]
    lock = threading.Lock()
    measuring = threading.Event()

    sim_times: list[float] = []  # first and last SessionState.sim_time seen while measuring

    def counter(name: str):
        def on_sample(sample: zenoh.Sample) -> None:
            if measuring.is_set():
                with lock:
                    counts[name][0] += 1
                    counts[name][1] += len(sample.payload)
                if name == "state":
                    sim_times[1:] = [pb.SessionState.FromString(sample.payload.to_bytes()).sim_time]
                    if len(sim_times) == 1:
                        sim_times.append(sim_times[0])
        return on_sample

    with zenoh_client(router_port) as z:
        link = next(iter(z.info.links()))
        wire = lambda: tcp_bytes(str(link.src), str(link.dst))  # noqa: E731
        subs = [
            z.declare_subscriber(keys.wrench_key(session, trainee), counter("wrench")),
            z.declare_subscriber(keys.state_key(session), counter("state")),
            z.declare_subscriber(keys.error_key(session), counter("error")),
        ]
        pub = z.declare_publisher(keys.handle_key(session, trainee), express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
        token = z.liveliness().declare_token(keys.presence_key(session, trainee))
        first: list[pb.SessionState] = []
        probe = z.declare_subscriber(keys.state_key(session), lambda s: first.append(pb.SessionState.FromString(s.payload.to_bytes())))
        wait_until(lambda: first, 10.0, "a SessionState through the router")
        probe.undeclare()
        base = next(frames.pose_to_matrix(t.proxy) for t in first[-1].trainees if t.trainee == trainee)
        amplitude = np.full(6, 0.02)
        period = 1.0 / pose_hz
        seq = 0

        def send(t: float) -> None:
            nonlocal seq
            seq += 1
            data = make_handle_pose(session, trainee, seq, offset_pose(base, amplitude * math.sin(2 * math.pi * 0.5 * t))).SerializeToString()
            pub.put(data)
            if measuring.is_set():
                sent[0] += 1
                sent[1] += len(data)

        start = time.monotonic()
        k = 0
        warm_until = start + 1.0  # joined, streaming: measure the steady state only
        while True:
            due = start + k * period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            if not measuring.is_set() and time.monotonic() >= warm_until:
                wire0, t0 = wire(), time.monotonic()
                measuring.set()
            if measuring.is_set() and time.monotonic() - t0 >= seconds:
                break
            send(due - start)
            k += 1
        measuring.clear()
        elapsed = time.monotonic() - t0
        wire1 = wire()
        status = next((pb.Status.FromString(r.ok.payload.to_bytes()) for r in z.get(keys.status_key(session), timeout=3.0) if r.ok), None)
        token.undeclare()
        pub.undeclare()
        for s in subs:
            s.undeclare()
    received_payload = sum(v[1] for v in counts.values())
    sim_elapsed = sim_times[-1] - sim_times[0] if len(sim_times) == 2 else float("nan")
    return {
        "seconds": round(elapsed, 3),
        "sim_seconds": round(sim_elapsed, 3),  # < seconds when the loaded server's session clock slipped
        "state_per_sim_s": round((counts["state"][0] - 1) / sim_elapsed, 1) if sim_elapsed > 0 else None,
        "wrench_per_sim_s": round(counts["wrench"][0] / sim_elapsed, 1) if sim_elapsed > 0 else None,
        "pose_hz": round(sent[0] / elapsed, 1),
        "wrench_hz": round(counts["wrench"][0] / elapsed, 1),
        "state_hz": round(counts["state"][0] / elapsed, 1),
        "error_hz": round(counts["error"][0] / elapsed, 2),
        "bytes_per_message": {
            "handle_pose": round(sent[1] / max(sent[0], 1), 1),
            "wrench_out": round(counts["wrench"][1] / max(counts["wrench"][0], 1), 1),
            "session_state": round(counts["state"][1] / max(counts["state"][0], 1), 1),
        },
        "payload_up_Bps": round(sent[1] / elapsed),
        "payload_down_Bps": round(received_payload / elapsed),
        "wire_up_Bps": round((wire1[0] - wire0[0]) / elapsed),
        "wire_down_Bps": round((wire1[1] - wire0[1]) / elapsed),
        "server_tick_rate_hz": round(status.tick_rate_hz, 1) if status else None,
        "server_tick_overruns": status.tick_overruns if status else None,
    }


@pytest.mark.skipif(shutil.which("ss") is None, reason="needs `ss` (iproute2) to read the kernel's TCP byte counters")
def test_traffic_per_trainee_is_measured_on_the_wire(fabric: Fabric) -> None:
    result = measure_trainee_traffic(fabric.router_port, "alpha", "trainee2", seconds=10.0)
    out = REPO / "out" / "traffic_per_trainee.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"session_trainees": 2, **result}, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    # default rates: 90 Hz poses up; down 250 Hz scheduled wrenches plus (answer_promptly) one
    # prompt answer per pose that lands between two scheduled ones, and 60 Hz state (loaded box: margins)
    # Rates are per *simulated* second: a loaded box (the suite runs servers, routers and clients
    # on 2 cores) slips the session clock and then the wall-clock rates drop with it (Status says so).
    assert 60 <= result["pose_hz"] <= 95, result
    assert result["sim_seconds"] > 2.0, result
    assert 55 <= result["state_per_sim_s"] <= 62, result
    assert 240 <= result["wrench_per_sim_s"] <= 250 + result["pose_hz"] * result["seconds"] / result["sim_seconds"] + 10, result
    assert result["wire_up_Bps"] >= result["payload_up_Bps"] > 0, result
    assert result["wire_down_Bps"] >= result["payload_down_Bps"] > 0, result
    assert result["error_hz"] == 0, result


if __name__ == "__main__":  # python tests/test_router.py [--seconds S]: measure against a fresh router + server
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        port = free_port()
        router, _ = start_router(tmp, port)
        server = start_serve(tmp, port, "alpha", "srv-a")
        try:
            wait_served(port, "alpha", server)
            print(json.dumps(measure_trainee_traffic(port, "alpha", "trainee1", args.seconds), indent=2))
        finally:
            server.stop()
            router.stop()
