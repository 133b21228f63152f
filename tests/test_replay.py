"""Replay: a recording made through SessionCore re-simulates bit for bit; divergences are named."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.commands.bench_replay import configure_replay_parser, run_replay_bench, synthesize_recording
from cocarry.recordings.reader import Recording, RecordedMessage
from cocarry.recordings.recorder import SessionRecorder
from cocarry.recordings.replay import first_difference, iter_states, parse_overrides, replay
from cocarry.commands.cli import main as cocarry_main

SECONDS = 0.6


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "session.mcap"
    stats = synthesize_recording(path, seconds=SECONDS, n_trainees=2, seed=3)
    assert stats["error"] is None
    assert sum(t["dropped"] for t in stats["topics"].values()) == 0
    return path


def rewrite(src: Path, dst: Path, edit: Callable[[RecordedMessage], bytes | None]) -> None:
    """Copy a recording message by message (same topics, sequences, times, config);
    ``edit`` returns new bytes, or None to leave the message out."""
    r = Recording(src)
    with SessionRecorder(dst, r.session, r.config_toml, metadata=r.user_metadata, foxglove=False) as out:
        for m in r.messages():
            data = edit(m)
            if data is not None:
                cls = type(m.decode())
                out.write_serialized(m.topic, cls, data, m.log_time_ns, m.publish_time_ns, m.sequence)


def edit_output(topic: str, sequence: int, change: Callable[[Any], None]) -> Callable[[RecordedMessage], bytes]:
    """An edit for :func:`rewrite`: output #``sequence`` on ``topic`` decoded, ``change``d in place, re-encoded."""

    def edit(m: RecordedMessage) -> bytes:
        if m.topic == topic and m.sequence == sequence:
            msg = m.decode()
            change(msg)
            return msg.SerializeToString()
        return m.data

    return edit


def test_recording_through_session_core_replays_bit_for_bit(recording: Path) -> None:
    result = replay(recording)
    assert result.ok, (result.first_mismatch, result.notes)
    assert result.first_mismatch is None and result.mismatches == 0
    assert result.notes == []  # same build, nothing dropped, recorded from tick 0
    assert len(Recording(recording).build["simulation_source_sha256"]) == 64
    assert result.ticks == round(SECONDS / 1e-3)
    summary = Recording(recording).summary()
    recorded_outputs = sum(v["recorded"] for t, v in summary["topics"].items() if t.startswith("/out/"))
    assert result.outputs_compared == recorded_outputs > 200
    # the scripted session exercised rejections and a live parameter change, and they replayed too
    inputs = [m.decode() for m in Recording(recording).messages(prefixes=["/in/"])]
    assert result.inputs == len(inputs)
    assert {i.rejection for i in inputs if not i.accepted} >= {pb.ERROR_NOT_FINITE, pb.ERROR_STALE_SEQUENCE}
    assert any(i.key.endswith("/control") and i.accepted for i in inputs)
    # and the recorded outputs carry a server time, which the comparison ignored
    states = list(iter_states(recording))
    assert states and all(st.server_time_ns != 0 for _t, st in states)


def test_a_changed_field_is_named_with_tick_topic_and_field(recording: Path, tmp_path: Path) -> None:
    target = {"n": 0, "tick": None}

    def nudge(m: RecordedMessage) -> bytes:
        if m.topic == "/out/bench/state":
            target["n"] += 1
            if target["n"] == 20:
                st = m.decode()
                st.trainees[1].wrench.force.y = st.trainees[1].wrench.force.y + 1e-9
                target["tick"] = st.tick
                return st.SerializeToString()
        return m.data

    bad = tmp_path / "tampered.mcap"
    rewrite(recording, bad, nudge)
    result = replay(bad)
    assert not result.ok
    mm = result.first_mismatch
    assert mm is not None
    assert (mm.tick, mm.topic, mm.field, mm.sequence) == (target["tick"], "/out/bench/state", "trainees[1].wrench.force.y", 20)
    assert mm.reason == "value differs"


