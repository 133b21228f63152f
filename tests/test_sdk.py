"""The client SDK against a real Zenoh responder on a free loopback port.

`LoopbackResponder` is a small protocol-faithful stand-in for the server (real
Zenoh session, real queryables, liveliness, codec validation and sequence
checks) so the SDK is tested on the wire without the physics. It echoes one
WrenchOut per accepted HandlePose (a spring pulling the handle back to where
it started) and publishes SessionState at 60 Hz. test_examples.py reuses it
when the real server is not available.
"""

from __future__ import annotations

import collections
import contextlib
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from cocarry.clients.sdk import ProtocolError, ServerUnavailable, TraineeClient
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import codec, frames, keys

SPRING_N_PER_M = 100.0
HOLD_POSITION = np.array([0.5, 0.0, 1.0])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def cocarry_serve(session: str, *extra: str) -> Iterator[str]:
    """A real `cocarry serve` subprocess on a free loopback port; yields its endpoint once it answers."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cocarry.commands.cli", "serve", "--listen", ep, "--session", session, "--no-record", *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 60.0
        while True:  # ready when it answers a status query
            assert proc.poll() is None, f"cocarry serve exited early: {proc.stderr.read() if proc.stderr else ''}"
            try:
                with TraineeClient(session, "probe", [ep], role=pb.ROLE_INSTRUCTOR) as probe:
                    probe.query_status(timeout=1.0)
                break
            except ServerUnavailable:
                assert time.monotonic() < deadline, "cocarry serve did not answer within 60 s"
                time.sleep(0.1)
        yield ep
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=20) == 0, "cocarry serve did not stop cleanly on SIGTERM"
        finally:
            if proc.poll() is None:
                proc.kill()


class LoopbackResponder:
    """Answers the cocarry protocol for one session on tcp/127.0.0.1:<port>."""

    def __init__(self, session: str, trainees: dict[str, int], port: int | None = None, state_hz: float = 60.0) -> None:
        self.session = session
        self.trainees = dict(trainees)  # name -> pb.Role
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.state_period = 1.0 / state_hz
        self.lock = threading.Lock()
        self.received: list[pb.HandlePose] = []
        self.measured: list[pb.MeasuredWrench] = []
        self.commands: list[pb.Command] = []
        self.presence_events: list[tuple[str, str]] = []  # (trainee, "PUT" | "DELETE")
        self.present: set[str] = set()
        self.last_seq: dict[str, int] = {}
        self.error_counts: collections.Counter[tuple[str, int]] = collections.Counter()
        self.paused = False
        self.tick = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.z: zenoh.Session | None = None

    def __enter__(self) -> LoopbackResponder:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", f'["{self.endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.z = zenoh.open(conf)
        s = self.session
        self._entities = [
            self.z.declare_subscriber(keys.all_handles(s), self._on_handle),
            self.z.declare_subscriber(keys.all_measured_wrenches(s), self._on_measured),
            self.z.declare_queryable(keys.all_joins(s), self._on_join),
            self.z.declare_queryable(keys.status_key(s), self._on_status),
            self.z.declare_queryable(keys.config_key(s), self._on_config),
            self.z.declare_queryable(keys.control_key(s), self._on_control),
            self.z.liveliness().declare_subscriber(keys.all_presence(s), self._on_presence, history=True),
            self.z.liveliness().declare_token(keys.server_token_key("loopback", s)),
        ]
        self._thread = threading.Thread(target=self._publish_state, name="responder-state", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()  # also tells late callbacks that put errors are expected
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for e in reversed(self._entities):
            e.undeclare()
        assert self.z is not None
        self.z.close()

    def _put(self, key: str, payload: bytes) -> None:
        # BLOCK: on a CPU-starved test box DROP loses samples, and these tests
        # check that every answer arrives
        assert self.z is not None
        try:
            self.z.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError:
            if not self._stop.is_set():  # closing: late callbacks may race the close
                raise

    # --- inputs -------------------------------------------------------------

    def _reject(self, trainee: str, rejection: codec.Rejection) -> None:
        with self.lock:
            self.error_counts[(trainee, rejection.code)] += 1
            count = self.error_counts[(trainee, rejection.code)]
        err = rejection.to_error(self.session, trainee, count)
        self._put(keys.error_key(self.session), err.SerializeToString())

    def _check(self, sample: zenoh.Sample, message_type: type, validate) -> object | None:  # noqa: ANN001
        parsed = keys.parse_trainee_key(str(sample.key_expr))
        assert parsed is not None
        trainee = parsed[1]
        if trainee not in self.trainees:
            self._reject(trainee, codec.Rejection(pb.ERROR_UNKNOWN_TRAINEE, f"no trainee {trainee!r}"))
            return None
        msg = codec.decode(message_type, sample.payload.to_bytes())
        if isinstance(msg, codec.Rejection):
            self._reject(trainee, msg)
            return None
        problem = validate(msg)
        if problem is not None:
            self._reject(trainee, problem)
            return None
        with self.lock:
            if msg.seq <= self.last_seq.get(trainee, 0):
                stale = True
            else:
                stale = False
                self.last_seq[trainee] = msg.seq
        if stale:
            self._reject(trainee, codec.Rejection(pb.ERROR_STALE_SEQUENCE, f"seq {msg.seq} not increasing"))
            return None
        return msg

    def _on_handle(self, sample: zenoh.Sample) -> None:
        msg = self._check(sample, pb.HandlePose, codec.validate_handle_pose)
        if msg is None:
            return
        with self.lock:
            self.received.append(msg)
            self.tick += 1
            tick = self.tick
        position = frames.msg_to_vec3(msg.pose.position)
        force = -SPRING_N_PER_M * (position - HOLD_POSITION)
        out = pb.WrenchOut(
            schema_version=1,
            session=self.session,
            trainee=msg.trainee,
            tick=tick,
            sim_time=tick * 1e-3,
            answers_seq=msg.seq,
            answers_client_time_ns=msg.client_time_ns,
            server_time_ns=time.time_ns(),
            frame=f"proxy/{msg.trainee}",
            wrench=frames.wrench_to_msg(np.concatenate([force, [0.0, 0.0, 0.5]])),
            status=pb.TRAINEE_STATUS_ACTIVE,
        )
        self._put(keys.wrench_key(self.session, msg.trainee), out.SerializeToString())

    def _on_measured(self, sample: zenoh.Sample) -> None:
        msg = self._check(sample, pb.MeasuredWrench, codec.validate_measured_wrench)
        if msg is not None:
            with self.lock:
                self.measured.append(msg)

    def _on_presence(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_presence_key(str(sample.key_expr))
        if parsed is None:
            return
        trainee = parsed[1]
        with self.lock:
            self.presence_events.append((trainee, "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"))
            if sample.kind == zenoh.SampleKind.PUT:
                self.present.add(trainee)
                return
            self.present.discard(trainee)
        released = pb.WrenchOut(schema_version=1, session=self.session, trainee=trainee,
                                status=pb.TRAINEE_STATUS_RELEASED, wrench=frames.wrench_to_msg(np.zeros(6)))
        self._put(keys.wrench_key(self.session, trainee), released.SerializeToString())

    # --- queryables -------------------------------------------------------------

    def _on_join(self, query: zenoh.Query) -> None:
        msg = codec.decode(pb.Join, query.payload.to_bytes() if query.payload else b"")
        if isinstance(msg, codec.Rejection):
            reply = pb.JoinReply(schema_version=1, accepted=False, reason=f"{msg.name}: {msg.message}")
        elif msg.trainee not in self.trainees:
            reply = pb.JoinReply(schema_version=1, accepted=False,
                                 reason=f"unknown trainee {msg.trainee!r}; this session has {sorted(self.trainees)}")
        elif msg.role != self.trainees[msg.trainee]:
            reply = pb.JoinReply(schema_version=1, accepted=False, reason=f"{msg.trainee!r} has another role")
        else:
            reply = pb.JoinReply(schema_version=1, accepted=True, config_toml=self.config_toml())
        query.reply(query.key_expr, reply.SerializeToString())

    def config_toml(self) -> str:
        return f'session = "{self.session}"\n' + "".join(f'[[trainees]]\nname = "{t}"\n' for t in self.trainees)

    def _on_status(self, query: zenoh.Query) -> None:
        with self.lock:
            status = pb.Status(schema_version=1, session=self.session, server_id="loopback", tick=self.tick,
                               paused=self.paused)
            for name, role in self.trainees.items():
                rejected = [pb.RejectCount(reason=pb.ErrorCode.Name(code), count=n)
                            for (t, code), n in self.error_counts.items() if t == name]
                status.trainees.add(trainee=name, role=role, accepted=self.last_seq.get(name, 0), rejected=rejected)
        query.reply(query.key_expr, status.SerializeToString())

    def _on_config(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, pb.JoinReply(schema_version=1, accepted=True,
                                                 config_toml=self.config_toml()).SerializeToString())

    def _on_control(self, query: zenoh.Query) -> None:
        cmd = codec.decode(pb.Command, query.payload.to_bytes() if query.payload else b"")
        if isinstance(cmd, codec.Rejection):
            reply = pb.CommandReply(schema_version=1, ok=False, message=cmd.message)
        else:
            with self.lock:
                self.commands.append(cmd)
                action = cmd.WhichOneof("action")
                if action == "pause":
                    self.paused = True
                elif action == "resume":
                    self.paused = False
            ok = action != "set_parameter" or cmd.set_parameter.key.startswith("sensor.")
            reply = pb.CommandReply(schema_version=1, ok=ok, message=f"{action} done" if ok else "unknown key")
        query.reply(query.key_expr, reply.SerializeToString())

    def _publish_state(self) -> None:
        while not self._stop.wait(self.state_period):
            with self.lock:
                state = pb.SessionState(schema_version=1, session=self.session, tick=self.tick, paused=self.paused,
                                        server_time_ns=time.time_ns())
                for name, role in self.trainees.items():
                    hold = frames.position_quaternion_to_matrix(HOLD_POSITION, [1, 0, 0, 0])
                    status = pb.TRAINEE_STATUS_ACTIVE if name in self.present else pb.TRAINEE_STATUS_WAITING
                    state.trainees.add(trainee=name, role=role, status=status, handle=frames.matrix_to_pose(hold),
                                       proxy=frames.matrix_to_pose(hold), last_seq=self.last_seq.get(name, 0))
            self._put(keys.state_key(self.session), state.SerializeToString())

    # --- test helpers -------------------------------------------------------------

    def wait_until(self, predicate, timeout: float = 3.0) -> None:  # noqa: ANN001
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if predicate():
                    return
            time.sleep(0.005)
        raise AssertionError("responder condition not reached")


SESSION = "sdktest"


@pytest.fixture
def responder() -> Iterator[LoopbackResponder]:
    with LoopbackResponder(SESSION, {"alice": pb.ROLE_VR_HANDLE, "bob": pb.ROLE_VR_HANDLE,
                                     "robot": pb.ROLE_REAL_ROBOT}) as r:
        yield r


def client(r: LoopbackResponder, trainee: str = "alice", **kw: object) -> TraineeClient:
    return TraineeClient(SESSION, trainee, [r.endpoint], **kw)  # type: ignore[arg-type]


def test_join_accepts_configured_trainee_and_explains_refusals(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        reply = c.join(timeout=2.0)
        assert reply.accepted and 'name = "alice"' in reply.config_toml
    with client(responder, "zed") as c:
        reply = c.join(timeout=2.0)
        assert not reply.accepted and "unknown trainee 'zed'" in reply.reason
    with client(responder, "robot") as c:  # configured as a real robot, joins as VR
        assert not c.join(timeout=2.0).accepted


def test_pose_gets_an_answering_wrench_with_round_trip(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        c.join()
        sent = c.publish_pose([0.6, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])
        assert sent.seq == 1 and sent.schema_version == 1 and sent.tracking_valid
        w = c.wait_for_wrench(timeout=3.0, answering_seq=1)
        assert w.answers_seq == 1 and w.answers_client_time_ns == sent.client_time_ns
        np.testing.assert_allclose(frames.msg_to_wrench(w.wrench), [-10.0, 0, 0, 0, 0, 0.5], atol=1e-9)
        rtt = c.last_round_trip_s()
        assert rtt is not None and 0.0 < rtt < 3.0
        assert c.latest_wrench() == w == c.first_answer(1)
        assert c.first_answer(2) is None
        assert c.wrenches_received >= 1


def test_seq_strictly_increases_and_4x4_pose_is_accepted(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        c.join()
        T = frames.position_quaternion_to_matrix([0.5, 0.1, 1.0], [np.cos(0.2), 0.0, 0.0, np.sin(0.2)])
        for i in range(20):
            assert c.next_seq() == i + 1
            c.publish_pose(T)
        c.wait_for_wrench(timeout=3.0, answering_seq=20)
    seqs = [m.seq for m in responder.received]
    assert seqs == list(range(1, 21))
    np.testing.assert_allclose(frames.pose_to_matrix(responder.received[-1].pose), T, atol=1e-12)
    assert not responder.error_counts


def test_unity_client_converts_at_the_edge(responder: LoopbackResponder) -> None:
    s = np.sqrt(0.5)
    with client(responder, unity=True) as c:
        c.join()
        # Unity: 0.1 m to the right of the hold point, yawed 90 degrees (forward -> right)
        hold_u = frames.server_to_unity_vector(HOLD_POSITION)
        c.publish_pose(hold_u + [0.1, 0.0, 0.0], rotation_xyzw=[0.0, s, 0.0, s])
        c.wait_for_wrench(timeout=3.0, answering_seq=1)
        with pytest.raises(ValueError, match="rotation_xyzw"):
            c.publish_pose(hold_u, [1.0, 0.0, 0.0, 0.0])
        w_unity = c.latest_wrench_vector()
    got = responder.received[-1].pose
    np.testing.assert_allclose(frames.msg_to_vec3(got.position), HOLD_POSITION + [0.0, -0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(frames.msg_to_quaternion(got.orientation), [s, 0.0, 0.0, -s], atol=1e-12)
    # the spring pushes back to the left in Unity (-x) and the torque about server z reads about Unity -y
    np.testing.assert_allclose(w_unity, [-10.0, 0.0, 0.0, 0.0, -0.5, 0.0], atol=1e-9)


def test_presence_token_tracks_the_context_manager(responder: LoopbackResponder) -> None:
    with client(responder, "bob") as c:
        responder.wait_until(lambda: "bob" in responder.present)
        state = c.wait_for_state(timeout=3.0)
        assert state.session == SESSION
    responder.wait_until(lambda: "bob" not in responder.present)
    assert responder.presence_events[-2:] == [("bob", "PUT"), ("bob", "DELETE")]


def test_my_state_comes_from_the_state_broadcast(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        responder.wait_until(lambda: "alice" in responder.present)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            mine = c.my_state()
            if mine is not None and mine.status == pb.TRAINEE_STATUS_ACTIVE:
                break
            time.sleep(0.01)
        assert mine is not None and mine.status == pb.TRAINEE_STATUS_ACTIVE
        np.testing.assert_allclose(frames.msg_to_vec3(mine.handle.position), HOLD_POSITION)
        assert c.states_received >= 1


def test_instructor_queries_and_commands(responder: LoopbackResponder) -> None:
    with client(responder, "instructor", role=pb.ROLE_INSTRUCTOR) as c:
        assert c.pause().ok
        assert c.query_status().paused
        assert c.resume().ok
        assert not c.query_status().paused
        assert c.set_parameter("sensor.dt1", 0.04).ok
        refused = c.set_parameter("nonsense.key", 1.0)
        assert not refused.ok and refused.message == "unknown key"
        assert c.kick([10, 0, 0, 0, 0, 0], 0.1).ok
        assert 'session = "sdktest"' in c.query_config().config_toml
        with pytest.raises(RuntimeError, match="ROLE_VR_HANDLE"):
            c.publish_pose([0, 0, 0])
    actions = [cmd.WhichOneof("action") for cmd in responder.commands]
    assert actions == ["pause", "resume", "set_parameter", "set_parameter", "kick"]
    assert all(cmd.session == SESSION and cmd.schema_version == 1 for cmd in responder.commands)
    assert responder.commands[2].set_parameter.value == 0.04
    assert "instructor" not in {t for t, _ in responder.presence_events}  # no presence token


def test_real_robot_publishes_measured_wrench(responder: LoopbackResponder) -> None:
    with client(responder, "robot", role=pb.ROLE_REAL_ROBOT) as c:
        assert c.join().accepted
        for _ in range(3):
            c.publish_measured_wrench([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
        responder.wait_until(lambda: len(responder.measured) == 3)
        with pytest.raises(ValueError, match="ERROR_OUT_OF_RANGE"):
            c.publish_measured_wrench([1e6, 0, 0, 0, 0, 0])
    assert [m.seq for m in responder.measured] == [1, 2, 3]
    assert frames.msg_to_wrench(responder.measured[0].wrench).tolist() == [1.0, 2.0, 3.0, 0.1, 0.2, 0.3]


def test_bad_pose_is_caught_locally_or_reported_by_the_server(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        with pytest.raises(ValueError, match="ERROR_NON_UNIT_QUATERNION"):
            c.publish_pose([0.5, 0.0, 1.0], [2.0, 0.0, 0.0, 0.0])
        assert c.next_seq() == 1  # nothing was sent
        c.publish_pose([0.5, 0.0, 1.0], [2.0, 0.0, 0.0, 0.0], check=False)
        err = c.wait_for_error(timeout=3.0)
        assert err.code == pb.ERROR_NON_UNIT_QUATERNION and err.trainee == "alice" and err.count == 1
        c.publish_raw(b"\xff\xff\xff")
        err = c.wait_for_error(timeout=3.0, code=pb.ERROR_TRUNCATED)
        assert "truncated" in err.message
        assert c.latest_error() == err


def test_stale_sequence_is_rejected_on_the_wire(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        c.publish_pose([0.5, 0.0, 1.0])
        c.wait_for_wrench(timeout=3.0, answering_seq=1)
        replay = pb.HandlePose(schema_version=1, session=SESSION, trainee="alice", seq=1,
                               pose=pb.Pose(orientation=pb.Quaternion(w=1.0)))
        c.publish_raw(replay.SerializeToString())
        assert c.wait_for_error(timeout=3.0).code == pb.ERROR_STALE_SEQUENCE


def test_undecodable_server_output_is_counted_not_raised(responder: LoopbackResponder) -> None:
    with client(responder) as c:
        c.publish_pose([0.5, 0.0, 1.0])
        good = c.wait_for_wrench(timeout=3.0, answering_seq=1)
        assert responder.z is not None
        responder.z.put(keys.wrench_key(SESSION, "alice"), b"\xff\x01")
        responder.z.put(keys.wrench_key(SESSION, "alice"), pb.WrenchOut(schema_version=9).SerializeToString())
        deadline = time.monotonic() + 3.0
        while sum(c.rejected.values()) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert c.rejected == {"ERROR_TRUNCATED": 1, "ERROR_WRONG_SCHEMA_VERSION": 1}
        assert c.latest_wrench() == good


def test_release_on_leaving_reaches_the_wrench_key(responder: LoopbackResponder) -> None:
    with client(responder, "bob") as watcher:
        with client(responder, "bob", role=pb.ROLE_INSTRUCTOR):
            pass  # an instructor session with the same name does not touch presence
        assert watcher.latest_wrench() is None
    # the responder released bob when the token went away
    responder.wait_until(lambda: responder.presence_events[-1] == ("bob", "DELETE"))


def test_no_server_gives_a_clear_error() -> None:
    port = free_port()
    with pytest.raises(ServerUnavailable, match="cannot connect"):
        TraineeClient("nobody", "alice", [f"tcp/127.0.0.1:{port}"]).open()


def test_query_without_a_queryable_times_out_clearly(responder: LoopbackResponder) -> None:
    with TraineeClient("othersession", "alice", [responder.endpoint]) as c:
        with pytest.raises(ServerUnavailable, match="cocarry serve --session othersession"):
            c.join(timeout=0.3)
        with pytest.raises(TimeoutError, match="no WrenchOut"):
            c.wait_for_wrench(timeout=0.05)


def test_error_reply_becomes_protocol_error(responder: LoopbackResponder) -> None:
    assert responder.z is not None
    q = responder.z.declare_queryable(keys.status_key("broken"), lambda query: query.reply_err(b"disk on fire"))
    try:
        with TraineeClient("broken", "alice", [responder.endpoint], role=pb.ROLE_INSTRUCTOR) as c:
            with pytest.raises(ProtocolError, match="disk on fire"):
                c.query_status(timeout=2.0)
    finally:
        q.undeclare()


def test_concurrent_readers_get_whole_messages(responder: LoopbackResponder) -> None:
    """latest_wrench() returns copies: readers never see a message the callback is replacing."""
    with client(responder) as c:
        c.join()
        bad: list[str] = []
        stop = threading.Event()

        def reader() -> None:
            while not stop.is_set():
                w = c.latest_wrench()
                # fields of one message belong together: force.x encodes the seq it answers
                if w is not None and abs(w.wrench.force.x + 0.1 * (w.answers_seq - 1)) > 1e-9:
                    bad.append(str(w))

        threads = [threading.Thread(target=reader) for _ in range(3)]
        for t in threads:
            t.start()
        for i in range(200):
            c.publish_pose([0.5 + 0.001 * i, 0.0, 1.0])
        c.wait_for_wrench(timeout=3.0, answering_seq=200)
        stop.set()
        for t in threads:
            t.join()
        assert not bad
        assert c.latest_wrench().answers_seq == 200


def test_bad_names_and_roles_are_refused_before_connecting() -> None:
    with pytest.raises(ValueError, match="invalid trainee"):
        TraineeClient("demo", "a/b")
    with pytest.raises(ValueError, match="role"):
        TraineeClient("demo", "alice", role=99)


def test_docstring_examples_run() -> None:
    """Every docstring example of cocarry.clients.sdk is a test."""
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module("cocarry.clients.sdk"))
    assert result.attempted > 0 and result.failed == 0


# --- against the real server (`cocarry serve` subprocess) -------------------------

REAL = "sdkreal"


@pytest.fixture(scope="module")
def real_server() -> Iterator[str]:
    with cocarry_serve(REAL) as ep:
        yield ep


def reset_session(endpoint: str, session: str) -> str:
    """Reset a real server's session to its initial state (a pushed payload keeps drifting in weightlessness)."""
    with TraineeClient(session, "instructor", [endpoint], role=pb.ROLE_INSTRUCTOR) as instructor:
        assert instructor.reset().ok
    return endpoint


