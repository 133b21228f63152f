"""Every kind of bad input against a real `cocarry serve` subprocess over real Zenoh (free loopback port).

Each case must give a counted rejection visible in Status and an Error on the
error key, while the physics loop keeps ticking and the well-behaved trainee
(trainee2, 90 Hz in the background) sees no rejection and keeps being answered.
"""

from __future__ import annotations

import functools
import math
import signal
import subprocess
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames, keys
from test_runtime import (
    COCARRY,
    PoseSender,
    endpoint,
    fast_session_toml,
    free_port,
    handle_pose,
    initial_proxy,
    rejected,
    status_of,
    trainee_report,
    wait_until,
    zenoh_client_retry,
)

S = "bad"
N = 3


@dataclass
class Rig:
    port: int
    z: zenoh.Session
    server: subprocess.Popen
    good: PoseSender
    errors: list[pb.Error]
    seq: int = 0

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def put(self, key: str, payload: bytes) -> None:
        self.z.put(key, payload)

    def status(self) -> pb.Status:
        st = status_of(self.z, S)
        assert st is not None, "server stopped answering status queries"
        return st


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    port = free_port()
    config = tmp_path_factory.mktemp("bad") / "bad.toml"
    # release after 1 s of silence: long enough that a starved test process never releases the
    # well-behaved trainee, short enough for the kill test
    config.write_text(fast_session_toml(n_trainees=N, release_timeout_s=1.0))
    server = subprocess.Popen(
        [*COCARRY, "serve", "--listen", endpoint(port), "--session", f"{S}={config}", "--no-record"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    z = zenoh_client_retry(port)
    errors: list[pb.Error] = []
    subs = [
        z.declare_subscriber(keys.error_key(S), lambda s: errors.append(pb.Error.FromString(s.payload.to_bytes()))),
        z.declare_subscriber(keys.error_key("nosuch"), lambda s: errors.append(pb.Error.FromString(s.payload.to_bytes()))),
    ]
    try:
        wait_until(lambda: status_of(z, S), timeout=30.0, what="server up")
        with PoseSender(z, S, "trainee2", initial_proxy(N, 1)) as good:
            wait_until(lambda: trainee_report(status_of(z, S), "trainee2").accepted > 5, what="good trainee accepted")
            yield Rig(port, z, server, good, errors)
    finally:
        for sub in subs:
            sub.undeclare()
        z.close()
        server.send_signal(signal.SIGTERM)
        try:
            server.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.communicate()
        assert server.returncode == 0


@functools.lru_cache(maxsize=1)
def _proxy1() -> np.ndarray:
    return initial_proxy(N, 0)


def T1() -> np.ndarray:
    return _proxy1().copy()


def pose_bytes(rig: Rig, T: np.ndarray | None = None, **fields: object) -> bytes:
    return handle_pose(S, "trainee1", rig.next_seq(), T1() if T is None else T, **fields).SerializeToString()


def non_finite(value: float):
    def send(rig: Rig) -> None:
        msg = handle_pose(S, "trainee1", rig.next_seq(), T1())
        msg.pose.position.x = value
        rig.put(keys.handle_key(S, "trainee1"), msg.SerializeToString())

    return send


def non_unit_quaternion(rig: Rig) -> None:
    msg = handle_pose(S, "trainee1", rig.next_seq(), T1())
    msg.pose.orientation.w = 2.0
    rig.put(keys.handle_key(S, "trainee1"), msg.SerializeToString())


def jump(rig: Rig) -> None:
    key = keys.handle_key(S, "trainee1")
    far = T1()
    far[:3, 3] += (0.0, 0.0, 1.2)
    rig.put(key, pose_bytes(rig))
    rig.put(key, pose_bytes(rig, far))


def rotation_jump(rig: Rig) -> None:
    """A tracking flip: the handle turned 90° about its own x in one sample."""
    key = keys.handle_key(S, "trainee1")
    flipped = T1()
    flipped[:3, :3] = flipped[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    rig.put(key, pose_bytes(rig))
    rig.put(key, pose_bytes(rig, flipped))


def stale_sequence(rig: Rig) -> None:
    key = keys.handle_key(S, "trainee1")
    rig.seq += 10
    rig.put(key, pose_bytes(rig))
    rig.put(key, handle_pose(S, "trainee1", rig.seq - 5, T1()).SerializeToString())


def out_of_order_sequence(rig: Rig) -> None:
    key = keys.handle_key(S, "trainee1")
    first, second = rig.next_seq(), rig.next_seq()
    rig.put(key, handle_pose(S, "trainee1", second, T1()).SerializeToString())
    rig.put(key, handle_pose(S, "trainee1", first, T1()).SerializeToString())


def unknown_session(rig: Rig) -> None:
    rig.put(keys.handle_key("nosuch", "trainee1"), handle_pose("nosuch", "trainee1", 1, T1()).SerializeToString())


def unknown_trainee(rig: Rig) -> None:
    rig.put(keys.handle_key(S, "mallory"), handle_pose(S, "mallory", 1, T1()).SerializeToString())


def wrong_version(rig: Rig) -> None:
    rig.put(keys.handle_key(S, "trainee1"), pose_bytes(rig, schema_version=2))


def truncated(rig: Rig) -> None:
    data = pose_bytes(rig)
    rig.put(keys.handle_key(S, "trainee1"), data[: len(data) // 2])


def oversized(rig: Rig) -> None:
    rig.put(keys.handle_key(S, "trainee1"), pose_bytes(rig) + b"\x00" * 5000)


def wrong_role(rig: Rig) -> None:
    msg = pb.MeasuredWrench(schema_version=1, session=S, trainee="trainee1", seq=rig.next_seq(), wrench=frames.wrench_to_msg([1, 0, 0, 0, 0, 0]))
    rig.put(keys.measured_wrench_key(S, "trainee1"), msg.SerializeToString())


def flood(rig: Rig) -> None:
    """100x the nominal 90 Hz for 0.5 s: 4500 well-formed poses."""
    pub = rig.z.declare_publisher(keys.handle_key(S, "trainee1"), express=True)
    try:
        start, sent = time.monotonic(), 0
        while sent < 4500:
            due = min(4500, int((time.monotonic() - start) * 9000) + 1)
            while sent < due:
                pub.put(pose_bytes(rig))
                sent += 1
            time.sleep(0.0005)
    finally:
        pub.undeclare()


CASES = [
    ("nan", non_finite(math.nan), "trainee1", pb.ERROR_NOT_FINITE, 1),
    ("inf", non_finite(math.inf), "trainee1", pb.ERROR_NOT_FINITE, 1),
    ("non_unit_quaternion", non_unit_quaternion, "trainee1", pb.ERROR_NON_UNIT_QUATERNION, 1),
    ("jump", jump, "trainee1", pb.ERROR_POSE_JUMP, 1),
    ("rotation_jump", rotation_jump, "trainee1", pb.ERROR_ROTATION_JUMP, 1),
    ("stale_sequence", stale_sequence, "trainee1", pb.ERROR_STALE_SEQUENCE, 1),
    ("out_of_order_sequence", out_of_order_sequence, "trainee1", pb.ERROR_STALE_SEQUENCE, 1),
    ("unknown_session", unknown_session, None, pb.ERROR_UNKNOWN_SESSION, 1),
    ("unknown_trainee", unknown_trainee, None, pb.ERROR_UNKNOWN_TRAINEE, 1),
    ("wrong_version", wrong_version, "trainee1", pb.ERROR_WRONG_SCHEMA_VERSION, 1),
    ("truncated", truncated, "trainee1", pb.ERROR_TRUNCATED, 1),
    ("oversized", oversized, "trainee1", pb.ERROR_OVERSIZED, 1),
    ("wrong_role", wrong_role, "trainee1", pb.ERROR_WRONG_ROLE, 1),
    # The transport may drop part of a flood on a loaded machine (congestion control "drop"):
    # what matters is that what arrives beyond ~3x nominal is refused (checked below).
    ("flood_100x", flood, "trainee1", pb.ERROR_RATE_LIMITED, 500),
]


def count_of(status: pb.Status, trainee: str | None, code: int) -> int:
    where = status if trainee is None else trainee_report(status, trainee)
    return rejected(where, pb.ErrorCode.Name(code))


@pytest.mark.parametrize("name, send, trainee, code, at_least", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_counted_announced_and_harmless(rig: Rig, name, send, trainee, code, at_least):
    before = rig.status()
    good_before = trainee_report(before, "trainee2").accepted
    answers_before = len(rig.good.answers)
    errors_before = len(rig.errors)
    t0 = time.monotonic()
    send(rig)
    after = wait_until(
        lambda: (st := rig.status()) and count_of(st, trainee, code) >= count_of(before, trainee, code) + at_least and st,
        timeout=10.0,
        what=f"{pb.ErrorCode.Name(code)} counted in Status",
    )
    error = wait_until(
        lambda: next((e for e in rig.errors[errors_before:] if e.code == code and e.count >= 1), None),
        timeout=5.0,
        what=f"an Error {pb.ErrorCode.Name(code)} on the error key",
    )
    assert error.message and (trainee is None or error.trainee == trainee)
    if name == "unknown_session":
        assert error.session == "nosuch"
    if name == "flood_100x":
        time.sleep(0.3)  # let the rest of the flood drain
        accepted = trainee_report(rig.status(), "trainee1").accepted - trainee_report(before, "trainee1").accepted
        span_s = time.monotonic() - t0  # every accepted pose was received within it
        # token bucket on the receive times: burst 30 + 3 x 90 Hz over the span they fall in
        assert accepted <= 30 + 270 * span_s + 10, (accepted, span_s)
        assert accepted < 4500 / 5, accepted  # and far from all of them
    # the well-behaved trainee is unaffected
    wait_until(lambda: trainee_report(rig.status(), "trainee2").accepted > good_before + 3, what="good trainee still accepted")
    time.sleep(max(0.0, 1.0 - (time.monotonic() - t0)))
    final = rig.status()
    # The loop keeps ticking: over >= 1 s at least a tenth of real time. A loop stalled or
    # killed by the bad input would not advance at all; the margin is for a 2-core machine
    # shared with other test runs (where the server may get little CPU for a while).
    wall_ms = (time.monotonic() - t0) * 1000.0
    assert final.tick - before.tick >= 0.1 * wall_ms, (final.tick - before.tick, wall_ms)
    assert final.tick > after.tick
    good = trainee_report(final, "trainee2")
    assert not good.rejected, list(good.rejected)
    assert good.status in (pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE)
    wait_until(lambda: len(rig.good.answers) > answers_before + 10, what="good trainee still answered")
    assert rig.good.answers[-1].status in (pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE)


def test_killed_client_is_released_and_the_server_carries_on(rig: Rig):
    client = subprocess.Popen(
        [*COCARRY, "trainee", "--session", S, "--trainee", "trainee3", "--motion", "sine", "--connect", endpoint(rig.port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        wait_until(lambda: trainee_report(rig.status(), "trainee3").accepted > 20, timeout=30.0, what="trainee3 sending")
        assert trainee_report(rig.status(), "trainee3").status in (pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE)
        client.send_signal(signal.SIGKILL)
        client.wait(timeout=10)
        killed_at = time.monotonic()
        released = wait_until(
            lambda: (st := rig.status()) and trainee_report(st, "trainee3").status == pb.TRAINEE_STATUS_RELEASED and st,
            timeout=10.0,
            what="trainee3 released after the kill",
        )
        assert time.monotonic() - killed_at >= 0.9  # not before the 1 s timeout (minus query latency)
    finally:
        if client.poll() is None:
            client.kill()
    assert rig.server.poll() is None
    assert not trainee_report(released, "trainee3").rejected
    good_before = trainee_report(released, "trainee2").accepted
    wait_until(lambda: trainee_report(rig.status(), "trainee2").accepted > good_before + 3, what="good trainee carries on")
