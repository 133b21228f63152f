"""Hardening (issue 15): no input kills or hangs the server, no NaN reaches a trainee, no outsider takes a session.

Real Zenoh on free loopback ports, real `cocarry serve` subprocesses where the point is the process
(exit codes, a busy machine); the SessionCore directly where the point is the arithmetic of many
values (every settable key × extreme values), since the core is what the server runs.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from cocarry.server.config import default_config
from cocarry.server.runtime import ServerConfig, SessionSpec, TrainingServer
from cocarry.server.session import SessionCore
from cocarry.server.config import CoreParams, session_toml
from core_messages import advance
from test_runtime import (
    COCARRY,
    PoseSender,
    endpoint,
    fast_session_toml,
    free_port,
    initial_proxy,
    query,
    rejected,
    status_of,
    trainee_report,
    wait_until,
    zenoh_client,
    zenoh_client_retry,
)

S = "hard"
EXTREMES = (0.0, -1.0, 1e-300, -1e-300, 1e300, -1e300, math.inf, -math.inf, math.nan, 5e-324, 1e308, 2.0**63, 2.0**64 + 1, 1e19)


def command(**action: object) -> bytes:
    return pb.Command(schema_version=keys.SCHEMA_VERSION, **action).SerializeToString()


def set_parameter(key: str, value: float) -> bytes:
    return command(set_parameter=pb.SetParameter(key=key, value=value))


def settable_keys(core: SessionCore) -> list[str]:
    """Every number a live set_parameter may name: each config leaf (a vector's components one by one,
    the trainees by index) and each [runtime] key, plus the spellings that must be refused."""
    out: list[str] = []

    def walk(node: object, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        elif isinstance(node, list):
            out.append(prefix[:-1])  # the vector itself: refused (a number is not a vector)
            for i, v in enumerate(node):
                walk(v, f"{prefix}{i}.")
        else:
            out.append(prefix[:-1])

    walk(core.cfg.to_dict(), "")
    out += [f"runtime.{k}" for k in CoreParams().to_dict()]
    return out


def finite_outputs(outputs: list) -> list[str]:
    """What of the published messages is not finite (empty: all finite)."""
    bad = []
    for key, msg in outputs:
        if isinstance(msg, pb.WrenchOut):
            values = [*frames.msg_to_wrench(msg.wrench), msg.sim_time]
        elif isinstance(msg, pb.SessionState):
            values = [*frames.pose_to_matrix(msg.payload_pose).ravel(), *frames.msg_to_twist(msg.payload_twist),
                      *frames.msg_to_wrench(msg.team_wrench), *frames.msg_to_wrench(msg.internal_wrench)]
            for t in msg.trainees:
                values += [*frames.msg_to_wrench(t.wrench), *frames.pose_to_matrix(t.proxy).ravel(),
                           *frames.pose_to_matrix(t.end_effector).ravel(), t.energy_balance_rate_w]
        else:
            continue
        if not all(math.isfinite(v) for v in values):
            bad.append(f"{type(msg).__name__} on {key}")
    return bad


class MovingTrainees:
    """Both trainees of a core send 90 Hz poses swaying round their grip (the physics has work to do)."""

    def __init__(self, core: SessionCore) -> None:
        self.core = core
        self.base = [core.model.hold_inputs(core.state).handle_T[i].copy() for i in range(len(core.slots))]
        self.seq = [0] * len(core.slots)

    def run(self, ticks: int) -> list:
        core, out = self.core, []
        end = core.tick + ticks
        while core.tick < end:
            now = 1_000_000_000 + core.tick * 1_000_000
            for i, name in enumerate(core.trainee_names):
                self.seq[i] += 1
                T = self.base[i].copy()
                T[:3, 3] += 0.15 * math.sin(core.tick * 0.004 + i) * np.array([1.0, 0.5, 0.2])
                msg = pb.HandlePose(schema_version=keys.SCHEMA_VERSION, session=S, trainee=name, seq=self.seq[i],
                                    client_time_ns=now, pose=frames.matrix_to_pose(T), tracking_valid=True)
                core.submit(keys.handle_key(S, name), msg.SerializeToString(), now)
            out += advance(core, min(11, end - core.tick))
        return out


# ---- 1. every Command value is validated like the config at load --------------------------
def test_state_rate_values_that_broke_the_loop_are_refused_over_zenoh():
    """5e-324 (ZeroDivisionError), 1e308 (OverflowError) and 1e-300 (an endless loop) against a real
    server with a trainee: each refused naming the bound, and the server keeps ticking and answering."""
    port = free_port()
    server = TrainingServer(ServerConfig(sessions=(SessionSpec(S, config_toml=fast_session_toml(release_timeout_s=5.0)),),
                                         listen=(endpoint(port),), server_id=f"hard-{port}"))
    server.start()
    try:
        z = zenoh_client(port)
        errors: list[pb.Error] = []
        sub = z.declare_subscriber(keys.error_key(S), lambda s: errors.append(pb.Error.FromString(s.payload.to_bytes())))
        with PoseSender(z, S, "trainee1", initial_proxy(2, 0)) as good:
            wait_until(lambda: len(good.answers) > 10, 10.0, "the trainee answered")
            for value in (5e-324, 1e308, 1e-300):
                reply = query(z, keys.control_key(S), pb.CommandReply, set_parameter("runtime.state_rate_hz", value), timeout=5.0)
                assert reply is not None and not reply.ok, (value, reply)
                assert "runtime.state_rate_hz must be in [0.1, 1e+09] Hz" in reply.message, reply.message
                before_tick = status_of(z, S).tick
                before = len(good.answers)
                wait_until(lambda: len(good.answers) > before + 20, 10.0, f"wrenches after state_rate_hz = {value!r}")
                wait_until(lambda: status_of(z, S).tick > before_tick + 100, 10.0, "the physics still ticking")
            assert server.loop_error is None
            wait_until(lambda: any(e.code == pb.ERROR_BAD_COMMAND and "state_rate_hz" in e.message for e in errors), 5.0,
                       "the refusal announced as ERROR_BAD_COMMAND")
            st = status_of(z, S)
            assert rejected(st, "ERROR_BAD_COMMAND") == 3
            assert not finite_outputs([("", w) for w in good.answers])
            # a value inside the bounds is taken, and the schedule follows it
            reply = query(z, keys.control_key(S), pb.CommandReply, set_parameter("runtime.state_rate_hz", 30.0), timeout=5.0)
            assert reply.ok, reply.message
        sub.undeclare()
        z.close()
    finally:
        server.stop()


@pytest.mark.parametrize("spelling", ["trainees.-1.force_limit", "trainees.+0.force_limit", "trainees.00.force_limit",
                                      "trainees.2.force_limit", "trainees.0.proxy.position", "trainees.0.proxy.position.3",
                                      "trainees.0.proxy.position.-1", "payload.size", "payload", "nosuch.key", "runtime.nosuch",
                                      "runtime.recording", "", ".", "sensor..dt1", "dt", "seed", "trainees.0.name"])
def test_odd_keys_are_refused(spelling):
    core = SessionCore(default_config(2), S)
    before = core.cfg, core.params
    reply, rec = core.command(set_parameter(spelling, 1.0), 0)
    assert not reply.ok and rec.rejection == pb.ERROR_BAD_COMMAND, (spelling, reply.message)
    assert (core.cfg, core.params) == before


def test_refusals_name_the_bound():
    core = SessionCore(default_config(2), S)
    cases = {
        ("payload.mass", 1e-300): "payload.mass must be in [0.1, 100000] kg",
        ("robot.estimate_mass", 1e6): "robot.estimate_mass must be in [0.5, 2]",
        ("trainees.0.proxy.position", 1.0): "names a 3-vector, not a number; set one component",
        ("runtime.wrench_every_ticks", 1e300): "runtime.wrench_every_ticks must be in [1, 1000] ticks",
        ("runtime.answer_promptly", 0.5): "runtime.answer_promptly is a flag: 0 (false) or 1 (true)",
        ("sensor.dt1", 1e-6): "sensor.dt1, dt2 and t3 must each be at least one physics step dt",
    }
    for (key, value), text in cases.items():
        reply, rec = core.command(set_parameter(key, value), 0)
        assert not reply.ok and rec.rejection == pb.ERROR_BAD_COMMAND and text in reply.message, (key, value, reply.message)
    reply, _ = core.command(set_parameter("trainees.0.proxy.position.1", 0.25), 0)
    assert reply.ok, reply.message
    assert core.cfg.trainees[0].proxy.position == (-1.0, 0.25, 0.0)


def test_a_toml_meets_the_same_bounds_as_a_command():
    from cocarry.server.config import parse_session_toml

    text = session_toml(default_config(2), CoreParams())
    with pytest.raises(ValueError, match=r"runtime.state_rate_hz must be in \[0.1, 1e\+09\] Hz"):
        parse_session_toml(text.replace("state_rate_hz = 60.0", "state_rate_hz = 1e-300"))
    with pytest.raises(ValueError, match=r"payload.mass must be in \[0.1, 100000\] kg"):
        parse_session_toml(text.replace("mass = 500.0", "mass = 1e-300"))


def test_extreme_values_for_every_settable_key_never_crash_hang_or_go_non_finite():
    """Every settable key (each vector component, the trainees by index, the [runtime] keys) set live to
    0, ±1e-300, ±1e300, ±inf, nan, denormals and huge integers on a session whose trainees move: each
    value is refused with ERROR_BAD_COMMAND naming its key, or taken, and then the session runs on
    with every output finite and the output guard never tripping."""
    keys_ = settable_keys(SessionCore(default_config(2), S))
    assert len(keys_) > 100 and "runtime.state_rate_hz" in keys_ and "robot.motor.gear.5" in keys_
    accepted, refused = [], 0
    for key in keys_:
        core = None
        for value in EXTREMES:
            if core is None:
                core = SessionCore(default_config(2), S)
                trainees = MovingTrainees(core)
                trainees.run(60)
                original = (core.cfg, core.params)
            reply, rec = core.command(set_parameter(key, value), 0)
            if not reply.ok:
                refused += 1
                assert rec.rejection == pb.ERROR_BAD_COMMAND, (key, value, reply.message)
                assert key.split(".")[-1] in reply.message or "not finite" in reply.message, (key, value, reply.message)
                assert (core.cfg, core.params) == original, (key, value)
                continue
            accepted.append((key, value))
            out = trainees.run(400)
            assert not finite_outputs(out), (key, value, finite_outputs(out)[:3])
            assert not core.paused, (key, value, [m.message for _, m in out if isinstance(m, pb.Error)])
            assert sum(isinstance(m, pb.WrenchOut) for _, m in out) >= 2 * 400 // core.params.wrench_every_ticks
            core = None  # the next value on a fresh session
    print(f"{len(keys_)} keys × {len(EXTREMES)} values: {len(accepted)} taken, {refused} refused")
    assert refused > len(accepted)


# ---- 3. a served session is never given up because of a message from outside -------------------
from test_router import Proc, START_TIMEOUT_S, server_tokens, start_router, start_serve, wait_served  # noqa: E402
from test_router import zenoh_client as router_client  # noqa: E402


def status_ids(z: zenoh.Session, session: str) -> list[str]:
    ids = []
    for reply in z.get(keys.status_key(session), target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0):
        if reply.ok is not None:
            ids.append(pb.Status.FromString(reply.ok.payload.to_bytes()).server_id)
    return sorted(ids)


@pytest.fixture
def held_session(tmp_path):
    """A router and `cocarry serve` holding session "held" (past its settling period)."""
    port = free_port()
    router, _ = start_router(tmp_path, port)
    server = start_serve(tmp_path, port, "held", "srv-held")
    try:
        wait_served(port, "held", server)
        time.sleep(3.5)  # past settle_s: the session is held
        yield port, server, tmp_path
    finally:
        server.stop(expect_rc=None)
        router.stop()


def test_a_forged_claim_query_and_a_forged_token_leave_the_session_served(held_session):
    port, server, _ = held_session
    with router_client(port) as z:
        errors: list[pb.Error] = []
        sub = z.declare_subscriber(keys.error_key("held"), lambda s: errors.append(pb.Error.FromString(s.payload.to_bytes())))
        forged = json.dumps({"claimed_ns": 1, "server_id": "0"}).encode()
        replies = list(z.get(keys.server_token_key("srv-held", "held"), attachment=forged, timeout=5.0))
        assert any(r.ok is not None for r in replies)  # it answers the question, and that is all
        token = z.liveliness().declare_token(keys.server_token_key("0", "held"))
        # a claim queryable behind the forged token, answering with the earliest claim there can be
        fake = z.declare_queryable(keys.server_token_key("0", "held"),
                                   lambda q: q.reply(q.key_expr, b"", attachment=forged), complete=True)
        for _ in range(3):  # the same forgery again, now with a token behind it
            list(z.get(keys.server_token_key("srv-held", "held"), attachment=forged, timeout=5.0))
        wait_until(lambda: any("claims session 'held' too" in e.message for e in errors), 15.0, "the conflict announced")
        time.sleep(3.0)  # a step-down took about a second before (issue 15)
        assert server.popen.poll() is None, server.stderr()
        assert status_ids(z, "held") == ["srv-held"]
        assert keys.server_token_key("srv-held", "held") in server_tokens(z, "held")
        assert "keeps serving it" in server.stderr()
        token.undeclare()
        fake.undeclare()
        sub.undeclare()


def _cpu_burner() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@pytest.mark.timeout(1800)
def test_a_second_server_is_refused_every_time_even_under_load(held_session):
    """20 times in a row, with a process burning a CPU beside: the newcomer exits 3 with the refusal, the
    holder keeps the session."""
    port, server, tmp = held_session
    burner = _cpu_burner()
    outcomes = []
    try:
        for rep in range(20):
            dup = start_serve(tmp, port, "held", f"srv-dup{rep}")
            try:
                rc = dup.popen.wait(timeout=START_TIMEOUT_S + 15)
            except subprocess.TimeoutExpired:
                rc = None
            text = dup.stderr()
            dup.stop(expect_rc=None)
            outcomes.append("refused at start" if "no session left" not in text else "refused after serving")
            assert rc == 3, f"round {rep}: the second server was not refused (rc={rc}): {text}"
            assert "session 'held' is already served by another server" in text and "srv-held" in text, text
            assert server.popen.poll() is None, server.stderr()
    finally:
        burner.kill()
        burner.wait()
    print("second servers:", {o: outcomes.count(o) for o in set(outcomes)})
    with router_client(port) as z:
        assert status_ids(z, "held") == ["srv-held"]
        assert server_tokens(z, "held") == [keys.server_token_key("srv-held", "held")]


# ---- 4. a Join never refills the rate bucket -------------------------------------------------------
def test_a_join_every_25_poses_does_not_buy_more_than_the_rate_limit():
    """Flood poses as fast as this process can, with a Join every 25: the server accepts no more than
    its limit (3 × 90 Hz) over the time it ran plus one burst; before the fix a Join refilled the bucket
    (1,817 poses/s accepted against 270/s)."""
    port = free_port()
    server = TrainingServer(ServerConfig(sessions=(SessionSpec(S, config_toml=fast_session_toml(release_timeout_s=5.0)),),
                                         listen=(endpoint(port),), server_id=f"join-{port}"))
    server.start()
    try:
        z = zenoh_client(port)
        pub = z.declare_publisher(keys.handle_key(S, "trainee1"), express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        T = initial_proxy(2, 0)
        join = pb.Join(schema_version=keys.SCHEMA_VERSION, session=S, trainee="trainee1", role=pb.ROLE_VR_HANDLE).SerializeToString()
        assert query(z, keys.join_key(S, "trainee1"), pb.JoinReply, join, timeout=5.0).accepted
        before = trainee_report(status_of(z, S), "trainee1").accepted
        start = time.monotonic()
        seq, joins = 0, 0
        while time.monotonic() - start < 3.0:
            for _ in range(25):
                seq += 1
                msg = pb.HandlePose(schema_version=1, session=S, trainee="trainee1", seq=seq, client_time_ns=time.time_ns(),
                                    pose=frames.matrix_to_pose(T), tracking_valid=True)
                pub.put(msg.SerializeToString())
            answer = query(z, keys.join_key(S, "trainee1"), pb.JoinReply, join, timeout=5.0)  # None: the join was rate-limited
            joins += answer is not None and answer.accepted
        time.sleep(0.5)
        elapsed = time.monotonic() - start
        report = trainee_report(status_of(z, S), "trainee1")
        accepted = report.accepted - before
        params = CoreParams()
        limit = params.rate_limit_factor * params.nominal_rate_hz * elapsed + params.burst
        print(f"{seq} poses and {joins} joins in {elapsed:.2f} s: {accepted} accepted (limit {limit:.0f}), "
              f"{rejected(report, 'ERROR_RATE_LIMITED')} rate-limited")
        assert joins >= 10 and seq > limit * 1.5, "the flood was too slow to test the limit"
        assert accepted <= limit, (accepted, limit)
        assert rejected(report, "ERROR_RATE_LIMITED") > 0
        pub.undeclare()
        z.close()
    finally:
        server.stop()


# ---- 6. publisher loss counted on the client side -------------------------------------------------
def test_scripted_trainee_counts_what_its_publisher_lost():
    from cocarry.clients.scripted import ScriptedTrainee, ScriptedTraineeConfig

    port = free_port()
    server = TrainingServer(ServerConfig(sessions=(SessionSpec(S, config_toml=fast_session_toml()),),
                                         listen=(endpoint(port),), server_id=f"loss-{port}"))
    server.start()
    try:
        stats = ScriptedTrainee(ScriptedTraineeConfig(S, "trainee1", duration=1.0, connect=(endpoint(port),))).run()
        summary = stats.summary()
        assert summary["sent"] > 40 and summary["received_by_server"] is not None
        assert summary["publisher_lost"] == summary["sent"] - summary["received_by_server"] >= 0
        assert summary["publisher_lost"] <= summary["sent"] // 20, summary
        # the same count from the SDK; a pose that never leaves (published to nobody: another key) is lost
        from cocarry.clients.sdk import TraineeClient

        with TraineeClient(S, "trainee2", [endpoint(port)]) as client:
            client.start_delivery_count(timeout=5.0)
            T = initial_proxy(2, 1)
            for _ in range(20):
                client.publish_pose(T)
                time.sleep(0.012)
            client.sent += 5  # five more "sent" that the server never sees: they must show as lost
            count = client.delivery(settle_s=3.0)
            assert count["sent"] == 25 and count["received_by_server"] == 20 and count["lost"] == 5, count
    finally:
        server.stop()


# ---- 2. the output guard ----------------------------------------------------------------------
def test_guard_at_the_core_boundary_a_non_finite_state_is_never_published():
    """The physics state made non-finite between two ticks (as a bug in a kernel would): nothing of it is
    published, the session pauses itself with an Error naming the cause, and a reset brings it back."""
    core = SessionCore(default_config(2), S)
    trainees = MovingTrainees(core)
    trainees.run(100)
    flat = core._flat.copy()
    flat[core.model.flat_offsets["payload_V"]] = math.nan  # the payload's speed: NaN
    core._flat, core._state = flat, None
    out = trainees.run(200)
    assert not finite_outputs([o for o in out if not isinstance(o[1], pb.SessionState)])
    errors = [m for _, m in out if isinstance(m, pb.Error)]
    assert core.paused and errors and "output guard: the physics state or a wrench is not finite" in errors[0].message, errors
    assert "session paused, send reset" in errors[0].message
    reply, _ = core.command(command(reset=True), 0)
    assert reply.ok
    reply, _ = core.command(command(resume=True), 0)
    assert reply.ok and not core.paused
    out = trainees.run(300)
    assert not core.paused and not finite_outputs(out)
    assert sum(isinstance(m, pb.WrenchOut) for _, m in out) > 100


@pytest.mark.parametrize("spoil, said", [
    (None, None),
    ("state_nan", "not finite"), ("wrench_inf", "not finite"), ("wrench_over", "outside its box"),
    ("far", "m from the station origin"), ("fast", "m/s (envelope"), ("spinning", "rad/s (envelope"),
])  # fmt: skip
def test_the_guard_names_each_way_out(spoil: str | None, said: str | None):
    """The guard's compiled test (kernels.outputs_within) and its description agree on every way out."""
    from cocarry.server.config import OUTPUT_ENVELOPE as env
    from cocarry.server.layout import STATE

    core = SessionCore(default_config(2), S)
    MovingTrainees(core).run(60)
    flat, wrenches = core._flat.copy(), np.zeros((3, 2, 6))
    wrenches[1, 1] = 0.5 * core._wrench_bound[1]
    views = STATE.views(flat, n=2)
    if spoil == "state_nan":
        views.payload_T[1, 1] = math.nan
    elif spoil == "wrench_inf":
        wrenches[2, 0, 4] = -math.inf
    elif spoil == "wrench_over":
        wrenches[0, 1, 2] = 1.01 * core._wrench_bound[1, 2]
    elif spoil == "far":
        views.payload_T[:3, 3] = (0.0, 1.01 * env["position_m"], 0.0)
    elif spoil == "fast":
        views.payload_V[:3] = (0.0, 0.0, -1.01 * env["speed_m_s"])
    elif spoil == "spinning":
        views.payload_V[3:] = (0.8 * env["spin_rad_s"], 0.8 * env["spin_rad_s"], 0.0)
    fault = core._output_fault(flat, wrenches)
    assert (fault is None) if said is None else (fault is not None and said in fault), fault


