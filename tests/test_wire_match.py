"""Replay's bulk comparison: a recorded message decodes to the values protobuf reads from it, a
message that differs in any value from the core's rows is found, the rows are the messages the
core would have sent, and replay takes the bulk path only where it is exact."""

from __future__ import annotations

import dataclasses
import functools
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.recordings.replay import replay
from cocarry.recordings.wire_match import first_unequal, wrench_fields
from cocarry.server import kernels
from cocarry.server.config import default_config
from cocarry.recordings.replay_core import ReplayCore, WrenchRows, saturation_masks
from cocarry.server.session import SCHEMA_VERSION, SessionCore
from core_messages import advance
from cocarry.server.outputs import saturation_mask

from test_replay import edit_output, rewrite
from test_session_batching import PARAMS, S, _script

NAMES = ["trainee1", "trainee2"]
FIELDS = wrench_fields(S, NAMES, [f"proxy/{n}" for n in NAMES])

doubles = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e308, math.pi]),
)  # fmt: skip
row = st.tuples(
    st.integers(0, 1), st.integers(0, 2**64 - 1), doubles, st.integers(0, 2**64 - 1), st.integers(-(2**63), 2**63 - 1),
    st.integers(0, 4), st.lists(doubles, min_size=6, max_size=6), st.integers(0, 63),
)  # fmt: skip


def rows_of(items: list[tuple]) -> WrenchRows:
    cols = list(zip(*items))
    return WrenchRows(
        slot=np.array(cols[0], dtype=np.int64), tick=np.array(cols[1], dtype=np.uint64), sim_time=np.array(cols[2], dtype=np.float64),
        seq=np.array(cols[3], dtype=np.uint64), client_time_ns=np.array(cols[4], dtype=np.int64), status=np.array(cols[5], dtype=np.int64),
        wrench=np.array(cols[6], dtype=np.float64).reshape(-1, 6), saturation=np.array(cols[7], dtype=np.int64),
    )  # fmt: skip


def messages(rows: WrenchRows) -> list[pb.WrenchOut]:
    return [rows.message(i, S, NAMES[rows.slot[i]], f"proxy/{NAMES[rows.slot[i]]}") for i in range(len(rows))]


def _same_apart_from_wall_clock(data: bytes, want: pb.WrenchOut) -> bool:
    """Whether protobuf reads ``data`` as ``want`` (server_time_ns aside, floats as their bits)."""
    try:
        got = pb.WrenchOut.FromString(data)
    except Exception:  # noqa: BLE001 - protobuf refuses it: not the same
        return False
    got.server_time_ns = 0
    return got.SerializeToString() == want.SerializeToString()


@settings(max_examples=200, deadline=None)
@given(st.lists(row, min_size=1, max_size=20), st.lists(st.integers(0, 2**63 - 1), min_size=20, max_size=20))
def test_the_core_s_messages_are_equal_whatever_their_wall_clock(items, server_times):
    rows = rows_of(items)
    recorded = []
    for m, t in zip(messages(rows), server_times):  # -0.0, NaN bits, 10-byte varints
        m.server_time_ns = t
        recorded.append(m.SerializeToString())
    assert first_unequal(rows, recorded, FIELDS) == -1


@settings(max_examples=300, deadline=None)
@given(st.lists(row, min_size=1, max_size=8), st.data())
def test_a_changed_byte_is_found_unless_protobuf_reads_the_same_message(items, data):
    """Sound: the comparison says equal only where protobuf itself reads the recorded bytes as the
    core's message (a flipped bit in the wall clock, say); anything else is found at its index."""
    rows = rows_of(items)
    msgs = messages(rows)
    recorded = [m.SerializeToString() for m in msgs]
    i = data.draw(st.integers(0, len(recorded) - 1))
    k = data.draw(st.integers(0, len(recorded[i]) - 1))
    changed = bytearray(recorded[i])
    changed[k] ^= 1 << data.draw(st.integers(0, 7))
    recorded[i] = bytes(changed)
    found = first_unequal(rows, recorded, FIELDS)
    assert found in (i, -1)
    if found == -1:
        assert _same_apart_from_wall_clock(recorded[i], msgs[i])


