"""Checkpoints in recordings: replay reproduces every one exactly, can start from one (a recording
that began mid-session), and can cut a recording at them into segments replayed in parallel."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.commands.bench_replay import synthesize_recording
from cocarry.recordings.reader import Recording, RecordedMessage
from cocarry.recordings.recorder import CHECKPOINT_TOPIC, SessionRecorder
from cocarry.recordings.replay import checkpoints, replay
from core_messages import advance
from test_replay import edit_output, rewrite

SECONDS = 3.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("checkpoints") / "session.mcap"
    stats = synthesize_recording(path, seconds=SECONDS, n_trainees=2, seed=5, checkpoint_interval_s=0.5)
    assert stats["error"] is None
    return path


def test_every_checkpoint_is_reproduced_and_parallel_agrees(recording: Path) -> None:
    infos = checkpoints(Recording(recording))
    assert [c.tick for c in infos] == [0, 500, 1000, 1500, 2000, 2500, 3000]
    assert infos[0].inputs_before == infos[0].outputs_before == 0
    one = replay(recording)
    assert one.ok, one.to_dict()
    assert one.checkpoints_verified == len(infos)
    two = replay(recording, jobs=2)
    assert two.ok, two.to_dict()
    assert [(s["first_tick"], s["last_tick"]) for s in two.segments] == [(0, 1500), (1500, 3000)]
    assert (two.inputs, two.outputs_compared, two.checkpoints_verified, two.sim_seconds) == (
        one.inputs, one.outputs_compared, one.checkpoints_verified, one.sim_seconds)  # fmt: skip
    three = replay(recording, jobs=3)
    assert three.ok and len(three.segments) == 3 and three.outputs_compared == one.outputs_compared


def test_a_changed_checkpoint_is_named_by_its_field(recording: Path, tmp_path: Path) -> None:
    def nudge(m: RecordedMessage) -> bytes:
        if m.topic == CHECKPOINT_TOPIC and m.sequence == 3:  # checkpoint #2, tick 1000
            cp = pb.Checkpoint.FromString(m.data)
            state = json.loads(cp.core_json)
            state["slots"][1]["tokens"] += 1e-9
            cp.core_json = json.dumps(state, separators=(",", ":"))
            return cp.SerializeToString()
        return m.data

    bad = tmp_path / "bad-checkpoint.mcap"
    rewrite(recording, bad, nudge)
    for jobs in (1, 2):
        result = replay(bad, jobs=jobs)
        assert not result.ok
        mm = result.first_mismatch
        assert (mm.topic, mm.tick, mm.field) == (CHECKPOINT_TOPIC, 1000, "slots[1].tokens"), mm
        assert "checkpoint #2" in mm.reason


def test_a_divergence_in_the_second_half_is_found_in_parallel(recording: Path, tmp_path: Path) -> None:
    def nudge(w: pb.WrenchOut) -> None:
        w.wrench.torque.z += 1e-12

    bad = tmp_path / "late-divergence.mcap"
    rewrite(recording, bad, edit_output("/out/bench/trainee2/wrench", 700, nudge))  # ~tick 2600
    one, two = replay(bad), replay(bad, jobs=2)
    for result in (one, two):
        assert not result.ok
        assert (result.first_mismatch.topic, result.first_mismatch.sequence) == ("/out/bench/trainee2/wrench", 700)
        assert result.first_mismatch.field == "wrench.torque.z"
    assert [s["ok"] for s in two.segments] == [True, False]


def test_the_tail_of_a_recording_replays_alone_from_its_first_checkpoint(recording: Path, tmp_path: Path) -> None:
    """A file that starts at a checkpoint (a recording started mid-session, a later part) is exact from it."""
    src = Recording(recording)
    tail = tmp_path / "tail.mcap"
    seen = 0
    with SessionRecorder(tail, src.session, src.config_toml, metadata={**src.user_metadata, "start_tick": "1000"},
                         foxglove=False) as out:  # fmt: skip
        for m in src.messages():
            seen += m.topic == CHECKPOINT_TOPIC
            if seen >= 3:  # from checkpoint #2 (tick 1000) on, sequences as recorded
                out.write_serialized(m.topic, type(m.decode()), m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
    result = replay(tail)
    assert result.ok, result.to_dict()
    assert result.first_tick == 1000 and result.sim_seconds == pytest.approx(2.0)
    assert result.checkpoints_verified == 4  # 1500 .. 3000
    whole = replay(recording)
    assert 0 < result.outputs_compared < whole.outputs_compared


def test_without_checkpoints_a_late_start_is_not_called_exact(recording: Path, tmp_path: Path) -> None:
    src = Recording(recording)
    tail = tmp_path / "tail-no-checkpoints.mcap"
    with SessionRecorder(tail, src.session, src.config_toml, metadata={**src.user_metadata, "start_tick": "1000"},
                         foxglove=False) as out:  # fmt: skip
        cut_ns = next(c.log_time_ns for c in src.messages(topics=[CHECKPOINT_TOPIC]) if c.sequence == 3)
        for m in src.messages():
            if m.topic != CHECKPOINT_TOPIC and m.log_time_ns >= cut_ns:
                out.write_serialized(m.topic, type(m.decode()), m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
    result = replay(tail)
    assert not result.ok
    assert any("no checkpoint" in note for note in result.notes)


def test_reading_from_a_checkpoint_passes_over_what_comes_before(recording: Path) -> None:
    """Recording.messages(start_at=(topic, n)) is the full read from the n-th message on that topic,
    across chunk boundaries; past the last one it is empty."""
    everything = list(Recording(recording).messages())
    marks = [i for i, m in enumerate(everything) if m.topic == CHECKPOINT_TOPIC]
    assert len(marks) == 7
    for n in (0, 3, 6):
        tail = list(Recording(recording).messages(start_at=(CHECKPOINT_TOPIC, n)))
        assert tail == everything[marks[n]:]
    filtered = list(Recording(recording).messages(prefixes=["/out/", CHECKPOINT_TOPIC], start_at=(CHECKPOINT_TOPIC, 2)))
    assert filtered == [m for m in everything[marks[2]:] if m.topic.startswith("/out/") or m.topic == CHECKPOINT_TOPIC]
    assert list(Recording(recording).messages(start_at=(CHECKPOINT_TOPIC, 7))) == []


def test_bench_replay_prints_the_parallel_figure(capsys: pytest.CaptureFixture[str]) -> None:
    from cocarry.commands.cli import main as cocarry_main

    assert cocarry_main(["bench", "replay", "--seconds", "2.5", "--jobs", "2", "--repeats", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)  # one JSON object on stdout
    one, two = doc["replay"], doc["replay_parallel"]
    assert one["ok"] and one["checkpoints_verified"] == 3  # ticks 0, 1000, 2000
    assert two["ok"] and two["jobs"] == 2 and two["segments"] == 2
    assert two["speed_x_real_time"] > 0 and two["speedup_over_one_process"] > 0
    assert two["goal_x_real_time"] == one["goal_x_real_time"] == 100.0


# ---- bad checkpoints, dropped messages at a cut, dead workers, rotated parts (from a review) ----
CUT = 3
"""The checkpoint (of 7, every 500 ticks) where a replay with jobs=2 cuts (test_plans_cut_evenly)."""


def _edit_checkpoint(index: int, change):  # noqa: ANN001, ANN202
    def edit(m: RecordedMessage) -> bytes:
        return change(m.data) if m.topic == CHECKPOINT_TOPIC and m.sequence == index + 1 else m.data

    return edit


def _garble(_data: bytes) -> bytes:
    return b"\xff\xff\xff\xff garbage"


def test_an_unparsable_checkpoint_is_noted_and_a_cut_there_falls_back_to_one_pass(recording: Path, tmp_path: Path) -> None:
    bad = tmp_path / "garbled.mcap"
    rewrite(recording, bad, _edit_checkpoint(CUT, _garble))  # where jobs=2 cuts
    one, two = replay(bad), replay(bad, jobs=2)
    assert one.ok and any("does not parse" in n for n in one.notes), one.notes
    assert two.ok and any("replayed again in one pass" in n for n in two.notes), two.notes
    assert (two.inputs, two.outputs_compared, two.checkpoints_verified) == (one.inputs, one.outputs_compared, 6)
    from cocarry.recordings.replay import _replay_segment, _Segment

    first = _replay_segment(bad, _Segment(None, CUT), False, None, 2000)
    assert first.ticks <= 500 * CUT  # stopped at the cut, unreadable or not: not run on to the end


def test_a_checkpoint_that_does_not_restore_is_a_divergence_not_a_crash(recording: Path, tmp_path: Path) -> None:
    def truncate_json(data: bytes) -> bytes:
        cp = pb.Checkpoint.FromString(data)
        cp.core_json = cp.core_json[:-5]
        return cp.SerializeToString()

    bad = tmp_path / "bad-json.mcap"
    rewrite(recording, bad, _edit_checkpoint(CUT, truncate_json))
    for jobs in (1, 2):
        result = replay(bad, jobs=jobs)
        assert not result.ok and result.first_mismatch.topic == CHECKPOINT_TOPIC, result.to_dict()


def test_a_checkpoint_with_a_wrong_tick_is_found_out_not_run_to(recording: Path, tmp_path: Path) -> None:
    def far(data: bytes) -> bytes:
        cp = pb.Checkpoint.FromString(data)
        cp.tick = 10**12
        return cp.SerializeToString()

    bad = tmp_path / "far-tick.mcap"
    rewrite(recording, bad, _edit_checkpoint(6, far))  # the last one
    result = replay(bad)
    assert not result.ok and result.first_mismatch.topic == CHECKPOINT_TOPIC and result.ticks < 4000
    assert "more outputs than were published" in result.first_mismatch.reason


def test_a_differing_checkpoint_is_not_counted_as_reproduced(recording: Path, tmp_path: Path) -> None:
    def nudge(data: bytes) -> bytes:
        cp = pb.Checkpoint.FromString(data)
        state = json.loads(cp.core_json)
        state["slots"][1]["tokens"] += 1e-9
        cp.core_json = json.dumps(state, separators=(",", ":"))
        return cp.SerializeToString()

    bad = tmp_path / "nudged.mcap"
    rewrite(recording, bad, _edit_checkpoint(2, nudge))
    assert replay(bad).checkpoints_verified == 2  # #0 and #1
    assert replay(bad, keep_going=True).checkpoints_verified == 6  # all but #2


def _last_before_checkpoint(recording: Path, prefix: str, index: int) -> tuple[str, int]:
    last, seen = None, -1
    for m in Recording(recording).messages():
        if m.topic == CHECKPOINT_TOPIC:
            seen += 1
            if seen == index:
                return last
        elif m.topic.startswith(prefix):
            last = (m.topic, m.sequence)
    raise AssertionError("no such checkpoint")


@pytest.mark.parametrize("prefix", ["/out/", "/in/"])
def test_a_message_dropped_right_before_the_cut_counts_the_same_in_parallel(recording: Path, tmp_path: Path, prefix: str) -> None:
    gone = _last_before_checkpoint(recording, prefix, 3)
    bad = tmp_path / "dropped.mcap"
    rewrite(recording, bad, lambda m: None if (m.topic, m.sequence) == gone else m.data)
    one, two = replay(bad), replay(bad, jobs=2)
    fields = ("ok", "inputs", "inputs_missing", "outputs_recorded", "outputs_compared", "outputs_skipped_dropped",
              "checkpoints_verified", "mismatches")  # fmt: skip
    assert {f: getattr(one, f) for f in fields} == {f: getattr(two, f) for f in fields}
    if prefix == "/in/":  # a dropped input makes exact replay impossible, and says which
        assert one.inputs_missing == 1 and not one.ok


def test_a_dead_worker_is_reported_not_raised(recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    import cocarry.recordings.replay as rp

    real = rp._replay_segment

    def dying(path, segment, *args, **kwargs):  # noqa: ANN001, ANN202
        if segment.start is not None:  # in the forked child: as if the OOM killer took it
            os._exit(9)
        return real(path, segment, *args, **kwargs)

    monkeypatch.setattr(rp, "_replay_segment", dying)
    result = rp.replay(recording, jobs=2)
    assert not result.ok and any("died" in n for n in result.notes)


def _rotated(recording: Path, tmp_path: Path) -> list[Path]:
    src = Recording(recording)
    with SessionRecorder(tmp_path / "rot.mcap", src.session, src.config_toml, metadata=src.user_metadata, foxglove=False,
                         rotate_bytes=150_000) as out:  # fmt: skip
        for m in src.messages():
            out.write_serialized(m.topic, type(m.decode()), m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
    assert len(out.paths) >= 3
    return out.paths


def test_a_rotated_recording_replays_whole_and_a_later_part_alone(recording: Path, tmp_path: Path) -> None:
    parts = _rotated(recording, tmp_path)
    one = replay(parts[0])
    assert one.ok, one.to_dict()
    for jobs in (2, 3):
        many = replay(parts[0], jobs=jobs)
        assert many.ok and (many.inputs, many.outputs_compared, many.checkpoints_verified) == (
            one.inputs, one.outputs_compared, one.checkpoints_verified)  # fmt: skip
    parts[0].unlink()  # only the later parts kept
    alone = replay(parts[1])
    assert alone.ok and alone.first_tick > 0, alone.to_dict()
    assert any("earlier parts missing" in n for n in alone.notes)


def test_inputs_the_stats_count_but_the_file_lacks_make_replay_not_exact(recording: Path, tmp_path: Path) -> None:
    """The last input removed, and the checkpoints after it (nothing later shows the gap): the
    recorder's final stats still count it."""
    src = Recording(recording)
    last = max((m.sequence for m in src.messages(topics=["/in/handle"])))
    stats = dict(src.last_stats["topics"]["/in/handle"])
    bad = tmp_path / "last-input-gone.mcap"
    with SessionRecorder(bad, src.session, src.config_toml, metadata=src.user_metadata, foxglove=False) as out:
        out.set_source_counts(lambda: ({"/in/handle": stats["published"]}, {}))  # the producer's count
        gone = False
        for m in src.messages():
            gone = gone or (m.topic == "/in/handle" and m.sequence == last)
            if not (gone and (m.topic == CHECKPOINT_TOPIC or m.topic == "/in/handle")):
                out.write_serialized(m.topic, type(m.decode()), m.data, m.log_time_ns, m.publish_time_ns, m.sequence)
    result = replay(bad)
    assert not result.ok and result.inputs_missing == 1
    assert any("not in the file" in n for n in result.notes)


