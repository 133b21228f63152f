"""``cocarry replay FILE``: re-simulate a recording and compare bit for bit.

Exit status 0 when every recorded output was reproduced exactly, 1 on the
first divergence (named by tick, topic and field) or when exact replay is
impossible (dropped inputs, a damaged file: DAMAGED names the corrupt chunk), 2
when the file cannot be replayed at all (NOT A RECORDING, missing). A file the
server did not close (killed) replays what it holds and says so, with the
``mcap recover`` command that indexes it again.

``--set key=value`` (repeatable; any config key, e.g. ``sensor.dt1=0.01``,
``trainees.1.force_limit=300``, ``runtime.max_jump_m=0.3``) runs a
counterfactual instead: the same inputs on the changed config, written to a new
recording in ``--out`` with a comparison JSON and PNG.

Recordings carry checkpoints of the server's session state (one a second), and
replay reproduces each exactly. ``--jobs N`` cuts the replay at checkpoints into
N segments replayed side by side, each ending on the checkpoint the next starts
from; a recording started mid-session replays from its first checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from tqdm import tqdm


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="recording (.mcap, or the base name of a rotated one)")
    parser.add_argument(
        "--set", dest="overrides", action="append", metavar="KEY=VALUE", default=[],
        help="counterfactual: change a config key (repeatable)",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, help="output directory for --set (default: next to FILE)")
    parser.add_argument(
        "--jobs", type=int, default=0, metavar="N",
        help="replay in N processes, cut at checkpoints (default: one per CPU; 1 = one straight pass)",
    )  # fmt: skip
    parser.add_argument("--keep-going", action="store_true", help="count all mismatches instead of stopping at the first")
    parser.add_argument("--no-plot", action="store_true", help="with --set: skip the PNG")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _progress_bar(enabled: bool, desc: str) -> tuple[tqdm | None, object]:
    if not enabled:
        return None, None
    bar = tqdm(desc=desc, unit="tick", unit_scale=True, file=sys.stderr, leave=False)

    def update(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def _override_error(key: str, raw: str, exc: Exception) -> str:
    """A --set value the config refuses, said in the user's terms: the key, what it takes."""
    text = str(exc)
    if "could not convert" in text or "invalid literal" in text:
        return f"--set {raw}: config key {key!r} takes a number, got {raw.partition('=')[2].strip()!r}: give a number"
    if key not in text:
        text = f"config key {key!r}: {text}"
    return f"--set {raw}: {text}"


