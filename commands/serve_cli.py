"""``cocarry serve``: run the authoritative training server.

Examples::

    cocarry serve                                   # session "demo", 2 trainees, tcp/127.0.0.1:7447
    cocarry serve --session lab=server/scenarios/antagonism.toml --session free
    cocarry serve --connect tcp/10.0.0.5:7447 --no-record        # behind a zenohd router (client mode)
    cocarry serve --zenoh-config site/clients/server.json5 --record /data/rec

Recording is on by default, into ``out/recordings/<session>-<time>.mcap``.

Several sessions run in worker processes (``--workers N``, default one per CPU,
never more than there are sessions): the process opens a Zenoh router on the
``--listen`` endpoints and starts one ``cocarry serve`` worker per group of
sessions behind it (see :mod:`cocarry.commands.workers`); a worker that dies is
restarted and its sessions resume from their last recorded checkpoint. One
session, or ``--workers 1``, runs in this one process, as it always did; so do
``--zenoh-config`` and ``--mode`` (a site's own Zenoh config) unless ``--workers``
asks otherwise, which is refused.
SIGINT/SIGTERM stop cleanly (recordings flushed and closed, tokens undeclared)
with exit code 0. Exit code 3: a session is already served by another server,
refused at start-up, or given up later to a server that claimed it first (when
no session is left); 2: bad arguments or Zenoh would not open.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..recordings.recorder import open_recorder
from ..server.runtime import (
    DEFAULT_LISTEN,
    DEFAULT_RECORD_DIR,
    ServerConfig,
    SessionConflictError,
    SessionSpec,
    TrainingServer,
    default_server_id,
    install_signal_handlers,
)

BENCH_PREFIX = "cocarry/v1/@bench"  # (cocarry serve --echo; not a session key: no session is named @bench)


def bench_echo(server_id: str) -> Callable[[Any], list[Any]]:
    """``--echo``: what ``cocarry bench latency`` measures the server's I/O floor with: a put on
    ``cocarry/v1/@bench/<server_id>/ping`` echoed on ``.../pong`` from the server's Zenoh callback (so the
    echo waits for the GIL as the server's inputs do). For ``TrainingServer(on_open=...)``."""

    def declare(z: Any) -> list[Any]:
        pong = z.declare_publisher(f"{BENCH_PREFIX}/{server_id}/pong", express=True)
        return [pong, z.declare_subscriber(f"{BENCH_PREFIX}/{server_id}/ping", lambda s: pong.put(s.payload.to_bytes()))]

    return declare