def test_guard_a_session_driven_out_of_its_envelope_pauses_itself_and_the_others_go_on():
    """A real path: a 1e5 N kick for 10 s (accepted) would send the payload off at 2,000 m/s. The session
    pauses itself before publishing a state beyond the envelope's 50 m/s, says why on its error key; the
    instructor resets; the other session of the same server is served all along."""
    port = free_port()
    specs = (SessionSpec("kicked", config_toml=fast_session_toml(release_timeout_s=5.0)),
             SessionSpec("calm", config_toml=fast_session_toml(release_timeout_s=5.0)))
    server = TrainingServer(ServerConfig(sessions=specs, listen=(endpoint(port),), server_id=f"guard-{port}"))
    server.start()
    try:
        z = zenoh_client(port)
        errors: list[pb.Error] = []
        states: list[pb.SessionState] = []
        subs = [z.declare_subscriber(keys.error_key("kicked"), lambda s: errors.append(pb.Error.FromString(s.payload.to_bytes()))),
                z.declare_subscriber(keys.state_key("kicked"), lambda s: states.append(pb.SessionState.FromString(s.payload.to_bytes())))]
        with PoseSender(z, "calm", "trainee1", initial_proxy(2, 0)) as calm:
            wait_until(lambda: len(calm.answers) > 10, 10.0, "the calm session answering")
            kick = pb.Kick(wrench=frames.wrench_to_msg([1e5, 0, 0, 0, 0, 0]), duration=10.0)
            reply = query(z, keys.control_key("kicked"), pb.CommandReply, command(session="kicked", kick=kick), timeout=5.0)
            assert reply is not None and reply.ok, reply
            err = wait_until(lambda: next((e for e in errors if "output guard" in e.message), None), 10.0, "the guard's Error")
            assert "envelope 50 m/s" in err.message and "session paused" in err.message, err.message
            wait_until(lambda: status_of(z, "kicked").paused, 5.0, "the kicked session paused")
            n = len(calm.answers)
            wait_until(lambda: len(calm.answers) > n + 50, 10.0, "the calm session still served")
            speeds = [math.dist((0, 0, 0), frames.msg_to_twist(st.payload_twist)[:3]) for st in states]
            assert max(speeds) <= 50.0, max(speeds)
            assert query(z, keys.control_key("kicked"), pb.CommandReply, command(session="kicked", reset=True), timeout=5.0).ok
            assert query(z, keys.control_key("kicked"), pb.CommandReply, command(session="kicked", resume=True), timeout=5.0).ok
            wait_until(lambda: not status_of(z, "kicked").paused, 5.0, "the kicked session running again")
            assert server.loop_error is None
            assert all(np.all(np.isfinite(frames.msg_to_wrench(w.wrench))) for w in calm.answers)
        for sub in subs:
            sub.undeclare()
        z.close()
    finally:
        server.stop()


