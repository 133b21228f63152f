"""SessionRecorder / RecorderThread / reader: real MCAP files written and read back."""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.recordings import foxglove as fg
from cocarry.recordings.reader import Recording, find_parts
from cocarry.recordings.recorder import RecorderThread, SessionRecorder, input_topic, output_topic

CONFIG = '[payload]\nsize = [1.2, 0.6, 0.4]\nmass = 1000.0\n'
STATE_TOPIC = "/out/s1/state"
WRENCH_TOPIC = "/out/s1/alice/wrench"


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def make_state(tick: int, saturated: bool = False) -> pb.SessionState:
    st = pb.SessionState(schema_version=1, session="s1", tick=tick, sim_time=tick * 1e-3)
    half = 0.3 / 2  # payload yawed by 0.3 rad
    st.payload_pose.position.x, st.payload_pose.position.y, st.payload_pose.position.z = 1.0, 2.0, 0.5 + tick * 1e-4
    st.payload_pose.orientation.w, st.payload_pose.orientation.z = math.cos(half), math.sin(half)
    for i, name in enumerate(("alice", "bob")):
        tr = st.trainees.add(trainee=name, role=pb.ROLE_VR_HANDLE, status=pb.TRAINEE_STATUS_ACTIVE)
        tr.proxy.position.x, tr.proxy.position.y, tr.proxy.position.z = 1.0 + (0.6 if i == 0 else -0.6), 2.0, 0.5
        tr.proxy.orientation.w = 1.0
        tr.handle.position.x, tr.handle.orientation.w = 1.0 + i, 1.0
        tr.end_effector.position.y, tr.end_effector.orientation.w = 2.0 + i, 1.0
        tr.wrench.force.x = 100.0 * (1 if i == 0 else -1)
        tr.wrench.torque.z = 5.0
        tr.saturation = pb.SATURATION_FORCE_X if (saturated and i == 1) else 0
    return st


def make_wrench(tick: int) -> pb.WrenchOut:
    w = pb.WrenchOut(schema_version=1, session="s1", trainee="alice", tick=tick, frame="proxy/alice")
    w.wrench.force.x = 0.5 * tick
    return w


def make_input(tick: int) -> pb.RecordedInput:
    hp = pb.HandlePose(schema_version=1, session="s1", trainee="alice", seq=tick)
    hp.pose.orientation.w = 1.0
    return pb.RecordedInput(
        schema_version=1, key="cocarry/v1/s1/alice/handle", apply_tick=tick, receive_time_ns=tick * 1000,
        payload=hp.SerializeToString(), accepted=True,
    )  # fmt: skip


def test_topic_names() -> None:
    assert input_topic("cocarry/v1/s1/alice/handle") == "/in/handle"
    assert input_topic("cocarry/v1/s1/control") == "/in/control"
    assert output_topic("cocarry/v1/s1/alice/wrench") == WRENCH_TOPIC
    assert output_topic("cocarry/v1/s1/state") == STATE_TOPIC


def test_round_trip_with_metadata_and_standard_reader(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with SessionRecorder(path, "s1", CONFIG, metadata={"operator": "ada"}) as rec:
        for tick in range(200):
            rec.write_input(make_input(tick))
            rec.write(WRENCH_TOPIC, make_wrench(tick), log_time_ns=10_000 + tick)
            if tick % 10 == 0:
                rec.write(STATE_TOPIC, make_state(tick), log_time_ns=10_000 + tick)
        rec.write_output("cocarry/v1/s1/error", pb.Error(code=pb.ERROR_POSE_JUMP, trainee="bob"), 99_999)
    r = Recording(path)
    assert r.config_toml == CONFIG
    assert r.session == "s1"
    assert r.user_metadata == {"operator": "ada"}
    assert r.build["mcap"] and r.build["protobuf"] and r.build["python"]
    msgs = list(r.messages())
    assert r.issues == []
    by_topic: dict[str, list] = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m)
    assert {t: len(v) for t, v in by_topic.items()} == {
        "/in/handle": 200, WRENCH_TOPIC: 200, STATE_TOPIC: 20, "/tf": 20, "/scene": 20, "/out/s1/error": 1,
    }  # fmt: skip
    assert [m.decode().wrench.force.x for m in by_topic[WRENCH_TOPIC]] == [0.5 * t for t in range(200)]
    assert [m.sequence for m in by_topic[WRENCH_TOPIC]] == list(range(1, 201))
    assert by_topic["/in/handle"][7].decode() == make_input(7)
    # the receive time is kept (publish time, and in the message); the log time never goes back in the file
    assert by_topic["/in/handle"][7].publish_time_ns == 7000 == by_topic["/in/handle"][7].decode().receive_time_ns
    assert by_topic["/in/handle"][7].log_time_ns == 10_006  # the output before it was logged at 10_006
    log_times = [m.log_time_ns for m in msgs]
    assert log_times == sorted(log_times)
    # any MCAP tool can decode it: the schemas are embedded
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        seen = {}
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            seen[channel.topic] = (schema.name, schema.encoding, type(decoded).__name__)
        assert seen[STATE_TOPIC] == ("cocarry.v1.SessionState", "protobuf", "SessionState")
        assert seen["/tf"][0] == "foxglove.FrameTransforms"
        assert seen["/scene"][0] == "foxglove.SceneUpdate"
    summary = r.summary()
    assert summary["complete"] and summary["final_stats"] and summary["accounting_ok"], summary


