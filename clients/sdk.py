"""Python client SDK: one trainee (or instructor) talking to a cocarry server over Zenoh.

Example (server running with ``cocarry serve --session demo``)::

    import numpy as np
    from cocarry.clients.sdk import TraineeClient

    with TraineeClient("demo", "alice", ["tcp/127.0.0.1:7447"]) as client:
        reply = client.join(timeout=2.0)          # pb.JoinReply (config_toml inside)
        client.publish_pose(np.eye(4))            # 4x4 station-frame pose, or
        client.publish_pose([0.5, 0, 1], [1, 0, 0, 0])   # position + (w, x, y, z)
        wrench = client.wait_for_wrench(timeout=1.0)      # pb.WrenchOut
        print(client.last_round_trip_s())

Behind a secured router (``cocarry security init``), give the trainee's client
config, which holds its credentials and TLS settings::

    TraineeClient("lab", "trainee1", zenoh_config="site/clients/lab.trainee1.json5")

What the context manager does on entry: opens a Zenoh session (client mode by
default, multicast scouting off, connecting to ``connect``; or as the
``zenoh_config`` file says, with explicit ``connect``/``mode`` on top), declares the
presence liveliness token ``cocarry/v1/@presence/<session>/<trainee>`` (not for
instructors), a publisher on the trainee's input key (handle, or
measured_wrench for real robots) and subscribers on its wrench key, the session
state key and the error key. Received messages are decoded with
:mod:`cocarry.protocol.codec`, kept latest-wins behind a lock; undecodable ones
are counted in :attr:`TraineeClient.rejected`, never raised in Zenoh's threads.

Clock: ``client_time_ns`` is ``time.time_ns()`` (Unix epoch, wall clock), so it
is comparable with the server's ``server_time_ns`` when both clocks are synced
(same machine, NTP/PTP); the round trip uses only this process's clock.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np
import zenoh
from google.protobuf.message import Message
from numpy.typing import ArrayLike

from ..protocol import cocarry_pb2 as pb
from ..protocol import codec, frames, keys

DEFAULT_CONNECT: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
"""The embedded server's default endpoint."""

R = TypeVar("R", bound=Message)


class ServerUnavailable(TimeoutError):
    """No server answered a query in time (not running, wrong session, wrong endpoint)."""


class ProtocolError(RuntimeError):
    """The server answered with something this client cannot decode, or with an error reply."""


def load_zenoh_config(path: Path | str) -> zenoh.Config:
    """A Zenoh JSON5 config file as a ``zenoh.Config`` (ValueError naming the file and Zenoh's complaint)."""
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
        raise ValueError(f"zenoh config {path}: {exc}") from exc


def config_endpoints(conf: zenoh.Config, what: str = "connect") -> list[str]:
    """The ``connect`` (or ``listen``) endpoints a config names (a per-mode dict is flattened)."""
    try:
        value = json.loads(conf.get_json(f"{what}/endpoints"))
    except Exception:  # noqa: BLE001 - unset in this config
        return []
    if isinstance(value, dict):
        return [str(e) for eps in value.values() for e in (eps or [])]
    return [str(e) for e in value or []]


def client_config(
    connect: Sequence[str] | None = None,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    zenoh_config: Path | str | None = None,
) -> zenoh.Config:
    """Zenoh config of a cocarry client.

    Without ``zenoh_config``: client mode (or ``mode``), connecting to
    ``connect`` (default :data:`DEFAULT_CONNECT`), listening on ``listen``
    (default none), multicast scouting off. With ``zenoh_config`` (a JSON5
    file, e.g. a client config of ``cocarry security init`` holding
    credentials and TLS settings): that file, with ``connect``, ``listen`` and
    ``mode`` replacing its values only when given (as ``cocarry serve
    --zenoh-config``). The mode must be client or peer.

    >>> conf = client_config(["tcp/127.0.0.1:7447"])
    >>> conf.get_json("mode")
    '"client"'
    """
    if mode is not None and mode not in ("client", "peer"):
        raise ValueError(f"mode must be 'client' or 'peer', got {mode!r}")
    if zenoh_config is not None:
        conf = load_zenoh_config(zenoh_config)
        if mode is None:
            file_mode = json.loads(conf.get_json("mode"))
            if file_mode not in ("client", "peer"):
                raise ValueError(f"zenoh config {zenoh_config}: mode {file_mode!r} is not a client mode (client or peer)")
    else:
        conf = zenoh.Config()
        # one machine / known routers: never probe the LAN
        conf.insert_json5("scouting/multicast/enabled", "false")
        mode = mode or "client"
        connect = DEFAULT_CONNECT if connect is None else connect
        listen = () if listen is None else listen
    if mode is not None:
        conf.insert_json5("mode", f'"{mode}"')
    if connect is not None:
        conf.insert_json5("connect/endpoints", _json_list(connect))
    if listen is not None:
        conf.insert_json5("listen/endpoints", _json_list(listen))
    return conf