def test_unknown_fields_and_truncation_are_unequal_and_field_order_is_not():
    rows = rows_of([(0, 7, 0.007, 3, 1_700_000_000_000_000_000, 1, [1.0, -2.0, 0.0, -0.0, 5.0, 6.0], 33)] * 3)
    base = messages(rows)[0]
    base.server_time_ns = 99
    good = base.SerializeToString()
    unknown = good + b"\xa0\x06\x01"  # field 100, varint 1: an unknown field
    truncated = good[:-1]
    # server_time_ns written last instead of in number order (another serializer): the same values
    moved = good.replace(b"\x40\x63", b"", 1) + b"\x40\x63"
    assert pb.WrenchOut.FromString(moved) == base
    for bad in (unknown, truncated):
        assert first_unequal(rows, [good, bad, good], FIELDS) == 1
    assert first_unequal(rows, [good, moved, good], FIELDS) == -1
    other_trainee = messages(rows)[0]
    other_trainee.trainee = "trainee2"  # a string differs: found too
    assert first_unequal(rows, [good, good, other_trainee.SerializeToString()], FIELDS) == 2
    with pytest.raises(ValueError, match="3 rows but 2"):
        first_unequal(rows, [good, good], FIELDS)


def test_the_columns_come_from_the_descriptor():
    from cocarry.recordings.wire_match import Columns, decode

    columns = Columns.of(pb.SessionState.DESCRIPTOR, {"trainees": 2})
    assert "trainees[1].handle.orientation.z" in columns.names and "trainees[2].role" not in columns.names
    msg = pb.SessionState(tick=5)
    for name in ("a", "b", "c"):  # one more trainee than the table takes: left to the slow path
        msg.trainees.add(trainee=name)
    _, values, ok = decode(columns, [msg.SerializeToString()])
    assert not ok[0]
    del msg.trainees[2]
    msg.trainees[1].handle.orientation.z = -0.0
    _, values, ok = decode(columns, [msg.SerializeToString()])
    assert ok[0] and values[0, columns.index("trainees#count")] == 2 and values[0, columns.index("tick")] == 5
    assert values[0, columns.index("trainees[1].handle.orientation.z")] == np.float64(-0.0).view(np.uint64)
    with pytest.raises(ValueError, match="say how many elements"):
        Columns.of(pb.SessionState.DESCRIPTOR)


def test_saturation_masks_are_the_cores():
    flags = np.random.default_rng(0).random((50, 6)) < 0.4
    assert saturation_masks(flags).tolist() == [saturation_mask(f.tolist()) for f in flags]


def _run(rows: bool, deferred: bool = False, extra: list | None = None) -> tuple[dict[str, list[bytes]], ReplayCore]:
    """The batching script (stale, released, back, a kick, a pause) with WrenchOuts as messages or rows,
    and ``deferred``: SessionStates as rows and the physics deferred, the rows taken now and then."""
    core = ReplayCore(default_config(2), S, PARAMS)
    if rows:
        core.collect_wrench_rows()
    if deferred:
        core.collect_state_rows()
        core.defer_physics()
    by_topic: dict[str, list[bytes]] = {}
    calls = [0]

    def collect(outputs: list, last: bool = False) -> None:
        for key, msg in outputs:
            by_topic.setdefault(key, []).append(msg.SerializeToString())
        calls[0] += 1
        if deferred and not last and calls[0] % 9:
            return  # let the queue grow over several stretches, inputs and commands
        taken = core.take_wrench_rows() if rows else None
        if taken is not None:
            for i, m in enumerate(messages(taken)):
                by_topic.setdefault(core.wrench_keys[m.trainee], []).append(m.SerializeToString())
        states = core.take_state_rows() if deferred else None
        if states is not None:
            by_topic.setdefault(core.state_key, []).extend(m.SerializeToString() for m in core.state_messages(states))

    drive(core, 37, collect, extra or [])
    collect([], last=True)
    return by_topic, core


def drive(core: ReplayCore, chunk: int, collect, extra: list | tuple = ()) -> None:  # noqa: ANN001
    """The batching script (and ``extra`` events) through ``core``, advancing at most ``chunk`` ticks a call;
    ``collect(outputs)`` after each."""
    for tick, key, payload in sorted(_script() + list(extra), key=lambda e: e[0]) + [(1000, "", b"")]:
        while core.tick < tick:
            collect(advance(core, min(tick - core.tick, chunk)))
        if key.endswith("/control"):
            core.command(payload, tick * 1_000_000)
        elif key:
            core.submit(key, payload, tick * 1_000_000)


