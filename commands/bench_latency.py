"""``cocarry bench latency``: pose -> wrench latency over Zenoh loopback for 2, 8 and 32 scripted trainees.

For each trainee count the bench starts a real ``cocarry serve`` subprocess
(own process and GIL, as in production) on a free loopback port, with one
session holding the trainees (or sessions of ``--trainees-per-session``).
This process then plays every trainee at 90 Hz (phases staggered, holding
still) from one Zenoh client session and measures, per pose, the time from
``put`` to the arrival of the first WrenchOut whose ``answers_seq`` is that
pose's seq (one clock: this process's monotonic clock).

In the same run, 100 times a second, it measures two put/echo round trips:
the Zenoh floor (a bare echo peer in its own idle process) and the server's
I/O floor (``cocarry serve --echo`` echoes from its Zenoh callback, so the
echo waits for the GIL like the server's inputs do). From the server's Status it reports tick overruns (ticks the
session clock dropped because the physics could not keep up), the tick rate
and the server residence time (receive -> publish of the answer).

``--client native`` (or ``both``) plays the trainees through the native client library instead
(``clients/native``, its ``latency`` example: one process, each trainee joined, 90 Hz), against a
server started the same way, so what the Python client costs is not counted as the server's. Each
trainee measures its own round trips; the native run reports the median of the trainees' p50 and
the worst trainee's p99. ``both`` measures the two clients one after the other in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

TARGET_TRAINEES = 8
TARGET_P99_MS = 3.0
ECHO_PREFIX = "cocarry/v1/@bench"

# A bare echo peer in its own process: the Zenoh (+ Python callback) floor without the server's load.
_ECHO_SCRIPT = """
import sys, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("listen/endpoints", '["{ep}"]')
c.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(c) as z:
    pub = z.declare_publisher("{prefix}/pong", express=True)
    sub = z.declare_subscriber("{prefix}/ping", lambda s: pub.put(s.payload.to_bytes()))
    print("ready", flush=True)
    sys.stdin.read()
    sub.undeclare()
    pub.undeclare()
"""


def configure_latency_parser(p: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry bench latency``."""
    p.description = __doc__.split("\n\n")[0]
    p.add_argument("--trainees", type=int, nargs="+", default=[2, 8, 32], metavar="N", help="trainee counts (default 2 8 32)")
    p.add_argument("--seconds", type=float, default=5.0, help="measured seconds per count (default 5)")
    p.add_argument("--warmup", type=float, default=1.0, help="seconds before measuring (default 1)")
    p.add_argument("--rate", type=float, default=90.0, help="pose rate per trainee (default 90 Hz)")
    p.add_argument("--trainees-per-session", type=int, default=0, metavar="K", help="split trainees into sessions of K (default: one session)")
    p.add_argument("--client", choices=("python", "native", "both"), default="python",
                   help="who plays the trainees: this process in Python, the native client library, or both in turn (default python)")
    if not any(a.dest == "json" for a in p._actions):
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentiles(values_ms: list[float]) -> dict[str, float | int | None]:
    if not values_ms:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    a = np.asarray(values_ms)
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


