"""``cocarry bench physics|latency|replay|dashboard|attack|capacity``: benchmarks that print figures (``--json``: one JSON object)."""

from __future__ import annotations

import argparse
import json


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    sub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    from .bench_physics import configure_physics_parser

    p = sub.add_parser("physics", help="solution time per simulated second (paper: 0.1852 s)")
    configure_physics_parser(p)
    p = sub.add_parser("latency", help="pose→wrench latency over Zenoh loopback for 2, 8, 32 trainees")
    try:
        from .bench_latency import configure_latency_parser

        configure_latency_parser(p)
    except ImportError:
        pass
    p = sub.add_parser("replay", help="replay and grading speed (× real time) of a two-trainee recording")
    try:
        from .bench_replay import configure_replay_parser

        configure_replay_parser(p)
    except ImportError:
        pass
    p = sub.add_parser("attack", help="an honest trainee's latency with and without a fuzz + flood attack (issue 15)")
    from .bench_attack import configure_attack_parser

    configure_attack_parser(p)
    p = sub.add_parser("dashboard", help="server tick figures with 0 and with N browsers on the dashboard")
    from .bench_dashboard import configure_dashboard_parser

    configure_dashboard_parser(p)
    from .bench_capacity import configure_capacity_parser

    configure_capacity_parser(sub.add_parser("capacity", help="the capacity plan (docs/capacity.md) on loopback: predicted beside measured"))
    for p in sub.choices.values():
        if not any(a.dest == "json" for a in p._actions):
            p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    if args.bench == "capacity":
        from .bench_capacity import main_capacity

        return main_capacity(args)
    if args.bench == "physics":
        from .bench_physics import format_physics, run_physics_bench

        result = run_physics_bench(args)
        print(json.dumps(result) if args.json else format_physics(result))
        return 0
    if args.bench == "attack":
        from .bench_attack import format_attack, run_attack_bench

        result = run_attack_bench(args)
        print(json.dumps(result) if args.json else format_attack(result))
        return 0
    if args.bench == "latency":
        from .bench_latency import run_latency_bench

        result = run_latency_bench(args)
    elif args.bench == "dashboard":
        from .bench_dashboard import run_dashboard_bench

        result = run_dashboard_bench(args)
    else:
        from .bench_replay import run_replay_bench

        result = run_replay_bench(args)
    if args.json:
        print(json.dumps(result))
    else:
        formatter = result.pop("_text", None) if isinstance(result, dict) else None
        print(formatter or json.dumps(result, indent=2))
    return 0