def test_foxglove_tree_composes_back_to_station_poses() -> None:
    st = make_state(0, saturated=True)
    tfs = {(t.parent_frame_id, t.child_frame_id): t for t in fg.frame_transforms(st, 5).transforms}
    assert set(tfs) == {
        ("station", "payload"), ("payload", "proxy/alice"), ("payload", "proxy/bob"),
        ("station", "handle/alice"), ("station", "handle/bob"), ("station", "ee/alice"), ("station", "ee/bob"),
    }  # fmt: skip
    lc, prox = tfs[("station", "payload")], tfs[("payload", "proxy/alice")]
    q_lc = (lc.rotation.w, lc.rotation.x, lc.rotation.y, lc.rotation.z)
    p = np.array(fg.quat_rotate(q_lc, (prox.translation.x, prox.translation.y, prox.translation.z)))
    p += [lc.translation.x, lc.translation.y, lc.translation.z]
    np.testing.assert_allclose(p, [1.6, 2.0, 0.5], atol=1e-12)
    q = fg.quat_mul(q_lc, (prox.rotation.w, prox.rotation.x, prox.rotation.y, prox.rotation.z))
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert lc.timestamp.ToNanoseconds() == 5

    scene = fg.scene_update(st, (1.2, 0.6, 0.4), 5)
    ents = {e.id: e for e in scene.entities}
    box = ents["payload"].cubes[0].size
    assert (box.x, box.y, box.z) == pytest.approx((1.2, 0.6, 0.4))
    alice, bob = ents["wrench/alice"].arrows, ents["wrench/bob"].arrows
    np.testing.assert_allclose(fg.arrow_direction(alice[0]), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(fg.arrow_direction(bob[0]), [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(fg.arrow_direction(alice[1]), [0, 0, 1], atol=1e-12)
    assert alice[0].shaft_length + alice[0].head_length == pytest.approx(100.0 / 400.0)
    red = fg.SATURATED_COLOR[:3]
    assert (bob[0].color.r, bob[0].color.g, bob[0].color.b) == pytest.approx(red)  # bob's force saturates
    assert (alice[0].color.r, alice[0].color.g, alice[0].color.b) != pytest.approx(red)
    assert (bob[1].color.r, bob[1].color.g, bob[1].color.b) != pytest.approx(red)  # his torque does not


def test_rotation_by_bytes_makes_complete_parts_read_as_one(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    rec = SessionRecorder(path, "s1", CONFIG, chunk_size=4096, rotate_bytes=16 * 1024, foxglove=False)
    for tick in range(6000):
        rec.write(WRENCH_TOPIC, make_wrench(tick), log_time_ns=tick * 1_000_000)
    rec.close()
    assert not path.exists()
    names = [p.name for p in rec.paths]
    assert len(names) >= 3
    assert names[:2] == ["long-part0001.mcap", "long-part0002.mcap"]
    assert find_parts(path) == rec.paths == find_parts(rec.paths[1])
    for part in rec.paths:  # each part stands alone, with its config
        one = Recording(part, all_parts=False)
        assert one.config_toml == CONFIG and one.summary()["complete"]
        assert part.stat().st_size < 16 * 1024 + 8 * 4096
    r = Recording(path)
    seqs = [m.sequence for m in r.messages()]
    assert seqs == list(range(1, 6001))
    s = r.summary()
    assert s["accounting_ok"] and s["complete"], s


def test_rotation_by_duration(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "d.mcap", "s1", CONFIG, rotate_duration_s=1.0, foxglove=False)
    for tick in range(3500):  # 3.5 s of 1 kHz log time
        rec.write(WRENCH_TOPIC, make_wrench(tick), log_time_ns=tick * 1_000_000)
    rec.close()
    assert len(rec.paths) == 4
    firsts = [next(Recording(p, all_parts=False).messages()).log_time_ns for p in rec.paths]
    assert firsts == [0, 1_000_000_000, 2_000_000_000, 3_000_000_000]


def test_flush_closes_the_chunk_on_disk(tmp_path: Path) -> None:
    """After flush() the bytes are in the file although the writer is still open."""
    clock = FakeClock()
    path = tmp_path / "f.mcap"
    rec = SessionRecorder(path, "s1", CONFIG, flush_interval_s=1.0, clock=clock, foxglove=False)
    for tick in range(50):
        rec.write(WRENCH_TOPIC, make_wrench(tick), log_time_ns=tick)
    assert sum(1 for _ in Recording(path).messages()) == 0  # still in the open chunk
    clock.now = 1.0
    rec.write(WRENCH_TOPIC, make_wrench(50), log_time_ns=50)  # interval passed: this write flushes
    r = Recording(path)
    assert [m.sequence for m in r.messages()] == list(range(1, 52))
    assert [i.kind for i in r.issues] == []  # ends exactly after a record: no truncation
    assert r.last_stats is not None and not r.last_stats["final"]
    assert r.last_stats["topics"][WRENCH_TOPIC]["recorded"] == 51
    assert rec.stats()["flushes"] == 1
    rec.close()


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from cocarry.recordings.recorder import SessionRecorder
    from cocarry.protocol import cocarry_pb2 as pb

    class Clock:  # simulated time: 1 ms per message, so "1 s of data" is exact
        now = 0.0
        def __call__(self):
            return self.now

    path, stop_after = sys.argv[1], int(sys.argv[2])
    clock = Clock()
    rec = SessionRecorder(path, "s1", "[payload]\\n", flush_interval_s=0.25, clock=clock, chunk_size=2048, foxglove=False)
    flushes, tick = 0, 0
    while stop_after < 0 or tick < stop_after:
        tick += 1
        clock.now = tick / 1000
        w = pb.WrenchOut(schema_version=1, session="s1", trainee="alice", tick=tick)
        rec.write("/out/s1/alice/wrench", w, log_time_ns=tick * 1_000_000)
        if rec.stats()["flushes"] != flushes:
            flushes = rec.stats()["flushes"]
            print("FLUSHED", tick, flush=True)
        if stop_after < 0 and tick % 64 == 0:
            time.sleep(0.001)  # let the parent kill us mid-stream
    print("WROTE", tick, flush=True)
    time.sleep(600)  # never closes: killed by the test
    """
)


def _run_writer_until(tmp_path: Path, stop_after: int, min_flushes: int) -> tuple[Path, int, int | None]:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path), str(stop_after)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    last_flush, wrote = 0, None
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            word, value = line.split()
            if word == "FLUSHED":
                last_flush = int(value)
                if stop_after < 0 and last_flush >= min_flushes * 250:
                    break
            elif word == "WROTE":
                wrote = int(value)
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    return path, last_flush, wrote


def test_sigkill_after_writing_loses_at_most_the_flush_interval(tmp_path: Path) -> None:
    path, last_flush, wrote = _run_writer_until(tmp_path, stop_after=1234, min_flushes=0)
    assert wrote == 1234 and last_flush == 1000  # flushes at 250, 500, 750, 1000 simulated ms
    r = Recording(path)
    seqs = [m.sequence for m in r.messages()]
    # everything up to the last flush survives; chunks auto-closed later may too
    assert seqs == list(range(1, len(seqs) + 1))
    assert len(seqs) >= last_flush
    assert wrote - len(seqs) <= 250  # <= one flush interval (0.25 s of 1 ms messages) lost
    assert [m.decode().tick for m in r.messages()][-1] == len(seqs)
    assert r.config_toml == "[payload]\n"
    s = r.summary()
    assert not s["complete"] and not s["final_stats"]
    assert s["accounting_ok"], s  # the last flush's stats are consistent with the file


def test_sigkill_mid_stream_reads_a_clean_prefix(tmp_path: Path) -> None:
    path, last_flush, _ = _run_writer_until(tmp_path, stop_after=-1, min_flushes=3)
    r = Recording(path)
    seqs = [m.sequence for m in r.messages()]
    assert seqs == list(range(1, len(seqs) + 1))
    assert len(seqs) >= last_flush >= 750
    assert all(i.kind == "truncated" for i in r.issues), r.issues


def _chunk_offsets(path: Path) -> list[int]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [ci.chunk_start_offset for ci in reader.get_summary().chunk_indexes]


def _write_many(path: Path, n: int = 3000) -> None:
    with SessionRecorder(path, "s1", CONFIG, chunk_size=4096, foxglove=False) as rec:
        for tick in range(n):
            rec.write(WRENCH_TOPIC, make_wrench(tick), log_time_ns=tick)


def test_corrupt_chunk_is_reported_with_its_offset_and_skipped(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    _write_many(path)
    offsets = _chunk_offsets(path)
    assert len(offsets) > 5
    bad = offsets[3]
    data = bytearray(path.read_bytes())
    data[bad + 9 + 60] ^= 0x5A  # inside the compressed records of chunk 4
    path.write_bytes(bytes(data))
    r = Recording(path)
    seqs = [m.sequence for m in r.messages()]
    kinds = [(i.kind, i.offset) for i in r.issues]
    assert kinds == [("corrupt_chunk", bad)]
    assert 0 < 3000 - len(seqs) < 3000 // 5  # one chunk's messages lost, the rest read
    assert seqs[0] == 1 and seqs[-1] == 3000
    s = r.summary()
    assert not s["accounting_ok"]  # the final stats say more were recorded than the file holds
    assert any("file holds" in p for p in s["accounting_problems"])


def test_corrupt_first_chunk_does_not_lose_the_channel(tmp_path: Path) -> None:
    """The Channel record lives in chunk 1; its copy in metadata keeps later chunks readable."""
    path = tmp_path / "c1.mcap"
    _write_many(path)
    first = _chunk_offsets(path)[0]
    data = bytearray(path.read_bytes())
    data[first + 9 + 50] ^= 0xFF
    path.write_bytes(bytes(data))
    r = Recording(path)
    msgs = list(r.messages())
    assert [i.kind for i in r.issues] == ["corrupt_chunk"]
    assert len(msgs) > 2000 and all(m.topic == WRENCH_TOPIC for m in msgs)
    assert msgs[-1].decode().tick == 2999


def test_corrupt_record_length_resyncs_at_next_chunk(tmp_path: Path) -> None:
    path = tmp_path / "len.mcap"
    _write_many(path)
    offsets = _chunk_offsets(path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<Q", data, offsets[2] + 1, 1 << 40)  # absurd length of chunk 3
    path.write_bytes(bytes(data))
    r = Recording(path)
    seqs = [m.sequence for m in r.messages()]
    assert [i.kind for i in r.issues] == ["corrupt_record"]
    assert r.issues[0].offset == offsets[2]
    assert f"chunk at {offsets[3]}" in r.issues[0].detail
    assert seqs[-1] == 3000 and len(seqs) < 3000


def test_garbage_tail_is_reported_not_raised(tmp_path: Path) -> None:
    path = tmp_path / "g.mcap"
    _write_many(path, 500)
    data = path.read_bytes()
    cut = _chunk_offsets(path)[-1]
    path.write_bytes(data[:cut] + b"\x42" * 1000)
    r = Recording(path)
    n = sum(1 for _ in r.messages())
    assert 0 < n < 500
    assert [i.kind for i in r.issues] == ["unreadable_tail"]
    assert r.issues[0].offset == cut


def test_not_an_mcap(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    r = Recording(p)
    assert list(r.messages()) == []
    assert [i.kind for i in r.issues] == ["bad_magic"]
    with pytest.raises(FileNotFoundError, match="no recording"):
        Recording(tmp_path / "missing.mcap")


def test_recorder_thread_counts_drops_and_file_accounts_for_them(tmp_path: Path) -> None:
    path = tmp_path / "q.mcap"
    rec = SessionRecorder(path, "s1", CONFIG, foxglove=False)
    rt = RecorderThread(rec, max_queue=10)
    # not started yet: the queue fills after 10 and the rest are dropped, deterministically
    accepted = [rt.put_output("cocarry/v1/s1/alice/wrench", make_wrench(t), t) for t in range(25)]
    accepted += [rt.put_input(make_input(t)) for t in range(3)]
    assert accepted.count(True) == 10
    rt.start()
    deadline = time.monotonic() + 30
    while rt.stats()["queued"] and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rt.put_input(make_input(99))
    stats = rt.stop()
    assert stats["error"] is None
    assert stats["topics"][WRENCH_TOPIC] == {
        "published": 25, "recorded": 10, "recorded_in_part": 10, "dropped": 15, "in_flight": 0,
    }  # fmt: skip
    assert not rt.put_output("cocarry/v1/s1/alice/wrench", make_wrench(0), 0)  # after stop: counted, not lost silently
    s = Recording(path).summary()
    assert s["accounting_ok"], s["accounting_problems"]
    w = s["topics"][WRENCH_TOPIC]
    assert (w["published"], w["recorded"], w["dropped"]) == (25, 10, 15)
    # the producer-stamped sequences show the same drops: here all at the tail
    assert (w["last_sequence"], w["missing_sequences"]) == (10, 0)
    i = s["topics"]["/in/handle"]
    assert (i["published"], i["recorded"], i["dropped"]) == (4, 1, 3)
    # the input put after the drops has sequence 4: the gap of 3 shows in the file alone
    assert (i["last_sequence"], i["missing_sequences"]) == (4, 3)


def test_recorder_thread_flushes_when_idle(tmp_path: Path) -> None:
    clock = FakeClock()
    path = tmp_path / "idle.mcap"
    rec = SessionRecorder(path, "s1", CONFIG, clock=clock, foxglove=False)
    with RecorderThread(rec) as rt:
        for t in range(5):
            rt.put_output("cocarry/v1/s1/alice/wrench", make_wrench(t), t)
        deadline = time.monotonic() + 30
        while rec.stats()["messages"] < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert rec.stats()["flushes"] == 0
        clock.now = 2.0  # no more writes: the idle thread must flush on its own
        while rec.stats()["flushes"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rec.stats()["flushes"] >= 1
        assert sum(1 for _ in Recording(path).messages()) == 5


def test_concurrent_producers_keep_per_topic_sequences_dense(tmp_path: Path) -> None:
    path = tmp_path / "mt.mcap"
    rt = RecorderThread(SessionRecorder(path, "s1", CONFIG, foxglove=False), max_queue=100_000).start()

    def produce(trainee: str) -> None:
        for t in range(500):
            rt.put_output(f"cocarry/v1/s1/{trainee}/wrench", make_wrench(t), t)

    threads = [threading.Thread(target=produce, args=(n,)) for n in ("alice", "bob", "carol")]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    rt.stop()
    by_topic: dict[str, list[int]] = {}
    for m in Recording(path).messages():
        by_topic.setdefault(m.topic, []).append(m.sequence)
    assert sorted(by_topic) == [f"/out/s1/{n}/wrench" for n in ("alice", "bob", "carol")]
    assert all(v == list(range(1, 501)) for v in by_topic.values())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"chunk_size": 0}, "chunk_size"),
        ({"flush_interval_s": 0.0}, "flush_interval_s"),
        ({"rotate_bytes": 10}, "rotate_bytes"),
        ({"compression": "brotli"}, "compression"),
    ],
)
def test_bad_recorder_arguments_are_rejected(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SessionRecorder(tmp_path / "bad.mcap", "s1", CONFIG, **kwargs)


def test_write_after_close_raises(tmp_path: Path) -> None:
    rec = SessionRecorder(tmp_path / "c.mcap", "s1", CONFIG)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        rec.write(WRENCH_TOPIC, make_wrench(0), 0)
    assert os.path.getsize(tmp_path / "c.mcap") > 0
