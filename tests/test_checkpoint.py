"""SessionCore checkpoints: a core restored from checkpoint_json() goes on exactly as the original,
output for output, byte for byte — what lets a recording replay from any checkpoint."""

from __future__ import annotations

import json

import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import keys
from cocarry.server.config import default_config
from cocarry.server.session import SessionCore
from core_messages import advance
from test_session_batching import PARAMS, S, _script

SET_DT1 = pb.Command(schema_version=1, session=S)
SET_DT1.set_parameter.key, SET_DT1.set_parameter.value = "sensor.dt1", 0.03


def _events() -> list[tuple[int, str, bytes]]:
    """The batching script (poses, a NaN pose, a release and return, a kick, pause/resume) plus a live
    parameter change, so a checkpoint's config differs from the session's first one."""
    nan = pb.HandlePose(schema_version=1, session=S, trainee="trainee1", seq=10**6, tracking_valid=True)
    nan.pose.orientation.w, nan.pose.position.x = 1.0, float("nan")
    junk = [(t, keys.handle_key(S, "trainee1"), nan.SerializeToString()) for t in (452, 455, 458)]  # 2nd, 3rd held back
    events = _script() + junk + [(450, keys.control_key(S), SET_DT1.SerializeToString())]
    return sorted(events, key=lambda e: e[0]) + [(1000, "", b"")]


def _apply(core: SessionCore, key: str, payload: bytes, tick: int) -> None:
    if key.endswith("/control"):
        core.command(payload, tick * 1_000_000)
    elif key:
        core.submit(key, payload, tick * 1_000_000)


def _run(core: SessionCore, events: list[tuple[int, str, bytes]], split: int | None = None) -> tuple[list[bytes], str | None, SessionCore]:
    """Outputs of driving ``core`` through ``events``; with ``split``, the core is replaced by one
    restored from its checkpoint at that tick (after the tick's advance, before its inputs)."""
    out: list[bytes] = []
    taken = None
    for tick, key, payload in events:
        if split is not None and taken is None and tick >= split:
            out += [k.encode() + m.SerializeToString() for k, m in advance(core, split - core.tick)]
            taken = core.checkpoint_json()
            core = SessionCore.from_checkpoint(core.config_toml(), S, taken)
        if core.tick < tick:
            out += [k.encode() + m.SerializeToString() for k, m in advance(core, tick - core.tick)]
        _apply(core, key, payload, tick)
    return out, taken, core


@pytest.fixture(scope="module")
def straight() -> tuple[list[bytes], SessionCore]:
    out, _, core = _run(SessionCore(default_config(2), S, PARAMS), _events())
    return out, core


# 37: early, both active; 205: during the kick; 330: trainee 2 stale; 400: trainee 2 released;
# 620: paused; 460: after the parameter change, with an Error pending on its throttle
@pytest.mark.parametrize("split", [37, 205, 330, 400, 460, 620])
def test_a_restored_core_goes_on_byte_for_byte(straight, split):
    expected, final = straight
    out, taken, core = _run(SessionCore(default_config(2), S, PARAMS), _events(), split)
    assert taken is not None and json.loads(taken)["tick"] == split
    assert len(out) == len(expected)
    first = next((i for i, (a, b) in enumerate(zip(out, expected)) if a != b), None)
    assert first is None, f"output {first} differs after a restore at tick {split}"
    assert core.checkpoint_json() == final.checkpoint_json()


def test_checkpoint_round_trips_and_names_live_changes():
    core = SessionCore(default_config(2), S, PARAMS)
    out, _, core = _run(core, [e for e in _events() if e[0] <= 470])
    text = core.checkpoint_json()
    again = SessionCore.from_checkpoint(core.config_toml(), S, text)
    assert again.checkpoint_json() == text
    assert again.cfg.sensor.dt1 == 0.03 != default_config(2).sensor.dt1
    state = json.loads(text)
    assert state["tick"] == core.tick and len(state["slots"]) == 2
    assert state["slots"][0]["accepted"] > 0
    assert state["error_pending"], "the script leaves an Error held back by its throttle at this tick"
    assert any(n > 0 for _, n in state["slots"][0]["rejected"])  # the NaN pose, counted


def test_a_checkpoint_differs_when_the_state_does():
    a = SessionCore(default_config(2), S, PARAMS)
    b = SessionCore(default_config(2), S, PARAMS)
    advance(a, 10)
    advance(b, 10)
    assert a.checkpoint_json() == b.checkpoint_json()
    advance(b, 1)
    assert a.checkpoint_json() != b.checkpoint_json()


def test_the_per_tick_path_restores_too():
    """A session with a real robot runs the readable per-tick physics (no flat state): same contract."""
    from pathlib import Path

    from cocarry.protocol import frames

    toml = (Path(__file__).parent.parent / "server" / "scenarios" / "real_robot.toml").read_text()

    def drive(core: SessionCore, ticks: range) -> list[bytes]:
        out = []
        for tick in ticks:
            if tick % 4 == 0:
                m = pb.MeasuredWrench(schema_version=1, session="lab", trainee="robot1", seq=tick + 1,
                                      wrench=frames.wrench_to_msg([5.0 * (tick % 9), 0, 1, 0, 0.1, 0]))  # fmt: skip
                core.submit(keys.measured_wrench_key("lab", "robot1"), m.SerializeToString(), tick * 1_000_000)
            out += [k.encode() + m.SerializeToString() for k, m in advance(core, 1)]
        return out

    straight = SessionCore.from_toml(toml, "lab")
    assert not straight.model.fused
    expected = drive(straight, range(120))
    first = SessionCore.from_toml(toml, "lab")
    head = drive(first, range(60))
    restored = SessionCore.from_checkpoint(first.config_toml(), "lab", first.checkpoint_json())
    assert head + drive(restored, range(60, 120)) == expected
    assert restored.checkpoint_json() == straight.checkpoint_json()


def test_a_restore_may_take_over_a_model_of_the_same_config():
    """A parallel replay's worker restores onto the model of its unused core (no second build): the
    same core, byte for byte; a model of another config (a live change since) is not taken."""
    out, _, core = _run(SessionCore(default_config(2), S, PARAMS), _events()[:40])
    text, config = core.checkpoint_json(), core.config_toml()
    spare = SessionCore(default_config(2), S, PARAMS)  # the session's first config
    built = SessionCore.from_checkpoint(config, S, text)
    taken = SessionCore.from_checkpoint(config, S, text, model=spare.model)
    assert taken.checkpoint_json() == built.checkpoint_json() == text
    assert (taken.model is spare.model) == (taken.cfg == spare.cfg)
    later, _, changed = _run(SessionCore(default_config(2), S, PARAMS), _events())  # past the dt1 change
    other = SessionCore.from_checkpoint(changed.config_toml(), S, changed.checkpoint_json(), model=SessionCore(default_config(2), S, PARAMS).model)
    assert other.model.cfg == changed.cfg and other.checkpoint_json() == changed.checkpoint_json()
    with pytest.raises(ValueError, match="another config"):
        SessionCore(changed.cfg, S, PARAMS, model=spare.model)
