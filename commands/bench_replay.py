"""``cocarry bench replay``: how fast replay re-simulates, and what recording costs.

Without ``--file`` it first records a scripted session (``--seconds`` of
``--trainees`` VR trainees driving SessionCore the way the runtime does: poses
at ~90 Hz with jitter, one bad pose, one stale duplicate, one live parameter
change, outputs stamped with a server time and queued through a
RecorderThread), then replays it and prints:

* ``replay.speed_x_real_time``: simulated seconds per wall second of replay, the wall time
  including ``replay.setup_seconds`` before the first tick (config, build check, core);
* ``replay.speed_x_cpu_time``: the same per second of the replay's own CPU time (steadier than
  wall time on a shared machine, which may not run the process all the time);
* ``replay.physics_fraction``: share of the replay spent inside SessionCore
  (the rest is reading, decoding and comparing);
* ``replay.inputs_compiled_fraction``: share of the inputs the core took on its compiled path
  (``SessionCore.take_recorded``; the rest went through Python: rejections, re-anchoring, commands);
* ``replay_parallel``: the same replay cut at the recording's checkpoints into ``--jobs``
  segments (default: one per CPU) replayed side by side, with its speed-up over one process;
* ``replay_costs_us``: the non-physics work per message of the message-by-message replay (the
  one a divergence is named by; a clean recording is compared in bulk), each part timed alone
  (:func:`measure_replay_costs`);
* ``record.write_us_per_message`` / ``record.flush_ms_max``: recorder cost as
  seen from its thread (includes waiting for the GIL while physics runs);
  ``record_single_thread``: the same work alone (its real CPU cost);
* ``grade.speed_x_real_time``: grading speed.

:func:`synthesize_recording` is also what the replay tests record with.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any

import numpy as np

from ..protocol import cocarry_pb2 as pb
from ..recordings.recorder import RecorderThread, SessionRecorder

WALL_BASE_NS = 1_700_000_000_000_000_000  # a fixed "wall clock" so synthetic files are reproducible


def _handle_payload(session: str, trainee: str, seq: int, t: float, offset: float, nan: bool = False) -> bytes:
    hp = pb.HandlePose(schema_version=1, session=session, trainee=trainee, seq=seq, tracking_valid=True)
    hp.client_time_ns = int(t * 1e9) + 1
    # a reach of 0.15 m in +x (first order, tau 0.4 s) plus a small sway in y
    hp.pose.position.x = offset + 0.15 * (1.0 - math.exp(-t / 0.4))
    hp.pose.position.y = 0.02 * math.sin(2 * math.pi * 0.7 * t)
    hp.pose.position.z = float("nan") if nan else 0.0
    hp.pose.orientation.w = 1.0
    return hp.SerializeToString()


def synthesize_recording(
    path: str | Path,
    seconds: float = 2.0,
    n_trainees: int = 2,
    seed: int = 0,
    session: str = "bench",
    config_toml: str | None = None,
    events: bool = True,
    max_queue: int = 1_000_000,
    server_time_offset_ns: int = 0,
    checkpoint_interval_s: float = 1.0,
) -> dict[str, Any]:
    """Drive a SessionCore like the runtime and record it to ``path``.

    Returns the recorder stats plus ``ticks`` and ``record_wall_s`` (which
    includes the physics). ``events`` adds a NaN pose, a duplicate sequence
    and a ``set_parameter sensor.dt1`` command half-way. Outputs get
    ``server_time_ns`` = their log time + ``server_time_offset_ns`` (the
    runtime stamps both from one clock reading: offset 0).
    """
    from ..server.messages import SessionMessages
    from ..server.session import SessionCore
    from ..server.config import default_session_toml

    toml = config_toml if config_toml is not None else default_session_toml(n_trainees)
    core = SessionCore.from_toml(toml, session)
    names = core.trainee_names
    rng = np.random.default_rng(seed)
    n_ticks = int(round(seconds / core.cfg.dt))
    # (tick, order, kind, trainee index) of every input, like ~90 Hz trackers with jitter
    schedule: list[tuple[int, int, str, int]] = []
    for i in range(len(names)):
        t = float(rng.uniform(0.0, 1 / 90))
        while t < seconds:
            tick = int(math.ceil(t / core.cfg.dt))
            if tick < n_ticks:
                schedule.append((tick, len(schedule), "pose", i))
            t += 1 / 90 + float(rng.normal(0.0, 0.002))
    if events:
        schedule.append((n_ticks // 4, len(schedule), "nan", 0))
        schedule.append((n_ticks // 3, len(schedule), "dup", len(names) - 1))
        schedule.append((n_ticks // 2, len(schedule), "set_dt1", 0))
    schedule.sort()
    seq = [0] * len(names)
    rec = SessionRecorder(path, session, core.config_toml(), metadata={"start_tick": "0", "synthetic": "bench_replay"})
    rt = RecorderThread(rec, max_queue=max_queue).start()
    t0 = time.perf_counter()

    make = SessionMessages.of(core)

    def publish(outs: list) -> None:
        for key, msg in make.messages(outs):
            stamp = WALL_BASE_NS + int(core.tick * core.cfg.dt * 1e9)
            if "server_time_ns" in msg.DESCRIPTOR.fields_by_name:
                msg.server_time_ns = stamp + server_time_offset_ns  # wall time: replay must ignore it
            rt.put_output(key, msg, stamp)

    checkpoint_ticks = max(1, round(checkpoint_interval_s / core.cfg.dt))
    next_checkpoint = 0

    def checkpoint() -> None:
        nonlocal next_checkpoint
        rt.put_checkpoint(core.checkpoint_later(), WALL_BASE_NS + int(core.tick * core.cfg.dt * 1e9))
        next_checkpoint = core.tick + checkpoint_ticks

    def advance_to(tick: int) -> None:
        """Advance like the runtime: outputs published, then a checkpoint when one is due."""
        while core.tick < tick:
            publish(core.advance(min(tick, next_checkpoint) - core.tick))
            if core.tick == next_checkpoint:
                checkpoint()

    checkpoint()  # the first, before any input (as at the runtime's recording start)
    for tick, _order, kind, i in schedule:
        if tick > core.tick:
            advance_to(tick)
        receive_ns = WALL_BASE_NS + int(tick * core.cfg.dt * 1e9) + int(rng.integers(0, 900_000))
        name = names[i]
        key = f"cocarry/v1/{session}/{name}/handle"
        if kind == "set_dt1":
            cmd = pb.Command(schema_version=1, session=session)
            cmd.set_parameter.key, cmd.set_parameter.value = "sensor.dt1", 0.03
            _reply, recorded = core.command(cmd.SerializeToString(), receive_ns)
        elif kind == "dup":
            recorded = core.submit(key, _handle_payload(session, name, seq[i], tick * core.cfg.dt, 0.3 * i), receive_ns)
        else:
            seq[i] += 1
            payload = _handle_payload(session, name, seq[i], tick * core.cfg.dt, 0.3 * i, nan=(kind == "nan"))
            recorded = core.submit(key, payload, receive_ns)
        rt.put_input(recorded)
    advance_to(n_ticks)
    stats = rt.stop()
    stats["ticks"] = int(core.tick)
    stats["record_wall_s"] = time.perf_counter() - t0
    stats["inputs"] = len(schedule)
    return stats


def measure_recorder_cost(path: str | Path, out_path: str | Path) -> dict[str, Any]:
    """Recorder CPU cost without thread/GIL contention: re-record ``path``'s
    messages from one thread (Foxglove /tf and /scene regenerated from the
    states), flushing once per recorded second of log time."""
    from ..recordings.reader import Recording

    class LogClock:
        now = 0.0

        def __call__(self) -> float:
            return self.now

    src = Recording(path)
    msgs = [(m, m.decode()) for m in src.messages() if m.topic not in ("/tf", "/scene")]
    clock = LogClock()
    rec = SessionRecorder(out_path, src.session, src.config_toml, clock=clock)
    t0 = time.perf_counter()
    first = msgs[0][0].log_time_ns if msgs else 0
    for m, msg in msgs:
        clock.now = (m.log_time_ns - first) * 1e-9
        rec.write(m.topic, msg, m.log_time_ns, m.publish_time_ns, m.sequence)
    rec.close()
    wall = time.perf_counter() - t0
    st = rec.stats()
    sim = (msgs[-1][0].log_time_ns - first) * 1e-9 if msgs else 0.0
    return {
        "messages_in": len(msgs),
        "messages_written": st["messages"],
        "us_per_input_message": wall / max(1, len(msgs)) * 1e6,
        "cpu_fraction_of_real_time": wall / sim if sim > 0 else None,
        "flushes": st["flushes"],
        "flush_ms_max": st["flush_s_max"] * 1e3,
        "flush_ms_mean": st["flush_s_total"] / max(1, st["flushes"]) * 1e3,
    }


def _best_of(repeats: int, run: Callable[[], Any]) -> float:
    """Smallest wall time of ``run()`` over ``repeats`` runs (s)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t0)
    return best


