"""Checkpoints in recordings: replay reproduces every one exactly, can start from one (a recording
that began mid-session), and can cut a recording at them into segments replayed in parallel."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.recordings.bench_replay import synthesize_recording
from cocarry.recordings.reader import Recording, RecordedMessage
from cocarry.recordings.recorder import CHECKPOINT_TOPIC, SessionRecorder
from cocarry.recordings.replay import checkpoints, replay
from test_replay import rewrite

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
    def nudge(m: RecordedMessage) -> bytes:
        if m.topic == "/out/bench/trainee2/wrench" and m.sequence == 700:  # ~tick 2600
            w = m.decode()
            w.wrench.torque.z += 1e-12
            return w.SerializeToString()
        return m.data

    bad = tmp_path / "late-divergence.mcap"
    rewrite(recording, bad, nudge)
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
    from cocarry.server.cli import main as cocarry_main

    assert cocarry_main(["bench", "replay", "--seconds", "2.5", "--jobs", "2", "--repeats", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)  # one JSON object on stdout
    one, two = doc["replay"], doc["replay_parallel"]
    assert one["ok"] and one["checkpoints_verified"] == 3  # ticks 0, 1000, 2000
    assert two["ok"] and two["jobs"] == 2 and two["segments"] == 2
    assert two["speed_x_real_time"] > 0 and two["speedup_over_one_process"] > 0
    assert two["goal_x_real_time"] == one["goal_x_real_time"] == 100.0