def test_checkpoints_are_made_on_the_recorder_thread_and_one_that_fails_is_counted(tmp_path: Path) -> None:
    """The physics thread only captures the state; the recorder thread writes the JSON. A checkpoint that
    cannot be made is dropped and counted, and the recording goes on."""
    import threading

    from cocarry.recordings.recorder import RecorderThread
    from cocarry.server.session import SessionCore
    from cocarry.server.config import default_session_toml

    core = SessionCore.from_toml(default_session_toml(2), "lazy")
    made_on: list[str] = []
    later = core.checkpoint_later()
    expected = later().core_json

    def make() -> pb.Checkpoint:
        made_on.append(threading.current_thread().name)
        return later()

    def broken() -> pb.Checkpoint:
        raise RuntimeError("a bug")

    advance(core, 50)  # the capture is of the state when it was taken, not when it is made
    rec = SessionRecorder(tmp_path / "lazy.mcap", "lazy", core.config_toml())
    rt = RecorderThread(rec, name="rec-thread").start()
    assert rt.put_checkpoint(make, 1) and rt.put_checkpoint(broken, 2) and rt.put_checkpoint(core.checkpoint_later(), 3)
    stats = rt.stop()
    assert made_on == ["rec-thread"]
    written = [pb.Checkpoint.FromString(m.data) for m in Recording(tmp_path / "lazy.mcap").messages(topics=[CHECKPOINT_TOPIC])]
    assert [c.tick for c in written] == [0, 50] and written[0].core_json == expected
    assert stats["topics"][CHECKPOINT_TOPIC]["dropped"] == 1 and stats["error"] is None