class _Driver:
    """N trainees at ``rate`` Hz from one Zenoh session; first-answer latency per pose."""

    def __init__(self, z: Any, sessions: dict[str, list[str]], proxies: dict[tuple[str, str], np.ndarray], rate: float, server_id: str) -> None:
        import zenoh

        from ..protocol import keys

        self.z = z
        self.rate = rate
        self.trainees = [(s, t) for s, names in sessions.items() for t in names]
        self.proxies = proxies
        self.lock = threading.Lock()
        self.sent: dict[tuple[str, str], dict[int, int]] = {k: {} for k in self.trainees}
        self.answered: dict[tuple[str, str], int] = {k: 0 for k in self.trainees}
        self.latencies_ms: list[float] = []
        self.measuring = False
        self.pubs = {k: z.declare_publisher(keys.handle_key(*k), express=True, priority=zenoh.Priority.INTERACTIVE_HIGH) for k in self.trainees}
        self.subs = [z.declare_subscriber(keys.all_wrenches(s), self._on_wrench) for s in sessions]
        # two echoes: the bare peer (Zenoh floor) and the server's own callback (server I/O floor)
        self.echoes = {"zenoh_floor_ms": f"{ECHO_PREFIX}/bare-{server_id}", "server_echo_ms": f"{ECHO_PREFIX}/{server_id}"}
        self.ping_pubs = {name: z.declare_publisher(f"{prefix}/ping", express=True) for name, prefix in self.echoes.items()}
        self.ping_sent: dict[str, dict[int, int]] = {name: {} for name in self.echoes}
        self.echo_ms: dict[str, list[float]] = {name: [] for name in self.echoes}
        for name, prefix in self.echoes.items():
            self.subs.append(z.declare_subscriber(f"{prefix}/pong", lambda s, name=name: self._on_pong(name, s)))
        self.stop = threading.Event()
        self.sent_count = 0

    def _on_wrench(self, sample: Any) -> None:
        now = time.perf_counter_ns()
        from ..protocol import cocarry_pb2 as pb

        msg = pb.WrenchOut.FromString(sample.payload.to_bytes())
        k = (msg.session, msg.trainee)
        with self.lock:
            if k not in self.answered or msg.answers_seq <= self.answered[k]:
                return
            self.answered[k] = msg.answers_seq
            sent = self.sent[k].pop(msg.answers_seq, None)
            if sent is not None and self.measuring:
                self.latencies_ms.append((now - sent) * 1e-6)

    def _on_pong(self, name: str, sample: Any) -> None:
        now = time.perf_counter_ns()
        n = int.from_bytes(sample.payload.to_bytes()[:8], "little")
        with self.lock:
            sent = self.ping_sent[name].pop(n, None)
            if sent is not None and self.measuring:
                self.echo_ms[name].append((now - sent) * 1e-6)

    def run(self) -> None:
        from ..protocol import cocarry_pb2 as pb
        from ..protocol import frames, keys

        period_ns = int(1e9 / self.rate)
        n = len(self.trainees)
        poses = {k: frames.matrix_to_pose(T) for k, T in self.proxies.items()}
        seq = {k: 0 for k in self.trainees}
        start = time.perf_counter_ns()
        slot = 0  # sends are spread evenly: trainee i at phase i/n of the period
        ping_every = max(1, round(self.rate * n / 100.0))  # ~100 pings per second
        ping_no = 0
        while not self.stop.is_set():
            due = start + slot * period_ns // n
            delay = (due - time.perf_counter_ns()) * 1e-9
            if delay > 0:
                if self.stop.wait(delay):
                    break
            k = self.trainees[slot % n]
            seq[k] += 1
            msg = pb.HandlePose(
                schema_version=keys.SCHEMA_VERSION, session=k[0], trainee=k[1], seq=seq[k],
                client_time_ns=time.time_ns(), pose=poses[k], tracking_valid=True,
            )
            data = msg.SerializeToString()
            with self.lock:
                self.sent[k][seq[k]] = time.perf_counter_ns()
                if len(self.sent[k]) > 1000:  # forget poses never answered individually (superseded)
                    for old in sorted(self.sent[k])[:500]:
                        del self.sent[k][old]
            self.pubs[k].put(data)
            self.sent_count += 1
            if slot % ping_every == 0:
                ping_no += 1
                for name, pub in self.ping_pubs.items():
                    with self.lock:
                        self.ping_sent[name][ping_no] = time.perf_counter_ns()
                    pub.put(ping_no.to_bytes(8, "little"))
            slot += 1

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        for p in self.pubs.values():
            p.undeclare()
        for pub in self.ping_pubs.values():
            pub.undeclare()