# ---- 5. queries off the physics thread, rate-limited; inputs limited before they cost the loop -------
def test_a_query_flood_is_rate_limited_and_the_trainee_keeps_being_answered():
    port = free_port()
    server = TrainingServer(ServerConfig(sessions=(SessionSpec(S, config_toml=fast_session_toml(release_timeout_s=5.0)),),
                                         listen=(endpoint(port),), server_id=f"queries-{port}"))
    server.start()
    try:
        z = zenoh_client(port)
        with PoseSender(z, S, "trainee1", initial_proxy(2, 0)) as good:
            wait_until(lambda: len(good.answers) > 10, 10.0, "the trainee answered")
            handlers = [z.get(keys.status_key(S), timeout=5.0) for _ in range(600)]  # at once, none waited for
            handlers += [z.get(keys.config_key(S), timeout=5.0) for _ in range(200)]
            ok = errors = 0
            for h in handlers:
                for reply in h:
                    ok += reply.ok is not None
                    errors += reply.err is not None and b"rate limited" in reply.err.payload.to_bytes()
            rate = server.config.query_rate_hz
            assert errors > 0 and ok >= rate, (ok, errors)
            assert ok + errors == len(handlers)  # every query answered, one way or the other
            n = len(good.answers)
            wait_until(lambda: len(good.answers) > n + 20, 10.0, "the trainee still answered")
            st = wait_until(lambda: status_of(z, S), 5.0, "a status once the flood is over")
            assert rejected(st, "QUERY_RATE_LIMITED") == errors
            assert server.loop_error is None
        z.close()
    finally:
        server.stop()


