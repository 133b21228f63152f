"""``cocarry grade FILE``: metrics per trainee and team, rubric pass/fail, plots.

Writes ``<stem>.grade.json`` and PNG plots (``<stem>.payload.png``,
``<stem>.wrench.png``, ``<stem>.energy.png``) into ``--out`` (default: ``<stem>.grade/`` next to the
recording), prints the table (to stderr with ``--json``, which prints the
report as one JSON object on stdout). Exit status: 0 graded (1 with
``--strict`` when the rubric fails), 1 when the file is damaged (a corrupt
chunk: graded on what could be read, the report names the chunk), 2 when the
file or rubric is unusable (NOT A RECORDING). A file the server did not close
(killed) is graded and flagged, with the ``mcap recover`` command that indexes
it again.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from tqdm import tqdm


def _target(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--target expects x,y,z in metres, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"--target expects three finite numbers x,y,z, got {text!r}")
    return values


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="recording (.mcap, or the base name of a rotated one)")
    parser.add_argument("--rubric", type=Path, help="rubric TOML (default: rubrics/default.toml)")
    parser.add_argument("--out", type=Path, help="output directory (default: <stem>.grade/ next to FILE)")
    parser.add_argument("--target", type=_target, help="payload target position x,y,z (m), overrides rubric/config")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--strict", action="store_true", help="exit 1 when the rubric fails")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    from ..recordings.grade import NotARecording, format_table, grade_with_series, load_rubric, plot_report
    from ..recordings.reader import find_parts

    try:
        rubric = load_rubric(args.rubric)
        parts = find_parts(args.file)
    except (OSError, ValueError) as exc:
        print(f"cocarry grade: {exc}", file=sys.stderr)
        return 2
    total = sum(p.stat().st_size for p in parts)
    # a bar only when reading takes a while (tqdm also hides itself when stderr is not a terminal)
    with tqdm(total=total, unit="B", unit_scale=True, desc="grade", file=sys.stderr, leave=False,
              disable=None if total > 4 * 1024 * 1024 else True) as bar:  # fmt: skip
        try:
            report, series = grade_with_series(args.file, rubric, args.target, progress=bar.update)
        except NotARecording as exc:
            bar.close()
            print(f"cocarry grade: NOT A RECORDING: {exc}; give the .mcap file that `cocarry serve --record` or "
                  "`cocarry demo` wrote", file=sys.stderr)  # fmt: skip
            if args.json:
                print(json.dumps({"file": str(args.file), "verdict": "NOT A RECORDING", "error": str(exc)}))
            return 2
    stem = Path(args.file).name.removesuffix(".mcap")
    out_dir = args.out if args.out is not None else Path(args.file).parent / f"{stem}.grade"
    out_dir.mkdir(parents=True, exist_ok=True)
    if not args.no_plots:
        report["plots"] = plot_report(series, report, out_dir, stem)
    json_path = out_dir / f"{stem}.grade.json"
    report["json"] = str(json_path)
    json_path.write_text(json.dumps(report, indent=2, sort_keys=False))
    table = format_table(report)
    if args.json:
        print(table, file=sys.stderr)
        print(json.dumps(report))
    else:
        print(table)
        print(f"report: {json_path}")
    if report["recording"]["damaged"]:
        return 1  # graded on what could be read: the figures miss what the damaged chunks held
    if args.strict and not report["rubric"]["passed"]:
        return 1
    return 0