@pytest.fixture
def fresh_real(real_server: str) -> str:
    return reset_session(real_server, REAL)


def test_unity_motion_moves_the_server_handle_the_right_way(fresh_real: str) -> None:
    """Unity forward (+z) is server +x; a Unity yaw to the right is a rotation about server -z.

    The server re-anchors the first pose onto the held one, and the grasp is fixed in the hand's
    frame (the handle turns about the hand): the hand starts where the handle is, as a tracker
    calibrated to the station frame would put it, so the yaw swings nothing.
    """
    with TraineeClient(REAL, "trainee1", [fresh_real], unity=True) as c:
        assert c.join().accepted
        before = frames.pose_to_matrix(c.my_state(c.wait_for_state(3.0)).handle)
        start = frames.server_to_unity_vector(before[:3, 3])
        n = 30
        for k in range(n):
            yaw = 0.2 * k / (n - 1)
            c.publish_pose(start + [0.0, 0.0, 0.001 * k], rotation_xyzw=[0.0, np.sin(yaw / 2), 0.0, np.cos(yaw / 2)])
            time.sleep(1 / 90)
        c.wait_for_wrench(timeout=3.0, answering_seq=n)
        deadline = time.monotonic() + 3.0
        while (mine := c.my_state()) is None or mine.last_seq < n:
            assert time.monotonic() < deadline, "state never showed the last pose"
            time.sleep(0.01)
    after = frames.pose_to_matrix(mine.handle)
    moved = after[:3, 3] - before[:3, 3]
    # 29 mm forward, plus at most 50 ms of extrapolation at ~90 mm/s
    assert 0.025 < moved[0] < 0.04, moved
    assert np.abs(moved[1:]).max() < 1e-3, moved
    q = frames.matrix_to_quaternion(before[:3, :3].T @ after[:3, :3])
    assert np.abs(q[1:3]).max() < 1e-6 and q[3] < 0, q  # about -z only
    assert 0.18 < 2 * np.arcsin(-q[3]) < 0.27, q


