"""``cocarry demo``: the whole system on one machine, one command.

Starts the training server (embedded Zenoh default: a peer listening on tcp/127.0.0.1:7447, multicast
scouting off) with session ``demo`` (server/scenarios/carry.toml: two trainees carry the 500 kg payload
0.5 m along +x and 0.3 m along +y and set it down), two scripted trainees as ``cocarry trainee``
subprocesses (trainee1 leads, moving its hand there over 4 s; trainee2 follows over 4.4 s), and the
instructor dashboard (if ``cocarry.web.dashboard`` is installed), then prints where to look. Runs until
Ctrl-C or ``--duration``, records the session (``cocarry grade`` grades it against the scenario's task),
and ends with a short summary of what the physics did, one line per trainee.

``--scenario server/scenarios/antagonism.toml`` runs the paper's antagonism instead (section 3.3):
trainee1 moves its hand by (0.4, 0.4, 0.4 m; 0.4, 0.4, 0.4 rad) from where it grips, on the -x face,
1 m from the payload's centre, while trainee2 holds still. The offset is the hand's, not the payload's:
the hand also turns (0.69 rad about the (1, 1, 1) axis), which swings the centre, 1 m away, by another
0.45 m in y. Had the payload followed trainee1's hand exactly, its centre would end at
(0.25, 0.85, 0.11) m; it ends near there (y about 0.84 m), trainee2's weaker hold pulling it back a little.
"""

from __future__ import annotations

import argparse
import importlib.resources
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..protocol import cocarry_pb2 as pb
from ..protocol import frames
from ..recordings.recorder import open_recorder
from ..server.messages import SessionMessages
from ..server.runtime import DEFAULT_LISTEN, DEFAULT_RECORD_DIR, ServerConfig, SessionConflictError, SessionSpec, TrainingServer

SESSION = "demo"


@dataclass(frozen=True)
class TeamMember:
    """One scripted trainee of the demo: an ``antagonist`` motion (a minimum-jerk ramp of the hand by
    ``offset`` = (x, y, z m; rx, ry, rz rad) from where it gripped, over ``ramp_s``), then holding."""

    trainee: str
    offset: tuple[float, float, float, float, float, float]
    ramp_s: float
    role: str  # what it does, for the start-up lines

    def trainee_args(self) -> list[str]:
        return ["--motion", "antagonist", "--target", ",".join(f"{v:g}" for v in self.offset), "--ramp", f"{self.ramp_s:g}"]


# The demo's team carries the payload 0.5 m along +x and 0.3 m along +y (the target of
# server/scenarios/carry.toml's [task]): trainee1 leads over 4 s, trainee2 follows a little slower (4.4 s),
# so the two disagree a little, as people do, and share the load. Each moves its hand by the offset
# from where it gripped; the payload's centre follows by the same offset.
TEAM = (
    TeamMember("trainee1", (0.5, 0.3, 0.0, 0.0, 0.0, 0.0), 4.0, "leads"),
    TeamMember("trainee2", (0.5, 0.3, 0.0, 0.0, 0.0, 0.0), 4.4, "follows"),
)
DEFAULT_SCENARIO = "carry"


def simulate_team(
    path: str | Path,
    scenario: str | Path | None = None,
    team: tuple[TeamMember, ...] = TEAM,
    seconds: float = 10.0,
    rate_hz: float = 90.0,
    session: str = SESSION,
) -> Path:
    """Record ``team`` in ``scenario`` (default: the demo's) without a network or the wall clock: the
    session core stepped in simulated time, each trainee's hand pose sent at ``rate_hz`` as
    ``cocarry trainee`` sends it. The recording is what ``cocarry demo`` records, minus network jitter
    and loss: ``cocarry grade`` grades it the same (the tests grade the shipped scenarios so)."""
    from ..clients.scripted import MotionSpec, make_motion, offset_pose
    from ..recordings.recorder import RecorderThread, SessionRecorder
    from ..server.config import session_task
    from ..server.session import SessionCore

    text = (Path(scenario) if scenario is not None and Path(scenario).exists() else scenario_path(str(scenario or DEFAULT_SCENARIO))).read_text()
    core = SessionCore.from_toml(text, session)
    make = SessionMessages.of(core)
    state = make.session_state(core.state_row())
    base = {t.trainee: frames.pose_to_matrix(t.proxy) for t in state.trainees}
    motions = {m.trainee: make_motion(MotionSpec(kind="antagonist", target=m.offset, ramp_s=m.ramp_s)) for m in team}
    task = session_task(text)
    meta = {"start_tick": "0", "from_initial_state": "true", "synthetic": "demo.simulate_team"}
    if task:
        meta["task"] = json.dumps(task)
    recorder = RecorderThread(SessionRecorder(path, session, core.config_toml(), metadata=meta,
                                              payload_size=tuple(core.cfg.payload.size))).start()  # fmt: skip
    t0_ns = 1_700_000_000_000_000_000
    dt = core.cfg.dt
    every = max(1, round(1.0 / (rate_hz * dt)))
    seq = dict.fromkeys(motions, 0)
    recorder.put_checkpoint(core.checkpoint_later(), t0_ns)
    next_checkpoint = round(1.0 / dt)
    n_ticks = round(seconds / dt)
    while core.tick < n_ticks:
        now_ns = t0_ns + int(round(core.tick * dt * 1e9))
        if core.tick % every == 0:
            for name, motion in motions.items():
                seq[name] += 1
                pose = pb.HandlePose(schema_version=1, session=session, trainee=name, seq=seq[name], client_time_ns=now_ns,
                                     pose=frames.matrix_to_pose(offset_pose(base[name], motion(core.tick * dt))),
                                     tracking_valid=True)  # fmt: skip
                recorder.put_input(core.submit(f"cocarry/v1/{session}/{name}/handle", pose.SerializeToString(), now_ns))
        for key, msg in make.messages(core.advance(1)):
            stamp = t0_ns + int(round(core.tick * dt * 1e9))
            if "server_time_ns" in msg.DESCRIPTOR.fields_by_name:
                msg.server_time_ns = stamp
            recorder.put_output(key, msg, stamp)
        if core.tick >= next_checkpoint:
            recorder.put_checkpoint(core.checkpoint_later(), t0_ns + int(round(core.tick * dt * 1e9)))
            next_checkpoint += round(1.0 / dt)
    stats = recorder.stop()
    if stats.get("error"):
        raise RuntimeError(f"recording {path} failed: {stats['error']}")
    return Path(path)


