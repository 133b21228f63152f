"""``cocarry bench latency``: pose -> wrench latency over Zenoh loopback for 2, 8 and 32 scripted trainees.

For each trainee count the bench starts a real ``cocarry serve`` subprocess
(own process and GIL, as in production) on a free loopback port, with one
session holding the trainees, or sessions of ``--sessions-of K`` trainees each
(all of them served by that one server process).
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
(``clients/native``, its ``latency`` example: one process per session, each trainee joined with its
own Zenoh session, 90 Hz), against a server started the same way, so what the Python client costs
is not counted as the server's. Each trainee measures its own round trips; the native run reports
the median of the trainees' p50 and the worst trainee's p99 (an upper bound of the pooled p99).
``both`` measures the two clients one after the other in the same run.

CPU is read from /proc over the measured window: the server process's CPU seconds per wall second
beside the clients' (the native client processes, or this process when it plays the trainees).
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
TARGET_P99_MS = 2.0
# issue 18's bar, with the clients on the same machine: (trainees, p99 ms at most, real-time fraction at least)
TARGETS = ((8, 2.0, None), (64, 5.0, 0.99))
NATIVE_TAIL_S = 3.0  # the native clients run this much past the measured window (their joins end at different times)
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


_FIGURES = """\
what each figure means (per trainee count; --json gives them all, under "runs"):
  p50 / p99 / max ms    pose -> wrench round trip: put of a HandlePose to the arrival of the first WrenchOut
                        answering it. python: pooled over every pose of every trainee. native: p50 is the
                        median of the trainees' own p50, p99 / max the worst trainee's (p99: an upper bound
                        of the pooled p99), each client counting from its warm-up's end to its own end (the
                        clients start one session after another, so a little more than the window)
  sessions              how many sessions the trainees were spread over (--sessions-of K: K each, the last
                        one may hold fewer), all served by one `cocarry serve` (and its --workers)
  real time             simulated ticks / (ticks + overruns) over the window, summed over the sessions: the
                        server's own account (a late session drops the ticks it is behind by beyond 50 as
                        overruns); 1.00 = every session kept its 1 kHz clock. The JSON also has
                        real_time_fraction_by_replies: ticks per second of the bench's clock between the
                        arrivals of each session's two Status replies
  overruns              ticks the session clocks dropped in the window because the physics thread was late
  srv CPU               the server's CPU seconds (user + system, all threads, from /proc; with workers the
                        parent and every worker process) per wall second of the window: 1.00 = one core busy
  cli CPU               the same for the trainees' side: the native client processes (one per session),
                        or this bench process when it plays the Python trainees (its pings included)
  machine               the whole machine's busy CPU seconds per wall second in the window (/proc/stat: the
                        server, the clients and everything else running, e.g. other users)
  floor p99             python only: put/echo round trip through a bare Zenoh peer in its own process
  srv echo p99          python only: put/echo round trip through the server's own Zenoh callback
  WrenchOuts/s          WrenchOuts received per trainee per second (the answers to its poses and the
                        periodic ones: 250 Hz by default, --wrench-rate-hz asks each trainee's Join for another)
The window: after --warmup (and, for native, after every trainee's first pose was accepted), --seconds long.
native: a client whose Join misses its 5 s is started again (client_restarts), up to 3 times per session; a session
still not publishing is given up and named (sessions_given_up, trainees_publishing): a target is then not met.
"""


def configure_latency_parser(p: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry bench latency``."""
    p.description = __doc__.split("\n\n")[0]
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = _FIGURES
    p.add_argument("--trainees", type=int, nargs="+", default=[2, 8, 32], metavar="N", help="trainee counts (default 2 8 32)")
    p.add_argument("--seconds", type=float, default=5.0, help="measured seconds per count (default 5)")
    p.add_argument("--warmup", type=float, default=1.0, help="seconds before measuring (default 1)")
    p.add_argument("--rate", type=float, default=90.0, help="pose rate per trainee (default 90 Hz)")
    p.add_argument("--sessions-of", "--trainees-per-session", dest="sessions_of", type=int, default=0, metavar="K",
                   help="spread the trainees over sessions of K trainees each, all served by one server process "
                   "(default: one session holding them all)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="the server's worker processes (cocarry serve --workers; default: its own default, one per CPU "
                   "and never more than sessions); server CPU counts the server and all its workers")
    p.add_argument("--wrench-rate-hz", type=float, default=None, metavar="HZ",
                   help="the periodic WrenchOut rate every trainee asks for in its Join (SPEC.md, \"Join\"), besides the "
                   "answers to its poses; default: no rate asked, the session's 250 Hz")
    p.add_argument("--no-state", action="store_true",
                   help="native trainees do not subscribe to the SessionState (a headset drawing the payload does; the "
                   "Python trainees never do): with no subscriber the server builds none")
    p.add_argument("--client", choices=("python", "native", "both"), default="python",
                   help="who plays the trainees: this process in Python, the native client library (one process per session), "
                   "or both in turn (default python)")
    if not any(a.dest == "json" for a in p._actions):
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def process_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all threads) of a running process, from /proc; None once it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) ": state is fields[0], utime fields[11]
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def machine_busy_s() -> float:
    """The machine's busy CPU seconds since boot (every core; /proc/stat, idle and iowait left out)."""
    try:
        values = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except OSError:
        return 0.0
    return (sum(values) - values[3] - values[4]) / _CLK_TCK