def measure_replay_costs(path: str | Path, repeats: int = 3) -> dict[str, float]:
    """What the non-physics work of a replay of ``path`` costs per message (us), each part alone.

    Best of ``repeats``, so warm caches: inside a replay, where the physics runs
    in between, the same work costs more. ``read``: one pass over the recorded
    inputs and outputs; ``compare``: a recorded output checked against the same
    message as the core would produce it; ``submit``: a recorded input
    re-applied to the core (SessionCore.apply_recorded, the ticks between not
    counted); ``session_state``: building one SessionState (its team and
    internal wrench come from the physics model).
    """
    from ..recordings.reader import Recording
    from ..recordings.recorder import INPUT_PREFIX, OUTPUT_PREFIX, output_key
    from ..recordings.replay import ReplayResult, _canonical, _Comparator, make_core

    recording = Recording(path)
    messages = list(recording.messages(prefixes=[INPUT_PREFIX, OUTPUT_PREFIX]))
    outputs = [m for m in messages if m.topic.startswith(OUTPUT_PREFIX)]
    inputs = [pb.RecordedInput.FromString(m.data) for m in messages if m.topic.startswith(INPUT_PREFIX)]
    read = _best_of(repeats, lambda: sum(1 for _ in recording.messages(prefixes=[INPUT_PREFIX, OUTPUT_PREFIX])))

    compare = math.inf
    for _ in range(repeats):
        replayed = [(output_key(m.topic), _canonical(m.decode())) for m in outputs]  # as the core makes them
        recorded = iter(outputs)
        comparator = _Comparator(lambda: next(recorded, None), ReplayResult(ok=False, file=str(path)), keep_going=True)
        t0 = time.perf_counter()
        for key, msg in replayed:
            comparator.feed(key, msg, 0)
        compare = min(compare, time.perf_counter() - t0)

    submit = math.inf
    for _ in range(repeats):
        core, spent = make_core(recording.config_toml, recording.session), 0.0
        for rec in inputs:
            core.advance(rec.apply_tick - core.tick)
            t0 = time.perf_counter()
            core.apply_recorded(rec)
            spent += time.perf_counter() - t0
        submit = min(submit, spent)
    n = 200
    from ..server.messages import SessionMessages

    make = SessionMessages.of(core)
    session_state = _best_of(repeats, lambda: [make.session_state(core.state_row()) for _ in range(n)]) / n
    return {
        "read": read / max(1, len(messages)) * 1e6,
        "compare": compare / max(1, len(outputs)) * 1e6,
        "submit": submit / max(1, len(inputs)) * 1e6,
        "session_state": session_state * 1e6,
    }