def test_silence_releases_and_fresh_poses_resume(fresh_real: str) -> None:
    with TraineeClient(REAL, "trainee2", [fresh_real]) as c:
        assert c.join().accepted
        T = frames.pose_to_matrix(c.my_state(c.wait_for_state(3.0)).proxy)
        for _ in range(10):
            c.publish_pose(T)
            time.sleep(1 / 90)
        c.wait_for_wrench(timeout=3.0, answering_seq=10)
        # the first answer, not the latest: a descheduled test may read 30 ms later, when it is STALE
        assert c.first_answer(10).status == pb.TRAINEE_STATUS_ACTIVE
        silent_at = time.monotonic()
        deadline = silent_at + 5.0
        while (w := c.latest_wrench()).status != pb.TRAINEE_STATUS_RELEASED:
            assert time.monotonic() < deadline, "never released"
            time.sleep(0.005)
        assert time.monotonic() - silent_at > 0.4  # default release timeout 0.5 s
        assert frames.msg_to_wrench(w.wrench).tolist() == [0.0] * 6
        seq = c.publish_pose(T).seq
        c.wait_for_wrench(timeout=3.0, answering_seq=seq)
        assert c.first_answer(seq).status == pb.TRAINEE_STATUS_ACTIVE


def test_real_server_rejections_reach_the_sdk(fresh_real: str) -> None:
    with TraineeClient(REAL, "trainee1", [fresh_real]) as c:
        assert c.join().accepted
        T = frames.pose_to_matrix(c.my_state(c.wait_for_state(3.0)).proxy)
        c.publish_pose(T)
        c.publish_pose(T[:3, 3], [0.0, 0.0, 0.0, 0.0], check=False)
        assert c.wait_for_error(timeout=3.0).code == pb.ERROR_NON_UNIT_QUATERNION
        c.wait_for_wrench(timeout=3.0, answering_seq=1)
        replay = pb.HandlePose(schema_version=1, session=REAL, trainee="trainee1", seq=1,
                               pose=frames.matrix_to_pose(T), tracking_valid=True)
        c.publish_raw(replay.SerializeToString())
        err = c.wait_for_error(timeout=3.0)
        assert err.code == pb.ERROR_STALE_SEQUENCE and err.trainee == "trainee1"
        report = next(t for t in c.query_status().trainees if t.trainee == "trainee1")
        reasons = {r.reason for r in report.rejected}
        assert {"ERROR_NON_UNIT_QUATERNION", "ERROR_STALE_SEQUENCE"} <= reasons, reasons


def test_instructor_controls_the_real_server(fresh_real: str) -> None:
    with TraineeClient(REAL, "instructor", [fresh_real], role=pb.ROLE_INSTRUCTOR) as c:
        assert c.pause().ok
        deadline = time.monotonic() + 3.0
        while not c.wait_for_state(1.0).paused:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert c.query_status().paused
        assert c.resume().ok and not c.query_status().paused
        assert c.set_parameter("sensor.dt1", 0.03).ok
        bad = c.set_parameter("no.such.key", 1.0)
        assert not bad.ok and "no.such.key" in bad.message
        config = c.query_config().config_toml
        assert "[payload]" in config and 'name = "trainee1"' in config and "dt1 = 0.03" in config