class CpuWindow:
    """CPU seconds per wall second of groups of processes over one window (``start`` ... ``stop``)."""

    def __init__(self, groups: dict[str, list[int]]) -> None:
        self.groups = groups
        self.t0 = self.t1 = 0.0
        self.before: dict[str, float] = {}
        self.after: dict[str, float] = {}

    def _read(self) -> dict[str, float]:
        out = {name: sum(process_cpu_s(pid) or 0.0 for pid in pids) for name, pids in self.groups.items()}
        out["machine"] = machine_busy_s()
        return out

    def start(self) -> None:
        self.t0, self.before = time.monotonic(), self._read()

    def stop(self) -> None:
        self.t1, self.after = time.monotonic(), self._read()

    def result(self) -> dict[str, Any]:
        wall = max(1e-9, self.t1 - self.t0)
        out: dict[str, Any] = {"window_s": self.t1 - self.t0}
        for name in self.before:
            out[f"{name}_s_per_s"] = (self.after[name] - self.before[name]) / wall
        out["processes"] = {name: len(pids) for name, pids in self.groups.items()}
        return out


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
        self.wrench_outs = 0  # WrenchOuts received while measuring (all of them: answers and periodic)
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
            if self.measuring:
                self.wrench_outs += 1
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

    def join_all(self, wrench_rate_hz: float, timeout_s: float = 10.0) -> int:
        """Join every trainee asking for ``wrench_rate_hz``; the period granted (ticks; the same for all)."""
        from ..protocol import cocarry_pb2 as pb
        from ..protocol import keys

        granted = set()
        for session, trainee in self.trainees:
            msg = pb.Join(schema_version=keys.SCHEMA_VERSION, session=session, trainee=trainee, client_name="cocarry-bench-latency",
                          wrench_rate_hz=wrench_rate_hz)  # fmt: skip
            replies = [r for r in self.z.get(keys.join_key(session, trainee), payload=msg.SerializeToString(), timeout=timeout_s) if r.ok]
            if not replies:
                raise RuntimeError(f"no server answered the Join of {session}/{trainee} within {timeout_s:g} s")
            reply = pb.JoinReply.FromString(replies[0].ok.payload.to_bytes())
            if not reply.accepted:
                raise ValueError(f"the server refused --wrench-rate-hz {wrench_rate_hz:g}: {reply.reason}")
            granted.add(reply.wrench_every_ticks)
        return granted.pop() if len(granted) == 1 else -1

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