def _json_list(items: Sequence[str]) -> str:
    if isinstance(items, str):
        items = [items]
    return "[" + ", ".join(f'"{e}"' for e in items) + "]"


class TraineeClient:
    """A trainee's (or an instructor's) connection to one cocarry session.

    Args:
        session, trainee: names as in the server config (see protocol/SPEC.md).
        connect: Zenoh endpoints of the server or of a zenohd router (default
            :data:`DEFAULT_CONNECT`, or the ``zenoh_config`` file's endpoints).
        zenoh_config: a Zenoh JSON5 file (e.g. ``clients/<session>.<trainee>.json5``
            of ``cocarry security init``: the credentials and TLS files a
            secured router wants). Given ``connect`` and ``mode`` replace the
            file's values (see :func:`client_config`).
        role: ``pb.ROLE_VR_HANDLE`` (default), ``pb.ROLE_REAL_ROBOT`` (publishes
            measured wrenches) or ``pb.ROLE_INSTRUCTOR`` (no presence token, no
            input publisher; uses :meth:`send_command`).
        unity: poses/wrenches given to and read from this client are in Unity
            axes (left-handed, y up); they are converted at the edge.
        mode: Zenoh mode, "client" (default, or the file's: fails fast if nothing
            listens) or "peer".
        client_name: sent in the Join.
        wrench_rate_hz: the periodic WrenchOut rate asked for in the Join, besides the prompt answer to
            each accepted pose (SPEC.md, "Join"): 0 (default) = the session's (250 Hz); a VR loop at 90 Hz
            that reads one wrench a frame needs little more than the answers, e.g. 10. The server grants a
            whole number of ticks: ``join().wrench_rate_hz``.
        history: how many received wrench/state/error messages to keep.
        drop_when_congested: Zenoh congestion control of the input publisher (SPEC.md, "Congestion
            control"). Whatever it drops is counted: :meth:`start_delivery_count` then :meth:`delivery`.
            False (default, BLOCK): every input reaches the server even when
            this machine is CPU-starved, which scripted trainees, replay and
            tests need (measured: with DROP a loaded 2-core box lost the tail
            of a 20-pose burst in 6 of 30 runs, with BLOCK in 0 of 30). True
            (DROP): a live VR loop never waits on the network; a lost pose is
            superseded by the next one ~11 ms later.

    Example:
        >>> c = TraineeClient("demo", "alice", ["tcp/127.0.0.1:7447"])
        >>> c.handle_key
        'cocarry/v1/demo/alice/handle'
    """

    def __init__(
        self,
        session: str,
        trainee: str,
        connect: Sequence[str] | None = None,
        role: int = pb.ROLE_VR_HANDLE,
        *,
        unity: bool = False,
        mode: str | None = None,
        zenoh_config: Path | str | None = None,
        client_name: str = "cocarry-python-sdk",
        history: int = 1024,
        drop_when_congested: bool = False,
        wrench_rate_hz: float = 0.0,
    ) -> None:
        self.session = keys.check_name(session, "session")
        self.trainee = keys.check_name(trainee, "trainee")
        if role not in (pb.ROLE_VR_HANDLE, pb.ROLE_REAL_ROBOT, pb.ROLE_INSTRUCTOR):
            raise ValueError(f"role must be ROLE_VR_HANDLE, ROLE_REAL_ROBOT or ROLE_INSTRUCTOR, got {role!r}")
        self._connect_arg = None if connect is None else ([connect] if isinstance(connect, str) else list(connect))
        self._mode_arg = mode
        self.zenoh_config = None if zenoh_config is None else Path(zenoh_config)
        conf = client_config(self._connect_arg, mode, None, self.zenoh_config)  # bad file or mode: ValueError now
        self.connect = config_endpoints(conf)
        """The endpoints this client connects to (given, from the config file, or the default)."""
        self.mode = json.loads(conf.get_json("mode"))
        self.role = role
        self.unity = unity
        self.client_name = client_name
        if not (math.isfinite(wrench_rate_hz) and wrench_rate_hz >= 0.0):
            raise ValueError(f"wrench_rate_hz must be 0 (the session's default) or a positive rate in Hz, got {wrench_rate_hz!r}")
        self.wrench_rate_hz = float(wrench_rate_hz)
        self.drop_when_congested = drop_when_congested
        self.handle_key = keys.handle_key(session, trainee)
        self.measured_wrench_key = keys.measured_wrench_key(session, trainee)
        self.wrench_key = keys.wrench_key(session, trainee)
        self._lock = threading.Condition()
        self._zenoh: zenoh.Session | None = None
        self._declared: list[object] = []
        self._publisher: zenoh.Publisher | None = None
        self._seq = 0
        self._latest_wrench: pb.WrenchOut | None = None
        self._latest_state: pb.SessionState | None = None
        self._wrenches_received = 0
        self._states_received = 0
        self._errors_received = 0
        self._error_cursor = 0
        self._last_answered_seq: int | None = None
        # Wrenches answer by seq, and a previous client of the same trainee numbered its poses
        # from 1 too: an answer is ours only if it echoes a client time from this client's life.
        self._created_ns = time.time_ns()
        self.wrench_history: collections.deque[pb.WrenchOut] = collections.deque(maxlen=history)
        self.errors: collections.deque[pb.Error] = collections.deque(maxlen=history)
        self.round_trips_ns: collections.deque[int] = collections.deque(maxlen=history)
        self.rejected: collections.Counter[str] = collections.Counter()
        """Received messages this client could not decode, by ErrorCode name."""
        self.sent = 0

    # --- lifecycle ---------------------------------------------------------

    def __enter__(self) -> TraineeClient:
        self.open()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the Zenoh session and declare everything (see the module docstring)."""
        if self._zenoh is not None:
            return
        try:
            z = zenoh.open(client_config(self._connect_arg, self._mode_arg, None, self.zenoh_config))
        except zenoh.ZError as exc:
            if self.zenoh_config is not None:
                hint = f"; check the credentials and certificates in {self.zenoh_config} against the router's"
            else:
                hint = "; a secured router needs this trainee's client config (zenoh_config / --zenoh-config FILE)"
            raise ServerUnavailable(
                f"cannot connect to {self.connect}: {exc}; start the server (`cocarry serve`) or a router there, "
                f"or pass the right --connect endpoint{hint}"
            ) from exc
        self._zenoh = z
        try:
            self._declared.append(z.declare_subscriber(self.wrench_key, self._on_wrench))
            self._declared.append(z.declare_subscriber(keys.state_key(self.session), self._on_state))
            self._declared.append(z.declare_subscriber(keys.error_key(self.session), self._on_error))
            input_key = {pb.ROLE_VR_HANDLE: self.handle_key, pb.ROLE_REAL_ROBOT: self.measured_wrench_key}.get(self.role)
            if input_key is not None:
                congestion = zenoh.CongestionControl.DROP if self.drop_when_congested else zenoh.CongestionControl.BLOCK
                self._publisher = z.declare_publisher(
                    input_key, priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=congestion
                )
            if self._publisher is not None:
                self._declared.append(self._publisher)
            if self.role != pb.ROLE_INSTRUCTOR:
                # declared last: once the server sees us, our subscriptions already exist
                self._declared.append(z.liveliness().declare_token(keys.presence_key(self.session, self.trainee)))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Drop the presence token (the server releases the trainee) and close the session."""
        z, self._zenoh = self._zenoh, None
        if z is None:
            return
        for entity in reversed(self._declared):
            try:
                entity.undeclare()  # type: ignore[attr-defined]
            except zenoh.ZError:
                pass  # already gone with the session
        self._declared.clear()
        self._publisher = None
        z.close()

    @property
    def zenoh_session(self) -> zenoh.Session:
        """The open Zenoh session (raises if the client is not open)."""
        if self._zenoh is None:
            raise RuntimeError("TraineeClient is not open: use `with TraineeClient(...) as client:`")
        return self._zenoh

    # --- publishing ----------------------------------------------------------

    def next_seq(self) -> int:
        """The seq the next published input will carry (starts at 1, strictly increasing)."""
        return self._seq + 1

    def publish_pose(
        self,
        T_or_position: ArrayLike,
        quaternion_wxyz: ArrayLike | None = None,
        tracking_valid: bool = True,
        *,
        rotation_xyzw: ArrayLike | None = None,
        check: bool = True,
    ) -> pb.HandlePose:
        """Publish one HandlePose; returns the message sent.

        Server frames (default): a 4x4 pose, or a position plus
        ``quaternion_wxyz``. With ``unity=True``: a 4x4 Unity matrix, or a Unity
        position plus ``rotation_xyzw`` (Unity's x, y, z, w order).
        ``check`` validates locally first (ValueError with the server's
        message), so a bad pose is caught at the source.
        """
        if self.role != pb.ROLE_VR_HANDLE or self._publisher is None:
            raise RuntimeError("publish_pose needs an open client with role ROLE_VR_HANDLE")
        position, q = self._pose_arguments(T_or_position, quaternion_wxyz, rotation_xyzw)
        msg = pb.HandlePose(
            schema_version=keys.SCHEMA_VERSION,
            session=self.session,
            trainee=self.trainee,
            seq=self._seq + 1,
            client_time_ns=time.time_ns(),
            pose=pb.Pose(position=frames.vec3_to_msg(position), orientation=frames.quaternion_to_msg(q)),
            tracking_valid=bool(tracking_valid),
        )
        return self._send(msg, codec.validate_handle_pose if check else None)

    def _pose_arguments(
        self, T_or_position: ArrayLike, quaternion_wxyz: ArrayLike | None, rotation_xyzw: ArrayLike | None
    ) -> tuple[np.ndarray, np.ndarray]:
        arr = np.asarray(T_or_position, dtype=np.float64)
        if self.unity and quaternion_wxyz is not None:
            raise ValueError("this client has unity=True: give rotation_xyzw (Unity's x, y, z, w order)")
        if not self.unity and rotation_xyzw is not None:
            raise ValueError("rotation_xyzw is for unity=True clients; give quaternion_wxyz in station frame")
        if arr.shape == (4, 4):
            if quaternion_wxyz is not None or rotation_xyzw is not None:
                raise ValueError("give either a 4x4 pose or a position and a rotation, not both")
            T = frames.unity_to_server_matrix(arr) if self.unity else arr
            return T[:3, 3].copy(), frames.matrix_to_quaternion(T[:3, :3])
        if arr.shape != (3,):
            raise ValueError(f"pose must be a 4x4 matrix or a 3-vector position, got shape {arr.shape}")
        if self.unity:
            rot = np.array([0.0, 0.0, 0.0, 1.0]) if rotation_xyzw is None else rotation_xyzw
            return frames.unity_to_server_pose(arr, rot)
        q = np.array([1.0, 0.0, 0.0, 0.0]) if quaternion_wxyz is None else np.asarray(quaternion_wxyz, float)
        return arr, q

    def publish_measured_wrench(self, w6: ArrayLike, *, check: bool = True) -> pb.MeasuredWrench:
        """Publish a real robot's measured wrench [f, τ] (at and in its proxy frame)."""
        if self.role != pb.ROLE_REAL_ROBOT or self._publisher is None:
            raise RuntimeError("publish_measured_wrench needs an open client with role ROLE_REAL_ROBOT")
        w = frames.unity_to_server_wrench(w6) if self.unity else np.asarray(w6, dtype=np.float64)
        msg = pb.MeasuredWrench(
            schema_version=keys.SCHEMA_VERSION,
            session=self.session,
            trainee=self.trainee,
            seq=self._seq + 1,
            client_time_ns=time.time_ns(),
            wrench=frames.wrench_to_msg(w),
        )
        return self._send(msg, codec.validate_measured_wrench if check else None)

    def _send(self, msg: R, validate: Callable[[R], codec.Rejection | None] | None) -> R:
        """Validate locally (the server's own checks), publish, and advance seq only once sent."""
        if validate is not None:
            problem = validate(msg)
            if problem is not None:
                raise ValueError(f"{problem.name}: {problem.message}")
        assert self._publisher is not None
        self._publisher.put(codec.encode(msg))
        self._seq = msg.seq  # type: ignore[attr-defined]
        self.sent += 1
        return msg

    def publish_raw(self, payload: bytes, key: str | None = None) -> None:
        """Put raw bytes on the input key (or ``key``): for testing the server's rejections."""
        congestion = zenoh.CongestionControl.DROP if self.drop_when_congested else zenoh.CongestionControl.BLOCK
        self.zenoh_session.put(key or self.handle_key, payload, congestion_control=congestion)

    # --- receiving -----------------------------------------------------------

    def _decode(self, message_type: type[R], sample: zenoh.Sample) -> R | None:
        result = codec.decode(message_type, sample.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
        if isinstance(result, codec.Rejection):
            with self._lock:
                self.rejected[result.name] += 1
            return None
        return result

    def _on_wrench(self, sample: zenoh.Sample) -> None:
        arrival_ns = time.time_ns()
        msg = self._decode(pb.WrenchOut, sample)
        if msg is None:
            return
        with self._lock:
            # only the first wrench answering a new pose measures the round trip; later
            # ones (250 Hz out vs ~90 Hz in) answer the same pose and include hold time
            if self._answers_ours(msg) and msg.answers_seq != self._last_answered_seq:
                self._last_answered_seq = msg.answers_seq
                self.round_trips_ns.append(arrival_ns - msg.answers_client_time_ns)
            self._latest_wrench = msg
            self._wrenches_received += 1
            self.wrench_history.append(msg)
            self._lock.notify_all()

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = self._decode(pb.SessionState, sample)
        if msg is None:
            return
        with self._lock:
            self._latest_state = msg
            self._states_received += 1
            self._lock.notify_all()

    def _on_error(self, sample: zenoh.Sample) -> None:
        msg = self._decode(pb.Error, sample)
        if msg is None:
            return
        if msg.trainee and msg.trainee != self.trainee:
            return  # another trainee's problem
        with self._lock:
            self.errors.append(msg)
            self._errors_received += 1
            self._lock.notify_all()

    def latest_wrench(self) -> pb.WrenchOut | None:
        """The newest WrenchOut received (a copy), or None."""
        with self._lock:
            return _copy(self._latest_wrench)

    def first_answer(self, seq: int) -> pb.WrenchOut | None:
        """The first WrenchOut (still in ``wrench_history``) that answered input ``seq``, or None.

        Its status is the server's verdict on that input; later WrenchOuts
        answering the same seq may already say STALE.
        """
        with self._lock:
            return _copy(next((w for w in self.wrench_history if w.answers_seq == seq and self._answers_ours(w)), None))

    def _answers_ours(self, msg: pb.WrenchOut) -> bool:
        """Whether ``msg`` answers a pose this client sent (not an earlier client's same seq)."""
        return msg.answers_client_time_ns >= self._created_ns

    def latest_wrench_vector(self) -> np.ndarray | None:
        """The newest wrench as [f, τ] (Unity axes if ``unity=True``), or None."""
        msg = self.latest_wrench()
        if msg is None:
            return None
        w = frames.msg_to_wrench(msg.wrench)
        return frames.server_to_unity_wrench(w) if self.unity else w

    def latest_state(self) -> pb.SessionState | None:
        """The newest SessionState received (a copy), or None."""
        with self._lock:
            return _copy(self._latest_state)

    def latest_error(self) -> pb.Error | None:
        """The newest Error concerning this trainee (or the whole session), or None."""
        with self._lock:
            return _copy(self.errors[-1]) if self.errors else None

    @property
    def wrenches_received(self) -> int:
        with self._lock:
            return self._wrenches_received

    @property
    def states_received(self) -> int:
        with self._lock:
            return self._states_received

    def last_round_trip_s(self) -> float | None:
        """Latest pose -> wrench round trip in seconds, or None before the first answer."""
        with self._lock:
            return self.round_trips_ns[-1] * 1e-9 if self.round_trips_ns else None

    def _wait(self, ready: Callable[[], object], timeout: float, what: str) -> object:
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                value = ready()
                if value:
                    return value
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"no {what} for trainee {self.trainee!r} of session {self.session!r} within {timeout:g} s; "
                        f"is the server running on {self.connect} and does its config list this trainee?"
                    )
                self._lock.wait(remaining)

    def wait_for_wrench(self, timeout: float = 1.0, answering_seq: int | None = None) -> pb.WrenchOut:
        """Block until a WrenchOut answering a seq >= ``answering_seq`` has arrived (returns at
        once if the latest already does); without ``answering_seq``, until one arrives after the call.

        Waiting on the seq you published is race-free: the answer may arrive
        before this call starts.
        """
        with self._lock:
            start_count = self._wrenches_received

        def ready() -> pb.WrenchOut | None:
            w = self._latest_wrench
            if w is None:
                return None
            if answering_seq is not None:
                return w if w.answers_seq >= answering_seq and self._answers_ours(w) else None
            return w if self._wrenches_received > start_count else None

        return _copy(self._wait(ready, timeout, "WrenchOut"))  # type: ignore[arg-type]

    def wait_for_state(self, timeout: float = 1.0) -> pb.SessionState:
        """Block until a SessionState is available (returns the latest one at once if any)."""
        return _copy(self._wait(lambda: self._latest_state, timeout, "SessionState"))  # type: ignore[arg-type]

    def wait_for_error(self, timeout: float = 1.0, code: int | None = None) -> pb.Error:
        """Return the oldest Error (optionally of ``code``) not yet returned by this method,
        waiting up to ``timeout`` for one; errors it skips over (other codes) are consumed.

        A cursor rather than "after the call": the server's answer to a bad
        input can arrive before this call starts.
        """

        def ready() -> pb.Error | None:
            first_kept = self._errors_received - len(self.errors)  # absolute index of errors[0]
            for index in range(max(self._error_cursor, first_kept), self._errors_received):
                err = self.errors[index - first_kept]
                self._error_cursor = index + 1
                if code is None or err.code == code:
                    return err
            return None

        return _copy(self._wait(ready, timeout, "Error"))  # type: ignore[arg-type]

    def my_state(self, state: pb.SessionState | None = None) -> pb.TraineeState | None:
        """This trainee's entry in ``state`` (default: the latest state), or None."""
        state = state or self.latest_state()
        if state is None:
            return None
        for t in state.trainees:
            if t.trainee == self.trainee:
                return t
        return None

    # --- queries ---------------------------------------------------------------

    def _query(self, key: str, payload: bytes | None, reply_type: type[R], timeout: float) -> R:
        replies = self.zenoh_session.get(key, payload=payload, timeout=timeout)
        for reply in replies:
            if reply.ok is None:
                err = reply.err
                text = err.payload.to_bytes().decode("utf-8", "replace") if err is not None else "unknown error"
                raise ProtocolError(f"{key}: server replied with an error: {text}")
            result = codec.decode(reply_type, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
            if isinstance(result, codec.Rejection):
                raise ProtocolError(f"{key}: undecodable reply ({result.name}): {result.message}")
            return result
        acl = (
            f" Behind a secured router: is {self.zenoh_config} the client config of "
            f"{'an instructor' if self.role == pb.ROLE_INSTRUCTOR else f'{self.session}.{self.trainee}'}"
            f" (the router's access control drops other users' queries)?"
            if self.zenoh_config is not None
            else ""
        )
        raise ServerUnavailable(
            f"no cocarry server answered {key} within {timeout:g} s: is `cocarry serve --session {self.session}` "
            f"running and reachable at {self.connect}?{acl}"
        )

    def join(self, timeout: float = 2.0) -> pb.JoinReply:
        """Ask to join (optional: presence alone also joins); returns the JoinReply.

        ``reply.accepted`` False comes with ``reply.reason`` (unknown trainee, wrong role, a wrench rate out
        of range...); an accepted one gives the periodic wrench rate granted (``reply.wrench_rate_hz``,
        ``reply.wrench_every_ticks``).
        """
        msg = pb.Join(
            schema_version=keys.SCHEMA_VERSION,
            session=self.session,
            trainee=self.trainee,
            role=self.role,
            client_name=self.client_name,
            wrench_rate_hz=self.wrench_rate_hz,
        )
        return self._query(keys.join_key(self.session, self.trainee), codec.encode(msg), pb.JoinReply, timeout)

    def query_status(self, timeout: float = 2.0) -> pb.Status:
        """The server's Status (rates, latency, rejection counts)."""
        return self._query(keys.status_key(self.session), None, pb.Status, timeout)

    def server_received(self, timeout: float = 2.0) -> int:
        """How many of this trainee's inputs the server has taken in so far, accepted or refused (its Status),
        the trainee's whole session long: compare two readings with what was sent between them."""
        status = self.query_status(timeout)
        report = next((t for t in status.trainees if t.trainee == self.trainee), None)
        return 0 if report is None else int(report.accepted) + sum(int(r.count) for r in report.rejected)

    def start_delivery_count(self, timeout: float = 2.0) -> None:
        """Start counting publisher loss: the inputs sent from now on against those the server receives."""
        self._delivery_base = (self.sent, self.server_received(timeout))

    def delivery(self, timeout: float = 2.0, settle_s: float = 2.0) -> dict[str, int]:
        """Inputs sent since :meth:`start_delivery_count`, received by the server, and lost on the way
        (Zenoh's congestion control dropped them, or the link): waits up to ``settle_s`` for the last ones."""
        base_sent, base_received = getattr(self, "_delivery_base", (0, 0))
        return delivery_count(self.sent - base_sent, lambda: self.server_received(timeout) - base_received, settle_s)

    def query_config(self, timeout: float = 2.0) -> pb.JoinReply:
        """The running session config (``reply.config_toml``), without joining."""
        return self._query(keys.config_key(self.session), None, pb.JoinReply, timeout)

    def send_command(self, cmd: pb.Command, timeout: float = 2.0) -> pb.CommandReply:
        """Send an instructor Command; returns the CommandReply (``ok``, ``message``)."""
        full = pb.Command()
        full.CopyFrom(cmd)
        full.session = full.session or self.session
        return self._query(keys.control_key(self.session), codec.encode(full), pb.CommandReply, timeout)

    def pause(self, timeout: float = 2.0) -> pb.CommandReply:
        """Pause the physics."""
        return self.send_command(pb.Command(pause=True), timeout)

    def resume(self, timeout: float = 2.0) -> pb.CommandReply:
        """Resume the physics."""
        return self.send_command(pb.Command(resume=True), timeout)

    def reset(self, timeout: float = 2.0) -> pb.CommandReply:
        """Reset the session to its initial state."""
        return self.send_command(pb.Command(reset=True), timeout)

    def set_parameter(self, key: str, value: float, timeout: float = 2.0) -> pb.CommandReply:
        """Change one dotted config key live, e.g. ``set_parameter("sensor.dt1", 0.04)``."""
        return self.send_command(pb.Command(set_parameter=pb.SetParameter(key=key, value=float(value))), timeout)

    def kick(self, w6: ArrayLike, duration: float, timeout: float = 2.0) -> pb.CommandReply:
        """Apply a wrench [f, τ] at the payload CoM (in its frame) for ``duration`` s."""
        kick = pb.Kick(wrench=frames.wrench_to_msg(w6), duration=float(duration))
        return self.send_command(pb.Command(kick=kick), timeout)

    def start_recording(self, timeout: float = 2.0) -> pb.CommandReply:
        """Start recording the session to MCAP."""
        return self.send_command(pb.Command(start_recording=True), timeout)

    def stop_recording(self, timeout: float = 2.0) -> pb.CommandReply:
        """Stop recording."""
        return self.send_command(pb.Command(stop_recording=True), timeout)


def delivery_count(sent: int, received: Callable[[], int], settle_s: float = 2.0) -> dict[str, int]:
    """``{"sent", "received_by_server", "lost"}``: ``received()`` polled until it reaches ``sent`` or stops
    growing for a while (the inputs still in flight), at most ``settle_s``."""
    deadline = time.monotonic() + settle_s
    got, last_change = received(), time.monotonic()
    while got < sent and time.monotonic() < deadline and time.monotonic() - last_change < 0.5:
        time.sleep(0.05)
        now = received()
        if now != got:
            got, last_change = now, time.monotonic()
    return {"sent": int(sent), "received_by_server": int(got), "lost": max(0, int(sent) - int(got))}


def _copy(msg: R | None) -> R | None:
    # callers get their own copy: the callback thread may replace the latest at any time
    if msg is None:
        return None
    out = type(msg)()
    out.CopyFrom(msg)
    return out