def test_rows_are_the_wrench_outs_the_core_sends():
    sent, a = _run(rows=False)
    collected, b = _run(rows=True)
    wrench_topics = [k for k in sent if k.endswith("/wrench")]
    assert len(wrench_topics) == 2 and all(len(sent[k]) > 300 for k in wrench_topics)
    assert collected == sent  # per topic, byte for byte, through the pause (one tick at a time) too
    statuses = {pb.WrenchOut.FromString(x).status for k in wrench_topics for x in sent[k]}
    assert {pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE, pb.TRAINEE_STATUS_RELEASED} <= statuses
    assert a.checkpoint_json() == b.checkpoint_json()
    assert b.take_wrench_rows() is None and b.wrench_rows_pending == 0


def test_rows_need_every_trainee_virtual():
    from cocarry.server.config import default_session_toml

    text = default_session_toml(2).replace('role = "vr"', 'role = "real"', 1)
    core = ReplayCore.from_toml(text, S)
    assert core.slots[0].role == "real"
    with pytest.raises(ValueError, match="every trainee virtual"):
        core.collect_wrench_rows()


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cocarry.commands.bench_replay import synthesize_recording

    path = tmp_path_factory.mktemp("wire") / "session.mcap"
    synthesize_recording(path, seconds=1.2, n_trainees=2, seed=5, checkpoint_interval_s=0.25)
    return path


def _classic(path: Path, **kwargs) -> object:
    from cocarry.recordings import replay as replay_module

    original = replay_module._replay_segment_once

    def message_by_message(*args, **kw):
        kw["bulk"] = False
        return original(*args, **kw)

    replay_module._replay_segment_once = message_by_message
    try:
        return replay(path, **kwargs)
    finally:
        replay_module._replay_segment_once = original


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_clean_recording_is_decided_in_bulk_with_the_counts_of_one_message_at_a_time(recording: Path, jobs: int):
    bulk, classic = replay(recording, jobs=jobs), _classic(recording, jobs=jobs)
    assert bulk.ok and classic.ok
    assert bulk.bulk and not classic.bulk
    for name in ("ticks", "inputs", "outputs_recorded", "outputs_compared", "checkpoints_verified", "mismatches"):
        assert getattr(bulk, name) == getattr(classic, name), name
    assert bulk.outputs_compared > 700


def test_a_changed_wrench_is_named_by_the_message_by_message_replay(recording: Path, tmp_path: Path):
    def nudge(w: pb.WrenchOut) -> None:  # one unit in the last place
        w.wrench.torque.z = struct.unpack("<d", struct.pack("<q", struct.unpack("<q", struct.pack("<d", w.wrench.torque.z))[0] + 1))[0]

    bad = tmp_path / "nudged.mcap"
    rewrite(recording, bad, edit_output("/out/bench/trainee2/wrench", 300, nudge))
    for jobs in (1, 2):
        result = replay(bad, jobs=jobs)
        assert not result.ok and not result.bulk
        mm = result.first_mismatch
        assert (mm.topic, mm.sequence, mm.field, mm.reason) == ("/out/bench/trainee2/wrench", 300, "wrench.torque.z", "value differs")


def test_a_dropped_wrench_is_counted_by_the_message_by_message_replay(recording: Path, tmp_path: Path):
    cut = tmp_path / "dropped.mcap"
    rewrite(recording, cut, lambda m: None if (m.topic == "/out/bench/trainee1/wrench" and m.sequence == 200) else m.data)
    result = replay(cut)
    assert not result.bulk and result.outputs_skipped_dropped == 1
    assert result.first_mismatch is None


def _states(rows: bool) -> tuple[list, ReplayCore]:
    core = ReplayCore(default_config(2), S, PARAMS)
    if rows:
        core.collect_state_rows()
    out: list = []

    def collect(outputs: list) -> None:
        out.extend(m for _k, m in outputs if isinstance(m, pb.SessionState))
        taken = core.take_state_rows() if rows else None
        if taken is not None:
            out.append(taken)

    drive(core, 41, collect)
    return out, core