def native_start(ep: str, session: str, trainees: list[str], seconds: float, args: argparse.Namespace, tmp: Path) -> subprocess.Popen:
    """Start the native ``latency`` example for one session against ``ep`` (stdout and stderr to files in ``tmp``)."""
    binary = native_latency_binary()
    if not binary.is_file():
        raise RuntimeError(f"the native client is not built ({binary} missing): run `make native`, or set CARGO_TARGET_DIR to its build")
    cmd = [str(binary), "--connect", ep, "--session", session, "--trainees", ",".join(trainees), "--seconds", str(seconds),
           "--rate", str(args.rate), "--warmup", str(args.warmup), "--json",
           *([] if getattr(args, "wrench_rate_hz", None) is None else ["--wrench-rate-hz", str(args.wrench_rate_hz)]),
           *(["--no-state"] if getattr(args, "no_state", False) else [])]  # fmt: skip
    out = open(tmp / f"native-{session}-{os.getpid()}-{time.monotonic_ns()}.out", "w+")  # noqa: SIM115 - closed in native_finish
    err = open(out.name[:-4] + ".err", "w+")  # noqa: SIM115
    proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
    proc.out_file, proc.err_file = out, err  # type: ignore[attr-defined]
    return proc


def native_finish(proc: subprocess.Popen, timeout: float) -> dict[str, Any]:
    """Wait for a native ``latency`` process; its JSON, checked (RuntimeError saying what went wrong)."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    out, err = proc.out_file, proc.err_file  # type: ignore[attr-defined]
    try:
        out.seek(0), err.seek(0)
        stdout, stderr = out.read(), err.read()
    finally:
        out.close(), err.close()
    if proc.returncode != 0:
        raise RuntimeError(f"the native latency client failed (exit {proc.returncode}): {stderr.strip()[-400:]}")
    return json.loads(stdout)


def _native_latency(per: list[dict[str, Any]]) -> dict[str, Any]:
    """The native trainees' figures: median of their p50, worst p99 and max (no raw samples to pool)."""
    answered = sum(int(t["answered"]) for t in per)
    if not answered:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None, "p99_best_trainee": None}
    live = [t for t in per if int(t["answered"]) > 0]
    return {"n": answered, "p50": float(np.median([t["p50_ms"] for t in live])),
            "p99": max(float(t["p99_ms"]) for t in live), "max": max(float(t["max_ms"]) for t in live),
            "mean": sum(float(t["mean_ms"]) * int(t["answered"]) for t in per) / answered,
            "p99_best_trainee": min(float(t["p99_ms"]) for t in live)}  # fmt: skip


def _statuses(z: Any, names: list[str], timeout: float = 2.0) -> dict[str, Any]:
    """Every session's Status (None where none came), the queries sent together (about one instant)."""
    return {name: None if got is None else got[0] for name, got in _statuses_at(z, names, timeout).items()}