def scenario_path(name: str = DEFAULT_SCENARIO) -> Path:
    """Path of a shipped scenario TOML (server/scenarios/<name>.toml)."""
    return Path(str(importlib.resources.files("cocarry.server") / "scenarios" / f"{name}.toml"))


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry demo``."""
    parser.description = " ".join(__doc__.split("\n\n")[1].split()).replace("``", "")
    parser.add_argument("--listen", default=DEFAULT_LISTEN, metavar="EP", help=f"server endpoint (default {DEFAULT_LISTEN})")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--dashboard-port", type=int, default=8080, metavar="PORT", help="dashboard web port (default 8080; 0 = any free)")
    parser.add_argument("--no-dashboard", action="store_true", help="do not start the dashboard")
    rec = parser.add_mutually_exclusive_group()
    rec.add_argument("--record", type=Path, metavar="DIR", default=DEFAULT_RECORD_DIR, help=f"record to DIR (default {DEFAULT_RECORD_DIR})")
    rec.add_argument("--no-record", action="store_true", help="do not record")
    parser.add_argument("--scenario", type=Path, metavar="TOML",
                        help="session config (default: the shipped carry scenario, server/scenarios/carry.toml)")
    parser.add_argument("--jitter-ms", type=float, default=2.0, metavar="MS", help="trainees' send jitter ± MS (default 2)")
    parser.add_argument("--loss", type=float, default=0.01, metavar="P", help="trainees' sample loss probability (default 0.01)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object on stdout at the end")


def _trainee_commands(args: argparse.Namespace) -> list[list[str]]:
    common = ["--session", SESSION, "--connect", args.listen, "--jitter-ms", str(args.jitter_ms), "--loss", str(args.loss)]
    if args.duration is not None:
        common += ["--duration", str(args.duration)]
    base = [sys.executable, "-m", "cocarry.commands.cli", "trainee"]
    if _is_antagonism(args):  # the paper's: trainee1 pulls, trainee2 holds still
        return [
            [*base, "--trainee", "trainee1", "--motion", "antagonist", "--seed", "1", *common],
            [*base, "--trainee", "trainee2", "--motion", "hold", "--seed", "2", *common],
        ]
    return [[*base, "--trainee", m.trainee, *m.trainee_args(), "--seed", str(i), *common] for i, m in enumerate(TEAM, start=1)]


def _is_antagonism(args: argparse.Namespace) -> bool:
    return args.scenario is not None and Path(args.scenario).stem == "antagonism"


def _team_lines(args: argparse.Namespace) -> list[str]:
    if _is_antagonism(args):
        return [
            "trainee1: moves its hand by (0.4, 0.4, 0.4 m; 0.4, 0.4, 0.4 rad) from its grip, 1 m from the payload's centre "
            "(the turn swings the centre too: followed exactly it would end at (0.25, 0.85, 0.11) m), limits ±400 N / ±60 Nm",
            "trainee2: holds still, limits ±200 N / ±30 Nm",
        ]
    return [f"{m.trainee}: {m.role}, moving its hand by ({m.offset[0]:g}, {m.offset[1]:g}, {m.offset[2]:g}) m over "
            f"{m.ramp_s:g} s" for m in TEAM]  # fmt: skip


def _start_dashboard(args: argparse.Namespace) -> Any:
    if args.no_dashboard:
        return None
    try:
        from ..web.dashboard import Dashboard
    except ImportError as exc:
        print(f"cocarry demo: dashboard not available ({exc}); running without it", file=sys.stderr)
        return None
    try:
        return Dashboard(connect=[args.listen], port=args.dashboard_port, session=SESSION).start()
    except Exception as exc:  # noqa: BLE001 - the demo runs on without its dashboard
        print(f"cocarry demo: dashboard failed to start ({exc}); running without it", file=sys.stderr)
        return None


def summarize(server: TrainingServer) -> dict[str, Any]:
    """What the session did: payload pose, each trainee's wrench and saturation, status counters."""
    core = server.core(SESSION)
    state = SessionMessages.of(core).session_state(core.state_row())
    status = server.status(SESSION)
    out: dict[str, Any] = {
        "session": SESSION,
        "sim_time": state.sim_time,
        "ticks": state.tick,
        "tick_overruns": status.tick_overruns,
        "payload_position": frames.msg_to_vec3(state.payload_pose.position).round(4).tolist(),
        "team_wrench": frames.msg_to_wrench(state.team_wrench).round(2).tolist(),
        "internal_wrench": frames.msg_to_wrench(state.internal_wrench).round(2).tolist(),
        "recording": status.recording_path,
        "trainees": {},
    }
    reports = {t.trainee: t for t in status.trainees}
    for t in state.trainees:
        r = reports[t.trainee]
        out["trainees"][t.trainee] = {
            "status": pb.TraineeStatus.Name(t.status),
            "wrench": frames.msg_to_wrench(t.wrench).round(2).tolist(),
            "saturation_mask": t.saturation,
            "accepted": r.accepted,
            "rejected": {x.reason: x.count for x in r.rejected},
            "latency_ms": round(r.latency_ms, 3),
        }
    return out