def _state_fields(core: ReplayCore):  # noqa: ANN202
    from cocarry.recordings.wire_match import state_fields
    from cocarry.server.session import ROLE_OF_CONFIG

    return state_fields(S, NAMES, [ROLE_OF_CONFIG[s.role] for s in core.slots])


def test_state_rows_are_the_session_states_the_core_sends_and_a_changed_value_is_found():
    from cocarry.recordings.wire_match import states_first_unequal

    sent, _ = _states(rows=False)
    taken, core = _states(rows=True)
    fields = _state_fields(core)
    built = [m.SerializeToString() for rows in taken for m in core.state_messages(rows)]
    assert len(sent) == len(built) > 50
    assert built == [m.SerializeToString() for m in sent]  # paused ones, stale and released trainees included
    assert any(m.paused for m in sent) and {t.status for m in sent for t in m.trainees} >= {pb.TRAINEE_STATUS_STALE, pb.TRAINEE_STATUS_RELEASED}
    assert any(t.energy_to_payload_j > 0 and t.energy_from_hand_j != 0 for m in sent for t in m.trainees)  # the observer is published
    start = 0
    for rows in taken:  # every run of rows decides its recorded states equal, whatever their wall clock
        recorded = []
        for i in range(len(rows)):
            m = pb.SessionState()
            m.CopyFrom(sent[start + i])
            m.server_time_ns = 1_765_000_000_000_000_000 + i
            recorded.append(m.SerializeToString())
        assert states_first_unequal(rows, recorded, fields) == -1
        start += len(rows)
    rows = taken[3]
    recorded = [m.SerializeToString() for m in core.state_messages(rows)]
    changes = [
        lambda m: setattr(m.trainees[1].handle.orientation, "z", np.nextafter(m.trainees[1].handle.orientation.z, 1.0)),
        lambda m: setattr(m.payload_pose.position, "x", -m.payload_pose.position.x if m.payload_pose.position.x else -0.0),
        lambda m: setattr(m.team_wrench.torque, "y", np.nextafter(m.team_wrench.torque.y, 1.0)),
        lambda m: setattr(m.trainees[0], "status", m.trainees[0].status + 1),
        lambda m: setattr(m.trainees[0], "trainee", "someone"),
        lambda m: m.trainees.add(trainee="extra"),
        lambda m: m.trainees.pop(),
        lambda m: setattr(m, "recording", not m.recording),
    ]
    for change in changes:
        changed = pb.SessionState.FromString(recorded[-1])
        change(changed)
        assert states_first_unequal(rows, recorded[:-1] + [changed.SerializeToString()], fields) == len(rows) - 1


_FLAG = kernels.GENERATION_FLAG_W
energy_doubles = st.one_of(
    doubles, st.sampled_from([-_FLAG, np.nextafter(-_FLAG, -1.0), np.nextafter(-_FLAG, 0.0), -1.0, 12.5, -0.0, math.nan]),
)  # fmt: skip


@functools.cache
def _state_rows_and_core() -> tuple[object, ReplayCore]:
    taken, core = _states(rows=True)
    return max(taken, key=len), core


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_energy_fields_are_compared_bit_for_bit(data):
    """The observer's five doubles (any bits: -0.0, NaN, subnormals) and the generating flag (either side
    of the threshold): the core's messages of such rows are equal to them, and one flipped bit is not."""
    from cocarry.recordings.wire_match import states_first_unequal

    rows, core = _state_rows_and_core()
    fields = _state_fields(core)
    k = data.draw(st.integers(1, min(6, len(rows))))
    rows = rows.take(np.arange(k))
    n, e = len(NAMES), core.model.flat_offsets["energy"]
    flat = rows.flat.copy()
    flat[:, e : e + 5 * n] = np.array(data.draw(st.lists(energy_doubles, min_size=5 * n * k, max_size=5 * n * k))).reshape(k, 5 * n)
    rows = dataclasses.replace(rows, flat=flat)
    want = core.state_messages(rows)
    assert states_first_unequal(rows, [m.SerializeToString() for m in want], fields) == -1
    i, t, c = data.draw(st.integers(0, k - 1)), data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, 4))
    name = ("energy_to_payload_j", "energy_from_payload_j", "energy_from_hand_j", "energy_stored_j", "energy_balance_rate_w")[c]
    value = getattr(want[i].trainees[t], name)
    flipped = struct.unpack("<d", struct.pack("<Q", struct.unpack("<Q", struct.pack("<d", value))[0] ^ 1))[0]
    setattr(want[i].trainees[t], name, flipped)
    assert states_first_unequal(rows, [m.SerializeToString() for m in want], fields) == i


