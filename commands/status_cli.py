"""``cocarry status [SESSION ...]``: ask running servers how their sessions are doing.

Queries ``cocarry/v1/<session>/status`` over Zenoh (a client session, as the
trainees and the dashboard open) and prints, per session: the server that
runs it, tick and simulated time, tick rate and overruns, paused or not, the
recording, and one line per trainee (status, receive rate, latency, poses
accepted and rejected by reason). Without SESSION it asks for every session
(``cocarry/v1/*/status``).

Examples::

    cocarry status                                        # every session on tcp/127.0.0.1:7447
    cocarry status demo --connect tcp/10.0.0.5:7447
    cocarry status --zenoh-config site/clients/instructor.json5 --json

Exit status 0 when every session asked for answered, 1 when one did not (no
server runs it, or it did not answer within ``--timeout``), 2 when Zenoh would
not open (bad endpoint or config file).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry status``."""
    from ..clients.sdk import DEFAULT_CONNECT

    parser.description = " ".join(__doc__.split("\n\n")[1].split()).replace("``", "")
    parser.add_argument("sessions", nargs="*", metavar="SESSION", help="sessions to ask about (default: every session found)")
    parser.add_argument("--connect", action="append", default=None, metavar="EP",
                        help=f"server/router endpoint (repeatable; default {DEFAULT_CONNECT[0]}, or the --zenoh-config file's)")  # fmt: skip
    parser.add_argument("--zenoh-config", type=Path, metavar="FILE",
                        help="Zenoh JSON5 client config (credentials, TLS), e.g. one of `cocarry security init`")  # fmt: skip
    parser.add_argument("--timeout", type=float, default=2.0, metavar="S", help="how long to wait for answers (default 2 s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def status_dict(st: Any) -> dict[str, Any]:
    """A pb.Status as plain JSON-able data (enum values by name)."""
    from ..protocol import cocarry_pb2 as pb

    return {
        "session": st.session,
        "server_id": st.server_id,
        "tick": int(st.tick),
        "sim_time_s": float(st.sim_time),
        "paused": bool(st.paused),
        "tick_rate_hz": float(st.tick_rate_hz),
        "tick_overruns": int(st.tick_overruns),
        "recording": bool(st.recording),
        "recording_path": st.recording_path,
        "rejected": {r.reason: int(r.count) for r in st.rejected},
        "trainees": {
            t.trainee: {
                "role": pb.Role.Name(t.role).removeprefix("ROLE_").lower(),
                "status": pb.TraineeStatus.Name(t.status).removeprefix("TRAINEE_STATUS_").lower(),
                "receive_rate_hz": float(t.receive_rate_hz),
                "latency_ms": float(t.latency_ms),
                "accepted": int(t.accepted),
                "rejected": {r.reason: int(r.count) for r in t.rejected},
            }
            for t in st.trainees
        },
    }


def format_status(d: dict[str, Any]) -> str:
    """The human-readable lines of one session's status."""
    rec = f"recording to {d['recording_path']}" if d["recording"] else "not recording"
    lines = [
        f"session {d['session']!r} on server {d['server_id']}: tick {d['tick']} ({d['sim_time_s']:.2f} s simulated), "
        f"{d['tick_rate_hz']:.0f} ticks/s, {d['tick_overruns']} overruns{', PAUSED' if d['paused'] else ''}; {rec}"
    ]
    if d["rejected"]:
        lines.append(f"  session-level rejections: {d['rejected']}")
    for name, t in d["trainees"].items():
        rejected = sum(t["rejected"].values())
        lines.append(
            f"  {name} ({t['role']}): {t['status']}, {t['receive_rate_hz']:.0f} Hz received, latency {t['latency_ms']:.1f} ms, "
            f"{t['accepted']} accepted" + (f", {rejected} rejected {t['rejected']}" if rejected else "")
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from ..clients.sdk import client_config, config_endpoints
    from ..protocol.zenoh_text import zenoh_error
    from ..protocol import codec, keys
    from ..protocol import cocarry_pb2 as pb

    try:
        conf = client_config(args.connect, None, None, args.zenoh_config)
        endpoints = config_endpoints(conf)
        for name in args.sessions:
            keys.check_name(name, "session")
    except (OSError, ValueError) as exc:
        print(f"cocarry status: {exc}", file=sys.stderr)
        return 2
    try:
        z = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"cocarry status: cannot open Zenoh towards {', '.join(endpoints)} ({zenoh_error(exc)}); "
              "check the --connect endpoint or the --zenoh-config file", file=sys.stderr)  # fmt: skip
        return 2
    found: dict[str, dict[str, Any]] = {}
    try:
        wanted = [keys.status_key(s) for s in args.sessions] or [f"{keys.PREFIX}/*/status"]
        for key in wanted:
            # every reply kept: servers reply on each session's own key, but one that replies on the query's key (the
            # wildcard; cocarry before 2026-12-21) would otherwise be cut to one reply per key by Zenoh's consolidation
            for reply in z.get(key, timeout=args.timeout, consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                msg = codec.decode(pb.Status, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
                if isinstance(msg, codec.Rejection):
                    continue
                found[msg.session] = status_dict(msg)
    finally:
        z.close()
    missing = [s for s in args.sessions if s not in found]
    if args.json:
        print(json.dumps({"connect": endpoints, "sessions": found, "missing": missing}, sort_keys=True))
    else:
        for d in found.values():
            print(format_status(d))
    where = ", ".join(endpoints)
    for name in missing:
        print(f"cocarry status: no answer for session {name!r} within {args.timeout:g} s via {where} "
              "(is a server running it? `cocarry serve --session NAME` or `cocarry demo`)", file=sys.stderr)  # fmt: skip
    if not args.sessions and not found:
        print(f"cocarry status: no session answered within {args.timeout:g} s via {where} "
              "(is a server running? `cocarry serve` or `cocarry demo`)", file=sys.stderr)  # fmt: skip
        return 1
    return 1 if missing else 0