def _statuses_at(z: Any, names: list[str], timeout: float = 2.0) -> dict[str, tuple[Any, float] | None]:
    """Every session's Status and when its reply arrived (this process's monotonic clock), the queries sent together."""
    from ..protocol import cocarry_pb2 as pb
    from ..protocol import codec, keys

    out: dict[str, tuple[Any, float] | None] = {name: None for name in names}
    lock = threading.Lock()
    done = threading.Event()

    def on_reply(name: str, reply: Any) -> None:
        now = time.monotonic()
        if reply.ok is None:
            return
        msg = codec.decode(pb.Status, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
        with lock:
            if out[name] is None and not isinstance(msg, codec.Rejection):
                out[name] = (msg, now)
            if all(v is not None for v in out.values()):
                done.set()

    for name in names:
        z.get(keys.status_key(name), lambda reply, name=name: on_reply(name, reply), timeout=timeout)
    done.wait(timeout + 0.2)
    with lock:
        return dict(out)


def snapshot(z: Any, names: list[str], tries: int = 3, timeout: float = 3.0) -> dict[str, tuple[Any, float]]:
    """Every session's Status with its arrival time, asking again (up to ``tries`` times) for those not answered."""
    got: dict[str, tuple[Any, float]] = {}
    for _ in range(tries):
        missing = [n for n in names if n not in got]
        if not missing:
            break
        got.update({n: v for n, v in _statuses_at(z, missing, timeout).items() if v is not None})
    if len(got) < len(names):
        raise RuntimeError(f"{len(names) - len(got)} session(s) did not answer a status query ({tries} tries of {timeout:g} s); "
                           "is the machine overloaded?")  # fmt: skip
    return got


def tick_figures(before: dict[str, tuple[Any, float]], after: dict[str, tuple[Any, float]]) -> dict[str, float]:
    """Ticks, overruns and real-time fractions between two snapshots.

    ``real_time_fraction``: ticks / (ticks + overruns), the server's own account (a session's clock drops
    the ticks it is late by beyond 50, as overruns, so ticks + overruns is its wall time in ms, to within
    those 50); ``real_time_fraction_by_replies``: ticks per second of this process's clock between the
    arrivals of each session's two Status replies (a reply delayed by a busy server moves it).
    """
    ticks = sum(after[n][0].tick - before[n][0].tick for n in before)
    overruns = sum(after[n][0].tick_overruns - before[n][0].tick_overruns for n in before)
    wall = sum(after[n][1] - before[n][1] for n in before)  # session-seconds
    return {
        "tick_overruns": int(overruns),
        "ticks_per_s_per_session": ticks / wall,
        "real_time_fraction": ticks / max(1, ticks + overruns),
        "real_time_fraction_by_replies": ticks / (wall * 1000.0),
    }


def split_sessions(trainees: int, sessions_of: int) -> list[int]:
    """Trainees per session: sessions of ``sessions_of`` (the last may hold fewer); 0: one session.

    >>> split_sessions(64, 4) == [4] * 16, split_sessions(5, 2), split_sessions(8, 0)
    (True, [2, 2, 1], [8])
    """
    per = sessions_of or trainees
    return [min(per, trainees - i) for i in range(0, trainees, per)]


def process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants now (a ``cocarry serve`` with workers is a parent and its worker processes)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                text = (entry / "stat").read_text()
            except OSError:
                continue
            ppid = int(text[text.rindex(")") + 2 :].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


STAGGER_S = 2.0  # native clients start one session after another: the next when the last is publishing, or after this


def natives_ready(z: Any, names: list[str], start: Any, deadline_s: float) -> tuple[dict[str, subprocess.Popen], dict[str, float], list[str], list[str]]:
    """See ``_natives_ready``; every client it started is stopped if it fails."""
    started: dict[str, subprocess.Popen] = {}

    def tracked(j: int) -> subprocess.Popen:
        proc = start(j)
        started[f"{j}-{proc.pid}"] = proc
        return proc

    try:
        return _natives_ready(z, names, tracked, deadline_s)
    except BaseException:
        for proc in started.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            for f in (proc.out_file, proc.err_file):  # type: ignore[attr-defined]
                f.close()
        raise


def _natives_ready(z: Any, names: list[str], start: Any, deadline_s: float) -> tuple[dict[str, subprocess.Popen], dict[str, float], list[str], list[str]]:
    """Start one native client process per session of ``names`` (``start(j)``) and wait until each trainee has had a pose accepted.

    The sessions start one after another (the next once the last is publishing, or ``STAGGER_S`` after it
    started), so the server is not asked for every Join at once. A client that stopped first (on a loaded
    machine a Join can miss the client's 5 s) is started again, up to 3 times per session, and counted; so
    is one that finished its run before the others were publishing. A session still not publishing after
    that, or at the deadline, is given up (its client stopped) and named. Returns the publishing sessions'
    processes, when each was first seen publishing, why each restart, and the sessions given up.
    """
    natives: dict[str, subprocess.Popen] = {}
    started: dict[str, float] = {}
    tries: dict[str, int] = {n: 0 for n in names}
    ready: dict[str, float] = {}
    gave_up: list[str] = []
    base: dict[str, dict[str, int]] = {n: {} for n in names}  # accepted counts when its client (re)started
    restarts: list[str] = []
    latest: dict[str, Any] = {}  # each session's latest Status
    deadline = time.monotonic() + deadline_s
    order = list(names)
    while len(ready) + len(gave_up) < len(names):
        now = time.monotonic()
        if now > deadline:
            for n in names:
                if n not in ready and n not in gave_up:
                    gave_up.append(n)
            break
        todo = [n for n in order if n not in started]
        last = max(started, key=started.get) if started else None
        if todo and (last is None or last in ready or last in gave_up or now - started[last] >= STAGGER_S):
            natives[todo[0]], started[todo[0]] = start(names.index(todo[0])), now
        live = [n for n in natives if n not in gave_up]
        statuses = _statuses(z, [n for n in live if n not in ready])  # (publishing sessions are not asked again: less load)
        latest.update({n: st for n, st in statuses.items() if st is not None})
        for n in live:
            p = natives[n]
            if p.poll() is None:
                continue
            try:
                native_finish(p, 1.0)
                why = "finished its run before every session was publishing"
            except RuntimeError as exc:
                why = str(exc)
            restarts.append(f"{n}: {why}")
            ready.pop(n, None)
            tries[n] += 1
            if tries[n] > 3:
                gave_up.append(n)
                continue
            st = latest.get(n)
            base[n] = {} if st is None else {t.trainee: t.accepted for t in st.trainees}
            natives[n], started[n] = start(names.index(n)), time.monotonic()
        now = time.monotonic()
        for n, st in statuses.items():
            if n not in ready and n not in gave_up and st is not None and st.trainees and all(t.accepted > base[n].get(t.trainee, 0) for t in st.trainees):
                ready[n] = now
        time.sleep(0.1)
    for n in gave_up:
        p = natives.pop(n, None)
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()
        if p is not None:
            for f in (p.out_file, p.err_file):  # type: ignore[attr-defined]
                f.close()
    if not ready:
        raise RuntimeError(f"no session's native trainees had a pose accepted ({len(restarts)} client restarts: "
                           f"{restarts[-1] if restarts else 'none stopped'}); is the machine overloaded?")  # fmt: skip
    return natives, ready, restarts, gave_up


def _bench_one(n: int, args: argparse.Namespace, tmp: Path, client: str = "python") -> dict[str, Any]:
    import zenoh

    from ..server.config import default_config
    from ..server.physics import SessionModel
    from ..server.config import CoreParams, session_toml

    per = args.sessions_of or n
    counts = split_sessions(n, args.sessions_of)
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
    names = list(sessions)
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    server_id = f"bench-{port}"
    server_log = tmp / f"server-{port}.log"  # a file, not a pipe: a pipe nobody reads fills up and stalls the server's logging
    with open(server_log, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cocarry.commands.cli", "serve", "--listen", ep, *session_args, "--no-record", "--echo", "--server-id", server_id,
             *([] if getattr(args, "workers", None) is None else ["--workers", str(args.workers)])],
            stdout=subprocess.DEVNULL, stderr=log, text=True,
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
    natives: list[subprocess.Popen] = []
    try:
        deadline = time.monotonic() + 30.0
        while z is None:
            try:
                z = zenoh.open(conf)
            except zenoh.ZError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"bench server did not start: {server_log.read_text()[-600:] if proc.poll() is not None else 'timeout'}")
                time.sleep(0.1)
        while any(v is None for v in _statuses(z, names).values()):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("bench server never answered its status queries")
            time.sleep(0.1)
        granted_every_ticks: int | None = None  # (the native clients report theirs in their output)
        wrench_outs_per_s: float | None = None
        if client == "native":
            # each client runs on past the window by NATIVE_TAIL_S, and by the later sessions' start (STAGGER_S each at most)
            durations = {n: args.seconds + NATIVE_TAIL_S + STAGGER_S * (len(names) - 1 - j) for j, n in enumerate(names)}
            start = lambda j: native_start(ep, names[j], sessions[names[j]], durations[names[j]], args, tmp)  # noqa: E731
            by_session, ready, restarts, gave_up = natives_ready(z, names, start, 30.0 + 5.0 * len(names))
            natives = list(by_session.values())
            cpu = CpuWindow({"server": process_tree(proc.pid), "clients": [p.pid for p in natives]})
            window_start = max(ready.values()) + args.warmup
            # (a client was seen publishing at ready[...], so it stops before ready + warmup + its duration)
            window_end = min([window_start + args.seconds] + [ready[n] + args.warmup + durations[n] - 0.6 for n in ready])
            time.sleep(max(0.0, window_start - time.monotonic()))
            cpu.start()
            before = snapshot(z, names)
            t0 = time.monotonic()
            time.sleep(max(0.1, window_end - time.monotonic()))
            after = snapshot(z, names)
            wall = time.monotonic() - t0
            cpu.stop()
            outs = [native_finish(p, durations[n] + args.warmup + 60.0) for n, p in by_session.items()]
            trainees = [t for o in outs for t in o["per_trainee"]]
            latency = _native_latency(trainees)
            rates = [t["wrenches_per_s"] for t in trainees if t.get("wrenches_per_s") is not None]
            wrench_outs_per_s = float(np.mean(rates)) if rates else None
            grants = {t.get("wrench_every_ticks") for t in trainees}
            granted_every_ticks = grants.pop() if len(grants) == 1 else -1  # (None: the clients were granted nothing)
            sent_per_s = sum(int(t["sent"]) / (args.warmup + durations[n]) for n, o in zip(by_session, outs) for t in o["per_trainee"])
            echo_ms: dict[str, list[float]] = {"zenoh_floor_ms": [], "server_echo_ms": []}
        else:
            restarts, gave_up = [], []
            cpu = CpuWindow({"server": process_tree(proc.pid), "clients": [os.getpid()]})
            driver = _Driver(z, sessions, proxies, args.rate, server_id)
            if getattr(args, "wrench_rate_hz", None) is not None:
                granted_every_ticks = driver.join_all(args.wrench_rate_hz)
            thread = threading.Thread(target=driver.run, name="bench-driver", daemon=True)
            thread.start()
            time.sleep(args.warmup)
            cpu.start()
            before = snapshot(z, names)
            driver.measuring = True
            t0 = time.monotonic()
            time.sleep(args.seconds)
            driver.measuring = False
            after = snapshot(z, names)
            wall = time.monotonic() - t0
            cpu.stop()
            driver.stop.set()
            thread.join()
            driver.close()
            latency, echo_ms = _percentiles(driver.latencies_ms), driver.echo_ms
            sent_per_s = driver.sent_count / (wall + args.warmup)
            wrench_outs_per_s = driver.wrench_outs / wall / n
        ticks = tick_figures(before, after)
        residence = [t.latency_ms for s in names for t in after[s][0].trainees if t.latency_ms > 0]
        return {
            "client": client,
            "trainees": n,
            "sessions": len(names),
            "trainees_per_session": per,
            "seconds": wall,
            "poses_sent_per_s": sent_per_s,
            "wrench_rate_hz_asked": getattr(args, "wrench_rate_hz", None),
            "wrench_every_ticks_granted": granted_every_ticks,
            "wrench_outs_received_per_s_per_trainee": wrench_outs_per_s,
            "latency_ms": latency,
            "zenoh_floor_ms": _percentiles(echo_ms["zenoh_floor_ms"]),
            "server_echo_ms": _percentiles(echo_ms["server_echo_ms"]),
            **ticks,
            "server_residence_ms_mean": float(np.mean(residence)) if residence else None,
            "cpu": cpu.result(),
            "server_processes": len(cpu.groups["server"]),
            "client_restarts": len(restarts),
            "client_restart_reasons": restarts[:5],
            # sessions whose trainees never got to publish (their Joins kept timing out): they ran, empty, in the window
            "sessions_given_up": gave_up,
            "trainees_publishing": n - sum(len(sessions[g]) for g in gave_up),
        }
    finally:
        for p in natives:
            if p.poll() is None:
                p.kill()
                p.wait()
            for f in (p.out_file, p.err_file):  # type: ignore[attr-defined]
                f.close()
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
    m = result["machine"]
    lines = [
        f"pose -> wrench latency over Zenoh loopback ({m['cpus']} CPUs, load {m['load_before']} before, {m['load_after']} after)",
        f"{'client':>7} {'trainees':>8} {'sessions':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'floor p99':>9} {'srv echo p99':>12} "
        f"{'overruns':>9} {'real time':>9} {'srv CPU':>8} {'cli CPU':>8} {'machine':>8}",
    ]
    for r in result["runs"]:
        lat, floor, srv, cpu = r["latency_ms"], r["zenoh_floor_ms"], r["server_echo_ms"], r["cpu"]
        fmt = lambda v: f"{v:8.2f}" if v is not None else "       -"  # noqa: E731
        lines.append(
            f"{r['client']:>7} {r['trainees']:>8} {r['sessions']:>8} {fmt(lat['p50'])} {fmt(lat['p99'])} {fmt(lat['max'])} {fmt(floor['p99']):>9} "
            f"{fmt(srv['p99']):>12} {r['tick_overruns']:>9} {r['real_time_fraction']:>9.2f} {cpu['server_s_per_s']:>8.2f} "
            f"{cpu['clients_s_per_s']:>8.2f} {cpu['machine_s_per_s']:>8.2f}"
        )
    for r in result["runs"]:
        if r.get("wrench_rate_hz_asked") is not None or r.get("wrench_outs_received_per_s_per_trainee") is not None:
            got = r.get("wrench_outs_received_per_s_per_trainee")
            lines.append(f"{r['client']} {r['trainees']}: wrench rate asked {r.get('wrench_rate_hz_asked') or 'none (the default)'}"
                         + (f", granted every {r['wrench_every_ticks_granted']} ticks" if r.get("wrench_every_ticks_granted") else "")
                         + (f"; {got:.0f} WrenchOuts/s received per trainee" if got is not None else ""))
        if r["sessions_given_up"]:
            lines.append(f"{r['client']} {r['trainees']}: only {r['trainees_publishing']} trainees publishing; sessions given up (Joins kept "
                         f"timing out): {', '.join(r['sessions_given_up'])}")
    for t in result["targets"]:
        bar = f"p99 <= {t['p99_ms']} ms" + (f", real time >= {t['real_time_fraction']}" if t["real_time_fraction"] else "")
        state = "not run" if t["met"] is None else ("met" if t["met"] else "NOT met")
        lines.append(f"target ({t['client']}): {t['trainees']} trainees {bar}: {state}")
    lines.append("(cocarry bench latency --help says what each figure means)")
    return "\n".join(lines)


def _targets(runs: list[dict[str, Any]], client: str) -> list[dict[str, Any]]:
    out = []
    for trainees, p99_ms, rt in TARGETS:
        run = next((r for r in runs if r["trainees"] == trainees and r["client"] == client), None)
        met = None
        if run is not None:
            p99 = run["latency_ms"]["p99"]
            met = (p99 is not None and p99 <= p99_ms and (rt is None or run["real_time_fraction"] >= rt)
                   and run["trainees_publishing"] == run["trainees"])  # fmt: skip
        out.append({"client": client, "trainees": trainees, "p99_ms": p99_ms, "real_time_fraction": rt, "met": met,
                    "sessions_of": None if run is None else run["trainees_per_session"]})  # fmt: skip
    return out


def run_latency_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Run the bench for every ``args.trainees`` count; returns one JSON-able dict."""
    from tqdm import tqdm

    if args.sessions_of < 0:
        raise SystemExit("cocarry bench latency: --sessions-of takes a number of trainees per session (1 or more)")
    machine = {"cpus": os.cpu_count(), "load_before": [round(v, 2) for v in os.getloadavg()]}
    runs = []
    with tempfile.TemporaryDirectory(prefix="cocarry-bench-") as tmp:
        clients = ("python", "native") if args.client == "both" else (args.client,)
        cases = [(n, c) for n in args.trainees for c in clients]
        for n, c in tqdm(cases, desc="bench latency", unit="run", file=sys.stderr):
            try:
                runs.append(_bench_one(n, args, Path(tmp), c))
            except RuntimeError as exc:
                raise SystemExit(f"cocarry bench latency ({n} trainees, {c} client): {exc}") from None
    machine["load_after"] = [round(v, 2) for v in os.getloadavg()]
    target_run = next((r for r in runs if r["trainees"] == TARGET_TRAINEES and r["client"] == clients[0]), None)
    measured = None if target_run is None else target_run["latency_ms"]["p99"]
    result: dict[str, Any] = {
        "bench": "latency",
        "rate_hz": args.rate,
        "sessions_of": args.sessions_of or None,
        "runs": runs,
        "target": {"trainees": TARGET_TRAINEES, "p99_ms": TARGET_P99_MS, "measured_p99_ms": measured, "met": measured is not None and measured <= TARGET_P99_MS},
        "targets": [t for c in clients for t in _targets(runs, c)],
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
