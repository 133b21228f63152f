"""``cocarry bench capacity``: the capacity plan of docs/capacity.md, simulated on loopback, its predictions beside the measures.

For each size (default 2 and 4 sessions of 4 trainees; ``--sizes 4 8 --sessions-per-server 2
--sessions-per-router 2`` for a larger run) the bench starts, on free loopback ports:

* one core router (``cocarry router``) that the servers connect to,
* one edge router per room (``cocarry router --connect <core>``), a room holding
  ``--sessions-per-router`` whole sessions, as the plan's rooms do,
* ``cocarry serve`` processes (client mode, ``--connect <core>``), each owning
  ``--sessions-per-server`` sessions (session j goes to server j mod P, so a server's
  sessions sit in different rooms),
* one native client process per session (clients/native's ``latency`` example, each
  trainee with its own Zenoh session, 90 Hz), connected to its room's edge router (a
  client whose Join is not answered in its 5 s is started again, and counted).

Once every trainee has had a pose accepted, and after ``--warmup``, it measures for
``--seconds``: the TCP bytes each process sent and received (``ss -tip``: the kernel's
per-socket counters, Zenoh framing included, TCP/IP headers not), the CPU seconds of
each process per wall second (/proc), the sessions' tick rate, overruns and the
servers' residence time (Status); the clients are stopped after the window. Beside each measured figure it prints
what the plan (``PLAN`` below, the figures docs/capacity.md is built on) predicts for
that topology.

``--calibrate`` measures the plan's byte figures instead: one server, one core and one
edge router, ``--calibrate-sessions`` sessions; it prints the per-trainee up and down
bytes, the wrench and state shares and the routers' CPU per megabyte forwarded.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from .bench_latency import CpuWindow, _free_port, _statuses, native_finish, native_start, natives_ready, process_tree, snapshot, tick_figures

# The plan's per-unit figures (docs/capacity.md, "Measured figures"), 2026-12-21 on this 2-core machine. Bytes:
# `cocarry bench capacity --calibrate --json` (2 sessions of 4 trainees, one server, one core and one edge router,
# 90 Hz poses; a run at real time 1.00). Server CPU: `cocarry bench latency --trainees 4 8 --sessions-of 4
# --workers 1 --client native --json` (1 and 2 sessions in one process, both at real time 1.00): a straight line.
PLAN: dict[str, float] = {
    # TCP bytes per second per trainee, by hop (sessions of 4 trainees, each session's trainees in one room)
    "trainee_up_B_per_s": 7_400.0,  # trainee -> edge router: HandlePose at 90 Hz, Zenoh framing
    "trainee_down_B_per_s": 147_000.0,  # edge router -> trainee: its WrenchOuts (~43 kB/s) + its session's SessionState (~104 kB/s)
    "link_up_B_per_s_per_trainee": 11_300.0,  # edge -> core router, per trainee of the room
    "link_down_B_per_s_per_trainee": 78_000.0,  # core -> edge router, per trainee of the room (the state once per session)
    "server_in_B_per_s_per_trainee": 11_300.0,  # core router -> server
    "server_out_B_per_s_per_trainee": 69_000.0,  # server -> core router
    # CPU seconds per wall second
    "server_cpu_per_process": 0.15,  # a server process, beyond its sessions
    "server_cpu_per_trainee": 0.070,  # per trainee in sessions of 4 (0.28 per session: its 1 kHz clock and I/O)
    "client_cpu_per_trainee": 0.020,  # native client, per trainee (the headset's, not the centre's)
    "router_cpu_s_per_MB": 0.084,  # a router's CPU seconds per megabyte it receives + sends
}

_SS_BYTES = re.compile(r"bytes_(sent|received):(\d+)")
_SS_PID = re.compile(r"pid=(\d+)")
_SS_ADDR = re.compile(r"^\S+:\d+$")


def configure_capacity_parser(p: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry bench capacity``."""
    p.description = __doc__.split("\n\n")[0]
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = """\
what each figure means (per size; predicted = from the plan's figures for that topology, measured = this run):
  up / down B/s per trainee   TCP bytes a trainee's process sent to / received from its edge router, per second
                              and per trainee
  core in / out B/s           TCP bytes the core router received / sent (from and to the servers and the edges)
  edge uplink up / down B/s   one edge router's bytes to / from the core router (the room's link), mean of the edges
  edge in / out B/s           one edge router's received / sent bytes (mean of the edges); out / in is its fan-out
  server CPU per trainee      the server processes' CPU seconds per wall second, divided by the trainees
  client CPU per trainee      the same for the native client processes
  router CPU                  all routers' CPU seconds per wall second
  total CPU                   servers + clients + routers (CPU s/s); more than the machine's cores: it does not fit
  machine busy                measured only: the whole machine's busy CPU (/proc/stat: other users' too); "others":
                              that less our total, what other jobs took (rough: /proc/stat is tick-sampled)
  real time / overruns        measured only: ticks / (ticks + overruns), as `cocarry bench latency`; ticks dropped
  server residence            measured only: the servers' mean time from receiving a pose to publishing its answer
                              (Status); the round trip itself is `cocarry bench latency --client native`'s figure
Judge a size's figures only where its real time is 1.00: a late server's streams shrink with it.
"""
    p.add_argument("--sizes", type=int, nargs="+", default=[2, 4], metavar="S", help="numbers of sessions to simulate (default 2 4)")
    p.add_argument("--sessions-of", type=int, default=4, metavar="K", help="trainees per session (default 4)")
    p.add_argument("--sessions-per-server", type=int, default=1, metavar="N", help="sessions each `cocarry serve` owns (default 1)")
    p.add_argument("--sessions-per-router", type=int, default=1, metavar="N", help="sessions per room, i.e. per edge router (default 1)")
    p.add_argument("--server-workers", type=int, default=1, metavar="W",
                   help="cocarry serve --workers of each server (default 1: each server stands for one machine's core)")
    p.add_argument("--seconds", type=float, default=4.0, help="measured seconds per size (default 4)")
    p.add_argument("--warmup", type=float, default=1.0, help="seconds after every trainee is publishing, before measuring (default 1)")
    p.add_argument("--rate", type=float, default=90.0, help="pose rate per trainee (default 90 Hz)")
    p.add_argument("--calibrate", action="store_true", help="measure the plan's byte figures instead (one server, one edge router)")
    p.add_argument("--calibrate-sessions", type=int, default=2, metavar="S", help="sessions of the calibration run (default 2)")
    if not any(a.dest == "json" for a in p._actions):
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def topology(sessions: int, per_session: int, per_server: int, per_router: int) -> dict[str, Any]:
    """Who owns and who carries each session: servers (j mod P), rooms (j // per_router)."""
    servers = -(-sessions // per_server)
    edges = -(-sessions // per_router)
    return {
        "sessions": sessions,
        "trainees": sessions * per_session,
        "sessions_of": per_session,
        "servers": servers,
        "edge_routers": edges,
        "routers": edges + 1,
        "server_of": [j % servers for j in range(sessions)],
        "edge_of": [j // per_router for j in range(sessions)],
    }


def predict(topo: dict[str, Any], plan: dict[str, float] = PLAN, cores: int | None = None) -> dict[str, Any]:
    """The plan's figures for one topology (bytes/s, CPU s/s): linear in the trainees of each hop (docs/capacity.md)."""
    t, e = topo["trainees"], topo["edge_routers"]
    cores = cores or os.cpu_count() or 1
    room = t / e  # mean trainees per room (edge router)
    a_up, a_down = plan["trainee_up_B_per_s"], plan["trainee_down_B_per_s"]
    l_up, l_down = plan["link_up_B_per_s_per_trainee"], plan["link_down_B_per_s_per_trainee"]
    s_in, s_out = plan["server_in_B_per_s_per_trainee"], plan["server_out_B_per_s_per_trainee"]
    core_in, core_out = t * (l_up + s_out), t * (s_in + l_down)
    edge_in, edge_out = room * (a_up + l_down), room * (l_up + a_down)
    router_bytes = core_in + core_out + e * (edge_in + edge_out)
    server_cpu = topo["servers"] * plan["server_cpu_per_process"] + t * plan["server_cpu_per_trainee"]
    client_cpu = t * plan["client_cpu_per_trainee"]
    router_cpu = router_bytes / 1e6 * plan["router_cpu_s_per_MB"]
    return {
        "up_B_per_s_per_trainee": a_up,
        "down_B_per_s_per_trainee": a_down,
        "core_in_B_per_s": core_in,
        "core_out_B_per_s": core_out,
        "edge_uplink_up_B_per_s": room * l_up,
        "edge_uplink_down_B_per_s": room * l_down,
        "edge_in_B_per_s": edge_in,
        "edge_out_B_per_s": edge_out,
        "edge_fan_out": edge_out / edge_in,
        "server_cpu_per_trainee": server_cpu / t,
        "client_cpu_per_trainee": client_cpu / t,
        "router_cpu_s_per_s": router_cpu,
        "total_cpu_s_per_s": server_cpu + client_cpu + router_cpu,
        "fits_cores": cores,  # the plan holds real time only while total_cpu_s_per_s stays below the cores
        "fits": server_cpu + client_cpu + router_cpu <= 0.9 * cores,
    }


def tcp_bytes() -> dict[int, dict[str, Any]]:
    """Per process: TCP bytes sent and received so far, over all its loopback sockets, and per peer port (``ss -tinpH``)."""
    try:
        text = subprocess.run(["ss", "-tinpH", "state", "established"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RuntimeError(f"cannot read the sockets' byte counters with `ss` ({exc}); install iproute2") from exc
    out: dict[int, dict[str, Any]] = {}
    owner: list[int] = []
    peer_port = 0
    for line in text.splitlines():
        if not line.startswith((" ", "\t")):  # a socket: local, peer, users:(("x",pid=N,...))
            owner = [int(p) for p in _SS_PID.findall(line)]
            addresses = [f for f in line.split() if _SS_ADDR.match(f)]  # local, peer
            peer_port = int(addresses[1].rsplit(":", 1)[1]) if len(addresses) >= 2 else 0
            continue
        counts = {k: int(v) for k, v in _SS_BYTES.findall(line)}
        for pid in owner:
            rec = out.setdefault(pid, {"sent": 0, "received": 0, "by_peer": {}})
            rec["sent"] += counts.get("sent", 0)
            rec["received"] += counts.get("received", 0)
            peer = rec["by_peer"].setdefault(peer_port, [0, 0])
            peer[0] += counts.get("sent", 0)
            peer[1] += counts.get("received", 0)
    return out


def _delta(after: dict[int, dict[str, Any]], before: dict[int, dict[str, Any]], pids: list[int], peer: int | None = None) -> tuple[int, int]:
    """(sent, received) bytes of ``pids`` between two snapshots (only sockets to ``peer`` port when given)."""
    sent = received = 0
    for pid in pids:
        a, b = after.get(pid, {}), before.get(pid, {})
        if peer is None:
            sent += a.get("sent", 0) - b.get("sent", 0)
            received += a.get("received", 0) - b.get("received", 0)
        else:
            pa, pb_ = a.get("by_peer", {}).get(peer, [0, 0]), b.get("by_peer", {}).get(peer, [0, 0])
            sent += pa[0] - pb_[0]
            received += pa[1] - pb_[1]
    return sent, received


def _log(tmp: Path, name: str) -> Any:
    """A file for a child's stderr (a pipe nobody reads would fill up and stall the child)."""
    return open(tmp / f"{name}-{time.monotonic_ns()}.log", "w+")  # noqa: SIM115 - closed by the caller


def _tail(f: Any) -> str:
    f.flush()
    f.seek(0)
    return f.read().strip()[-400:]


def _start_router(listen: str, connect: str | None, log: Any) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "cocarry.commands.cli", "router", "--listen", listen, "--json"]
    if connect:
        cmd += ["--connect", connect]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True)
    line = proc.stdout.readline()
    if not line.startswith("{"):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"a router did not start on {listen}: {_tail(log)}")
    return proc


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_size(topo: dict[str, Any], args: argparse.Namespace, tmp: Path, tag: str) -> dict[str, Any]:
    """Start the topology, measure one window, stop everything; the measured figures."""
    import zenoh

    from ..server.config import default_config
    from ..server.config import CoreParams, session_toml

    t_begin = time.monotonic()
    k = topo["sessions_of"]
    names = [f"{tag}s{j}" for j in range(topo["sessions"])]
    cfg = default_config(n_trainees=k)
    toml = tmp / f"{tag}-k{k}.toml"
    toml.write_text(session_toml(cfg, CoreParams()))
    trainees = list(cfg.trainee_names)
    core_port = _free_port()
    core_ep = f"tcp/127.0.0.1:{core_port}"
    routers: list[subprocess.Popen] = []
    servers: list[subprocess.Popen] = []
    natives: list[subprocess.Popen] = []
    logs: dict[str, Any] = {}
    z = None
    try:
        routers.append(_start_router(core_ep, None, logs.setdefault("router-core", _log(tmp, "router-core"))))
        edge_eps = []
        for _ in range(topo["edge_routers"]):
            ep = f"tcp/127.0.0.1:{_free_port()}"
            routers.append(_start_router(ep, core_ep, logs.setdefault(f"router-{ep}", _log(tmp, "router-edge"))))
            edge_eps.append(ep)
        for i in range(topo["servers"]):
            own = [n for j, n in enumerate(names) if topo["server_of"][j] == i]
            cmd = [sys.executable, "-m", "cocarry.commands.cli", "serve", "--connect", core_ep, "--no-unknown-session-reports",
                   "--no-record", "--server-id", f"{tag}-srv{i}", "--workers", str(args.server_workers)]  # fmt: skip
            for n in own:
                cmd += ["--session", f"{n}={toml}"]
            log = logs.setdefault(f"server{i}", _log(tmp, f"server{i}"))
            servers.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log, text=True))
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([core_ep]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        z = zenoh.open(conf)
        deadline = time.monotonic() + 60.0
        while any(v is None for v in _statuses(z, names).values()):
            for i, p in enumerate(servers):
                if p.poll() is not None:
                    raise RuntimeError(f"a server stopped at start-up: {_tail(logs[f'server{i}'])}")
            if time.monotonic() > deadline:
                raise RuntimeError("the servers never answered their status queries through the routers")
            time.sleep(0.2)
        native_s = 3600.0  # the clients run until stopped after the window (their own figures are not needed here)
        start_native = lambda j: native_start(edge_eps[topo["edge_of"][j]], names[j], trainees, native_s, args, tmp)  # noqa: E731
        by_session, ready, restarts, gave_up = natives_ready(z, names, start_native, 60.0 + 5.0 * len(names))
        natives = list(by_session.values())
        if gave_up:
            raise RuntimeError(f"the trainees of {len(gave_up)} session(s) never got to publish (their Joins kept timing out: "
                               f"{restarts[-1] if restarts else ''}); is the machine overloaded?")  # fmt: skip
        t_ready = max(ready.values())
        start = t_ready + args.warmup
        end = start + args.seconds
        time.sleep(max(0.0, start - time.monotonic()))
        router_pids = [p.pid for p in routers]
        cpu = CpuWindow({"server": [q for p in servers for q in process_tree(p.pid)], "clients": [p.pid for p in natives],
                         "routers": router_pids, "core": router_pids[:1]})  # fmt: skip
        b0 = tcp_bytes()
        cpu.start()
        st0 = snapshot(z, names)
        time.sleep(max(0.1, end - time.monotonic()))
        st1 = snapshot(z, names)
        cpu.stop()
        b1 = tcp_bytes()
        wall = cpu.t1 - cpu.t0
        for p in natives:
            if p.poll() is not None:
                native_finish(p, 1.0)  # raises with its message
                raise RuntimeError("a native client stopped during the window")
    finally:
        if z is not None:
            z.close()
        _stop(natives + servers + routers[::-1])
        for p in natives:
            for f in (p.out_file, p.err_file):  # type: ignore[attr-defined]
                f.close()
        for f in logs.values():
            f.close()
    c = cpu.result()
    t = topo["trainees"]
    up, down = _delta(b1, b0, [p.pid for p in natives])
    # (natives' sent = up, received = down)
    core_sent, core_recv = _delta(b1, b0, router_pids[:1])
    edges = router_pids[1:]
    edge_sent, edge_recv = _delta(b1, b0, edges)
    link_up, link_down = _delta(b1, b0, edges, peer=core_port)  # the edges' sockets to the core: their sent = uplink up
    router_bytes = sum(_delta(b1, b0, router_pids))
    server_sent, server_recv = _delta(b1, b0, cpu.groups["server"], peer=core_port)  # the servers' links to the core
    ticks = tick_figures(st0, st1)
    residence = [tr.latency_ms for n in names for tr in st1[n][0].trainees if tr.latency_ms > 0]
    e = max(1, len(edges))
    return {
        "up_B_per_s_per_trainee": up / wall / t,
        "down_B_per_s_per_trainee": down / wall / t,
        "core_in_B_per_s": core_recv / wall,
        "core_out_B_per_s": core_sent / wall,
        "edge_uplink_up_B_per_s": link_up / wall / e,
        "edge_uplink_down_B_per_s": link_down / wall / e,
        "edge_in_B_per_s": edge_recv / wall / e,
        "edge_out_B_per_s": edge_sent / wall / e,
        "edge_fan_out": edge_sent / edge_recv if edge_recv else None,
        "server_cpu_per_trainee": c["server_s_per_s"] / t,
        "client_cpu_per_trainee": c["clients_s_per_s"] / t,
        "router_cpu_s_per_s": c["routers_s_per_s"],
        "total_cpu_s_per_s": c["server_s_per_s"] + c["clients_s_per_s"] + c["routers_s_per_s"],
        "machine_busy_s_per_s": c["machine_s_per_s"],
        # what else ran (other users): the machine's busy CPU less ours (/proc/stat is tick-sampled: rough, may read < 0)
        "others_cpu_s_per_s": c["machine_s_per_s"] - (c["server_s_per_s"] + c["clients_s_per_s"] + c["routers_s_per_s"]),
        "router_cpu_s_per_MB": c["routers_s_per_s"] / (router_bytes / wall / 1e6) if router_bytes else None,
        "core_cpu_s_per_s": c["core_s_per_s"],
        "server_out_B_per_s": server_sent / wall,
        "server_in_B_per_s": server_recv / wall,
        "server_cpu_s_per_s": c["server_s_per_s"],
        "real_time_fraction": ticks["real_time_fraction"],
        "tick_overruns": ticks["tick_overruns"],
        "server_residence_ms_mean": sum(residence) / len(residence) if residence else None,
        "window_s": wall,
        "client_restarts": len(restarts),
        "client_restart_reasons": restarts[:5],
        "start_up_s": t_ready - t_begin,
    }


# the figures both predicted and measured, in the printed table's order
FIGURES = ("up_B_per_s_per_trainee", "down_B_per_s_per_trainee", "core_in_B_per_s", "core_out_B_per_s", "edge_uplink_up_B_per_s",
         "edge_uplink_down_B_per_s", "edge_in_B_per_s", "edge_out_B_per_s", "edge_fan_out", "server_cpu_per_trainee",
         "client_cpu_per_trainee", "router_cpu_s_per_s", "total_cpu_s_per_s")  # fmt: skip


def calibrate(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    """The plan's byte figures from one server, one core and one edge router (all sessions in one room)."""
    s, k = args.calibrate_sessions, args.sessions_of
    topo = topology(s, k, s, s)
    m = run_size(topo, args, tmp, "cal")
    t = topo["trainees"]
    d = m["down_B_per_s_per_trainee"]
    per_session = m["server_out_B_per_s"] / s  # k wrench streams + one state stream (+ status replies)
    w = (per_session - d) / (k - 1) if k > 1 else d
    return {
        "topology": {key: v for key, v in topo.items() if key not in ("server_of", "edge_of")},
        "plan_figures": {
            "trainee_up_B_per_s": m["up_B_per_s_per_trainee"],
            "trainee_down_B_per_s": d,
            "link_up_B_per_s_per_trainee": m["edge_uplink_up_B_per_s"] / t,
            "link_down_B_per_s_per_trainee": m["edge_uplink_down_B_per_s"] / t,
            "server_in_B_per_s_per_trainee": m["server_in_B_per_s"] / t,
            "server_out_B_per_s_per_trainee": m["server_out_B_per_s"] / t,
            "router_cpu_s_per_MB": m["router_cpu_s_per_MB"],
            "server_cpu_per_trainee_incl_process": m["server_cpu_per_trainee"],
            "client_cpu_per_trainee": m["client_cpu_per_trainee"],
        },
        "real_time_fraction": m["real_time_fraction"],  # below 0.99 the servers' streams were short of their rates
        "valid": m["real_time_fraction"] >= 0.99,
        "shares": {  # the trainee's downlink split: its own WrenchOuts and its session's SessionState
            "wrench_B_per_s_per_trainee": w,
            "state_B_per_s_per_session": d - w,
        },
        "measured": m,
    }


def format_capacity(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [f"capacity plan on loopback ({m['cpus']} CPUs, load {m['load_before']} before, {m['load_after']} after)"]
    if "calibration" in result:
        cal = result["calibration"]
        lines.append(f"calibration: {cal['topology']['sessions']} sessions of {cal['topology']['sessions_of']}, one server, one edge router")
        for key, v in cal["plan_figures"].items():
            lines.append(f"  {key:<40} {v:>12.4g}")
        for key, v in cal["shares"].items():
            lines.append(f"  ({key:<38} {v:>12.4g})")
        lines.append(f"real time {cal['real_time_fraction']:.2f}" + ("" if cal["valid"] else
                     ": the server was late (a loaded machine?), so the server's streams fell short; run it again"))
        return "\n".join(lines)
    head = f"{'figure':<28}" + "".join(f" {'S=' + str(sz['topology']['sessions']) + ' plan':>12} {'measured':>10}" for sz in result["sizes"])
    lines.append(head)
    for key in FIGURES:
        cells = ""
        for sz in result["sizes"]:
            p, v = sz["predicted"].get(key), sz["measured"].get(key)
            cells += f" {p:>12.4g} {v:>10.4g}" if p is not None and v is not None else f" {'-':>12} {'-':>10}"
        lines.append(f"{key:<28}{cells}")
    for sz in result["sizes"]:
        t, me = sz["topology"], sz["measured"]
        res = me["server_residence_ms_mean"]
        lines.append(
            f"S={t['sessions']}: {t['trainees']} trainees, {t['servers']} servers, {t['routers']} routers; machine busy "
            f"{me['machine_busy_s_per_s']:.2f} of {m['cpus']} CPUs (others ~{max(0.0, me['others_cpu_s_per_s']):.2f}); real time {me['real_time_fraction']:.2f}, "
            f"{me['tick_overruns']} overruns (plan: {'fits' if sz['predicted']['fits'] else 'does not fit'} {sz['predicted']['fits_cores']} CPUs "
            f"at {sz['predicted']['total_cpu_s_per_s']:.2f} CPU), server residence {res if res is None else round(res, 2)} ms, {me['client_restarts']} client restarts"
        )
    if len(result["sizes"]) >= 2:
        a, b = result["sizes"][0], result["sizes"][-1]
        ratio = lambda d, key: d[key] if d.get(key) else float("nan")  # noqa: E731
        for key in ("core_in_B_per_s", "total_cpu_s_per_s"):
            lines.append(
                f"scaling {a['topology']['sessions']} -> {b['topology']['sessions']} sessions, {key}: predicted x{ratio(b['predicted'], key) / ratio(a['predicted'], key):.2f}, "
                f"measured x{ratio(b['measured'], key) / ratio(a['measured'], key):.2f}"
            )
    lines.append("(cocarry bench capacity --help says what each figure means)")
    return "\n".join(lines)


def run_capacity_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Every size (or the calibration); one JSON-able dict."""
    if args.sessions_of < 1 or args.sessions_per_server < 1 or args.sessions_per_router < 1 or min(args.sizes) < 1:
        raise SystemExit("cocarry bench capacity: sizes, --sessions-of, --sessions-per-server and --sessions-per-router must be 1 or more")
    machine = {"cpus": os.cpu_count(), "load_before": [round(v, 2) for v in os.getloadavg()]}
    result: dict[str, Any] = {"bench": "capacity", "rate_hz": args.rate, "plan": dict(PLAN)}
    with tempfile.TemporaryDirectory(prefix="cocarry-capacity-") as tmp:
        try:
            if args.calibrate:
                result["calibration"] = calibrate(args, Path(tmp))
            else:
                sizes = []
                for n in args.sizes:
                    topo = topology(n, args.sessions_of, args.sessions_per_server, args.sessions_per_router)
                    print(f"cocarry bench capacity: {n} sessions ({topo['servers']} servers, {topo['routers']} routers) ...", file=sys.stderr)
                    measured = run_size(topo, args, Path(tmp), f"cap{n}")
                    sizes.append({"topology": {k: v for k, v in topo.items() if k not in ("server_of", "edge_of")},
                                  "predicted": predict(topo), "measured": measured})  # fmt: skip
                result["sizes"] = sizes
        except RuntimeError as exc:
            raise SystemExit(f"cocarry bench capacity: {exc}") from None
    machine["load_after"] = [round(v, 2) for v in os.getloadavg()]
    result["machine"] = machine
    return result


def main_capacity(args: argparse.Namespace) -> int:
    """``cocarry bench capacity``: run it and print (``--json``: one JSON object)."""
    result = run_capacity_bench(args)
    print(json.dumps(result) if args.json else format_capacity(result))
    return 0
