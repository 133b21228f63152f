"""The `cocarry` command: one entry point, one subcommand per job.

Each subcommand lives in its own module, imported only when it runs (so
`cocarry --help` is instant and a broken optional part cannot break the rest).
A subcommand module defines:

    def configure_parser(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

Commands that print figures accept ``--json`` and then print exactly one JSON
object on stdout.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("cocarry.server.demo", "run server, two scripted trainees and the dashboard on the embedded Zenoh default"),
    "serve": ("cocarry.server.serve_cli", "run the authoritative training server"),
    "trainee": ("cocarry.clients.trainee_cli", "run scripted VR / real-robot trainees against a server"),
    "dashboard": ("cocarry.web.dashboard_cli", "run the Viser instructor dashboard"),
    "experiment": ("cocarry.server.experiments", "reproduce the paper's experiments (figures + metrics JSON)"),
    "tune": ("cocarry.server.tune", "choose the sensor gains dt1, dt2, t3, t4 for a payload (targets + stability)"),
    "bench": ("cocarry.server.bench_cli", "benchmarks: physics, latency, replay"),
    "replay": ("cocarry.recordings.replay_cli", "re-simulate an MCAP recording and compare bit for bit"),
    "grade": ("cocarry.recordings.grade_cli", "grade a recording: metrics per trainee and team"),
    "playback": ("cocarry.recordings.playback_cli", "play a recording into the dashboard (1× or faster, pause, seek)"),
    "router": ("cocarry.server.router_cli", "run a Zenoh router for multi-server deployments"),
    "security": ("cocarry.server.security_cli", "write Zenoh credentials, access control and TLS certificates for a site"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cocarry",
        description="cocarry: networked cooperative-carrying training server (Lin et al., Machines 2023).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.print_help(sys.stderr)
            print(f"\ncocarry: unknown command {argv[0]!r}; choose one of: {', '.join(COMMANDS)}", file=sys.stderr)
            return 2
        parser.print_help()
        return 0
    name = argv[0]
    module_name, help_text = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        print(f"cocarry {name}: not available in this build ({exc})", file=sys.stderr)
        return 2
    sub_parser = argparse.ArgumentParser(prog=f"cocarry {name}", description=help_text)
    module.configure_parser(sub_parser)
    args = sub_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