def test_security_init_writes_per_trainee_downsampling_and_a_size_filter(tmp_path):
    out = tmp_path / "site"
    rc = subprocess.run([*COCARRY, "security", "init", "--out", str(out), "--session", "room", "--trainees", "3", "--json"],
                        capture_output=True, text=True, timeout=120)
    assert rc.returncode == 0, rc.stderr
    from cocarry.server import security

    conf = security.zenoh_config(json.loads((out / "router.json5").read_text()))  # a config Zenoh itself accepts
    down = json.loads(conf.get_json("downsampling"))
    rules = {r["key_expr"]: r["freq"] for block in down for r in block["rules"]}
    assert rules == {keys.handle_key("room", f"trainee{i}"): 8 * 270.0 for i in (1, 2, 3)}
    (size,) = json.loads(conf.get_json("low_pass_filter"))
    assert size["size_limit"] == 8192 and sorted(size["key_exprs"]) == sorted(rules)
    # the server adds the same limits to its own session
    srv = TrainingServer(ServerConfig(sessions=(SessionSpec("room", n_trainees=3),), server_id="dsmp", downsample_inputs=True))
    own = json.loads(srv._zenoh_config().get_json("downsampling"))
    assert {r["key_expr"] for block in own for r in block["rules"]} == set(rules)
    plain = TrainingServer(ServerConfig(sessions=(SessionSpec("room", n_trainees=3),), server_id="plain"))
    assert json.loads(plain._zenoh_config().get_json("downsampling")) == []  # off by default: every input counted


# ---- 7. the attack bench -----------------------------------------------------------------------
@pytest.mark.timeout(900)
def test_bench_attack_small_run_json_shape_and_no_crash():
    run = subprocess.run([*COCARRY, "bench", "attack", "--seconds", "1", "--fuzz", "2000", "--flood-factor", "10", "--json"],
                         capture_output=True, text=True, timeout=800)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout)
    for phase in ("baseline", "attack", "after"):
        lat = result[phase]["honest_latency_ms"]
        assert set(lat) >= {"n", "p50", "p99"} and lat["n"] > 0, (phase, lat)
        assert isinstance(result[phase]["tick_overruns"], int)
    assert result["attacker"]["fuzz_inputs"] + result["attacker"]["fuzz_queries"] == 2000
    assert result["attacker"]["flood_sent"] > 0
    assert set(result["rss_mb"]) == {"before", "after", "growth"} and result["rss_mb"]["before"] > 0
    assert result["crashes"] == 0 and result["server_alive_at_end"] and result["server_tracebacks"] == 0, result.get("server_first_traceback")
    assert result["server_counted"]["trainee2:ERROR_RATE_LIMITED"] > 0