def configure_replay_parser(p: argparse.ArgumentParser) -> None:
    """Arguments of ``cocarry bench replay``."""
    p.add_argument("--file", type=Path, help="replay this recording instead of synthesizing one")
    p.add_argument("--seconds", type=float, default=30.0, help="length of the synthesized session (s)")
    p.add_argument("--trainees", type=int, default=2, help="trainees in the synthesized session")
    p.add_argument("--keep", type=Path, help="keep the synthesized recording at this path")
    p.add_argument("--jobs", type=int, default=0, help="processes for the parallel replay (default: one per CPU)")
    p.add_argument("--repeats", type=int, default=3, help="replays of each kind; the fastest is reported")
    try:
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    except argparse.ArgumentError:
        pass  # the bench dispatcher already defines it


def run_replay_bench(args: argparse.Namespace) -> dict[str, Any]:
    """Record (unless ``--file``) and replay; returns the figures (see module doc)."""
    from ..recordings.replay import replay

    out: dict[str, Any] = {"benchmark": "replay"}
    with tempfile.TemporaryDirectory(prefix="cocarry-bench-replay-") as tmp:
        if args.file is not None:
            path = Path(args.file)
        else:
            path = Path(args.keep) if getattr(args, "keep", None) else Path(tmp) / "bench.mcap"
            print(f"recording {args.seconds:g} s with {args.trainees} trainees ...", file=sys.stderr)
            stats = synthesize_recording(path, seconds=args.seconds, n_trainees=args.trainees)
            n = max(1, stats["messages"])
            out["record"] = {
                "sim_seconds": stats["ticks"] * 1e-3,
                "wall_seconds_incl_physics": stats["record_wall_s"],
                "messages": stats["messages"],
                "bytes": stats["bytes"],
                "bytes_per_sim_second": stats["bytes"] / max(1e-9, stats["ticks"] * 1e-3),
                "write_us_per_message": stats["write_s_total"] / n * 1e6,
                "flushes": stats["flushes"],
                "flush_ms_max": stats["flush_s_max"] * 1e3,
                "flush_ms_mean": stats["flush_s_total"] / max(1, stats["flushes"]) * 1e3,
                "dropped": sum(t["dropped"] for t in stats["topics"].values()),
            }
            # the figures above come from a thread sharing the GIL with the physics;
            # this is the recorder's own cost
            out["record_single_thread"] = measure_recorder_cost(path, Path(tmp) / "rerecord.mcap")
        if args.file is not None:
            from ..server.physics import warm_up

            warm_up()  # compile the physics first, as set-up does (synthesizing did it above): replay is timed, not numba
        repeats = max(1, getattr(args, "repeats", 3))
        jobs = args.jobs if getattr(args, "jobs", 0) > 0 else (os.cpu_count() or 1)
        print(f"replaying {path} in one process and in {jobs}, alternately (best of {repeats} each) ...", file=sys.stderr)
        ones, parallels, cpu = [], [], math.inf
        for _ in range(repeats):  # alternately: both kinds see the same moods of a shared machine
            c0 = time.process_time()
            ones.append(replay(path, jobs=1))
            cpu = min(cpu, time.process_time() - c0)
            parallels.append(replay(path, jobs=jobs))
        result = min(ones, key=lambda r: r.wall_seconds)
        parallel = min(parallels, key=lambda r: r.wall_seconds)
        out["replay"] = {
            "file": str(path),
            "ok": result.ok,
            "ticks": result.ticks,
            "sim_seconds": result.sim_seconds,
            "wall_seconds": result.wall_seconds,
            "setup_seconds": result.setup_seconds,
            "speed_x_real_time": result.speed_x_real_time,
            "cpu_seconds": cpu,
            "speed_x_cpu_time": result.sim_seconds / cpu if cpu > 0 else None,  # what the replay itself costs
            "bulk": result.bulk,
            "inputs_compiled_fraction": result.inputs_compiled / result.inputs if result.inputs else None,
            "physics_fraction": result.physics_seconds / result.wall_seconds if result.wall_seconds else None,
            "speed_x_real_time_excluding_physics": (
                result.sim_seconds / (result.wall_seconds - result.physics_seconds)
                if result.wall_seconds > result.physics_seconds
                else None
            ),
            "outputs_compared": result.outputs_compared,
            "checkpoints_verified": result.checkpoints_verified,
            "first_mismatch": None if result.first_mismatch is None else str(result.first_mismatch),
            "goal_x_real_time": 100.0,
        }
        out["replay_parallel"] = {
            "ok": parallel.ok and parallel.outputs_compared == result.outputs_compared,
            "jobs": jobs,
            "segments": len(parallel.segments),
            "wall_seconds": parallel.wall_seconds,
            "setup_seconds": parallel.setup_seconds,
            "speed_x_real_time": parallel.speed_x_real_time,
            "speedup_over_one_process": result.wall_seconds / parallel.wall_seconds if parallel.wall_seconds else None,
            "segment_wall_seconds": [seg["wall_seconds"] for seg in parallel.segments],
            "first_mismatch": None if parallel.first_mismatch is None else str(parallel.first_mismatch),
            "goal_x_real_time": 100.0,
        }
        out["replay_costs_us"] = measure_replay_costs(path)
        from ..recordings.grade import grade

        reports: list[dict[str, Any]] = []
        wall = _best_of(repeats, lambda: reports.append(grade(path)))  # the fastest, as for the replays
        sim = float(reports[-1]["team"].get("duration_s") or result.sim_seconds)
        out["grade"] = {"wall_seconds": wall, "speed_x_real_time": sim / wall if wall > 0 else None}
    return out


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m cocarry.commands.bench_replay``)."""
    p = argparse.ArgumentParser(prog="cocarry bench replay", description=__doc__.splitlines()[0])
    configure_replay_parser(p)
    args = p.parse_args(argv)
    out = run_replay_bench(args)
    if args.json:
        print(json.dumps(out))
    else:
        for section in ("record", "record_single_thread", "replay", "replay_parallel", "replay_costs_us", "grade"):
            for k, v in out.get(section, {}).items():
                print(f"{section}.{k}: {v:.4g}" if isinstance(v, float) else f"{section}.{k}: {v}")
    return 0 if out["replay"]["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