def _check_overrides(path: Path, overrides: dict, raw: list[str]) -> int | str:
    """Each --set tried on the recording's config: an exit status (2) after saying what is wrong,
    "no change" when the values are the recording's own, else "ok"."""
    from ..recordings.reader import Recording, condition
    from ..recordings.replay import make_core

    try:
        recording = Recording(path)
        config_toml, session = recording.config_toml, recording.session
    except FileNotFoundError as exc:
        print(f"cocarry replay: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        cond = condition(recording)
        print(f"cocarry replay: NOT A RECORDING: {path} " + ("is not an MCAP file" if cond["not_mcap"] else f"({exc})"),
              file=sys.stderr)  # fmt: skip
        return 2
    by_key = {item.partition("=")[0].strip(): item for item in raw}
    for key, value in overrides.items():
        try:
            make_core(config_toml, session, {key: value})
        except (ValueError, TypeError) as exc:
            print(f"cocarry replay: {_override_error(key, by_key.get(key, key), exc)}", file=sys.stderr)
            return 2
    if make_core(config_toml, session, overrides).config_toml() == make_core(config_toml, session).config_toml():
        return "no change"
    return "ok"


def run(args: argparse.Namespace) -> int:
    from ..recordings.replay import counterfactual, parse_overrides, replay

    try:
        overrides = parse_overrides(args.overrides)
    except ValueError as exc:
        print(f"cocarry replay: {exc}", file=sys.stderr)
        return 2
    if overrides:
        checked = _check_overrides(args.file, overrides, args.overrides)
        if isinstance(checked, int):
            return checked
        if checked == "no change":
            report = {"counterfactual": "no change", "file": str(args.file), "overrides": overrides,
                      "note": "every --set value equals the recording's own: the counterfactual is the recording itself"}  # fmt: skip
            if args.json:
                print(json.dumps(report, sort_keys=True, default=str))
            else:
                keys = ", ".join(f"{k} = {v!r}" for k, v in overrides.items())
                print(f"counterfactual {overrides}: no change ({keys} already in the recording); nothing to compare, "
                      "so nothing was written: give a different value")  # fmt: skip
            return 0
    bar, update = _progress_bar(sys.stderr.isatty(), "replay")
    try:
        if overrides:
            out_dir = args.out if args.out is not None else Path(args.file).parent
            report = counterfactual(args.file, overrides, out_dir, plot=not args.no_plot, progress=update)
            if args.json:
                print(json.dumps(report, sort_keys=True, default=str))
            else:
                print(f"counterfactual {overrides}: {report['counterfactual']}")
                print(f"  payload position: max difference {report['payload_position_max_difference_m']!r} m, "
                      f"final {report['payload_position_final_difference_m']!r} m")  # fmt: skip
                for name, v in report["peak_force_n"].items():
                    print(f"  {name}: peak |force| {v['original']!r} N -> {v['counterfactual']!r} N")
                print(f"  report {report['json']}" + (f", plot {report['plot']}" if "plot" in report else ""))
            return 0
        jobs = args.jobs if args.jobs > 0 else (os.cpu_count() or 1)
        result = replay(args.file, keep_going=args.keep_going, progress=update, jobs=jobs)
    except FileNotFoundError as exc:
        print(f"cocarry replay: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # bad override key/value, unreadable config
        print(f"cocarry replay: {exc}", file=sys.stderr)
        return 2
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps(result.to_dict(), sort_keys=True))
    out = sys.stderr if args.json else sys.stdout
    verdict = result.verdict
    if verdict == "NOT A RECORDING":
        print(f"NOT A RECORDING: {'; '.join(result.notes)}; give the .mcap file that `cocarry serve --record` "
              "or `cocarry demo` wrote", file=out)  # fmt: skip
        return 2
    after_setup = result.wall_seconds - result.setup_seconds
    print(
        f"{verdict}: {result.outputs_compared} outputs compared over {result.ticks} ticks "
        f"({result.sim_seconds:.3f} s simulated in {result.wall_seconds:.3f} s, {result.speed_x_real_time:.1f}x real time; "
        f"{result.setup_seconds:.3f} s of it set-up"
        + (f", {result.sim_seconds / after_setup:.0f}x after it" if after_setup > 0 and result.sim_seconds > 0 else "") + ")",
        file=out,
    )
    if result.checkpoints_verified or len(result.segments) > 1:
        print(f"{result.checkpoints_verified} recorded checkpoints reproduced exactly; {len(result.segments)} segment(s) "
              f"from tick {result.first_tick}", file=out)  # fmt: skip
    if result.first_mismatch is not None:
        after = " (after inputs that could not be read, so expected)" if result.inputs_lost_to_damage else ""
        print(f"first divergence{after}: {result.first_mismatch}", file=out)
        if result.mismatches > 1:
            print(f"{result.mismatches} mismatching outputs in all", file=out)
    if result.outputs_lost_to_damage:
        print(f"{result.outputs_lost_to_damage} outputs were in the damaged part of the file (not compared)", file=out)
    if result.outputs_skipped_dropped:
        print(f"{result.outputs_skipped_dropped} outputs were dropped by the recorder (skipped)", file=out)
    for note in result.notes:
        print(f"note: {note}", file=out)
    for issue in result.issues:
        print(f"issue: {issue}", file=out)
    return 0 if result.ok else 1