def test_plans_cut_evenly() -> None:
    from cocarry.recordings.replay import _plan_segments, _Segment

    assert _plan_segments(31, None, 1) == [_Segment(None, None)]
    assert _plan_segments(31, None, 2) == [_Segment(None, 15), _Segment(15, None)]
    assert _plan_segments(31, None, 3) == [_Segment(None, 10), _Segment(10, 20), _Segment(20, None)]
    assert _plan_segments(31, 4, 2) == [_Segment(4, 17), _Segment(17, None)]  # a late start: from checkpoint #4
    assert _plan_segments(1, None, 4) == [_Segment(None, None)]  # nothing to cut at
    assert _plan_segments(7, None, 2)[1].start == CUT
    assert [seg.start for seg in _plan_segments(3601, None, 8)[1:]] == [450, 900, 1350, 1800, 2250, 2700, 3150]


def test_the_compiled_skip_counts_messages_on_the_topics_channels_and_stops_at_channels() -> None:
    import struct

    import numpy as np

    from cocarry.recordings import reader as R

    def record(op: int, body: bytes) -> bytes:
        return struct.pack("<BQ", op, len(body)) + body

    def message(cid: int, seq: int) -> bytes:
        return record(R.OP_MESSAGE, struct.pack("<HIQQ", cid, seq, 0, 0) + b"data")

    records = b"".join([message(1, 1), message(2, 1), message(1, 2), record(R.OP_CHANNEL, b"\x03\x00..."), message(1, 3), message(3, 1)])
    buf = np.frombuffer(records, dtype=np.uint8)
    at = [0]
    for part in (message(1, 1), message(2, 1), message(1, 2), record(R.OP_CHANNEL, b"\x03\x00..."), message(1, 3)):
        at.append(at[-1] + len(part))
    ones = np.array([1])
    assert R._count_messages(buf, 0, ones, 0) == (at[0], 0, R._FOUND)
    assert R._count_messages(buf, 0, ones, 1) == (at[2], 0, R._FOUND)  # channel 2's message passed over
    assert R._count_messages(buf, 0, ones, 2) == (at[3], 0, R._CHANNEL_OR_SCHEMA)  # stops to let the channel be learnt
    assert R._count_messages(buf, at[4], np.array([1, 3]), 1) == (at[5], 0, R._FOUND)
    assert R._count_messages(buf, at[4], ones, 5) == (len(records), 4, R._END)
    assert R._count_messages(buf[:-3], at[5], ones, 0)[2] == R._BAD_RECORD
    assert R._count_messages(buf[: at[5] + 4], at[5], ones, 0)[2] == R._BAD_HEADER


def test_a_corrupt_record_length_near_two_to_the_64_is_out_of_bounds_not_a_wrap() -> None:
    import struct

    import numpy as np

    from cocarry.recordings import reader as R

    records = struct.pack("<BQ", R.OP_MESSAGE, 2**63 + 5) + b"\x01\x00" + b"x" * 40
    assert R._count_messages(np.frombuffer(records, dtype=np.uint8), 0, np.array([1]), 3)[2] == R._BAD_RECORD
    records = struct.pack("<BQ", R.OP_MESSAGE, 2**64 - 3) + b"\x01\x00" + b"x" * 40
    assert R._count_messages(np.frombuffer(records, dtype=np.uint8), 0, np.array([1]), 3)[2] == R._BAD_RECORD


def test_a_build_difference_is_noted_in_one_process_and_in_parallel(recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cocarry.recordings import recorder

    real = recorder.build_fingerprint()
    monkeypatch.setattr(recorder, "build_fingerprint", lambda: {**real, "numpy": "0.0-other"})
    for jobs in (1, 2):
        result = replay(recording, jobs=jobs)
        assert result.ok and any(n.startswith("build differs from the recording's: numpy") for n in result.notes), (jobs, result.notes)