def test_a_generating_coupling_is_flagged_and_compared():
    from cocarry.recordings.wire_match import states_first_unequal

    rows, core = _state_rows_and_core()
    fields = _state_fields(core)
    rows = rows.take(np.arange(2))
    e = core.model.flat_offsets["energy"]
    flat = rows.flat.copy()
    flat[0, e : e + 10] = [3.0, 1.0, 2.5, 0.5, -0.5, 1.0, 0.0, 1.0, 0.0, -_FLAG]  # trainee1 generates, trainee2 sits on the line
    flat[1, e : e + 10] = [0.0] * 10
    rows = dataclasses.replace(rows, flat=flat)
    want = core.state_messages(rows)
    t1, t2 = want[0].trainees
    assert t1.generating_energy and t1.energy_balance_rate_w == -0.5 and t1.energy_to_payload_j == 3.0
    assert not t2.generating_energy and t2.energy_balance_rate_w == -_FLAG and t2.energy_from_payload_j == 0.0
    assert not any(t.ListFields()[-1][0].number >= 10 for t in want[1].trainees)  # zeros and False left out
    assert states_first_unequal(rows, [m.SerializeToString() for m in want], fields) == -1
    want[0].trainees[0].generating_energy = False
    assert states_first_unequal(rows, [m.SerializeToString() for m in want], fields) == 0


def test_state_rows_become_messages_when_the_model_leaves_the_compiled_path():
    """A live parameter change can leave the compiled path (here: wrist offsets, a non-spherical wrist);
    the rows collected before it come back as messages with those after it, in order."""
    import dataclasses

    def run(rows: bool) -> list[bytes]:
        core = ReplayCore(default_config(2), S, PARAMS)
        if rows:
            core.collect_state_rows()
        out = [m for _k, m in advance(core, 40) if isinstance(m, pb.SessionState)]
        cfg = dataclasses.replace(core.cfg, robot=dataclasses.replace(core.cfg.robot, wrist_offsets=((0.0, 0.0, 0.01), (0, 0, 0), (0, 0, 0))))
        core.cfg, core.model = cfg, core.model.with_config(cfg)
        assert not core.model.fused
        core.state = core.state  # the flat state goes with the compiled path
        out += [m for _k, m in advance(core, 40) if isinstance(m, pb.SessionState)]
        taken = core.take_state_rows() if rows else None
        if taken is not None:
            assert isinstance(taken, list)
            out += taken
        return [m.SerializeToString() for m in out]

    sent, collected = run(rows=False), run(rows=True)
    assert len(sent) >= 4 and collected == sent


def test_deferred_physics_gives_the_same_outputs_and_state():
    """Replay's deferred physics through stale, released and re-anchored trainees, a kick, a pause,
    a reset and a live parameter change: every output and the final core state, byte for byte."""
    from cocarry.protocol import keys

    def command(**action) -> bytes:  # noqa: ANN003
        return pb.Command(schema_version=1, session=S, **action).SerializeToString()

    def setting(tick: int, key: str, value: float) -> tuple[int, str, bytes]:
        return tick, keys.control_key(S), command(set_parameter=pb.SetParameter(key=key, value=value))

    extra = [(760, keys.control_key(S), command(reset=True)), setting(820, "sensor.dt1", 0.03),
             setting(830, "runtime.wrench_every_ticks", 3), setting(100, "runtime.state_rate_hz", 182.9268292652439),
             setting(250, "runtime.answer_promptly", 0.0), setting(300, "runtime.max_extrapolation_s", 0.01),
             setting(700, "runtime.state_rate_hz", 60.0)]  # fmt: skip
    sent, a = _run(rows=False, extra=extra)
    deferred, b = _run(rows=True, deferred=True, extra=extra)
    assert set(deferred) == set(sent) and len(sent[keys.state_key(S)]) > 50
    for topic in sent:
        assert deferred[topic] == sent[topic], topic
    assert a.checkpoint_json() == b.checkpoint_json()
    assert a.commands_applied == b.commands_applied == 10
    assert (b.params.state_rate_hz, b.params.answer_promptly, b.params.max_extrapolation_s, b.params.wrench_every_ticks) == (60.0, False, 0.01, 3)
    assert b.session_rejected == a.session_rejected and not b.session_rejected  # every command taken


