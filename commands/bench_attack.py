"""``cocarry bench attack``: an honest 90 Hz trainee's pose -> wrench latency with and without an attack, one run.

A real ``cocarry serve`` subprocess on a free loopback port serves one session of two trainees. This
process plays the honest one (trainee1, 90 Hz, holding still) and measures, per pose, the time from
``put`` to the first WrenchOut answering it (``bench_latency``'s driver). Phases, back to back:

1. **baseline**: the honest trainee alone (``--seconds``);
2. **attack**: an attacker in its own process (own GIL, as another program on the machine would be)
   runs a bounded fuzz, ``--fuzz`` malformed inputs and queries (random bytes, bit-flipped and truncated
   messages, NaN and out-of-range poses, oversized payloads, wrong keys, garbage commands and joins,
   status/config queries), and at the same time a flood of valid poses on trainee2's own key at
   ``--flood-factor`` × the session's rate limit; the phase lasts until the fuzz is done and at least
   ``--seconds``;
3. **after**: the honest trainee alone again (``--seconds``).

Reported: the honest p50/p99 of each phase, the server's tick overruns per phase (Status), its RSS
before and after (``/proc``), what the attacker sent and at what rate, what the server counted, and
crashes (the server process gone, or no longer answering Status). Goal (issue 15): p99 under attack
≤ 2× the baseline's, 0 crashes, RSS growth ≤ 10 MB.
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

SESSION = "attack"

_ATTACKER = r'''
import json, math, os, random, sys, threading, time
import zenoh
from cocarry.protocol import cocarry_pb2 as pb, keys
ep, session, fuzz_n, flood_hz, min_s, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
rng = random.Random(seed)
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([ep]))
c.insert_json5("scouting/multicast/enabled", "false")
z = zenoh.open(c)
own = keys.handle_key(session, "trainee2")
keys_in = [own, keys.measured_wrench_key(session, "trainee2"), keys.handle_key(session, "nobody"),
           keys.handle_key("nosuch", "trainee2"), f"cocarry/v1/{session}/trainee2/wrench_in"]
queries = [keys.status_key(session), keys.config_key(session), keys.control_key(session), keys.join_key(session, "trainee2"),
           keys.join_key(session, "trainee1"), keys.status_key("nosuch")]
def pose(seq, x=0.0, **kw):
    m = pb.HandlePose(schema_version=1, session=session, trainee="trainee2", seq=seq, client_time_ns=time.time_ns(), tracking_valid=True)
    m.pose.position.x, m.pose.orientation.w = x, 1.0
    for k, v in kw.items():
        setattr(m, k, v)
    return m.SerializeToString()
valid = pose(1, -1.0)
def fuzz_input(i):
    kind = i % 8
    if kind == 0: return bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 200)))
    if kind == 1:
        b = bytearray(valid); b[rng.randrange(len(b))] ^= 1 << rng.randrange(8); return bytes(b)
    if kind == 2: return valid[: rng.randrange(len(valid))]
    if kind == 3: return pose(rng.randrange(1, 2**63), x=float("nan"))
    if kind == 4: return pose(rng.randrange(1, 2**63), x=rng.choice([1e300, -1e308, 5e-324, 1e3]))
    if kind == 5: return os.urandom(rng.choice([4096, 70000]))
    if kind == 6: return pose(rng.randrange(1, 2**63), schema_version=rng.randrange(2, 99))
    return pose(rng.randrange(1, 2**63), session="other", trainee="x" * rng.randrange(1, 300))
def fuzz_query(i):
    kind = i % 4
    if kind == 0: return os.urandom(rng.randrange(0, 300))
    if kind == 1:
        return pb.Command(schema_version=1, set_parameter=pb.SetParameter(key=rng.choice(["runtime.state_rate_hz", "payload.mass", "x", "trainees.-1.force_limit"]),
                                                                         value=rng.choice([5e-324, 1e308, 1e-300, float("nan"), -1.0]))).SerializeToString()
    if kind == 2: return pb.Join(schema_version=1, session=session, trainee="trainee2", role=rng.randrange(0, 9)).SerializeToString()
    return b""
stop = threading.Event()
flood = {"sent": 0}
def flooder():
    pub = z.declare_publisher(own, express=False, congestion_control=zenoh.CongestionControl.DROP)
    seq, t0 = 10**12, time.monotonic()
    while not stop.is_set():
        due = t0 + flood["sent"] / flood_hz
        now = time.monotonic()
        if due > now:
            time.sleep(min(due - now, 0.01))
            continue
        seq += 1
        pub.put(pose(seq, -1.0))
        flood["sent"] += 1
    pub.undeclare()
t = threading.Thread(target=flooder, daemon=True); t.start()
t0 = time.monotonic()
inputs = queries_sent = 0
for i in range(fuzz_n):
    if i % 5 == 4:
        z.get(rng.choice(queries), payload=fuzz_query(i), timeout=0.2)  # not waited for
        queries_sent += 1
    else:
        z.put(rng.choice(keys_in) if i % 3 else own, fuzz_input(i))
        inputs += 1
fuzz_s = time.monotonic() - t0
while time.monotonic() - t0 < min_s:
    time.sleep(0.05)
stop.set(); t.join()
wall = time.monotonic() - t0
print(json.dumps({"fuzz_inputs": inputs, "fuzz_queries": queries_sent, "fuzz_seconds": fuzz_s, "flood_sent": flood["sent"],
                  "flood_rate_hz": flood["sent"] / wall, "seconds": wall}), flush=True)
z.close()
'''


def configure_attack_parser(p: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry bench attack``."""
    p.description = __doc__.split("\n\n")[0]
    p.add_argument("--seconds", type=float, default=5.0, help="measured seconds of the baseline and after phases, at least of the attack (default 5)")
    p.add_argument("--fuzz", type=int, default=100_000, help="malformed inputs and queries the attacker sends (default 100000)")
    p.add_argument("--flood-factor", type=float, default=100.0, help="flood rate as a multiple of the session's rate limit (default 100)")
    p.add_argument("--rate", type=float, default=90.0, help="the honest trainee's pose rate (default 90 Hz)")
    p.add_argument("--seed", type=int, default=1, help="the fuzz's random seed")
    p.add_argument("--downsample-inputs", action="store_true", help="run the server with --downsample-inputs")
    if not any(a.dest == "json" for a in p._actions):
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (/proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def run_attack_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Run the three phases; returns one JSON-able dict."""
    import zenoh

    from ..protocol import cocarry_pb2 as pb
    from ..protocol import codec, keys
    from .bench_latency import _Driver, _free_port, _percentiles
    from ..server.config import default_config
    from ..server.physics import SessionModel
    from ..server.config import CoreParams, session_toml

    if args.fuzz < 0 or not args.seconds > 0 or not args.flood_factor >= 0:
        raise ValueError("--fuzz must be >= 0, --seconds > 0, --flood-factor >= 0")
    machine = {"cpus": os.cpu_count(), "load_before": [round(v, 2) for v in os.getloadavg()]}
    cfg, params = default_config(2), CoreParams()
    limit_hz = params.rate_limit_factor * params.nominal_rate_hz
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="cocarry-attack-") as tmp:
        path = Path(tmp) / "attack.toml"
        path.write_text(session_toml(cfg, params))
        log_path = Path(tmp) / "serve.log"
        log = open(log_path, "w")
        proc = subprocess.Popen([sys.executable, "-m", "cocarry.commands.cli", "serve", "--listen", ep, "--session", f"{SESSION}={path}",
                                 "--no-record", "--server-id", f"attack-{port}", *(["--downsample-inputs"] if args.downsample_inputs else [])],
                                stdout=subprocess.DEVNULL, stderr=log, text=True)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{ep}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        z = None
        attacker = None
        try:
            deadline = time.monotonic() + 60.0
            while z is None:
                try:
                    z = zenoh.open(conf)
                except zenoh.ZError:
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError(f"the server did not start: {log_path.read_text()[-2000:]}") from None
                    time.sleep(0.1)

            def status() -> pb.Status | None:
                for reply in z.get(keys.status_key(SESSION), timeout=3.0):
                    if reply.ok is not None:
                        msg = codec.decode(pb.Status, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
                        return None if isinstance(msg, codec.Rejection) else msg
                return None

            while status() is None:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"the server never answered its status query: {log_path.read_text()[-2000:]}")
                time.sleep(0.1)
            proxy = SessionModel(cfg).initial_state().proxy_T[0].copy()
            driver = _Driver(z, {SESSION: ["trainee1"]}, {(SESSION, "trainee1"): proxy}, args.rate, f"attack-{port}")
            thread = threading.Thread(target=driver.run, name="bench-honest", daemon=True)
            thread.start()
            time.sleep(1.0)  # warm-up

            def phase(seconds: float | None, until: Any = None) -> dict[str, Any]:
                before = status()
                cpu0 = _cpu_s(proc.pid)
                with driver.lock:
                    driver.latencies_ms = []
                driver.measuring = True
                t0 = time.monotonic()
                while True:
                    time.sleep(0.05)
                    done = until() if until is not None else True
                    if done and time.monotonic() - t0 >= (seconds or 0.0):
                        break
                driver.measuring = False
                wall = time.monotonic() - t0
                after = status()
                with driver.lock:
                    latencies = list(driver.latencies_ms)
                cpu1 = _cpu_s(proc.pid)
                out = {"seconds": wall, "honest_latency_ms": _percentiles(latencies), "answered_poses": len(latencies),
                       "server_cpu_fraction": None if cpu0 is None or cpu1 is None else (cpu1 - cpu0) / wall}
                if before is not None and after is not None:
                    out["tick_overruns"] = int(after.tick_overruns - before.tick_overruns)
                    out["ticks_per_s"] = (after.tick - before.tick) / wall
                    out["paused"] = after.paused
                else:
                    out["tick_overruns"] = None
                return out

            rss_before = _rss_mb(proc.pid)
            baseline = phase(args.seconds)
            attacker = subprocess.Popen(
                [sys.executable, "-c", _ATTACKER, ep, SESSION, str(args.fuzz), str(args.flood_factor * limit_hz), str(args.seconds), str(args.seed)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )
            attack = phase(args.seconds, until=lambda: attacker.poll() is not None)
            attacker_out, attacker_err = attacker.communicate(timeout=60)
            try:
                sent = json.loads(attacker_out.strip().splitlines()[-1])
            except (ValueError, IndexError):
                sent = {"error": attacker_err[-2000:]}
            after_phase = phase(args.seconds)
            rss_after = _rss_mb(proc.pid)
            driver.stop.set()
            thread.join()
            driver.close()
            final = status()
            crashes = int(proc.poll() is not None) + int(final is None)
            counted: dict[str, int] = {}
            if final is not None:
                for r in final.rejected:
                    counted[r.reason] = counted.get(r.reason, 0) + int(r.count)
                for t in final.trainees:
                    for r in t.rejected:
                        counted[f"{t.trainee}:{r.reason}"] = int(r.count)
                    counted[f"{t.trainee}:accepted"] = int(t.accepted)
        finally:
            if z is not None:
                z.close()
            if attacker is not None and attacker.poll() is None:
                attacker.kill()
            alive = proc.poll() is None
            proc.terminate()
            try:
                rc = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
            log.close()
        server_log = log_path.read_text()
    base_p99, attack_p99 = baseline["honest_latency_ms"]["p99"], attack["honest_latency_ms"]["p99"]
    ratio = attack_p99 / base_p99 if base_p99 and attack_p99 is not None else None
    growth = rss_after - rss_before if rss_before is not None and rss_after is not None else None
    machine["load_after"] = [round(v, 2) for v in os.getloadavg()]
    return {
        "bench": "attack",
        "server_downsample_inputs": bool(args.downsample_inputs),
        "honest_rate_hz": args.rate,
        "rate_limit_hz": limit_hz,
        "flood_target_hz": args.flood_factor * limit_hz,
        "fuzz_target": args.fuzz,
        "baseline": baseline,
        "attack": attack,
        "after": after_phase,
        "attacker": sent,
        "server_counted": counted,
        "rss_mb": {"before": rss_before, "after": rss_after, "growth": growth},
        "crashes": crashes,
        "server_alive_at_end": alive,
        "server_exit_code": rc,
        "server_tracebacks": server_log.count("Traceback"),
        "server_first_traceback": server_log[server_log.find("Traceback") - 300 : server_log.find("Traceback") + 1500] if "Traceback" in server_log else "",
        "goal": {"p99_ratio": ratio, "p99_ratio_max": 2.0, "rss_growth_max_mb": 10.0,
                 "met": bool(ratio is not None and ratio <= 2.0 and crashes == 0 and growth is not None and growth <= 10.0)},
        "machine": machine,
    }


def format_attack(result: dict[str, Any]) -> str:
    def lat(phase: dict[str, Any]) -> str:
        h = phase["honest_latency_ms"]
        fmt = lambda v: f"{v:.2f}" if v is not None else "-"  # noqa: E731
        return f"p50 {fmt(h['p50'])} ms, p99 {fmt(h['p99'])} ms ({h['n']} poses), overruns {phase.get('tick_overruns')}"

    a, rss, g = result["attacker"], result["rss_mb"], result["goal"]
    lines = [
        f"honest 90 Hz trainee, pose -> wrench ({result['machine']['cpus']} CPUs, load {result['machine']['load_before']})",
        f"  baseline: {lat(result['baseline'])}",
        f"  attack:   {lat(result['attack'])}",
        f"  after:    {lat(result['after'])}",
        f"attacker: {a.get('fuzz_inputs')} fuzzed inputs + {a.get('fuzz_queries')} queries in {a.get('fuzz_seconds', 0):.1f} s, "
        f"flood {a.get('flood_sent')} poses at {a.get('flood_rate_hz', 0):.0f}/s (target {result['flood_target_hz']:.0f}/s)",
        f"server RSS {rss['before']} -> {rss['after']} MB; crashes {result['crashes']}",
        f"goal (p99 ≤ 2× baseline, 0 crashes, RSS growth ≤ 10 MB): {'met' if g['met'] else 'NOT met'} (ratio {g['p99_ratio']})",
    ]
    return "\n".join(lines)