def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry serve``."""
    parser.description = (
        "Run the authoritative cocarry training server: one SessionCore per session, 1 ms physics ticks paced to the "
        f"wall clock, Zenoh I/O. With no endpoint options it listens on {DEFAULT_LISTEN} (multicast scouting off)."
    )
    net = parser.add_argument_group("Zenoh")
    net.add_argument("--listen", action="append", default=[], metavar="EP",
                     help="endpoint to listen on (repeatable; replaces the --zenoh-config file's listen endpoints)")
    net.add_argument("--connect", action="append", default=[], metavar="EP",
                     help="endpoint (router/peer) to connect to (repeatable; replaces the --zenoh-config file's connect endpoints)")
    net.add_argument("--zenoh-config", type=Path, metavar="FILE",
                     help="Zenoh JSON5 config file, e.g. clients/server.json5 of `cocarry security init` (credentials, TLS); "
                     "precedence: --listen/--connect/--mode given here, then the file, then the defaults")
    net.add_argument("--mode", choices=("peer", "client", "router"), default=None,
                     help="Zenoh mode (default: the --zenoh-config file's; else client with --connect and no --listen, "
                     "as servers behind routers must be to see each other's session claims; else peer)")
    net.add_argument(
        "--no-unknown-session-reports",
        action="store_true",
        help="subscribe only to this server's sessions (at scale behind routers) instead of reporting inputs for unknown sessions",
    )
    parser.add_argument(
        "--session",
        action="append",
        default=[],
        metavar="NAME[=CONFIG.toml]",
        help="a session to run (repeatable); CONFIG is a session TOML (physics config + optional [runtime] table); "
        "default: one session 'demo' with the default 2-trainee config",
    )
    parser.add_argument("--trainees", type=int, default=2, metavar="N", help="trainees of sessions given without a config (default 2)")
    rec = parser.add_mutually_exclusive_group()
    rec.add_argument("--record", type=Path, metavar="DIR", default=DEFAULT_RECORD_DIR, help=f"record every session to DIR (default {DEFAULT_RECORD_DIR})")
    rec.add_argument("--no-record", action="store_true", help="do not record (start_recording commands still can)")
    parser.add_argument(
        "--checkpoint-interval", type=float, default=1.0, metavar="S",
        help="a recording gets a checkpoint of the session state every S seconds, for replay from there (default 1)",
    )  # fmt: skip
    parser.add_argument("--rotate-mb", type=float, metavar="MB",
                        help="split each recording into parts of about MB megabytes, each beginning with a checkpoint (default: one file)")
    parser.add_argument("--rotate-s", type=float, metavar="S",
                        help="split each recording into parts of about S seconds, each beginning with a checkpoint (default: one file)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--server-id", default=None, help="id in the @servers liveliness token (default <host>-<pid>)")
    parser.add_argument(
        "--trust-server-claims", action="store_true", default=None,
        help="let a held session go to another server that claimed it earlier (two sites linked up later); "
        "default: only with Zenoh access control, where no one else can declare a server's token",
    )
    parser.add_argument(
        "--downsample-inputs", action="store_true",
        help="let Zenoh drop inputs beyond 8x a trainee's rate limit before any Python runs (a flood costs nothing; "
        "the second of two inputs put back to back is dropped uncounted)",
    )
    parser.add_argument("--batch-ms", type=float, default=4.0, help="pacing period of the physics thread (default 4 ms)")
    parser.add_argument("--echo", action="store_true", help="diagnostics: echo cocarry/v1/@bench/<server-id>/ping on .../pong (latency floor)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    work = parser.add_argument_group("worker processes")
    work.add_argument(
        "--workers", type=int, default=None, metavar="N",
        help="run the sessions in N worker processes (round-robin in the order given) behind one Zenoh router that "
        "this process opens on the --listen endpoints; a worker that dies is restarted and its sessions resume from "
        "their last recorded checkpoint (with --no-record they start afresh at tick 0). Default: one per CPU "
        f"({os.cpu_count() or 1} here), never more than there are sessions; one session, or --workers 1, runs in this "
        "process. Not with --zenoh-config or --mode (there the default is one process)",
    )  # fmt: skip
    work.add_argument(
        "--worker-restarts", type=int, default=5, metavar="K",
        help="a worker that dies within 30 s of its start K times in a row is not restarted: cocarry serve stops, "
        "exit code 1, naming its sessions and why (default 5)",
    )  # fmt: skip
    work.add_argument("--resume-checkpoint", action="append", default=[], metavar="NAME=FILE", help=argparse.SUPPRESS)


def build_server_config(args: argparse.Namespace) -> ServerConfig:
    """The ServerConfig the parsed arguments describe (ValueError on bad input)."""
    specs = [SessionSpec.parse(text) for text in args.session] or [SessionSpec("demo")]
    specs = [s if s.config_path is not None else SessionSpec(s.name, n_trainees=args.trainees) for s in specs]
    specs = _resumed(specs, getattr(args, "resume_checkpoint", []))
    for spec in specs:
        spec.load()  # fail here, with the file name, not in the middle of start-up
    if args.rotate_mb is not None and not args.rotate_mb >= 0.005:
        raise ValueError(f"--rotate-mb must be at least 0.005 (5 kB), got {args.rotate_mb:g}")
    if args.rotate_s is not None and not args.rotate_s > 0:
        raise ValueError(f"--rotate-s must be a positive number of seconds, got {args.rotate_s:g}")
    return ServerConfig(
        sessions=tuple(specs),
        listen=tuple(args.listen),
        connect=tuple(args.connect),
        zenoh_config=args.zenoh_config,
        mode=args.mode,
        server_id=args.server_id or default_server_id(),
        record_dir=None if args.no_record else args.record,
        checkpoint_interval_s=args.checkpoint_interval,
        rotate_bytes=None if args.rotate_mb is None else int(args.rotate_mb * 1e6),
        rotate_duration_s=args.rotate_s,
        batch_ms=args.batch_ms,
        report_unknown_sessions=not args.no_unknown_session_reports,
        trust_claims=args.trust_server_claims,
        downsample_inputs=args.downsample_inputs,
    )


def _resumed(specs: list[SessionSpec], given: list[str]) -> list[SessionSpec]:
    """``--resume-checkpoint NAME=FILE`` (a worker's, from its parent): session NAME starts at the pb.Checkpoint in FILE."""
    from ..protocol import cocarry_pb2 as pb

    by_name = {s.name: i for i, s in enumerate(specs)}
    for text in given:
        name, sep, path = text.partition("=")
        if not sep or name not in by_name:
            raise ValueError(f"--resume-checkpoint {text!r}: expected NAME=FILE for one of the sessions given")
        try:
            cp = pb.Checkpoint.FromString(Path(path).read_bytes())
        except (OSError, ValueError) as exc:
            raise ValueError(f"--resume-checkpoint {text!r}: cannot read the checkpoint ({exc})") from exc
        if cp.session != name or not cp.core_json:
            raise ValueError(f"--resume-checkpoint {text!r}: not a checkpoint of session {name!r}")
        specs[by_name[name]] = dataclasses.replace(specs[by_name[name]], resume_from=cp)
    return specs


def worker_count(args: argparse.Namespace, n_sessions: int) -> int:
    """How many processes serve the sessions (1: this one, today's path); ValueError when --workers cannot be honoured.

    Default: one per CPU, at most one per session; a site's own Zenoh config (``--zenoh-config``/``--mode``) keeps
    the one-process default: its credentials, TLS and ACL are written for one server, not for a router and workers.
    """
    explicit = args.workers is not None
    if explicit and args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    wanted = args.workers if explicit else (os.cpu_count() or 1)
    n = max(1, min(wanted, n_sessions))
    if n > 1 and (args.zenoh_config is not None or args.mode is not None):
        if explicit:
            raise ValueError("--workers N > 1 runs a Zenoh router of its own on plain --listen/--connect endpoints and "
                             "cannot take --zenoh-config or --mode; run one process (--workers 1), or put a router with "
                             "your config in front (zenohd or cocarry router) and start one cocarry serve --connect per "
                             "group of sessions")  # fmt: skip
        return 1
    if args.worker_restarts < 1:
        raise ValueError(f"--worker-restarts must be at least 1, got {args.worker_restarts}")
    return n


def _worker_args(args: argparse.Namespace) -> list[str]:
    """The options every worker gets from the parent's (endpoints, ids, sessions and --duration are the parent's)."""
    out = ["--trainees", str(args.trainees), "--checkpoint-interval", repr(args.checkpoint_interval), "--batch-ms", repr(args.batch_ms)]
    out += ["--no-record"] if args.no_record else ["--record", str(args.record)]
    if args.rotate_mb is not None:
        out += ["--rotate-mb", repr(args.rotate_mb)]
    if args.rotate_s is not None:
        out += ["--rotate-s", repr(args.rotate_s)]
    for flag, on in (("--no-unknown-session-reports", args.no_unknown_session_reports), ("--trust-server-claims", args.trust_server_claims),
                     ("--downsample-inputs", args.downsample_inputs), ("--echo", args.echo), ("--verbose", args.verbose)):  # fmt: skip
        if on:
            out.append(flag)
    return out


def run(args: argparse.Namespace) -> int:
    """Run the server until a signal or ``--duration``; 0 on a clean stop."""
    from . import workers

    workers.worker_init()  # a worker of `cocarry serve --workers N` stops with its parent
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        config = build_server_config(args)
        n_workers = worker_count(args, len(config.sessions))
    except ValueError as exc:
        print(f"cocarry serve: {exc}", file=sys.stderr)
        return 2
    if n_workers > 1:
        print(f"cocarry serve: {len(config.sessions)} sessions in {n_workers} worker processes ({workers.describe_plan(config, n_workers)})",
              file=sys.stderr)  # fmt: skip
        supervisor = workers.Supervisor(args, config, n_workers, _worker_args(args), restart_limit=args.worker_restarts)
        return supervisor.run(duration=args.duration)
    server = TrainingServer(config, open_recorder=open_recorder, on_open=bench_echo(config.server_id) if args.echo else None)
    install_signal_handlers(server)
    try:
        server.start()
    except SessionConflictError as exc:
        print(f"cocarry serve: {exc}", file=sys.stderr)
        server.stop()
        return 3
    except (RuntimeError, ValueError) as exc:
        print(f"cocarry serve: {exc}", file=sys.stderr)
        server.stop()
        return 2
    for name in server.session_names:
        core = server.core(name)
        print(
            f"cocarry serve: session {name!r} with trainees {', '.join(core.trainee_names)}; "
            f"publish HandlePose on cocarry/v1/{name}/<trainee>/handle",
            file=sys.stderr,
        )
    try:
        server.serve_forever(duration=args.duration)
    except SessionConflictError as exc:  # every session given up to servers that claimed them first
        print(f"cocarry serve: {exc}", file=sys.stderr)
        return 3
    except RuntimeError as exc:
        print(f"cocarry serve: {exc}", file=sys.stderr)
        return 1
    finally:
        server.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cocarry serve")
    configure_parser(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
