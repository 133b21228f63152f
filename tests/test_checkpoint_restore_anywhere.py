"""A SessionCore restored from checkpoint_json() at any of many ticks of a rich script (rotating poses,
lost tracking, a NaN, junk keys, a rate-limited burst, joins, kicks, pause/resume, reset, garbage and
live runtime.* / sensor changes, a trainee going stale and released) gives the straight run's outputs
byte for byte and its final checkpoint; for the compiled path and the per-tick (real robot) one."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from cocarry.server.config import default_config
from cocarry.server.session import SessionCore
from cocarry.server.config import CoreParams
from core_messages import advance

S = "fz"


def _cmd(**kw) -> bytes:
    return pb.Command(schema_version=1, session=S, **kw).SerializeToString()


def _setp(key: str, value: float) -> bytes:
    c = pb.Command(schema_version=1, session=S)
    c.set_parameter.key, c.set_parameter.value = key, value
    return c.SerializeToString()


def _script(core: SessionCore, seed: int = 1) -> list[tuple[int, str, bytes]]:
    rng = np.random.default_rng(seed)
    base = core.state.proxy_T
    ev: list[tuple[int, str, bytes]] = []
    for s in core.slots:
        i, name = s.index, s.name
        tick, seq = 3 + 2 * i, 0
        while tick < 1400:
            if i == 1 and 500 <= tick < 640:
                tick += 13
                continue
            seq += 1
            if s.role == "vr":
                T = base[i].copy()
                T[:3, 3] += [0.05 * math.sin(tick * 0.01), 0.02 * i, 0.01 * math.cos(tick * 0.013)]
                a = 0.3 * math.sin(tick * 0.004)
                R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
                T[:3, :3] = T[:3, :3] @ R
                msg = pb.HandlePose(schema_version=1, session=S, trainee=name, seq=seq,
                                    client_time_ns=tick * 1_000_000 + int(rng.integers(0, 300_000)),
                                    pose=frames.matrix_to_pose(T), tracking_valid=bool(seq % 17 != 0))
                if seq == 30:
                    msg.pose.position.x = float("nan")
                ev.append((tick, keys.handle_key(S, name), msg.SerializeToString()))
            else:
                m = pb.MeasuredWrench(schema_version=1, session=S, trainee=name, seq=seq,
                                      wrench=frames.wrench_to_msg([5.0 * (tick % 9), 0, 1, 0, 0.1, 0]))
                ev.append((tick, keys.measured_wrench_key(S, name), m.SerializeToString()))
            tick += int(rng.integers(4, 14))
        # a burst: rate limited
        for j in range(40):
            seq += 1
            msg = pb.HandlePose(schema_version=1, session=S, trainee=name, seq=seq, tracking_valid=False)
            msg.pose.orientation.w = 1.0
            ev.append((700, keys.handle_key(S, name), msg.SerializeToString()))
        ev.append((720 + i, f"{keys.PREFIX}/{S}/{name}/join", pb.Join(schema_version=1, session=S, trainee=name).SerializeToString()))
    ev.append((90, f"{keys.PREFIX}/{S}/ghost/handle", b"junk"))
    ev.append((91, f"{keys.PREFIX}/other/x/handle", b"junk"))
    ev.append((200, keys.control_key(S), _cmd(kick=pb.Kick(wrench=frames.wrench_to_msg(np.array([40.0, 0, 0, 0, 0, 5.0])), duration=0.05))))
    ev.append((260, keys.control_key(S), _setp("runtime.wrench_every_ticks", 3)))
    ev.append((300, keys.control_key(S), _setp("runtime.state_rate_hz", 47.3)))
    ev.append((333, keys.control_key(S), _setp("runtime.answer_promptly", 0)))
    ev.append((350, keys.control_key(S), _setp("runtime.max_extrapolation_s", 0.02)))
    ev.append((400, keys.control_key(S), _setp("sensor.dt1", 0.03)))
    ev.append((450, keys.control_key(S), _cmd(pause=True)))
    ev.append((470, keys.control_key(S), _cmd(resume=True)))
    ev.append((800, keys.control_key(S), _cmd(reset=True)))
    ev.append((850, keys.control_key(S), _setp("runtime.burst", 3)))
    ev.append((900, keys.control_key(S), _setp("runtime.wrench_every_ticks", 7)))
    ev.append((901, keys.control_key(S), _setp("runtime.answer_promptly", 1)))
    ev.append((1000, keys.control_key(S), _setp("runtime.state_rate_hz", 200.0)))
    ev.append((1100, keys.control_key(S), b"\xff\xffgarbage"))
    ev.append((1150, keys.control_key(S), _cmd(kick=pb.Kick(wrench=frames.wrench_to_msg(np.array([0.0, 30, 0, 1, 0, 0])), duration=2.0))))
    ev.sort(key=lambda e: e[0])
    return ev + [(1500, "", b"")]


def _apply(core, key, payload, tick):
    t = tick * 1_000_000 + 17
    if key.endswith("/control"):
        core.command(payload, t)
    elif key.endswith("/join"):
        core.join(key, payload, t)
    elif key:
        core.submit(key, payload, t)


def _drive(core, events, split=None, chunk=None):
    out, restored = [], False
    for tick, key, payload in events:
        if split is not None and not restored and tick >= split:
            while core.tick < split:
                n = split - core.tick if chunk is None else min(chunk, split - core.tick)
                out += [k.encode() + m.SerializeToString() for k, m in advance(core, n)]
            core = SessionCore.from_checkpoint(core.config_toml(), S, core.checkpoint_json())
            restored = True
        while core.tick < tick:
            n = tick - core.tick if chunk is None else min(chunk, tick - core.tick)
            out += [k.encode() + m.SerializeToString() for k, m in advance(core, n)]
        _apply(core, key, payload, tick)
    return out, core


def _make(kind):
    if kind == "fused":
        return SessionCore(default_config(2), S, CoreParams(release_timeout_s=0.08, error_interval_s=0.05))
    toml = (Path(__file__).parent.parent / "server" / "scenarios" / "real_robot.toml").read_text()
    return SessionCore.from_toml(toml, S)


@pytest.mark.parametrize("kind", ["fused", "real"])
def test_restore_anywhere(kind):
    events = _script(_make(kind))
    expected, final = _drive(_make(kind), events)
    ticks = sorted({t for t, _, _ in events})
    splits = sorted(set([5, 91, 201, 261, 301, 334, 351, 401, 455, 471, 560, 650, 700, 701, 721, 801, 851, 905, 1001, 1101, 1151, 1300]
                        + ticks[::60]))
    bad = []
    for split in splits:
        out, core = _drive(_make(kind), events, split)
        first = next((i for i, (a, b) in enumerate(zip(out, expected)) if a != b), None)
        if first is not None or len(out) != len(expected) or core.checkpoint_json() != final.checkpoint_json():
            bad.append((split, first, len(out), len(expected)))
    assert not bad, bad