def test_cli_exit_codes_and_json(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cocarry_main(["replay", str(recording), "--json"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)  # exactly one JSON object on stdout
    assert doc["ok"] is True and doc["first_mismatch"] is None
    assert "IDENTICAL" in out.err

    def flip_status(m: RecordedMessage) -> bytes:
        if m.topic == "/out/bench/trainee1/wrench" and m.sequence == 7:
            w = m.decode()
            w.status = pb.TRAINEE_STATUS_STALE if w.status != pb.TRAINEE_STATUS_STALE else pb.TRAINEE_STATUS_ACTIVE
            return w.SerializeToString()
        return m.data

    bad = tmp_path / "bad.mcap"
    rewrite(recording, bad, flip_status)
    assert cocarry_main(["replay", str(bad)]) == 1
    text = capsys.readouterr().out
    assert "DIVERGED" in text and "/out/bench/trainee1/wrench #7" in text and "field status" in text
    assert cocarry_main(["replay", str(tmp_path / "missing.mcap")]) == 2


def test_server_times_apart_from_the_log_time_are_ignored_too(recording: Path, tmp_path: Path) -> None:
    """The runtime stamps server_time_ns with the log time (replay's cheap guess); any other value is ignored as well."""

    def shift_server_time(m: RecordedMessage) -> bytes:
        if m.topic.startswith("/out/") and m.schema != "cocarry.v1.Error":
            msg = m.decode()
            msg.server_time_ns = m.log_time_ns + 777 * m.sequence
            return msg.SerializeToString()
        return m.data

    shifted = tmp_path / "shifted.mcap"
    rewrite(recording, shifted, shift_server_time)
    result = replay(shifted)
    assert result.ok, result.first_mismatch
    assert result.outputs_compared == replay(recording).outputs_compared


def test_outputs_serialized_in_another_field_order_still_match(recording: Path, tmp_path: Path) -> None:
    """Equal messages whose recorded bytes are not this serializer's (fields out of order) are equal, not a divergence."""

    def reorder(m: RecordedMessage) -> bytes:
        if m.topic.endswith("/wrench"):
            msg = m.decode()
            wrench_only = type(msg)()
            wrench_only.wrench.CopyFrom(msg.wrench)
            msg.ClearField("wrench")
            data = wrench_only.SerializeToString() + msg.SerializeToString()  # field 10 first: parses as the same message
            assert data != m.data and type(msg).FromString(data).SerializeToString() == m.data
            return data
        return m.data

    reordered = tmp_path / "reordered.mcap"
    rewrite(recording, reordered, reorder)
    result = replay(reordered)
    assert result.ok, result.first_mismatch


def test_dropped_outputs_are_skipped_but_dropped_inputs_make_replay_inexact(recording: Path, tmp_path: Path) -> None:
    no_wrench = tmp_path / "no_wrench.mcap"
    rewrite(recording, no_wrench, lambda m: None if m.topic.endswith("/wrench") and m.sequence % 5 == 0 else m.data)
    result = replay(no_wrench)
    assert result.ok, result.first_mismatch
    assert result.outputs_skipped_dropped > 0

    def drop_one_input(m: RecordedMessage) -> bytes | None:
        if m.topic == "/in/handle" and m.sequence == 10:
            return None
        return m.data

    no_input = tmp_path / "no_input.mcap"
    rewrite(recording, no_input, drop_one_input)
    result = replay(no_input)
    assert not result.ok
    assert result.inputs_missing == 1
    assert any("/in/handle: inputs 10..10 missing" in n for n in result.notes)


def test_counterfactual_writes_a_new_recording_json_and_png(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cocarry_main(["replay", str(recording), "--set", "sensor.dt1=0.12", "--out", str(tmp_path), "--json"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    cf = Path(report["counterfactual"])
    assert cf.exists() and Path(report["json"]).exists() and Path(report["plot"]).stat().st_size > 10_000
    assert report["overrides"] == {"sensor.dt1": 0.12}
    assert report["payload_position_max_difference_m"] > 0.0  # a softer sensor moves the payload differently
    assert 'dt1 = 0.12' in Recording(cf).config_toml
    # the counterfactual is itself a faithful recording of its own config: it replays exactly
    assert replay(cf).ok


def test_bad_overrides_are_refused(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert parse_overrides(["a.b=0.5", "c=[1, 2, 3]", "d=vr"]) == {"a.b": 0.5, "c": [1, 2, 3], "d": "vr"}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["novalue"])
    assert cocarry_main(["replay", str(recording), "--set", "sensor.no_such_gain=1"]) == 2
    assert "no_such_gain" in capsys.readouterr().err


def test_first_difference_paths() -> None:
    a = pb.SessionState(tick=3)
    a.trainees.add(trainee="x").wrench.force.x = 1.0
    b = pb.SessionState()
    b.CopyFrom(a)
    assert first_difference(a, b) is None
    b.trainees[0].wrench.force.x = 1.0000000000000002  # one ulp
    assert first_difference(a, b)[0] == "trainees[0].wrench.force.x"
    b.CopyFrom(a)
    b.trainees.add(trainee="y")
    assert first_difference(a, b)[:2] == ("trainees[1]", "<missing>")
    c, d = pb.WrenchOut(), pb.WrenchOut()
    d.wrench.force.x = 0.0  # sets the submessage: presence differs
    assert first_difference(c, d)[0] == "wrench"
    e, f = pb.Vec3(x=0.0), pb.Vec3(x=-0.0)
    assert first_difference(e, f)[0] == "x"  # bitwise float comparison


def test_bench_replay_reports_figures(recording: Path) -> None:
    import argparse

    p = argparse.ArgumentParser()
    configure_replay_parser(p)
    out = run_replay_bench(p.parse_args(["--file", str(recording)]))
    assert out["replay"]["ok"] is True
    assert out["replay"]["speed_x_real_time"] > 0
    assert 0 < out["replay"]["physics_fraction"] < 1
    assert out["replay"]["bulk"] is True and out["replay"]["inputs_compiled_fraction"] > 0.5
    assert 0 < out["replay"]["setup_seconds"] < out["replay"]["wall_seconds"]
    assert set(out["replay_costs_us"]) == {"read", "compare", "submit", "session_state"}
    assert all(us > 0 for us in out["replay_costs_us"].values())
    parallel = out["replay_parallel"]  # 0.6 s holds one checkpoint (at tick 0): nothing to cut at
    assert parallel["ok"] is True and parallel["segments"] == 1 and parallel["speed_x_real_time"] > 0


def test_a_recording_of_another_physics_version_is_refused_by_name(recording: Path, tmp_path: Path, monkeypatch) -> None:
    """A file recorded before physics versions were recorded (version 1) is not replayed as if it
    were this physics: replay says which version recorded it and what to do, and exits non-zero."""
    from cocarry.recordings import recorder
    from cocarry.server.physics import PHYSICS_VERSION

    real = recorder.build_fingerprint
    monkeypatch.setattr(recorder, "build_fingerprint", lambda: {k: v for k, v in real().items() if k != "physics_version"})
    old = tmp_path / "old.mcap"
    rewrite(recording, old, lambda m: m.data)
    monkeypatch.setattr(recorder, "build_fingerprint", real)
    result = replay(old)
    assert not result.ok and result.outputs_compared == 0
    assert any(f"recorded with physics version 1; this build runs physics version {PHYSICS_VERSION}" in n for n in result.notes)
    assert replay(recording).ok  # this build's own recording replays


# ------------------------------------------------- damaged and unclosed files
def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of the top-level Chunk records of an MCAP file, walked by its framing."""
    import struct

    data = path.read_bytes()
    pos, found = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            found.append((pos, length))
        if op == 0x02:  # footer
            break
        pos += 9 + length
    return found


def flip_a_bit(src: Path, dst: Path) -> int:
    """``src`` with one bit flipped inside the compressed data of a middle chunk; returns the chunk's offset."""
    chunks = chunk_offsets(src)
    assert len(chunks) >= 3, chunks
    offset, length = chunks[len(chunks) // 2]
    data = bytearray(src.read_bytes())
    data[offset + 9 + length - 64] ^= 0x10  # well inside the chunk's records (its header is at the front)
    dst.write_bytes(bytes(data))
    return offset


def test_a_flipped_bit_is_reported_as_the_corrupt_chunk_not_as_drops(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "flipped.mcap"
    offset = flip_a_bit(recording, bad)
    for jobs in ("1", "2"):
        assert cocarry_main(["replay", str(bad), "--jobs", jobs, "--json"]) == 1
        out = capsys.readouterr()
        doc = json.loads(out.out)
        assert doc["ok"] is False and doc["verdict"] == "DAMAGED" and doc["damaged"] is True
        assert any(f"@{offset}: corrupt_chunk" in i for i in doc["issues"]), doc["issues"]
        assert doc["outputs_skipped_dropped"] == 0  # the recorder dropped nothing: its stats say so
        assert doc["outputs_lost_to_damage"] + doc["inputs_lost_to_damage"] > 0
        assert "dropped by the recorder" not in out.err
        assert "(dropped)" not in " ".join(doc["notes"])
        assert f"corrupt chunk(s), the first in flipped.mcap at byte {offset}" in out.err
        assert out.err.startswith("DAMAGED")


def test_an_unclosed_file_is_flagged_with_how_to_index_it_again(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # what a server killed with SIGKILL leaves: the chunks it flushed, no summary, no footer
    chunks = chunk_offsets(recording)
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(recording.read_bytes()[: chunks[-1][0]])
    assert cocarry_main(["replay", str(cut), "--jobs", "1", "--json"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["verdict"] == "IDENTICAL" and doc["complete"] is False and doc["damaged"] is False
    assert any("was not closed" in n and f"mcap recover {cut}" in n for n in doc["notes"]), doc["notes"]
    assert cocarry_main(["replay", str(recording), "--jobs", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["complete"] is True and not any("not closed" in n for n in doc["notes"])


def test_a_file_that_is_not_a_recording_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "notes.mcap"
    junk.write_text("shopping list\n" * 20)
    assert cocarry_main(["replay", str(junk)]) == 2
    text = capsys.readouterr().out
    assert text.startswith("NOT A RECORDING") and "not an MCAP file" in text and "0 outputs compared" not in text


# ------------------------------------------------------------ rotation (CLI)
def test_serve_rotates_and_every_part_replays_identical_on_its_own(tmp_path: Path) -> None:
    import shutil
    import signal
    import subprocess
    import sys
    import time

    from cocarry.clients.sdk import TraineeClient
    from cocarry.protocol import frames
    from tests.test_runtime import endpoint, fast_session_toml, free_port, status_of, wait_until, zenoh_client_retry

    port = free_port()
    config = tmp_path / "s.toml"
    config.write_text(fast_session_toml())
    rec_dir = tmp_path / "rec"

    def parts() -> list[Path]:
        return sorted(rec_dir.glob("rot-*-part*.mcap"))

    proc = subprocess.Popen(
        [sys.executable, "-m", "cocarry.commands.cli", "serve", "--listen", endpoint(port), "--session", f"rot={config}",
         "--record", str(rec_dir), "--rotate-s", "0.5", "--checkpoint-interval", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )  # fmt: skip
    try:
        z = zenoh_client_retry(port)
        try:
            wait_until(lambda: status_of(z, "rot"), timeout=30.0, what="the server's status")
        finally:
            z.close()
        with TraineeClient("rot", "trainee1", [endpoint(port)]) as client:
            client.join(timeout=5.0)
            T = frames.pose_to_matrix(client.my_state(client.wait_for_state(timeout=5.0)).proxy)
            k = 0
            # move until the recorder has begun a third part (0.5 s each, in wall-clock log time)
            while len(parts()) < 3 or k < 100:
                client.publish_pose(frames.position_quaternion_to_matrix(T[:3, 3] + [0, 0.0005 * (k % 200), 0], [1, 0, 0, 0]))
                time.sleep(1 / 90)
                k += 1
                assert k < 90 * 60, "no third part after a minute"
        wait_until(lambda: len(parts()) >= 3, timeout=10, what="three parts")
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    files = parts()
    assert len(files) >= 3
    for i, part in enumerate(files):
        topics = [m.topic for m in Recording(part, all_parts=False).messages()]
        assert topics[0] == "/checkpoint", (part.name, topics[0])  # each part begins with a checkpoint
        later_checkpoints = topics.count("/checkpoint") - 1  # (the last part, cut by the stop, may have none)
        alone = tmp_path / f"alone{i}"
        alone.mkdir()
        copy = Path(shutil.copy(part, alone / part.name))
        for jobs in (1, 2):  # one pass, and cut at its checkpoints (counted in this part alone)
            result = replay(copy, jobs=jobs)
            assert result.ok and result.verdict == "IDENTICAL", (part.name, jobs, result.to_dict())
            assert result.outputs_compared > 0 and result.checkpoints_verified >= later_checkpoints, (part.name, later_checkpoints)
    whole = replay(files[0], jobs=2)  # all parts, as one recording
    assert whole.ok and whole.verdict == "IDENTICAL", whole.to_dict()