def run(args: argparse.Namespace) -> int:
    """Run server + trainees (+ dashboard) until Ctrl-C or ``--duration``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    scenario = args.scenario or scenario_path()
    config = ServerConfig(
        sessions=(SessionSpec(SESSION, config_path=scenario),),
        listen=(args.listen,),
        record_dir=None if args.no_record else args.record,
    )
    try:
        server = TrainingServer(config, open_recorder=open_recorder)
    except ValueError as exc:
        print(f"cocarry demo: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(_signum: int, _frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    trainees: list[subprocess.Popen] = []
    dashboard = None
    try:
        try:
            server.start()
        except (SessionConflictError, RuntimeError) as exc:
            print(f"cocarry demo: {exc}", file=sys.stderr)
            return 3
        for cmd in _trainee_commands(args):
            # own process group: Ctrl-C reaches the demo, which then stops the trainees in order
            trainees.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, start_new_session=True))
        dashboard = _start_dashboard(args)
        where = [f"server: session '{SESSION}' on {args.listen} (scenario {scenario})", *_team_lines(args)]
        if dashboard is not None:
            where.append(f"dashboard: {dashboard.url}")
        if not args.no_record:
            where.append(f"recording: {server.status(SESSION).recording_path or args.record}")
        where.append(f"watch: cocarry dashboard --connect {args.listen}   |   status: cocarry status --connect {args.listen} {SESSION}")
        if not args.no_record:
            where.append("afterwards: cocarry grade <the recording above>   (graded against the scenario's [task])")
        where.append("Ctrl-C to stop" if args.duration is None else f"running for {args.duration:g} s (Ctrl-C to stop early)")
        print("\n".join(f"cocarry demo: {line}" for line in where), file=sys.stderr)
        # the trainees started a moment later with the same --duration: summarize while they still run
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            failed = [(cmd[cmd.index("--trainee") + 1], p.returncode) for cmd, p in zip(_trainee_commands(args), trainees)
                      if p.poll() not in (None, 0)]  # fmt: skip
            if failed:
                for name, code in failed:
                    print(f"cocarry demo: scripted {name} stopped (exit {code}; its message is above)", file=sys.stderr)
                return 1
            if server.loop_error is not None:
                print(f"cocarry demo: physics thread failed: {server.loop_error!r}", file=sys.stderr)
                return 1
            stop.wait(0.2)
        summary = summarize(server)
    finally:
        for proc in trainees:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in trainees:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        if dashboard is not None:
            dashboard.stop()
        server.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"cocarry demo: after {summary['sim_time']:.2f} s: payload at {summary['payload_position']} m", file=sys.stderr)
        for name, v in summary["trainees"].items():
            f, tau = v["wrench"][:3], v["wrench"][3:]
            sat = "saturated" if v["saturation_mask"] else "within its limits"
            rejected = sum(v["rejected"].values())
            print(f"cocarry demo: {name}: {v['status'].removeprefix('TRAINEE_STATUS_').lower()}, force {f} N, torque {tau} N m, "
                  f"{sat}; {v['accepted']} poses accepted" + (f", {rejected} rejected {v['rejected']}" if rejected else ""),
                  file=sys.stderr)  # fmt: skip
        if summary.get("recording"):
            print(f"cocarry demo: recording {summary['recording']}: cocarry grade {summary['recording']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="cocarry demo")
    configure_parser(p)
    sys.exit(run(p.parse_args()))
