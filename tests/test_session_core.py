"""SessionCore: pure, deterministic, tick-based (no Zenoh here; see test_runtime / test_bad_input)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from cocarry.server.config import TraineeConfig, default_config
from cocarry.server.session import SessionCore
from cocarry.server.config import CoreParams, parse_session_toml, session_toml
from cocarry.server.spatial import TransInv
from core_messages import advance, session_state

S = "unit"
FAST = CoreParams(release_timeout_s=0.1, stale_after_s=0.03)


def make_core(n: int = 2, params: CoreParams = FAST, real: bool = False) -> SessionCore:
    cfg = default_config(n_trainees=n)
    if real:
        trainees = list(cfg.trainees)
        trainees[1] = dataclasses.replace(trainees[1], role="real")
        cfg = dataclasses.replace(cfg, trainees=tuple(trainees))
    return SessionCore(cfg, S, params)


def proxy(core: SessionCore, i: int) -> np.ndarray:
    return core.state.proxy_T[i].copy()


def pose_bytes(trainee: str, seq: int, T: np.ndarray, client_time_ns: int = 0, session: str = S, **fields) -> bytes:
    msg = pb.HandlePose(
        schema_version=1, session=session, trainee=trainee, seq=seq, client_time_ns=client_time_ns,
        pose=frames.matrix_to_pose(T), tracking_valid=True,
    )
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg.SerializeToString()


def moved(T: np.ndarray, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += (dx, dy, dz)
    return out


def submit_pose(core: SessionCore, trainee: str, seq: int, T: np.ndarray, t_ns: int | None = None) -> pb.RecordedInput:
    t_ns = core.tick * 1_000_000 if t_ns is None else t_ns
    return core.submit(keys.handle_key(S, trainee), pose_bytes(trainee, seq, T, client_time_ns=t_ns), t_ns)


def wrenches(outputs, trainee: str) -> list[pb.WrenchOut]:
    return [m for k, m in outputs if isinstance(m, pb.WrenchOut) and m.trainee == trainee]


def errors(outputs) -> list[pb.Error]:
    return [m for _k, m in outputs if isinstance(m, pb.Error)]


def scripted_session(core: SessionCore) -> list[bytes]:
    """A fixed run: two trainees moving, one bad input, one command. Returns every output serialized."""
    base = [proxy(core, 0), proxy(core, 1)]
    out: list[bytes] = []
    for k in range(30):
        for i, name in enumerate(core.trainee_names):
            submit_pose(core, name, k + 1, moved(base[i], dx=0.002 * k * (1 if i == 0 else -0.5)))
        if k == 10:
            core.submit(keys.handle_key(S, "trainee1"), b"\x01\x02garbage", core.tick * 1_000_000)
        if k == 20:
            core.command(pb.Command(schema_version=1, session=S, kick=pb.Kick(wrench=frames.wrench_to_msg([50, 0, 0, 0, 0, 0]), duration=0.02)).SerializeToString(), core.tick * 1_000_000)
        out += [m.SerializeToString() for _k, m in advance(core, 11)]
    return out


def test_same_submits_give_identical_outputs_and_state():
    a, b = make_core(), make_core()
    out_a, out_b = scripted_session(a), scripted_session(b)
    assert len(out_a) > 100
    assert out_a == out_b
    assert a.state.equals(b.state)
    assert a.tick == b.tick == 330


def test_apply_recorded_replays_bit_for_bit():
    live = make_core()
    recorded: list[pb.RecordedInput] = []
    outputs: list[bytes] = []
    base = proxy(live, 0)
    for k in range(20):
        recorded.append(submit_pose(live, "trainee1", k + 1, moved(base, dy=0.003 * k)))
        if k == 5:
            _reply, rec = live.command(pb.Command(schema_version=1, set_parameter=pb.SetParameter(key="trainees.0.force_limit", value=300.0)).SerializeToString(), 7)
            recorded.append(rec)
        outputs += [m.SerializeToString() for _k, m in advance(live, 9)]
    replay = make_core()
    replayed: list[bytes] = []
    for rec in recorded:
        replayed += [m.SerializeToString() for _k, m in advance(replay, rec.apply_tick - replay.tick)]
        replay.apply_recorded(rec)
    replayed += [m.SerializeToString() for _k, m in advance(replay, live.tick - replay.tick)]
    assert replayed == outputs
    assert replay.cfg.trainees[0].force_limit == 300.0


def same_bytes(a, b) -> bool:
    return a.SerializeToString() == b.SerializeToString()


def check_built_with_checked_frames(core: SessionCore, m) -> None:
    """Every pose and wrench of output ``m`` is what the checked frames functions make of ``core.state``."""
    st, names = core.state, core.trainee_names
    if isinstance(m, pb.WrenchOut):
        i = names.index(m.trainee)
        assert same_bytes(m.wrench, frames.wrench_to_msg(st.wrench[i]))
        assert m.saturation == int(np.asarray(st.saturated[i], dtype=np.int64) @ [1, 2, 4, 8, 16, 32])
        assert m.HasField("proxy_command") == (i == 1)
        if m.HasField("proxy_command"):
            assert same_bytes(m.proxy_command, frames.matrix_to_pose(st.proxy_T[i]))
    elif isinstance(m, pb.SessionState):
        assert same_bytes(m.payload_pose, frames.matrix_to_pose(st.payload_T))
        assert same_bytes(m.payload_twist, frames.twist_to_msg(st.payload_V))
        assert same_bytes(m.team_wrench, frames.wrench_to_msg(core.model.team_wrench(st)))
        assert same_bytes(m.internal_wrench, frames.wrench_to_msg(core.model.internal_wrench(st)))
        for i, t in enumerate(m.trainees):
            assert same_bytes(t.proxy, frames.matrix_to_pose(st.proxy_T[i]))
            assert same_bytes(t.end_effector, frames.matrix_to_pose(st.ee_T[i]))
            assert same_bytes(t.handle, frames.matrix_to_pose(st.handle_T[i]))
            assert same_bytes(t.wrench, frames.wrench_to_msg(st.wrench[i]))


def test_outputs_carry_exactly_the_checked_frame_conversions():
    """Outputs are built with frames.fill_*_unchecked: byte for byte the checked conversions (VR and real robot)."""
    core = make_core(real=True)
    base = proxy(core, 0)
    checked: list = []
    for k in range(120):
        if k % 3 == 0:
            submit_pose(core, "trainee1", k + 1, moved(base, dx=0.004 * k / 3, dz=-0.003 * k / 3))
            measured = pb.MeasuredWrench(schema_version=1, seq=k + 1, wrench=frames.wrench_to_msg([90.0, -13.0 * k, 5.0, 0, 1.0, -2.0]))
            core.submit(keys.measured_wrench_key(S, "trainee2"), measured.SerializeToString(), core.tick * 1_000_000)
        for _key, m in advance(core, 1):  # one tick: every output describes the state after it
            check_built_with_checked_frames(core, m)
            checked.append(m)
    assert sum(isinstance(m, pb.SessionState) for m in checked) >= 7
    assert any(isinstance(m, pb.WrenchOut) and m.saturation for m in checked)  # the 90 N+ pushes saturate


def test_output_schedule_250hz_wrench_60hz_state():
    core = make_core()
    out = advance(core, 1000)
    for name in core.trainee_names:
        assert len(wrenches(out, name)) == 250
    states = [m for _k, m in out if isinstance(m, pb.SessionState)]
    assert len(states) == 60
    assert all(m.server_time_ns == 0 for _k, m in out if hasattr(m, "server_time_ns"))
    assert states[-1].tick == 1000 and states[0].trainees[0].status == pb.TRAINEE_STATUS_WAITING


def test_prompt_answer_on_the_tick_after_a_pose():
    core = make_core()
    advance(core, 1)  # tick 1: not a wrench tick
    submit_pose(core, "trainee1", 1, proxy(core, 0))
    out = advance(core, 1)
    w = wrenches(out, "trainee1")
    assert [m.tick for m in w] == [2] and w[0].answers_seq == 1
    assert wrenches(out, "trainee2") == []  # the other trainee keeps the 250 Hz schedule


def test_silent_trainee_is_released_with_zero_wrench():
    core = make_core()
    base = proxy(core, 0)
    for k in range(20):  # pull trainee 1 well away: a real wrench
        submit_pose(core, "trainee1", k + 1, moved(base, dx=-0.01 * k))
        advance(core, 11)
    held = wrenches(advance(core, 4), "trainee1")[-1]
    assert held.status in (pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE)
    assert abs(held.wrench.force.x) > 10.0
    out = advance(core, 150)  # silent for 0.15 s > the 0.1 s timeout
    statuses = [m.status for m in wrenches(out, "trainee1")]
    assert pb.TRAINEE_STATUS_STALE in statuses and statuses[-1] == pb.TRAINEE_STATUS_RELEASED
    assert frames.msg_to_wrench(wrenches(out, "trainee1")[-1].wrench).tolist() == [0.0] * 6
    assert core.status().trainees[0].status == pb.TRAINEE_STATUS_RELEASED
    assert session_state(core).trainees[0].status == pb.TRAINEE_STATUS_RELEASED


def resume_far_away(reanchor: bool) -> tuple[SessionCore, float]:
    """Hold, go silent past the timeout, come back 1.5 m away (tracker re-centred, seq restarted)."""
    core = make_core(params=dataclasses.replace(FAST, reanchor=reanchor))
    base = proxy(core, 0)
    for k in range(10):
        submit_pose(core, "trainee1", k + 1, base)
        advance(core, 11)
    advance(core, 150)
    assert core.slots[0].status == pb.TRAINEE_STATUS_RELEASED
    far = moved(base, dx=1.5)
    out = []
    for k in range(1, 11):
        assert submit_pose(core, "trainee1", k, far).accepted  # no jump / stale-seq rejection after a release
        out += advance(core, 11)
    resumed = wrenches(out, "trainee1")
    assert resumed[-1].status == pb.TRAINEE_STATUS_ACTIVE
    return core, max(float(np.abs(frames.msg_to_wrench(m.wrench)).max()) for m in resumed)


def test_resume_after_release_is_reanchored_without_a_jump():
    core, peak = resume_far_away(reanchor=True)
    np.testing.assert_allclose(core.state.handle_T[0], core.state.proxy_T[0], atol=1e-3)
    assert peak < 5.0, f"resume produced a wrench spike of {peak} N"
    _core, peak_without = resume_far_away(reanchor=False)
    assert peak_without > 100.0  # the same input without re-anchoring: the 1.5 m gap saturates


def test_extrapolation_is_bounded_then_held():
    core = make_core(params=dataclasses.replace(FAST, max_extrapolation_s=0.05, release_timeout_s=0.5))
    base = proxy(core, 0)
    for k in range(5):  # 0.9 m/s along y, 10 ms apart (client times)
        submit_pose(core, "trainee1", k + 1, moved(base, dy=0.009 * k), t_ns=k * 10_000_000)
        advance(core, 10)
    last_y = base[1, 3] + 0.009 * 4
    advance(core, 20)  # 30 ms after the last sample: still extrapolating
    y30 = core.state.handle_T[0][1, 3]
    advance(core, 60)  # 90 ms after: capped at 50 ms of extrapolation
    y90 = core.state.handle_T[0][1, 3]
    advance(core, 50)
    slot = core.slots[0]
    grip_shift = (slot.raw_T[:3, :3] @ slot.grip[:3, 3])[1]  # command = raw @ grip: the grasp offset, in the station frame
    assert y30 - grip_shift == pytest.approx(last_y + 0.9 * 0.029, abs=1e-6)
    assert y90 - grip_shift == pytest.approx(last_y + 0.9 * 0.05, abs=1e-6)
    assert core.state.handle_T[0][1, 3] == pytest.approx(y90)


def test_stale_and_out_of_order_sequence_rejected_and_counted():
    core = make_core()
    T = proxy(core, 0)
    assert submit_pose(core, "trainee1", 5, T).accepted
    dup = submit_pose(core, "trainee1", 5, T)
    older = submit_pose(core, "trainee1", 3, T)
    assert (dup.accepted, dup.rejection) == (False, pb.ERROR_STALE_SEQUENCE)
    assert (older.accepted, older.rejection) == (False, pb.ERROR_STALE_SEQUENCE)
    assert submit_pose(core, "trainee1", 6, T).accepted
    assert core.rejected_count("trainee1", pb.ERROR_STALE_SEQUENCE) == 2
    errs = errors(advance(core, 200))
    assert errs and errs[-1].code == pb.ERROR_STALE_SEQUENCE and errs[-1].count == 2 and errs[-1].trainee == "trainee1"
    report = core.status().trainees[0]
    assert {r.reason: r.count for r in report.rejected} == {"ERROR_STALE_SEQUENCE": 2}
    assert report.accepted == 2


def test_pose_jump_rejected_and_pose_held():
    core = make_core()
    T = proxy(core, 0)
    assert submit_pose(core, "trainee1", 1, T).accepted
    advance(core, 5)
    jump = submit_pose(core, "trainee1", 2, moved(T, dz=0.6))
    assert jump.rejection == pb.ERROR_POSE_JUMP
    small = submit_pose(core, "trainee1", 3, moved(T, dz=0.4))
    assert small.accepted
    assert core.rejected_count("trainee1", pb.ERROR_POSE_JUMP) == 1


def rotated(T: np.ndarray, rotvec, about_station: bool = False) -> np.ndarray:
    """``T`` turned by the rotation vector ``rotvec`` (rad) about its own origin: in its own frame
    (``R exp([w])``), or with ``about_station`` about station axes (``exp([w]) R``)."""
    out = T.copy()
    E = pin.exp3(np.asarray(rotvec, dtype=float))
    out[:3, :3] = E @ T[:3, :3] if about_station else T[:3, :3] @ E
    return out


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return frames.pose_to_matrix(pb.Pose(orientation=pb.Quaternion(w=q[0], x=q[1], y=q[2], z=q[3]), position=pb.Vec3()))[:3, :3]


@pytest.mark.parametrize("relative", ["yaw_90", "random"])
def test_the_grasp_is_fixed_in_the_hands_frame(relative: str):
    """A trainee grabs with the controller turned against the proxy (90° of yaw about the proxy's
    own z, or a random rotation), its tracker origin 0.4 m away. What this checks:

    1. at the grab the command is the held pose (the proxy): no jump;
    2. the hand moves 0.05 m along its own x axis (a station displacement d = 0.05 · R_hand x̂): the
       command moves by exactly d in the station frame and keeps its orientation. Expressed in
       the hand's frame that is (0.05, 0, 0), the hand's own displacement; in the proxy's frame
       it is R_proxyᵀ R_hand (0.05, 0, 0), i.e. (0, 0.05, 0) for the 90° yaw: along the proxy's
       own +y, not its x (the old ``anchor · raw`` moved it along the proxy's x, which is −y of
       a hand moving along station +x);
    3. the hand also moves 0.03 m along station +z: the command moves 0.03 m along station +z;
    4. the hand turns 0.3 rad about its own z: the handle turns with it, rigidly, about the hand
       (``hand⁻¹ · command`` is the same grasp offset at every pose);
    5. the physics' handle (the compiled ``raw · grip``) is the Python ``command_at`` each time.
    """
    core = make_core(params=dataclasses.replace(FAST, release_timeout_s=1.0))
    held = proxy(core, 0)
    R_rel = pin.exp3(np.array([0.0, 0.0, np.pi / 2])) if relative == "yaw_90" else random_rotation(np.random.default_rng(13))
    hand0 = np.eye(4)
    hand0[:3, :3] = held[:3, :3] @ R_rel
    hand0[:3, 3] = held[:3, 3] + [0.4, -0.3, 0.1]  # the tracker's origin is anywhere
    slot, dt = core.slots[0], core.cfg.dt

    def command(seq: int, hand: np.ndarray) -> np.ndarray:
        assert submit_pose(core, "trainee1", seq, hand).accepted
        cmd = slot.command_at(core.tick, dt, core.params)  # the tick of the pose: no extrapolation
        advance(core, 1)
        np.testing.assert_allclose(core.state.handle_T[0], cmd, rtol=0, atol=1e-12)  # 5.
        hand_used = frames.pose_to_matrix(frames.matrix_to_pose(hand))  # (as the wire carries it)
        np.testing.assert_allclose(TransInv(hand_used) @ cmd, slot.grip, rtol=0, atol=1e-12)  # the grasp offset
        advance(core, 10)
        return cmd

    c0 = command(1, hand0)
    np.testing.assert_allclose(c0, held, rtol=0, atol=1e-12)  # 1.
    d = 0.05 * hand0[:3, 0]
    c1 = command(2, moved(hand0, *d))
    np.testing.assert_allclose(c1[:3, 3] - c0[:3, 3], d, rtol=0, atol=1e-12)  # 2.
    np.testing.assert_allclose(c1[:3, :3], c0[:3, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(hand0[:3, :3].T @ (c1[:3, 3] - c0[:3, 3]), [0.05, 0.0, 0.0], atol=1e-12)
    in_proxy = held[:3, :3].T @ (c1[:3, 3] - c0[:3, 3])
    np.testing.assert_allclose(in_proxy, R_rel @ [0.05, 0.0, 0.0], atol=1e-12)
    if relative == "yaw_90":
        np.testing.assert_allclose(in_proxy, [0.0, 0.05, 0.0], atol=1e-12)
    c2 = command(3, moved(hand0, d[0], d[1], d[2] + 0.03))
    np.testing.assert_allclose(c2[:3, 3] - c1[:3, 3], [0.0, 0.0, 0.03], rtol=0, atol=1e-12)  # 3.
    hand3 = rotated(moved(hand0, d[0], d[1], d[2] + 0.03), [0.0, 0.0, 0.3])
    c3 = command(4, hand3)  # 4.
    np.testing.assert_allclose(c3, hand3 @ TransInv(hand0) @ held, rtol=0, atol=1e-9)
    np.testing.assert_allclose(c3[:3, :3], hand3[:3, :3] @ hand0[:3, :3].T @ held[:3, :3], atol=1e-9)


def test_a_rotation_flip_is_rejected_and_normal_turning_is_not():
    """At 90 Hz a hand turning at 3 rad/s (0.033 rad a sample, a radian in all) and at 30 Hz the
    same (0.1 rad a sample) are accepted; a 90° flip in one sample is rejected with
    ERROR_ROTATION_JUMP, counted once, announced with the angle and the limit, and leaves the
    held pose as it was (the next sample, turned on from the last accepted one, is accepted);
    a sample that jumps 0.6 m and flips is a POSE_JUMP (checked first)."""
    core = make_core(params=dataclasses.replace(FAST, release_timeout_s=1.0))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    hand = rotated(proxy(core, 0), [0.2, 0.1, -0.4])
    seq = 0
    for rate_hz, n in ((90, 30), (30, 10)):
        ticks = round(1000 / rate_hz)
        for _ in range(n):
            seq += 1
            assert submit_pose(core, "trainee1", seq, hand).accepted, (rate_hz, seq)
            advance(core, ticks)
            hand = rotated(hand, axis * 3.0 * ticks * core.cfg.dt)
    held = core.slots[0].raw_T.copy()
    flip = submit_pose(core, "trainee1", seq + 1, rotated(held, [np.pi / 2, 0.0, 0.0]))  # 90° from the last accepted
    assert (flip.accepted, flip.rejection) == (False, pb.ERROR_ROTATION_JUMP)
    assert core.rejected_count("trainee1", pb.ERROR_ROTATION_JUMP) == 1
    assert np.array_equal(core.slots[0].raw_T, held)
    both = submit_pose(core, "trainee1", seq + 2, moved(rotated(hand, [0.0, np.pi / 2, 0.0]), dz=0.6))
    assert both.rejection == pb.ERROR_POSE_JUMP
    assert submit_pose(core, "trainee1", seq + 3, hand).accepted  # from the last accepted: 0.1 rad on
    errs = [e for e in errors(advance(core, 200)) if e.code == pb.ERROR_ROTATION_JUMP]
    assert len(errs) == 1 and errs[0].count == 1 and errs[0].trainee == "trainee1"
    assert "turned 90" in errs[0].message and "limit 57.3°" in errs[0].message and "re-anchored" in errs[0].message
    report = core.status().trainees[0]
    assert {r.reason: r.count for r in report.rejected} == {"ERROR_ROTATION_JUMP": 1, "ERROR_POSE_JUMP": 1}


def test_the_rotation_jump_limit_is_a_finite_angle_up_to_pi():
    assert CoreParams().max_rotation_jump_rad == 1.0
    assert CoreParams(max_rotation_jump_rad=np.pi).max_rotation_jump_rad == np.pi
    for bad in (0.0, -0.5, 3.2, float("nan"), float("inf"), "1"):
        with pytest.raises(ValueError, match="runtime.max_rotation_jump_rad"):
            CoreParams(max_rotation_jump_rad=bad)
    assert CoreParams().with_value("max_rotation_jump_rad", 0.5).max_rotation_jump_rad == 0.5
    # with the limit at π nothing is a rotation jump (a rotation is at most π the short way)
    core = make_core(params=dataclasses.replace(FAST, max_rotation_jump_rad=np.pi))
    T = proxy(core, 0)
    assert submit_pose(core, "trainee1", 1, T).accepted
    assert submit_pose(core, "trainee1", 2, rotated(T, [0.0, 0.0, np.pi - 1e-9])).accepted


def test_unknown_trainee_wrong_role_and_session_mismatch():
    core = make_core(real=True)
    T = proxy(core, 0)
    unknown = core.submit(keys.handle_key(S, "mallory"), pose_bytes("mallory", 1, T), 0)
    assert unknown.rejection == pb.ERROR_UNKNOWN_TRAINEE
    assert core.rejected_count(None, pb.ERROR_UNKNOWN_TRAINEE) == 1
    wrong_role = core.submit(
        keys.measured_wrench_key(S, "trainee1"),
        pb.MeasuredWrench(schema_version=1, seq=1, wrench=frames.wrench_to_msg([1, 0, 0, 0, 0, 0])).SerializeToString(),
        0,
    )
    assert wrong_role.rejection == pb.ERROR_WRONG_ROLE
    pose_from_robot = core.submit(keys.handle_key(S, "trainee2"), pose_bytes("trainee2", 1, T), 0)
    assert pose_from_robot.rejection == pb.ERROR_WRONG_ROLE
    other_session = core.submit(keys.handle_key("elsewhere", "trainee1"), pose_bytes("trainee1", 1, T), 0)
    assert other_session.rejection == pb.ERROR_UNKNOWN_SESSION
    payload_says_other = core.submit(keys.handle_key(S, "trainee1"), pose_bytes("trainee1", 1, T, session="elsewhere"), 0)
    assert payload_says_other.rejection == pb.ERROR_UNKNOWN_SESSION
    assert core.rejected_count("trainee1", pb.ERROR_WRONG_ROLE) == 1
    assert core.rejected_count("trainee2", pb.ERROR_WRONG_ROLE) == 1
    codes = {e.code for e in errors(advance(core, 4))}
    assert {pb.ERROR_UNKNOWN_TRAINEE, pb.ERROR_WRONG_ROLE, pb.ERROR_UNKNOWN_SESSION} <= codes


def test_real_robot_measured_wrench_drives_payload_and_gets_proxy_command():
    core = make_core(real=True)
    msg = pb.MeasuredWrench(schema_version=1, seq=1, wrench=frames.wrench_to_msg([100.0, 0, 0, 0, 0, 0]))
    assert core.submit(keys.measured_wrench_key(S, "trainee2"), msg.SerializeToString(), 0).accepted
    out = advance(core, 40)
    w = wrenches(out, "trainee2")[-1]
    assert w.wrench.force.x == pytest.approx(100.0)
    assert w.HasField("proxy_command") and not wrenches(out, "trainee1")[-1].HasField("proxy_command")
    assert core.state.payload_V[0] > 0.0


def test_flood_is_rate_limited_per_trainee_and_errors_are_throttled():
    core = make_core()
    T = proxy(core, 0)
    accepted = 0
    # 100x nominal: 9 kHz for 0.5 s, i.e. 9 messages per 1 ms tick
    for tick in range(500):
        for j in range(9):
            seq = tick * 9 + j + 1
            accepted += submit_pose(core, "trainee1", seq, T, t_ns=tick * 1_000_000).accepted
        if tick % 100 == 0:
            submit_pose(core, "trainee2", tick + 1, proxy(core, 1))
        advance(core, 1)
    limited = core.rejected_count("trainee1", pb.ERROR_RATE_LIMITED)
    # allowance: burst 30 + 3 x 90 Hz x 0.5 s = 165 messages
    assert 150 <= accepted <= 170
    assert limited == 4500 - accepted
    assert core.rejected_count("trainee2", pb.ERROR_RATE_LIMITED) == 0
    assert core.status().trainees[1].accepted == 5
    # without throttling there would be ~4300 Errors; at most one per 0.1 s per (trainee, reason)
    out = advance(core, 200)
    flood_errors = [e for e in errors(out) if e.code == pb.ERROR_RATE_LIMITED]
    assert flood_errors and flood_errors[-1].count == limited


def test_honest_rate_not_limited_when_the_server_runs_behind():
    """Receive times (wall clock) refill the bucket too: a slow server does not punish a 90 Hz client."""
    core = make_core()
    T = proxy(core, 0)
    for k in range(300):  # 90 Hz of wall time, but only 2 ticks simulated per sample (server 5x slower)
        assert submit_pose(core, "trainee1", k + 1, T, t_ns=int(k * 1e9 / 90)).accepted
        advance(core, 2)


def test_commands_pause_resume_reset_parameter_kick_recording():
    core = make_core()

    def cmd(**action) -> pb.CommandReply:
        reply, rec = core.command(pb.Command(schema_version=1, session=S, **action).SerializeToString(), 0)
        assert rec.key == keys.control_key(S) and rec.accepted == reply.ok
        return reply

    assert cmd(kick=pb.Kick(wrench=frames.wrench_to_msg([400.0, 0, 0, 0, 0, 0]), duration=0.05)).ok
    advance(core, 60)
    assert core.state.payload_V[0] > 0.0
    assert cmd(pause=True).ok
    t_paused, tick_paused = core.state.time, core.tick
    out = advance(core, 20)
    assert core.tick == tick_paused + 20 and core.state.time == t_paused  # ticks go on, physics frozen
    assert wrenches(out, "trainee1")  # outputs continue while paused
    assert cmd(resume=True).ok
    advance(core, 1)
    assert core.state.time > t_paused
    reply = cmd(set_parameter=pb.SetParameter(key="sensor.dt1", value=0.04))
    assert reply.ok and core.cfg.sensor.dt1 == 0.04
    bad = cmd(set_parameter=pb.SetParameter(key="sensor.nope", value=1.0))
    assert not bad.ok and "sensor.nope" in bad.message
    assert not cmd(set_parameter=pb.SetParameter(key="sensor.dt1", value=-1.0)).ok
    assert not cmd(set_parameter=pb.SetParameter(key="dt", value=0.002)).ok
    assert cmd(set_parameter=pb.SetParameter(key="runtime.release_timeout_s", value=0.2)).ok
    assert core.params.release_timeout_s == 0.2
    assert cmd(reset=True).ok
    assert np.array_equal(core.state.payload_T, core.model.initial_state().payload_T)
    assert cmd(start_recording=True).ok and session_state(core).recording
    assert cmd(stop_recording=True).ok and not session_state(core).recording
    empty = cmd()
    assert not empty.ok and "no action" in empty.message
    reply, rec = core.command(b"\xff\xfe", 0)
    assert not reply.ok and rec.rejection == pb.ERROR_TRUNCATED
    assert core.rejected_count(None, pb.ERROR_BAD_COMMAND) >= 3


def test_join_checks_role_and_resets_sequence():
    core = make_core()
    T = proxy(core, 0)
    assert submit_pose(core, "trainee1", 100, T).accepted
    reply, rec = core.join(keys.join_key(S, "trainee1"), pb.Join(schema_version=1, role=pb.ROLE_VR_HANDLE).SerializeToString(), 0)
    assert reply.accepted and rec.accepted and "[runtime]" in reply.config_toml
    assert submit_pose(core, "trainee1", 1, T).accepted  # restarted client numbering accepted after a Join
    reply, _ = core.join(keys.join_key(S, "trainee2"), pb.Join(schema_version=1, role=pb.ROLE_REAL_ROBOT).SerializeToString(), 0)
    assert not reply.accepted and "ROLE_VR_HANDLE" in reply.reason
    reply, _ = core.join(keys.join_key(S, "nobody"), pb.Join(schema_version=1).SerializeToString(), 0)
    assert not reply.accepted and core.rejected_count(None, pb.ERROR_UNKNOWN_TRAINEE) == 1


def test_team_and_internal_wrench_in_state():
    core = make_core()
    base = [proxy(core, 0), proxy(core, 1)]
    for k in range(8):  # squeeze: both push toward the payload centre
        submit_pose(core, "trainee1", k + 1, moved(base[0], dx=0.004 * k))
        submit_pose(core, "trainee2", k + 1, moved(base[1], dx=-0.004 * k))
        advance(core, 11)
    state = session_state(core)
    mapped = [core.model.team_wrench(core.state), core.model.internal_wrench(core.state)]
    assert frames.msg_to_wrench(state.team_wrench).tolist() == mapped[0].tolist()
    internal = frames.msg_to_wrench(state.internal_wrench)
    assert internal.tolist() == mapped[1].tolist()
    assert abs(internal[0]) > 1.0  # a squeeze shows up as internal force along x


def test_session_toml_round_trip_with_runtime_table():
    cfg = default_config(n_trainees=3)
    params = CoreParams(wrench_every_ticks=2, release_timeout_s=1.0)
    cfg2, params2 = parse_session_toml(session_toml(cfg, params))
    assert params2 == params and cfg2.trainee_names == cfg.trainee_names
    core = SessionCore.from_toml(session_toml(cfg, params), S)
    assert len(wrenches(advance(core, 10), "trainee1")) == 5
    with pytest.raises(ValueError, match="runtime.extra"):
        parse_session_toml(session_toml(cfg, params) + "\n[runtime.extra]\n")  # a table is not a parameter
    with pytest.raises(ValueError, match="runtime"):
        CoreParams(release_timeout_s=-1)


def test_invalid_names_refused_at_construction():
    cfg = dataclasses.replace(default_config(1), trainees=(TraineeConfig(name="bad name"),))
    with pytest.raises(ValueError, match="trainee"):
        SessionCore(cfg, S)


@pytest.mark.parametrize("name", ["antagonism", "single", "real_robot", "team4"])
def test_shipped_scenarios_load_and_run(name):
    from cocarry.commands.demo import scenario_path

    core = SessionCore.from_toml(scenario_path(name).read_text(), S)
    out = advance(core, 8)
    assert len([m for _k, m in out if isinstance(m, pb.WrenchOut)]) == 2 * len(core.trainee_names)


def test_hands_moved_during_a_pause_are_regrabbed_on_resume():
    core = make_core(params=dataclasses.replace(FAST, release_timeout_s=1.0))
    base = proxy(core, 0)
    for k in range(5):
        submit_pose(core, "trainee1", k + 1, base)
        advance(core, 11)
    core.command(pb.Command(schema_version=1, pause=True).SerializeToString(), 0)
    for k in range(5, 10):  # the trainee walks 0.3 m away while paused
        assert submit_pose(core, "trainee1", k + 1, moved(base, dx=0.06 * (k - 4))).accepted
        advance(core, 11)
    core.command(pb.Command(schema_version=1, resume=True).SerializeToString(), 0)
    out = advance(core, 20)
    peak = max(float(np.abs(frames.msg_to_wrench(m.wrench)).max()) for m in wrenches(out, "trainee1"))
    assert peak < 5.0, peak


def test_team_and_internal_wrench_equal_their_definition():
    """The compiled team / internal wrench against the definition in numpy: Σ Ad(T_p,lc)ᵀ F_p, and half
    the summed magnitudes of each trainee's remainder from an equal share, signed like trainee 1's."""
    from cocarry.server.config import default_config
    from cocarry.server.physics import SessionModel

    rng = np.random.default_rng(11)
    for n in (1, 2, 3, 4):
        model = SessionModel(default_config(n))
        for _ in range(20):
            wrench = rng.normal(size=(n, 6)) * rng.choice([1e-6, 1.0, 300.0])
            mapped = np.einsum("kij,kj->ki", model.wrench_to_lc, wrench)
            remainder = mapped - mapped.mean(axis=0)
            team, internal = model.team_and_internal_wrench(wrench)
            np.testing.assert_allclose(team, mapped.sum(axis=0), rtol=1e-12, atol=1e-9)
            expected = 0.5 * np.abs(remainder).sum(axis=0) * np.where(remainder[0] < 0, -1.0, 1.0)
            np.testing.assert_allclose(internal, expected, rtol=1e-12, atol=1e-9)
    two = SessionModel(default_config(2))
    pushes = np.array([[50.0, 0, 0, 0, 0, 0], [-50.0, 0, 0, 0, 0, 0]])  # at the CoM: a pure squeeze along x
    team, internal = two.team_and_internal_wrench(np.linalg.solve(two.wrench_to_lc, pushes[:, :, None])[:, :, 0])
    assert np.allclose(team, 0.0, atol=1e-9) and np.isclose(internal[0], 50.0)


def test_the_bucket_refills_on_one_clock_so_jitter_does_not_add_up():
    """A flood whose receive times and ticks jitter against each other (ticks in bursts of 5,
    receive times smooth): the refill follows the receive times alone, so 0.5 s of 9 kHz gets
    burst + 3 x 90 Hz x 0.5 s, not the sum of the larger of the two clocks' steps."""
    core = make_core()
    T = proxy(core, 0)
    accepted = 0
    for k in range(4500):  # 9 kHz of wall time
        accepted += submit_pose(core, "trainee1", k + 1, T, t_ns=1_000_000_000 + int(k * 1e9 / 9000)).accepted
        if k % 45 == 44:
            advance(core, 5)  # the physics catches up 5 ms at a time
    assert 150 <= accepted <= 166, accepted  # 30 + 270 x 0.5 = 165 (+1 for the first)
