"""``cocarry trainee``: a scripted VR (or real-robot) trainee against a running server.

Examples::

    cocarry trainee --session demo --trainee trainee1 --motion antagonist
    cocarry trainee --session demo --trainee trainee2 --motion hold --jitter-ms 3 --loss 0.02
    cocarry trainee --session demo --trainee trainee1 --motion csv --csv path.csv --duration 10 --json
    cocarry trainee --session lab --trainee robot --real-robot --motion sine
    cocarry trainee --session lab --trainee trainee1 --zenoh-config site/clients/lab.trainee1.json5

Runs until ``--duration`` or Ctrl-C, then prints a summary (``--json``: one
JSON object on stdout): samples sent/lost, wrenches received, errors, the
pose -> wrench round trip (p50/p99/max, this machine's clock).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from ..clients.scripted import ANTAGONIST_TARGET, MOTIONS, MotionSpec, ScriptedTrainee, ScriptedTraineeConfig


def _six(text: str) -> tuple[float, ...]:
    values = [float(v) for v in text.replace(",", " ").split()]
    if len(values) == 1:
        values *= 6
    if len(values) != 6:
        raise argparse.ArgumentTypeError("give 1 or 6 numbers: x y z rx ry rz")
    return tuple(values)


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry trainee``."""
    parser.description = "Run a scripted trainee (VR handle or real robot) against a cocarry server."
    parser.add_argument("--session", default="demo", help="session name (default demo)")
    parser.add_argument("--trainee", required=True, help="trainee name as in the server's session config")
    parser.add_argument("--motion", choices=MOTIONS, default="hold", help="scripted hand motion (default hold)")
    parser.add_argument("--csv", type=Path, metavar="FILE", help="motion file for --motion csv (header t,x,y,z,rx,ry,rz)")
    parser.add_argument("--amplitude", type=_six, default=(0.05,) * 6, metavar="A", help="sine amplitude (1 or 6 numbers, m/rad)")
    parser.add_argument("--frequency", type=float, default=0.5, metavar="HZ", help="sine frequency (default 0.5 Hz)")
    parser.add_argument("--target", type=_six, default=ANTAGONIST_TARGET, metavar="X", help="step/antagonist offset (1 or 6 numbers)")
    parser.add_argument("--ramp", type=float, default=2.0, metavar="S", help="antagonist ramp time (default 2 s)")
    parser.add_argument("--step-time", type=float, default=0.5, metavar="S", help="step motion: when to jump (default 0.5 s)")
    parser.add_argument("--rate", type=float, default=90.0, metavar="HZ", help="send rate (default 90 Hz)")
    parser.add_argument("--jitter-ms", type=float, default=0.0, metavar="MS", help="uniform send-time jitter ± MS")
    parser.add_argument("--loss", type=float, default=0.0, metavar="P", help="probability of losing a sample")
    parser.add_argument("--seed", type=int, default=1, help="seed of jitter and loss (default 1)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="server/router endpoint (repeatable; default tcp/127.0.0.1:7447, or the --zenoh-config file's endpoints)")
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE",
                        help="Zenoh JSON5 config, e.g. clients/<session>.<trainee>.json5 of `cocarry security init` "
                        "(credentials, TLS) for a secured router; precedence: --connect given here, then the file, then the default")
    parser.add_argument("--real-robot", action="store_true", help="simulate a real robot with a force sensor (MeasuredWrench in, proxy pose out)")
    parser.add_argument("--no-join", action="store_true", help="skip the Join query (presence alone joins)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary object on stdout")


def run(args: argparse.Namespace) -> int:
    """Run the scripted trainee; 0 on success, 2 on bad arguments, 1 when the server is unreachable."""
    from ..clients.sdk import ServerUnavailable

    try:
        motion = MotionSpec(
            kind=args.motion,
            amplitude=args.amplitude,
            frequency_hz=args.frequency,
            target=args.target,
            step_time=args.step_time,
            ramp_s=args.ramp,
            csv_path=args.csv,
        )
        config = ScriptedTraineeConfig(
            session=args.session,
            trainee=args.trainee,
            motion=motion,
            rate_hz=args.rate,
            jitter_ms=args.jitter_ms,
            loss=args.loss,
            seed=args.seed,
            duration=args.duration,
            connect=tuple(args.connect),
            zenoh_config=args.zenoh_config,
            real_robot=args.real_robot,
            join=not args.no_join,
        )
        trainee = ScriptedTrainee(config)
    except ValueError as exc:
        print(f"cocarry trainee: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    print(
        f"cocarry trainee: {args.trainee} in session {args.session}: {args.motion} at {args.rate:g} Hz"
        f"{' (real robot)' if args.real_robot else ''}; Ctrl-C to stop",
        file=sys.stderr,
    )
    try:
        stats = trainee.run(stop)
    except (ServerUnavailable, TimeoutError) as exc:
        print(f"cocarry trainee: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"cocarry trainee: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"cocarry trainee: {exc}", file=sys.stderr)
        return 1
    summary = {"session": args.session, "trainee": args.trainee, "motion": args.motion, **stats.summary()}
    if args.json:
        print(json.dumps(summary))
    else:
        rt = summary["round_trip_ms"]
        rt_text = f"p50 {rt['p50']:.2f} ms, p99 {rt['p99']:.2f} ms, max {rt['max']:.2f} ms" if rt["n"] else "none measured"
        print(
            f"sent {stats.sent} (lost {stats.lost}), wrenches {stats.wrenches}, errors {stats.errors}, "
            f"round trip {rt_text}, last status {stats.final_status or '-'}",
            file=sys.stderr,
        )
    return 0
