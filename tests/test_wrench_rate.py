"""The periodic WrenchOut rate a client negotiates in its Join (SPEC.md, "Join"): granted as a whole number
of ticks, refused outside its bounds (counted), honoured per trainee beside the prompt answers, carried by
checkpoints only when granted, and the same through the live core, the compiled path and a real server."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from cocarry.clients.sdk import TraineeClient
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from cocarry.server.config import CoreParams, default_config
from cocarry.server.session import SessionCore
from core_messages import advance

S = "rates"


def join(core: SessionCore, trainee: str, rate_hz: float) -> pb.JoinReply:
    msg = pb.Join(schema_version=1, session=S, trainee=trainee, role=pb.ROLE_VR_HANDLE, wrench_rate_hz=rate_hz)
    return core.join(keys.join_key(S, trainee), msg.SerializeToString(), core.tick * 1_000_000)[0]


def pose(core: SessionCore, i: int, seq: int, tick: int) -> bytes:
    T = core.state.proxy_T[i].copy()
    T[:3, 3] += [0.03 * math.sin(tick * 0.01), 0.0, 0.01 * math.cos(tick * 0.02)]
    return pb.HandlePose(schema_version=1, session=S, trainee=core.slots[i].name, seq=seq, client_time_ns=tick * 1_000_000,
                         pose=frames.matrix_to_pose(T), tracking_valid=True).SerializeToString()  # fmt: skip


@pytest.mark.parametrize("dt", [0.001, 0.002])
@pytest.mark.parametrize("rate_hz", [90.0, 1.0, 250.0, 333.0, 0.0, 1e9])
def test_a_join_is_granted_the_nearest_whole_number_of_ticks(dt: float, rate_hz: float):
    core = SessionCore(default_config(2).with_overrides({"dt": dt}), S, CoreParams())
    fastest, slowest = 1.0 / dt, 1.0 / (1000 * dt)
    reply = join(core, "trainee1", rate_hz)
    if rate_hz != 0.0 and not slowest <= rate_hz <= fastest:
        assert not reply.accepted and f"[{slowest:g}, {fastest:g}] Hz" in reply.reason
        return
    assert reply.accepted, reply.reason
    want = core.params.wrench_every_ticks if rate_hz == 0.0 else round(1.0 / (rate_hz * dt))
    assert reply.wrench_every_ticks == want == core.wrench_period(core.slots[0])
    assert reply.wrench_rate_hz == pytest.approx(1.0 / (want * dt), rel=1e-12)
    assert rate_hz == 0.0 or abs(reply.wrench_rate_hz - rate_hz) <= 0.5 * rate_hz * rate_hz * dt + 1e-9  # nearest tick


@pytest.mark.parametrize("rate_hz", [0.5, 1000.5, 5000.0, -1.0, math.nan, math.inf, -math.inf])
def test_a_rate_out_of_bounds_is_refused_counted_and_changes_nothing(rate_hz: float):
    core = SessionCore(default_config(2), S, CoreParams())
    assert join(core, "trainee1", 50.0).wrench_every_ticks == 20
    reply = join(core, "trainee1", rate_hz)
    assert not reply.accepted and reply.wrench_every_ticks == 0
    assert "[1, 1000] Hz" in reply.reason and "0 (the session's default)" in reply.reason, reply.reason
    assert core.slots[0].rejected[pb.ERROR_OUT_OF_RANGE] == 1
    assert core.wrench_period(core.slots[0]) == 20  # the earlier grant stands


def _drive(core: SessionCore, ticks: int, chunk: int, joins: dict[int, tuple[int, float]]) -> list[pb.WrenchOut]:
    """Two trainees posing at ~90 Hz with jitter, joining (tick -> (trainee, rate)) on the way; advance at
    most ``chunk`` ticks a call (1: tick by tick, through the per-tick path's schedule; more: compiled stretches)."""
    rng = np.random.default_rng(11)
    events = [(t, "join", i, r) for t, (i, r) in joins.items()]
    for i in range(2):
        tick, seq = 3 + 5 * i, 0
        while tick < ticks:
            seq += 1
            events.append((tick, "pose", i, seq))
            tick += int(rng.integers(8, 15))
    out: list[pb.WrenchOut] = []
    for tick, kind, i, value in sorted(events, key=lambda e: (e[0], e[1])) + [(ticks, "", 0, 0)]:
        while core.tick < tick:
            out += [m for _k, m in advance(core, min(chunk, tick - core.tick)) if isinstance(m, pb.WrenchOut)]
        if kind == "join":
            assert join(core, core.slots[i].name, value).accepted
        elif kind == "pose":
            assert core.submit(keys.handle_key(S, core.slots[i].name), pose(core, i, value, tick), tick * 1_000_000).accepted
    return out


def test_each_trainee_gets_its_periodic_wrench_outs_on_its_own_grant():
    """trainee1 asks for 90 Hz (every 11 ticks), then for the default (4); trainee2 for 500 Hz (2), then 40 (25).
    Every WrenchOut is periodic (its tick a multiple of the trainee's period then) or the prompt answer to a new
    pose (the first with its answers_seq); every periodic tick has one; tick by tick and compiled agree."""
    joins = {1: (0, 90.0), 2: (1, 500.0), 900: (0, 0.0), 1300: (1, 40.0)}
    ticks = 2000
    compiled = _drive(SessionCore(default_config(2), S, CoreParams()), ticks, 97, joins)
    one_by_one = _drive(SessionCore(default_config(2), S, CoreParams()), ticks, 1, joins)
    assert [m.SerializeToString() for m in compiled] == [m.SerializeToString() for m in one_by_one]
    for name, periods in (("trainee1", ((3, 900, 11), (901, ticks, 4))), ("trainee2", ((3, 1300, 2), (1301, ticks, 25)))):
        mine = [m for m in compiled if m.trainee == name]
        answered: set[int] = set()
        periodic: set[int] = set()
        for m in mine:
            every = next(e for a, b, e in periods if a <= m.tick <= b)
            if m.tick % every == 0:
                periodic.add(m.tick)
            else:
                assert m.answers_seq not in answered, f"{name}: WrenchOut at tick {m.tick} is neither periodic (every {every}) nor an answer"
            answered.add(m.answers_seq)
        for a, b, every in periods:
            due = set(range(a + (-a) % every, b + 1, every))
            assert due <= periodic, f"{name}: periodic ticks missing: {sorted(due - periodic)[:5]}"
        assert len(mine) == len(set(m.tick for m in mine))  # one WrenchOut a tick at most


def test_a_checkpoint_carries_a_grant_only_when_there_is_one():
    core = SessionCore(default_config(2), S, CoreParams())
    slots = json.loads(core.checkpoint_json())["slots"]
    assert all("wrench_every_ticks" not in s for s in slots)  # as checkpoints were before rates were negotiated
    join(core, "trainee2", 125.0)
    advance(core, 50)
    text = core.checkpoint_json()
    assert [s.get("wrench_every_ticks") for s in json.loads(text)["slots"]] == [None, 8]
    restored = SessionCore.from_checkpoint(core.config_toml(), S, text)
    assert restored.checkpoint_json() == text and restored.wrench_period(restored.slots[1]) == 8
    a = [m.SerializeToString() for _k, m in advance(core, 200)]
    b = [m.SerializeToString() for _k, m in advance(restored, 200)]
    assert a == b and len(a) > 50


def test_a_real_server_honours_a_negotiated_rate():
    """Through `cocarry serve` on loopback: a trainee asking for 50 Hz gets WrenchOuts on every 20th tick
    besides the answers to its poses; a trainee asking for 5000 Hz is refused with the bound."""
    from test_sdk import cocarry_serve

    with cocarry_serve(S) as ep:
        with TraineeClient(S, "trainee2", [ep], wrench_rate_hz=5000.0) as refused:
            reply = refused.join(timeout=10.0)
            assert not reply.accepted and "[1, 1000] Hz" in reply.reason, reply.reason
        with TraineeClient(S, "trainee1", [ep], wrench_rate_hz=50.0) as client:
            reply = client.join(timeout=10.0)
            assert reply.accepted, reply.reason
            cfg_dt = float(next(line.split("=")[1] for line in reply.config_toml.splitlines() if line.startswith("dt")))
            assert reply.wrench_every_ticks == round(1.0 / (50.0 * cfg_dt)) == 20
            base = np.eye(4)
            base[:3, 3] = (0.0, 0.5, 0.0)
            deadline = time.monotonic() + 60.0
            while sum(m.answers_seq >= 1 for m in client.wrench_history) < 60 and time.monotonic() < deadline:
                client.publish_pose(base)
                time.sleep(0.011)
            # (its wrench subscription opened before the Join: what came before its first pose may be on the default period)
            history = [m for m in client.wrench_history if m.answers_seq >= 1]
    assert len(history) >= 40, f"only {len(history)} WrenchOuts answering its poses' era in 60 s"
    seen: set[int] = set()
    periodic = 0
    for m in history:
        if m.tick % 20 == 0:
            periodic += 1
        else:
            assert m.answers_seq not in seen, f"WrenchOut at tick {m.tick} is neither on the 20-tick period nor an answer"
        seen.add(m.answers_seq)
    assert periodic >= 10


def test_status_reports_each_trainee_s_periodic_rate():
    core = SessionCore(default_config(2), S, CoreParams())
    join(core, "trainee1", 90.0)
    rates = {r.trainee: r.wrench_rate_hz for r in core.status().trainees}
    assert rates == {"trainee1": pytest.approx(1000.0 / 11), "trainee2": pytest.approx(1000.0 / core.params.wrench_every_ticks)}