def test_a_step_refused_while_deferred_is_raised_where_the_state_is_next_needed(monkeypatch):
    from cocarry.server import physics
    from cocarry.recordings.replay_core import DeferredPhysicsError

    core = ReplayCore(default_config(2), S, PARAMS)
    with pytest.raises(ValueError, match="collect_wrench_rows"):
        core.defer_physics()
    core.collect_wrench_rows()
    core.collect_state_rows()
    core.defer_physics()
    advance(core, 30)

    def refuse(*args, **kwargs):  # noqa: ANN002, ANN003
        raise FloatingPointError("the step diverged")

    monkeypatch.setattr(physics.SessionModel, "advance_flat_batch", refuse)
    with pytest.raises(DeferredPhysicsError, match=r"physics steps 0\.\.29 failed \(the step diverged\) while deferred"):
        core.take_wrench_rows()


def test_replay_replays_without_deferring_when_the_physics_refuses(recording: Path, monkeypatch):
    """Refusing a step is a divergence the deferred replay cannot take back: the segment replays
    again message by message, whose verdict it is (here the physics refuses only when deferred)."""
    from cocarry.server import physics

    def refuse(*args, **kwargs):  # noqa: ANN002, ANN003
        raise FloatingPointError("refused")

    monkeypatch.setattr(physics.SessionModel, "advance_flat_batch", refuse)
    result = replay(recording)
    assert result.ok and not result.bulk and result.outputs_compared > 700


def test_the_longest_names_and_eight_trainees_are_decided_in_bulk(tmp_path: Path):
    """Session and trainee names of 64 characters (the longest keys.check_name allows), eight trainees."""
    from cocarry.commands.bench_replay import synthesize_recording
    from cocarry.server.config import default_session_toml

    n, session = 8, "S" * 64
    names = [f"{i}" + "t" * 63 for i in range(n)]
    toml = default_session_toml(n)
    for i, name in enumerate(names):
        toml = toml.replace(f'name = "trainee{i + 1}"', f'name = "{name}"', 1)
    path = tmp_path / "long.mcap"
    synthesize_recording(path, seconds=0.4, n_trainees=n, seed=1, session=session, config_toml=toml, checkpoint_interval_s=0.2)
    result = replay(path)
    assert result.ok and result.bulk and result.outputs_compared > 800


def test_session_states_past_the_recordings_end_are_not_a_divergence_in_bulk(recording: Path, tmp_path: Path):
    """As message by message: an output produced after the recording ended is not compared (a cut tail)."""
    from cocarry.recordings.reader import Recording

    states = sum(1 for m in Recording(recording).messages(topics=["/out/bench/state"]))
    cut = tmp_path / "cut.mcap"
    rewrite(recording, cut, lambda m: None if (m.topic == "/out/bench/state" and m.sequence > states - 3) else m.data)
    bulk, classic = replay(cut), _classic(cut)
    assert bulk.bulk and bulk.ok == classic.ok
    assert (bulk.outputs_compared, bulk.outputs_recorded) == (classic.outputs_compared, classic.outputs_recorded)


def test_the_progress_bar_does_not_go_back_when_a_segment_is_replayed_again(recording: Path, tmp_path: Path):
    from cocarry.recordings.reader import Recording

    late = sum(1 for _ in Recording(recording).messages(topics=["/out/bench/trainee1/wrench"])) - 20

    def nudge(w: pb.WrenchOut) -> None:
        w.wrench.force.x += 1.0

    bad = tmp_path / "late.mcap"
    rewrite(recording, bad, edit_output("/out/bench/trainee1/wrench", late, nudge))  # late: bulk has run most of the way
    seen: list[int] = []
    result = replay(bad, progress=lambda done, _hint: seen.append(done))
    assert not result.ok and not result.bulk and result.first_mismatch.sequence == late
    assert seen and seen == sorted(seen) and len(set(seen)) == len(seen), seen[:20]