def native_latency_binary() -> Path:
    """The native client's ``latency`` example, where ``make native`` builds it (``CARGO_TARGET_DIR``)."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", Path.home() / ".cache/cocarry/native-target"))
    return target / "release" / "examples" / "latency"


def _native_run(ep: str, session: str, trainees: list[str], args: argparse.Namespace) -> dict[str, Any]:
    """Run the native ``latency`` example against the server at ``ep``; its JSON, checked."""
    binary = native_latency_binary()
    if not binary.is_file():
        raise RuntimeError(f"the native client is not built ({binary} missing): run `make native`, or set CARGO_TARGET_DIR to its build")
    cmd = [str(binary), "--connect", ep, "--session", session, "--trainees", ",".join(trainees), "--seconds", str(args.seconds),
           "--rate", str(args.rate), "--warmup", str(args.warmup), "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=args.seconds + args.warmup + 60)
    if done.returncode != 0:
        raise RuntimeError(f"the native latency client failed (exit {done.returncode}): {done.stderr.strip()[-400:]}")
    return json.loads(done.stdout)


def _bench_one(n: int, args: argparse.Namespace, tmp: Path, client: str = "python") -> dict[str, Any]:
    import zenoh

    from ..protocol import cocarry_pb2 as pb
    from ..protocol import codec, keys
    from ..server.config import default_config
    from ..server.physics import SessionModel
    from ..server.session import CoreParams, session_toml

    per = args.trainees_per_session or n
    counts = [min(per, n - i) for i in range(0, n, per)]
    sessions: dict[str, list[str]] = {}
    proxies: dict[tuple[str, str], np.ndarray] = {}
    session_args: list[str] = []
    for j, count in enumerate(counts):
        name = f"bench{j}"
        cfg = default_config(n_trainees=count)
        path = tmp / f"{name}-{n}.toml"
        path.write_text(session_toml(cfg, CoreParams()))
        session_args += ["--session", f"{name}={path}"]
        sessions[name] = list(cfg.trainee_names)
        state = SessionModel(cfg).initial_state()
        for i, t in enumerate(cfg.trainee_names):
            proxies[(name, t)] = state.proxy_T[i].copy()
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    server_id = f"bench-{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cocarry.commands.cli", "serve", "--listen", ep, *session_args, "--no-record", "--echo", "--server-id", server_id],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    echo_ep = f"tcp/127.0.0.1:{_free_port()}"
    echo = subprocess.Popen(
        [sys.executable, "-c", _ECHO_SCRIPT.format(ep=echo_ep, prefix=f"{ECHO_PREFIX}/bare-{server_id}")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    echo.stdout.readline()  # "ready"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')  # a peer, to link to both the server and the bare echo
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", f'["{ep}", "{echo_ep}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    z = None
    try:
        deadline = time.monotonic() + 30.0
        while z is None:
            try:
                z = zenoh.open(conf)
            except zenoh.ZError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"bench server did not start: {proc.stderr.read() if proc.poll() is not None else 'timeout'}")
                time.sleep(0.1)

        def status(name: str) -> pb.Status | None:
            for reply in z.get(keys.status_key(name), timeout=2.0):
                if reply.ok is not None:
                    msg = codec.decode(pb.Status, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
                    return None if isinstance(msg, codec.Rejection) else msg
            return None

        while status("bench0") is None:
            if time.monotonic() > deadline:
                raise RuntimeError("bench server never answered its status query")
            time.sleep(0.1)
        if client == "native":
            before = {s: status(s) for s in sessions}
            t0 = time.monotonic()
            native = _native_run(ep, "bench0", sessions["bench0"], args)
            wall = time.monotonic() - t0  # (the ticks and overruns: the whole run, its joins and warm-up too)
            after = {s: status(s) for s in sessions}
            per = native["per_trainee"]
            answered = sum(int(t["answered"]) for t in per)
            latency = {"n": answered, "p50": float(np.median([t["p50_ms"] for t in per])),
                       "p99": max(float(t["p99_ms"]) for t in per), "max": max(float(t["max_ms"]) for t in per),
                       "mean": sum(float(t["mean_ms"]) * int(t["answered"]) for t in per) / max(1, answered)}  # fmt: skip
            sent_per_s = sum(int(t["sent"]) for t in per) / wall
            echo_ms: dict[str, list[float]] = {"zenoh_floor_ms": [], "server_echo_ms": []}
        else:
            driver = _Driver(z, sessions, proxies, args.rate, server_id)
            thread = threading.Thread(target=driver.run, name="bench-driver", daemon=True)
            thread.start()
            time.sleep(args.warmup)
            before = {s: status(s) for s in sessions}
            driver.measuring = True
            t0 = time.monotonic()
            time.sleep(args.seconds)
            driver.measuring = False
            wall = time.monotonic() - t0
            after = {s: status(s) for s in sessions}
            driver.stop.set()
            thread.join()
            driver.close()
            latency, echo_ms = _percentiles(driver.latencies_ms), driver.echo_ms
            sent_per_s = driver.sent_count / (wall + args.warmup)
        overruns = sum(after[s].tick_overruns - before[s].tick_overruns for s in sessions)
        ticks = sum(after[s].tick - before[s].tick for s in sessions)
        residence = [t.latency_ms for s in sessions for t in after[s].trainees if t.latency_ms > 0]
        return {
            "client": client,
            "trainees": n,
            "sessions": len(sessions),
            "seconds": wall,
            "poses_sent_per_s": sent_per_s,
            "latency_ms": latency,
            "zenoh_floor_ms": _percentiles(echo_ms["zenoh_floor_ms"]),
            "server_echo_ms": _percentiles(echo_ms["server_echo_ms"]),
            "tick_overruns": int(overruns),
            "ticks_per_s_per_session": ticks / wall / len(sessions),
            "real_time_fraction": ticks / (wall * 1000.0 * len(sessions)),
            "server_residence_ms_mean": float(np.mean(residence)) if residence else None,
        }
    finally:
        if z is not None:
            z.close()
        echo.stdin.close()
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def format_latency(result: dict[str, Any]) -> str:
    lines = [
        f"pose -> wrench latency over Zenoh loopback ({result['machine']['cpus']} CPUs, load {result['machine']['load_before']})",
        f"{'client':>7} {'trainees':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'floor p50':>9} {'floor p99':>9} {'srv echo p99':>12} {'overruns':>9} {'real time':>9}",
    ]
    for r in result["runs"]:
        lat, floor, srv = r["latency_ms"], r["zenoh_floor_ms"], r["server_echo_ms"]
        fmt = lambda v: f"{v:8.2f}" if v is not None else "       -"  # noqa: E731
        lines.append(
            f"{r['client']:>7} {r['trainees']:>8} {fmt(lat['p50'])} {fmt(lat['p99'])} {fmt(lat['max'])} {fmt(floor['p50']):>9} {fmt(floor['p99']):>9} {fmt(srv['p99']):>12} "
            f"{r['tick_overruns']:>9} {r['real_time_fraction']:>8.0%}"
        )
    t = result["target"]
    lines.append(f"target: {t['trainees']} trainees p99 <= {t['p99_ms']} ms: {'met' if t['met'] else 'NOT met'} ({t['measured_p99_ms']})")
    return "\n".join(lines)


def run_latency_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Run the bench for every ``args.trainees`` count; returns one JSON-able dict."""
    from tqdm import tqdm

    machine = {"cpus": os.cpu_count(), "load_before": [round(v, 2) for v in os.getloadavg()]}
    runs = []
    with tempfile.TemporaryDirectory(prefix="cocarry-bench-") as tmp:
        clients = ("python", "native") if args.client == "both" else (args.client,)
        if "native" in clients and args.trainees_per_session:
            raise SystemExit("cocarry bench latency: --client native plays one session; leave out --trainees-per-session")
        cases = [(n, c) for n in args.trainees for c in clients]
        for n, c in tqdm(cases, desc="bench latency", unit="run", file=sys.stderr):
            runs.append(_bench_one(n, args, Path(tmp), c))
    machine["load_after"] = [round(v, 2) for v in os.getloadavg()]
    target_run = next((r for r in runs if r["trainees"] == TARGET_TRAINEES and r["client"] == clients[0]), None)
    measured = None if target_run is None else target_run["latency_ms"]["p99"]
    result: dict[str, Any] = {
        "bench": "latency",
        "rate_hz": args.rate,
        "runs": runs,
        "target": {"trainees": TARGET_TRAINEES, "p99_ms": TARGET_P99_MS, "measured_p99_ms": measured, "met": measured is not None and measured <= TARGET_P99_MS},
        "machine": machine,
    }
    if not getattr(args, "json", False):
        result["_text"] = format_latency(result)
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="cocarry bench latency")
    configure_latency_parser(parser)
    ns = parser.parse_args()
    out = run_latency_bench(ns)
    print(json.dumps(out) if ns.json else out.pop("_text"))
