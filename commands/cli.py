"""The `cocarry` command: one entry point, one subcommand per job.

Each subcommand lives in its own module, imported only when it runs (so
`cocarry --help` is instant and a broken optional part cannot break the rest).
A subcommand module defines:

    def configure_parser(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

Commands that print figures accept ``--json`` and then print exactly one JSON
object on stdout.

Every subcommand's help is made plain here (:func:`plain_help`): docstring
markup (double backquotes, ``:mod:`` roles) taken out, the metavars of times
and rates the same everywhere (S, MS, HZ), and each option's default stated.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys


# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("cocarry.commands.demo", "run server, two scripted trainees and the dashboard on the embedded Zenoh default"),
    "serve": ("cocarry.commands.serve_cli", "run the authoritative training server"),
    "trainee": ("cocarry.commands.trainee_cli", "run scripted VR / real-robot trainees against a server"),
    "dashboard": ("cocarry.commands.dashboard_cli", "run the Viser instructor dashboard"),
    "experiment": ("cocarry.commands.experiments", "reproduce the paper's experiments (figures + metrics JSON)"),
    "tune": ("cocarry.commands.tune", "choose the sensor gains dt1, dt2, t3, t4 for a payload (targets + stability)"),
    "status": ("cocarry.commands.status_cli", "ask running servers how their sessions and trainees are doing"),
    "bench": ("cocarry.commands.bench_cli", "benchmarks: physics, latency, replay, attack, dashboard, capacity"),
    "replay": ("cocarry.commands.replay_cli", "re-simulate an MCAP recording and compare bit for bit"),
    "grade": ("cocarry.commands.grade_cli", "grade a recording: metrics per trainee and team"),
    "playback": ("cocarry.commands.playback_cli", "play a recording into the dashboard (1× or faster, pause, seek)"),
    "router": ("cocarry.commands.router_cli", "run a Zenoh router for multi-server deployments"),
    "security": ("cocarry.commands.security_cli", "write Zenoh credentials, access control and TLS certificates for a site"),
}


def version() -> str:
    """``cocarry --version``: the package, the wire schema and the physics it runs."""
    from importlib import metadata

    try:
        package = metadata.version("cocarry")
    except metadata.PackageNotFoundError:
        package = "unknown (not installed)"
    try:
        from ..protocol.keys import SCHEMA_VERSION
        from ..server.physics import PHYSICS_VERSION

        return f"cocarry {package} (wire schema v{SCHEMA_VERSION}, physics version {PHYSICS_VERSION})"
    except ImportError:
        return f"cocarry {package}"


_ROLE = re.compile(r":(?:mod|func|class|meth|attr|data|obj|exc|ref|doc):`~?([^`]+)`")
_LINK = re.compile(r"`([^`<]+?)(?:\s*<[^>]+>)?`_")


def plain(text: str | None) -> str | None:
    """Docstring markup out of help text: ``x`` -> x, :mod:`a.b` -> a.b, `name <url>`_ -> name.

    >>> plain("``cocarry bench physics|latency``: see :mod:`cocarry.server.physics`")
    'cocarry bench physics|latency: see cocarry.server.physics'
    """
    if not text:
        return text
    return _LINK.sub(r"\1", _ROLE.sub(r"\1", text)).replace("``", "")


_UNIT_METAVARS = (("-ms", "MS"), ("-hz", "HZ"), ("-s", "S"))


def plain_help(parser: argparse.ArgumentParser) -> None:
    """Make a subcommand's help plain (module docstring): markup out, unit metavars alike, defaults stated.
    Applied to its subcommands' parsers too."""
    parser.description = plain(parser.description)
    parser.epilog = plain(parser.epilog)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                choice.help = plain(choice.help)
            for sub in action.choices.values():
                plain_help(sub)
            continue
        if action.help in (None, argparse.SUPPRESS):
            continue
        action.help = plain(action.help)
        longs = [o for o in action.option_strings if o.startswith("--")]
        if longs and longs[0] in ("--connect", "--listen") and action.metavar in (None, "ENDPOINT"):
            action.metavar = "EP"  # a Zenoh endpoint, as every command names it
        elif longs and action.nargs != 0 and action.metavar is None:  # argparse would show DEST
            name = longs[0]
            if name in ("--duration", "--seconds", "--warmup"):
                action.metavar = "S"
            else:
                action.metavar = next((m for suffix, m in _UNIT_METAVARS if name.endswith(suffix)), None)
        default = action.default
        if (longs and action.nargs != 0 and default not in (None, False, [], argparse.SUPPRESS)
                and "default" not in action.help and "%(default)" not in action.help):  # fmt: skip
            shown = default.name if hasattr(default, "name") and not isinstance(default, str) else default
            action.help += f" (default {str(shown).replace('%', '%%')})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cocarry",
        description="cocarry: networked cooperative-carrying training server (Lin et al., Machines 2023).",
        epilog="`cocarry COMMAND --help` tells more; bench has physics, latency, replay, attack, dashboard and capacity "
        "(`cocarry bench dashboard --help`).",
    )
    parser.add_argument("--version", action="version", version=version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] == "--version":
        print(version())
        return 0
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
    plain_help(sub_parser)
    args = sub_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
