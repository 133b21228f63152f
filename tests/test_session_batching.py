"""SessionCore's compiled path runs quiet stretches of ticks in one call: the outputs and the state
must be those of one tick at a time, byte for byte, through every kind of event."""

from __future__ import annotations

import numpy as np

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from cocarry.server.config import default_config
from cocarry.server.session import SessionCore
from cocarry.server.config import CoreParams
from core_messages import advance

S = "batch"
PARAMS = CoreParams(release_timeout_s=0.08, stale_after_s=0.03, error_interval_s=0.05)


def _script() -> list[tuple[int, str, bytes]]:
    """(tick, kind, payload): two trainees posing at ~90 Hz with jitter, one falling silent long
    enough to go stale and be released, then coming back; a bad pose, a kick, a pause and a resume."""
    rng = np.random.default_rng(3)
    base = SessionCore(default_config(2), S, PARAMS).state.proxy_T
    events: list[tuple[int, str, bytes]] = []
    for i, name in enumerate(("trainee1", "trainee2")):
        tick, seq = 5 + 3 * i, 0
        while tick < 900:
            if name == "trainee2" and 300 <= tick < 420:  # silent: stale at +30, released at +80
                tick += 11
                continue
            seq += 1
            T = base[i].copy()
            T[:3, 3] += [0.05 * np.sin(tick * 0.01), 0.02 * i, 0.01 * np.cos(tick * 0.013)]
            msg = pb.HandlePose(schema_version=1, session=S, trainee=name, seq=seq, client_time_ns=tick * 1_000_000,
                                pose=frames.matrix_to_pose(T), tracking_valid=True)  # fmt: skip
            if seq == 40:
                msg.pose.position.x = float("nan")  # rejected, counted, Error flushed on its schedule
            events.append((tick, keys.handle_key(S, name), msg.SerializeToString()))
            tick += int(rng.integers(9, 14))
    kick = pb.Command(schema_version=1, kick=pb.Kick(wrench=frames.wrench_to_msg(np.array([40.0, 0, 0, 0, 0, 5.0])), duration=0.05))
    events.append((200, keys.control_key(S), kick.SerializeToString()))
    events.append((600, keys.control_key(S), pb.Command(schema_version=1, pause=True).SerializeToString()))
    events.append((650, keys.control_key(S), pb.Command(schema_version=1, resume=True).SerializeToString()))
    return sorted(events, key=lambda e: e[0])


def _run(chunked: bool) -> tuple[list[bytes], SessionCore]:
    core = SessionCore(default_config(2), S, PARAMS)
    assert core.model.fused
    out: list[bytes] = []
    for tick, key, payload in _script() + [(1000, "", b"")]:
        while core.tick < tick:
            n = tick - core.tick if chunked else 1
            out += [k.encode() + m.SerializeToString() for k, m in advance(core, n)]
        if key.endswith("/control"):
            core.command(payload, tick * 1_000_000)
        elif key:
            core.submit(key, payload, tick * 1_000_000)
    return out, core


def test_chunked_advance_equals_one_tick_at_a_time():
    one, a = _run(chunked=False)
    many, b = _run(chunked=True)
    assert len(one) > 500
    assert one == many
    assert a.state.equals(b.state)
    statuses = {m.status for m in (pb.WrenchOut.FromString(x.split(b"wrench", 1)[1]) for x in one if b"/wrench" in x[:40])}
    assert {pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE, pb.TRAINEE_STATUS_RELEASED} <= statuses
    assert a.rejected_count("trainee1", pb.ERROR_NOT_FINITE) == 1
    assert any(b"/error" in x[:40] for x in one)


def test_the_state_schedule_is_the_same_in_chunks_at_an_awkward_rate():
    """One rounding of tick·dt·rate for both the schedule and the stretch ends (this rate puts a
    slot boundary where two roundings of the product differ)."""
    params = CoreParams(state_rate_hz=182.9268292652439)
    one, many = SessionCore(default_config(2), S, params), SessionCore(default_config(2), S, params)
    ticks_one = [m.tick for _ in range(400) for _k, m in advance(one, 1) if isinstance(m, pb.SessionState)]
    ticks_many = [m.tick for _k, m in advance(many, 400) if isinstance(m, pb.SessionState)]
    assert len(ticks_one) == 73 and ticks_one == ticks_many


def test_next_state_tick_is_the_first_tick_whose_slot_grows():
    """The stretch end found from the rate equals a tick-by-tick search, at rates that round awkwardly."""
    for rate in (60.0, 7.3, 1000.0 / 3.0, 59.99, 1000.0, 0.5):
        core = SessionCore(default_config(2), S, CoreParams(state_rate_hz=rate))
        for tick in range(0, 2500, 7):
            core.tick = tick
            core._state_slot = core._state_slot_at(tick)
            expected = next(t for t in range(tick + 1, tick + 10_000) if core._state_slot_at(t) > core._state_slot)
            assert core._next_state_tick() == expected, (rate, tick)
