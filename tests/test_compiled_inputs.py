"""The compiled input path (recordings/compiled_inputs.py, ReplayCore.take_recorded) is the Python one.

Two cores replay the same recorded inputs with deferred physics and outputs as rows: one input by
input (advance + apply_recorded), one in runs through take_recorded. After every run their
checkpoints (the whole core state, as text) and every output must be equal, for clean streams
(where the compiled path must take nearly everything) and for streams full of what it must leave
to Python: rejections of every kind, lost tracking, silences, re-anchoring, commands.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from cocarry.recordings import compiled_inputs as ci
from cocarry.server.config import default_config
from cocarry.recordings.replay_core import ReplayCore
from cocarry.server.session import ROLE_OF_CONFIG, SCHEMA_VERSION, SessionCore
from cocarry.server.config import CoreParams
from core_messages import advance

S = "ci"
NAMES = ("trainee1", "trainee2")


def _pose_msg(core: ReplayCore, i: int, seq: int, tick: int, **fields) -> pb.HandlePose:  # noqa: ANN003
    T = core.model.initial_state().proxy_T[i].copy()
    T[:3, 3] += [0.05 * math.sin(tick * 0.01), 0.02 * i, 0.01 * math.cos(tick * 0.013)]
    c, s = math.cos(tick * 0.002), math.sin(tick * 0.002)
    T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    msg = pb.HandlePose(schema_version=1, session=S, trainee=NAMES[i], seq=seq, client_time_ns=tick * 1_000_000 + 7,
                        pose=frames.matrix_to_pose(T), tracking_valid=True)  # fmt: skip
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def _turned(q_wxyz, angle: float, axis: np.ndarray) -> pb.Quaternion:  # noqa: ANN001
    """``q ⊗ exp(angle/2 · axis)``: ``q`` turned by ``angle`` about the unit ``axis`` of its own frame."""
    w, x, y, z = q_wxyz
    c, s = math.cos(angle / 2), math.sin(angle / 2)
    a, b, d = s * axis[0], s * axis[1], s * axis[2]
    return pb.Quaternion(w=w * c - x * a - y * b - z * d, x=w * a + x * c + y * d - z * b,
                         y=w * b - x * d + y * c + z * a, z=w * d + x * b - y * a + z * c)  # fmt: skip


def _axis(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _hostile(msg: pb.HandlePose, kind: str, rng: np.random.Generator) -> tuple[str | None, bytes]:
    """One of the things the compiled path must leave to Python: (key leaf or None for the handle key, payload)."""
    if kind == "nan":
        msg.pose.position.y = float("nan")
    elif kind == "non_unit":
        msg.pose.orientation.w *= 1.01
    elif kind == "far":
        msg.pose.position.x = 150.0
    elif kind == "jump":
        msg.pose.position.z += 0.9
    elif kind in ("flip", "half_turn", "twist"):  # turned in one sample about some axis: a tracking flip
        # (90°, or 180° where the relative quaternion's w is ~0) is a rotation jump; a 0.6 rad twist is not
        o = msg.pose.orientation
        angle = {"flip": math.pi / 2, "half_turn": math.pi, "twist": 0.6}[kind]
        msg.pose.orientation.CopyFrom(_turned((o.w, o.x, o.y, o.z), angle, _axis(rng)))
    elif kind == "untracked":
        msg.tracking_valid = False
    elif kind == "old_seq":
        msg.seq = max(0, msg.seq - 3)
    elif kind == "session":
        msg.session = "another"
    elif kind == "trainee":
        msg.trainee = "someone"
    elif kind == "schema":
        msg.schema_version = 2
    elif kind == "no_client_time":
        msg.client_time_ns = 0
    elif kind == "negative_client_time":
        msg.client_time_ns = -5
    elif kind == "nonunit_small":  # within the tolerance: accepted, normalized
        msg.pose.orientation.x += 2e-4
    data = msg.SerializeToString()
    if kind == "truncated":
        data = data[: len(data) // 2]
    elif kind == "unknown_field":
        data += b"\x40\x01"  # field 8, a varint
    elif kind == "repeated_field":
        data += pb.HandlePose(seq=msg.seq + 1).SerializeToString()  # protobuf keeps the last
    elif kind == "oversized":
        data += b"\x42" + bytes([0x80 | 0x7F, 0x20]) + bytes(4095)  # an unknown length-delimited field
    elif kind == "empty":
        data = b""
    elif kind == "garbage":
        data = rng.bytes(24)
    elif kind == "measured":
        return keys.MEASURED_WRENCH, pb.MeasuredWrench(schema_version=1, seq=msg.seq).SerializeToString()
    elif kind == "unknown_trainee":
        return "/nobody", data
    return None, data


HOSTILE = ("nan", "non_unit", "far", "jump", "flip", "untracked", "old_seq", "session", "trainee", "schema",
           "no_client_time", "negative_client_time", "nonunit_small", "half_turn", "truncated", "unknown_field",
           "repeated_field", "oversized", "twist", "empty", "garbage", "measured", "unknown_trainee")  # fmt: skip


def record(
    params: CoreParams, ticks: int, seed: int, hostile: float = 0.0, extras: bool = False, clock_step: bool = False,
    joins: tuple[tuple[int, int, float], ...] = (),
) -> list[pb.RecordedInput]:
    """A live core's recorded inputs: two trainees at ~90 Hz with jitter (``hostile``: the share of their
    messages spoiled), and with ``extras`` a silence (stale, released, re-anchored), a flood, a receive
    clock stepped back, a kick, a pause, a reset and a parameter change; ``clock_step``: the receive
    clock steps back 1.5 s for a while (the rate window's cut is then Python's); ``joins``: (tick, trainee,
    wrench rate asked for) Joins on the way."""
    rng = np.random.default_rng(seed)
    core = ReplayCore(default_config(2), S, params)
    events: list[tuple[int, int, str, bytes]] = []  # (tick, receive ns, key, payload)
    spoiled = seed  # every kind in turn
    for i in range(2):
        tick, seq = 3 + 4 * i, 0
        while tick < ticks:
            if extras and i == 1 and 700 <= tick < 1100:  # silent past the release timeout
                tick += 13
                continue
            seq += 1
            receive = tick * 1_000_000 + int(rng.integers(0, 900_000))
            if extras and i == 0 and 1500 <= tick < 1600:  # a flood: one a tick
                msg = _pose_msg(core, i, seq, tick)
                events.append((tick, receive, keys.handle_key(S, NAMES[i]), msg.SerializeToString()))
                tick += 1
                continue
            if (extras or clock_step) and i == 0 and 1800 <= tick < 1830:
                receive -= 1_500_000_000  # the server's clock stepped back
            msg = _pose_msg(core, i, seq, tick)
            leaf, data = None, msg.SerializeToString()
            if hostile and rng.random() < hostile:
                leaf, data = _hostile(msg, HOSTILE[spoiled % len(HOSTILE)], rng)
                spoiled += 1
            key = keys.handle_key(S, NAMES[i])
            if leaf == "/nobody":
                key = keys.handle_key(S, "nobody")
            elif leaf is not None:
                key = key.rsplit("/", 1)[0] + "/" + leaf
            events.append((tick, receive, key, data))
            tick += int(rng.integers(9, 14))
    if extras:
        def command(tick: int, **action) -> None:  # noqa: ANN003
            events.append((tick, tick * 1_000_000, keys.control_key(S), pb.Command(schema_version=1, **action).SerializeToString()))

        command(400, kick=pb.Kick(wrench=frames.wrench_to_msg(np.array([40.0, 0, 0, 0, 0, 5.0])), duration=0.05))
        command(1200, pause=True)
        command(1260, resume=True)
        command(2100, set_parameter=pb.SetParameter(key="runtime.max_extrapolation_s", value=0.02))
        command(2500, reset=True)
    for tick, i, rate in joins:
        join = pb.Join(schema_version=1, session=S, trainee=NAMES[i], wrench_rate_hz=rate)
        events.append((tick, tick * 1_000_000, keys.join_key(S, NAMES[i]), join.SerializeToString()))
    recs = []
    for tick, receive, key, payload in sorted(events, key=lambda e: (e[0], e[1])):
        advance(core, tick - core.tick)
        if key.endswith("/join"):
            reply, rec = core.join(key, payload, receive)
            assert reply.accepted, reply.reason
            recs.append(rec)
        elif key.endswith("/control"):
            recs.append(core.command(payload, receive)[1])
        else:
            recs.append(core.submit(key, payload, receive))
    return recs


def _deferred_core(params: CoreParams) -> ReplayCore:
    core = ReplayCore(default_config(2), S, params)
    core.collect_wrench_rows()
    core.collect_state_rows()
    core.defer_physics()
    return core


def _outputs(core: ReplayCore, messages: list) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for key, msg in messages:
        out.setdefault(key, []).append(msg.SerializeToString())
    rows = core.take_wrench_rows()
    if rows is not None:
        for i in range(len(rows)):
            name = NAMES[int(rows.slot[i])]
            msg = rows.message(i, S, name, f"proxy/{name}")
            out.setdefault(core.wrench_keys[name], []).append(msg.SerializeToString())
    states = core.take_state_rows()
    if states is not None:
        out.setdefault(core.state_key, []).extend(
            m.SerializeToString() for m in (states if isinstance(states, list) else core.state_messages(states))
        )
    return out


def compare(recs: list[pb.RecordedInput], params: CoreParams, run: int = 97, max_ticks: int | None = None) -> float:
    """Replay ``recs`` both ways, checking after every run of ``run`` inputs (and, with ``max_ticks``,
    taking at most that many ticks a call, as replay does); the share taken compiled."""
    one, runs = _deferred_core(params), _deferred_core(params)
    compiled = early = 0
    for k in range(0, len(recs), run):
        chunk = recs[k : k + run]
        out_one: list = []
        for rec in chunk:
            out_one += advance(one, rec.apply_tick - one.tick)
            one.apply_recorded(rec)
        out_runs: list = []
        batch = runs.input_batch(chunk)
        i = 0
        while i < len(chunk):
            tick = runs.tick
            j = runs.take_recorded(batch, i) if max_ticks is None else runs.take_recorded(batch, i, max_ticks=max_ticks)
            compiled += j - i
            if j == len(chunk):
                break
            if runs.tick > tick and runs.tick < chunk[j].apply_tick:
                assert max_ticks is not None and runs.tick - tick == max_ticks
                early += 1
                i = j
                continue
            out_runs += advance(runs, chunk[j].apply_tick - runs.tick)
            runs.apply_recorded(chunk[j])
            i = j + 1
        assert runs.tick == one.tick
        assert runs.checkpoint_json() == one.checkpoint_json(), f"core state differs after input {k + len(chunk)}"
        assert _outputs(runs, out_runs) == _outputs(one, out_one), f"outputs differ before input {k + len(chunk)}"
    end = recs[-1].apply_tick + 300  # and on past the last input: timeouts, the schedule
    assert _outputs(runs, advance(runs, end - runs.tick)) == _outputs(one, advance(one, end - one.tick))
    assert runs.checkpoint_json() == one.checkpoint_json()
    assert max_ticks is None or early > 0
    return compiled / len(recs)


def test_a_clean_stream_is_taken_compiled_and_is_the_python_path():
    recs = record(CoreParams(), 3000, seed=1)
    assert len(recs) > 400 and all(r.accepted for r in recs)
    assert compare(recs, CoreParams()) > 0.98


def test_a_receive_clock_stepping_back_is_the_python_path():
    """Python cuts the one-second window of receive times message by message: the compiled path
    leaves a clock stepped back to it (a run ending right after the step shows the difference)."""
    recs = record(CoreParams(), 3000, seed=1, clock_step=True)
    assert all(r.accepted for r in recs)
    back = next(i for i in range(1, len(recs)) if recs[i].receive_time_ns < recs[i - 1].receive_time_ns - 10**9)
    assert 0.9 < compare(recs, CoreParams(), run=back + 2) < 1.0


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_rejections_silences_and_commands_are_left_to_python_with_the_same_result(seed: int):
    params = CoreParams(release_timeout_s=0.3, stale_after_s=0.05, error_interval_s=0.05)
    recs = record(params, 2800, seed=seed, hostile=0.12, extras=True)
    rejected = {r.rejection for r in recs if not r.accepted}
    assert {pb.ERROR_NOT_FINITE, pb.ERROR_STALE_SEQUENCE, pb.ERROR_RATE_LIMITED, pb.ERROR_TRUNCATED,
            pb.ERROR_POSE_JUMP, pb.ERROR_ROTATION_JUMP} <= rejected  # fmt: skip
    share = compare(recs, params)
    assert 0.3 < share < 0.95  # both paths had work


@pytest.mark.parametrize(
    "params",
    [
        CoreParams(answer_promptly=False),
        CoreParams(wrench_every_ticks=3, state_rate_hz=182.9268292652439),
        CoreParams(max_extrapolation_speed=0.05, max_extrapolation_rate=0.01, max_jump_m=0.02),
    ],
    ids=["not_prompt", "awkward_rates", "clamped_extrapolation"],
)
def test_other_parameters_are_the_python_path_too(params: CoreParams):
    recs = record(params, 1500, seed=5, hostile=0.05)
    assert compare(recs, params, run=41) > 0.5


def test_trainees_granted_their_own_wrench_rates_are_the_python_path_too():
    """Joins granting each trainee its own periodic WrenchOut rate (and back to the default) on the way."""
    joins = ((1, 0, 90.0), (2, 1, 500.0), (900, 1, 0.0), (1300, 0, 33.0), (1700, 1, 7.0))
    recs = record(CoreParams(), 2200, seed=6, joins=joins)
    assert sum(r.key.endswith("/join") for r in recs) == len(joins)
    assert compare(recs, CoreParams(), run=41) > 0.9


def test_silences_and_let_go_trainees_run_compiled_and_in_pieces_of_max_ticks():
    """Both trainees go stale and are let go in a silence; the status changes run compiled, and
    ``max_ticks`` cuts the long run there into pieces (replay compares the outputs in between)."""
    params = CoreParams(release_timeout_s=0.2, stale_after_s=0.05)
    recs = [r for r in record(params, 4000, seed=8) if not 1000 <= r.apply_tick < 3000]
    statuses = set()
    core = _deferred_core(params)
    share = compare(recs, params, run=300, max_ticks=150)
    for rec in recs:  # (what the statuses went through, from the Python path)
        advance(core, rec.apply_tick - core.tick)
        core.apply_recorded(rec)
        rows = core.take_wrench_rows()
        statuses |= set(rows.status.tolist()) if rows is not None else set()
    assert {pb.TRAINEE_STATUS_STALE, pb.TRAINEE_STATUS_RELEASED} <= statuses
    assert share > 0.97  # all but the anchoring poses (at the start and after being let go)


def test_a_turn_at_the_rotation_limit_is_left_to_python():
    """Poses turned from the last accepted one by the limit + 1e-12 rad (refused: ERROR_ROTATION_JUMP),
    the limit − 1e-12 (accepted by Python; within the compiled path's margin, so left to Python,
    which takes it) and the limit − 1e-6 (accepted by both): the compiled path stops at the first
    two, takes the third, and ends where the Python path does."""
    params = CoreParams(max_rotation_jump_rad=0.8)
    live = SessionCore(default_config(2), S, params)
    rng = np.random.default_rng(21)
    turns = {5: 1e-12, 8: -1e-12, 11: -1e-6}  # seq -> how far past the limit it turns
    recs = []
    for k in range(1, 16):
        tick = 11 * k
        advance(live, tick - live.tick)
        msg = _pose_msg(live, 0, k, tick)
        last = live.slots[0].raw_quat
        msg.pose.orientation.CopyFrom(_turned(last, params.max_rotation_jump_rad + turns[k], _axis(rng)) if k in turns
                                      else pb.Quaternion(w=last[0], x=last[1], y=last[2], z=last[3]) if last else msg.pose.orientation)  # fmt: skip
        recs.append(live.submit(keys.handle_key(S, NAMES[0]), msg.SerializeToString(), tick * 10**6 + 3))
    assert [r.rejection for r in recs if not r.accepted] == [pb.ERROR_ROTATION_JUMP]
    assert not recs[4].accepted and recs[7].accepted and recs[10].accepted
    core = _deferred_core(params)
    batch, i, python = core.input_batch(recs), 0, []
    while i < len(recs):
        i = core.take_recorded(batch, i)
        if i < len(recs):
            python.append(i)
            advance(core, recs[i].apply_tick - core.tick)
            core.apply_recorded(recs[i])
            i += 1
    # the grab, the refusal (and, while its Error is pending, what follows), the hair below the limit
    assert {0, 4, 7} <= set(python) and 10 not in python, python
    assert compare(recs, params) == pytest.approx(1 - len(python) / len(recs))


def test_a_huge_state_rate_costs_no_more_than_a_state_a_tick():
    params = CoreParams(state_rate_hz=1e9)
    recs = record(params, 400, seed=6)
    assert compare(recs, params) > 0.9


def test_inputs_out_of_order_are_refused_before_anything_is_applied():
    recs = record(CoreParams(), 300, seed=7)
    core = _deferred_core(CoreParams())
    with pytest.raises(ValueError, match="order"):
        core.input_batch([*recs[:10], recs[3]])
    first = core.input_batch(recs[:20])
    i = 0
    while i < 20:  # (the first poses anchor: Python's)
        i = core.take_recorded(first, i)
        if i < 20:
            advance(core, recs[i].apply_tick - core.tick)
            core.apply_recorded(recs[i])
            i += 1
    assert core.inputs_compiled > 10
    batch = core.input_batch(recs[5:20])
    before = core.checkpoint_json()
    with pytest.raises(ValueError, match="applied at tick"):
        core.take_recorded(batch, 0)
    assert core.checkpoint_json() == before


def test_its_status_codes_are_the_protocols():
    assert (ci._ACTIVE, ci._STALE, ci._RELEASED) == (
        pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE, pb.TRAINEE_STATUS_RELEASED,
    )  # fmt: skip


# ---- the decoder -----------------------------------------------------------------------
_SESSION = np.frombuffer(S.encode(), dtype=np.uint8)
_TRAINEE = np.frombuffer(NAMES[0].encode(), dtype=np.uint8)


def _decode(data: bytes) -> tuple[bool, np.ndarray, np.ndarray]:
    ints, pose = np.zeros(4, dtype=np.int64), np.zeros(7)
    bits = np.zeros(1, dtype=np.uint64)
    buf = np.frombuffer(data, dtype=np.uint8) if data else np.zeros(0, dtype=np.uint8)
    ok = ci.decode_handle_pose(buf, 0, len(data), _SESSION, _TRAINEE, len(_TRAINEE), ints, pose, bits, bits.view(np.float64))
    return ok, ints, pose


_doubles = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, -0.0, 1.0, 1e-310])


@st.composite
def _messages(draw: st.DrawFn) -> bytes:
    msg = pb.HandlePose(
        schema_version=draw(st.integers(0, 2**32 - 1) | st.just(1)),
        session=draw(st.sampled_from(["", S, "other", "ci2"])),
        trainee=draw(st.sampled_from(["", NAMES[0], NAMES[1], "é"])),
        seq=draw(st.integers(0, 2**64 - 1)),
        client_time_ns=draw(st.integers(-(2**63), 2**63 - 1)),
        tracking_valid=draw(st.booleans()),
    )
    if draw(st.booleans()):
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (draw(_doubles) for _ in range(3))
        msg.pose.orientation.w, msg.pose.orientation.x = draw(_doubles), draw(_doubles)
        msg.pose.orientation.y, msg.pose.orientation.z = draw(_doubles), draw(_doubles)
        if draw(st.booleans()):
            msg.pose.SetInParent()
    data = msg.SerializeToString()
    edit = draw(st.sampled_from(["none", "none", "cut", "append", "flip", "splice", "pad_varint"]))
    if edit == "cut" and data:
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif edit == "append":
        data += draw(st.binary(max_size=12))
    elif edit == "flip" and data:
        i = draw(st.integers(0, len(data) - 1))
        data = data[:i] + bytes([data[i] ^ (1 << draw(st.integers(0, 7)))]) + data[i + 1 :]
    elif edit == "splice":
        i = draw(st.integers(0, len(data)))
        data = data[:i] + draw(st.binary(max_size=8)) + data[i:]
    elif edit == "pad_varint" and data:  # a varint (tag, length or value) written in more bytes than it needs
        i = draw(st.integers(0, len(data) - 1))
        if data[i] < 0x80:
            data = data[:i] + bytes([data[i] | 0x80]) + b"\x80" * draw(st.integers(0, 9)) + b"\x00" + data[i + 1 :]
    return data


@settings(max_examples=600, deadline=None)
@given(_messages())
def test_what_the_decoder_accepts_protobuf_parses_to_the_same_values(data: bytes):
    ok, ints, pose = _decode(data)
    try:
        msg = pb.HandlePose.FromString(data)
    except Exception:  # noqa: BLE001 - protobuf refuses it: so must the decoder
        assert not ok
        return
    if not ok:
        return  # left to protobuf: always allowed
    assert msg.HasField("pose")
    assert ints[ci.F_SCHEMA] == msg.schema_version
    assert int(np.uint64(ints[ci.F_SEQ])) == msg.seq  # (the uint64's bits)
    assert ints[ci.F_CLIENT] == msg.client_time_ns
    assert bool(ints[ci.F_TRACKING]) == msg.tracking_valid
    assert msg.session in ("", S) and msg.trainee in ("", NAMES[0])
    p, q = msg.pose.position, msg.pose.orientation
    want = [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
    assert [struct.pack("<d", v) for v in pose] == [struct.pack("<d", v) for v in want]


def test_the_decoder_takes_the_messages_clients_send():
    core = ReplayCore(default_config(2), S)
    for seq in (1, 2**63 + 5, 2**64 - 1):
        msg = _pose_msg(core, 0, seq, 100)
        ok, ints, pose = _decode(msg.SerializeToString())
        assert ok and int(np.uint64(ints[ci.F_SEQ])) == seq and ints[ci.F_TRACKING] == 1
        assert pose[3] == msg.pose.orientation.w


@pytest.mark.parametrize(
    "data",
    [
        b"",
        pb.HandlePose(schema_version=1, seq=3).SerializeToString(),  # no pose
        pb.HandlePose(schema_version=1, pose=pb.Pose()).SerializeToString() + b"\x40\x01",  # unknown field 8
        pb.HandlePose(schema_version=1, pose=pb.Pose()).SerializeToString() * 2,  # every field twice
        b"\x08\x81\x80\x80\x80\x10" + pb.HandlePose(pose=pb.Pose()).SerializeToString(),  # schema_version past uint32
        b"\x38\x02" + pb.HandlePose(pose=pb.Pose()).SerializeToString(),  # tracking_valid = 2
        pb.HandlePose(session="elsewhere", pose=pb.Pose()).SerializeToString(),
        pb.HandlePose(trainee=NAMES[1], pose=pb.Pose()).SerializeToString(),
        b"\xa0\x80\x80\x80\x80\x00\x07" + pb.HandlePose(pose=pb.Pose()).SerializeToString(),  # a 6-byte tag
        b"\x32\x80\x80\x80\x80\x80\x00",  # the pose's length in 6 bytes
        b"\x32\x08\x8a\x80\x80\x80\x80\x00\x08\x00",  # a 6-byte tag inside the pose
        b"\x20" + b"\xff" * 9 + b"\x02" + pb.HandlePose(pose=pb.Pose()).SerializeToString(),  # a 10th varint byte > 1
    ],
    ids=["empty", "no_pose", "unknown_field", "repeated", "wide_uint32", "bool_2", "other_session", "other_trainee",
         "tag_6_bytes", "length_6_bytes", "inner_tag_6_bytes", "tenth_byte"],
)
def test_the_decoder_leaves_the_unusual_to_protobuf(data: bytes):
    assert not _decode(data)[0]


def test_state_rows_of_compiled_runs_become_messages_when_the_model_leaves_the_compiled_path():
    """A live change can leave the compiled path: the SessionStates collected as columns before it
    come back as the messages the Python path makes, in order with those after it."""
    import dataclasses

    recs = record(CoreParams(), 700, seed=9)

    def run(compiled: bool) -> list[bytes]:
        core = _deferred_core(CoreParams())
        batch, i = core.input_batch(recs), 0
        while i < len(recs):
            i = core.take_recorded(batch, i) if compiled else i
            if i < len(recs):
                advance(core, recs[i].apply_tick - core.tick)
                core.apply_recorded(recs[i])
                i += 1
        assert (core.inputs_compiled > 0) == compiled
        cfg = dataclasses.replace(core.cfg, robot=dataclasses.replace(core.cfg.robot, wrist_offsets=((0.0, 0.0, 0.01), (0, 0, 0), (0, 0, 0))))
        state = core.state  # (the queued physics run by the model that queued it)
        core.cfg, core.model = cfg, core.model.with_config(cfg)
        assert not core.model.fused
        core.state = state
        advance(core, 40)
        taken = core.take_state_rows()
        assert isinstance(taken, list)
        return [m.SerializeToString() for m in taken]

    compiled, python = run(True), run(False)
    assert len(compiled) > 40 and compiled == python


@pytest.mark.parametrize("what", ["stale", "released"])
def test_a_run_cut_by_max_ticks_at_a_status_change_is_where_python_would_be(what: str):
    """Cut at the tick a trainee goes stale (or is let go), the core is where advance() leaves it:
    that tick's status update is the next call's, as it is the next advance's."""
    params = CoreParams(stale_after_s=0.02, release_timeout_s=0.08)  # 20 and 80 ticks
    core = ReplayCore(default_config(2), S, params)
    recs = []
    for k, tick in enumerate([10, 20, 30, 40, 50, 400], 1):
        advance(core, tick - core.tick)
        for i in range(2):
            recs.append(core.submit(keys.handle_key(S, NAMES[i]), _pose_msg(core, i, k, tick).SerializeToString(), tick * 10**6))
    change = 50 + (21 if what == "stale" else 81)  # the first tick whose age is past the limit
    compiled, python = _deferred_core(params), _deferred_core(params)
    for core in (compiled, python):
        advance(core, 10)
        core.apply_recorded(recs[0])
        core.apply_recorded(recs[1])
    batch = compiled.input_batch(recs)
    i = compiled.take_recorded(batch, 2, max_ticks=change - compiled.tick)
    assert compiled.tick == change and recs[i].apply_tick == 400
    for rec in recs[2:i]:
        advance(python, rec.apply_tick - python.tick)
        python.apply_recorded(rec)
    advance(python, change - python.tick)
    assert compiled.checkpoint_json() == python.checkpoint_json()
    j = compiled.take_recorded(batch, i, max_ticks=1)  # and on from there: the update, one tick
    advance(python, 1)
    assert j == i and compiled.checkpoint_json() == python.checkpoint_json()
    assert compiled.slots[0].status == (pb.TRAINEE_STATUS_STALE if what == "stale" else pb.TRAINEE_STATUS_RELEASED)
