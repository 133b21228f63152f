"""codec: every rejection kind gives the right ErrorCode and a message that says what to do."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import codec
from cocarry.protocol.codec import Rejection, decode, validate_handle_pose, validate_measured_wrench


def good_pose(seq: int = 7) -> pb.HandlePose:
    msg = pb.HandlePose(schema_version=1, session="demo", trainee="alice", seq=seq, client_time_ns=123456789,
                        tracking_valid=True)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 0.4, -0.2, 1.1
    msg.pose.orientation.w, msg.pose.orientation.x = math.cos(0.3), math.sin(0.3)
    return msg


def good_wrench() -> pb.MeasuredWrench:
    msg = pb.MeasuredWrench(schema_version=1, session="demo", trainee="robot", seq=3, client_time_ns=5)
    msg.wrench.force.x, msg.wrench.torque.z = 120.0, -15.0
    return msg


def rejection(result: object) -> Rejection:
    assert isinstance(result, Rejection), f"expected a Rejection, got {result!r}"
    return result


def test_good_messages_decode_and_validate() -> None:
    msg = good_pose()
    out = decode(pb.HandlePose, msg.SerializeToString())
    assert out == msg
    assert validate_handle_pose(out) is None
    w = decode(pb.MeasuredWrench, bytearray(good_wrench().SerializeToString()))
    assert w == good_wrench()
    assert validate_measured_wrench(w) is None


def test_oversized() -> None:
    msg = good_pose()
    msg.trainee = "x" * (codec.MAX_MESSAGE_BYTES + 1)
    r = rejection(decode(pb.HandlePose, msg.SerializeToString()))
    assert r.code == pb.ERROR_OVERSIZED and r.name == "ERROR_OVERSIZED"
    assert "4096-byte limit" in r.message and "send one message per sample" in r.message
    # the same bytes pass with the larger limit clients use for server output
    assert not isinstance(decode(pb.HandlePose, msg.SerializeToString(), max_bytes=codec.MAX_OUTPUT_BYTES), Rejection)


def test_exactly_at_the_limit_is_accepted() -> None:
    msg = good_pose()
    base = len(msg.SerializeToString())
    msg.trainee = "x" * (len(msg.trainee) + codec.MAX_MESSAGE_BYTES - base - 1)  # length varint grows by 1
    data = msg.SerializeToString()
    assert len(data) == codec.MAX_MESSAGE_BYTES
    assert decode(pb.HandlePose, data) == msg


def test_empty_payload_is_truncated() -> None:
    r = rejection(decode(pb.HandlePose, b""))
    assert r.code == pb.ERROR_TRUNCATED and "empty payload" in r.message


def test_every_prefix_is_rejected_or_harmless() -> None:
    """A cut inside a field fails to parse; a cut at a field boundary loses the pose (or
    only tracking_valid, the last field, which then reads False: the safe direction)."""
    msg = good_pose()
    data = msg.SerializeToString()
    codes: set[int] = set()
    for n in range(len(data)):
        result = decode(pb.HandlePose, data[:n])
        if isinstance(result, Rejection):
            codes.add(result.code)
            continue
        problem = validate_handle_pose(result)
        if problem is not None:
            codes.add(problem.code)
            continue
        harmless = pb.HandlePose()
        harmless.CopyFrom(msg)
        harmless.tracking_valid = False
        assert result == harmless, f"prefix of {n} bytes decoded to an unsafe message {result}"
    assert codes == {pb.ERROR_TRUNCATED}


def test_truncated_bytes_message_says_what_to_do() -> None:
    data = good_pose().SerializeToString()
    r = rejection(decode(pb.HandlePose, data[: len(data) // 2 + 3]))
    assert r.code == pb.ERROR_TRUNCATED
    assert "truncated" in r.message and "SerializeToString" in r.message


@pytest.mark.parametrize("garbage", [b"\xff", b"\xff\xff\xff\xff", b"\x0a\x7f", b"\x08" + b"\x80" * 11, b"GET / HTTP/1.1\r\n"])
def test_garbage(garbage: bytes) -> None:
    r = rejection(decode(pb.HandlePose, garbage))
    assert r.code == pb.ERROR_TRUNCATED
    assert "do not parse as protobuf" in r.message


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise_and_never_pass_unnoticed(data: bytes) -> None:
    result = decode(pb.HandlePose, data)
    if isinstance(result, Rejection):
        assert result.code in (pb.ERROR_TRUNCATED, pb.ERROR_WRONG_SCHEMA_VERSION)
        assert result.message
    else:
        assert result.schema_version == 1
        problem = validate_handle_pose(result)
        # random bytes almost never form a unit quaternion; if they did, the message is well-formed
        assert problem is None or problem.code in (
            pb.ERROR_TRUNCATED, pb.ERROR_NOT_FINITE, pb.ERROR_NON_UNIT_QUATERNION, pb.ERROR_OUT_OF_RANGE,
        )


@pytest.mark.parametrize("version", [0, 2, 99])
@pytest.mark.parametrize("message_type", [pb.HandlePose, pb.MeasuredWrench, pb.Join, pb.Command])
def test_wrong_schema_version(version: int, message_type: type) -> None:
    msg = message_type(schema_version=version, session="demo")
    data = msg.SerializeToString() or b"\x12\x04demo"
    r = rejection(decode(message_type, data))
    assert r.code == pb.ERROR_WRONG_SCHEMA_VERSION
    assert f"schema_version {version}" in r.message and "set schema_version = 1" in r.message
    if version == 0:
        assert "field missing" in r.message


def test_messages_without_schema_version_skip_that_check() -> None:
    pose = pb.Pose(position=pb.Vec3(x=1.0))
    assert decode(pb.Pose, pose.SerializeToString()) == pose


FIELDS = ["position.x", "position.y", "position.z", "orientation.w", "orientation.x", "orientation.y", "orientation.z"]


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_not_finite_pose(field: str, value: float) -> None:
    msg = good_pose()
    part, comp = field.split(".")
    setattr(getattr(msg.pose, part), comp, value)
    decoded = decode(pb.HandlePose, msg.SerializeToString())  # NaN survives the wire
    r = rejection(validate_handle_pose(decoded))
    assert r.code == pb.ERROR_NOT_FINITE
    assert "NaN or Inf" in r.message and "tracking_valid = false" in r.message


@pytest.mark.parametrize("scale", [0.0, 0.5, 0.998, 1.0011, 2.0])
def test_non_unit_quaternion(scale: float) -> None:
    msg = good_pose()
    q = msg.pose.orientation
    q.w, q.x = q.w * scale, q.x * scale
    r = rejection(validate_handle_pose(msg))
    assert r.code == pb.ERROR_NON_UNIT_QUATERNION
    assert "normalize the quaternion" in r.message


@pytest.mark.parametrize("scale", [0.9991, 1.0, 1.0009])
def test_quaternion_within_tolerance_is_accepted(scale: float) -> None:
    msg = good_pose()
    q = msg.pose.orientation
    q.w, q.x = q.w * scale, q.x * scale
    assert validate_handle_pose(msg) is None


def test_missing_orientation_is_a_zero_quaternion() -> None:
    msg = good_pose()
    msg.pose.ClearField("orientation")
    r = rejection(validate_handle_pose(msg))
    assert r.code == pb.ERROR_NON_UNIT_QUATERNION and "all zeros" in r.message


def test_missing_pose_is_truncated() -> None:
    msg = good_pose()
    msg.ClearField("pose")
    r = rejection(validate_handle_pose(decode(pb.HandlePose, msg.SerializeToString())))
    assert r.code == pb.ERROR_TRUNCATED and "fill pose.position" in r.message


def test_out_of_range_position() -> None:
    msg = good_pose()
    msg.pose.position.x = 400.0  # e.g. millimetres sent as metres
    r = rejection(validate_handle_pose(msg))
    assert r.code == pb.ERROR_OUT_OF_RANGE
    assert "send metres" in r.message and "100 m" in r.message
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 57.0, 57.0, 57.0  # |p| = 98.7 m
    assert validate_handle_pose(msg) is None


@pytest.mark.parametrize("field", ["force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z"])
def test_measured_wrench_not_finite_and_out_of_range(field: str) -> None:
    part, comp = field.split(".")
    msg = good_wrench()
    setattr(getattr(msg.wrench, part), comp, math.nan)
    r = rejection(validate_measured_wrench(msg))
    assert r.code == pb.ERROR_NOT_FINITE and "finite readings" in r.message
    msg = good_wrench()
    limit = codec.MAX_FORCE_N if part == "force" else codec.MAX_TORQUE_NM
    setattr(getattr(msg.wrench, part), comp, -1.01 * limit)
    r = rejection(validate_measured_wrench(msg))
    assert r.code == pb.ERROR_OUT_OF_RANGE and "force first then torque" in r.message
    setattr(getattr(msg.wrench, part), comp, 0.99 * limit)
    assert validate_measured_wrench(msg) is None


def test_measured_wrench_missing_is_truncated_but_zero_wrench_is_fine() -> None:
    msg = good_wrench()
    msg.ClearField("wrench")
    r = rejection(validate_measured_wrench(msg))
    assert r.code == pb.ERROR_TRUNCATED and "fill wrench.force" in r.message
    msg.wrench.SetInParent()  # present but all zero: a legitimate reading
    assert validate_measured_wrench(decode(pb.MeasuredWrench, msg.SerializeToString())) is None


def test_rejection_to_error() -> None:
    err = Rejection(pb.ERROR_NON_UNIT_QUATERNION, "normalize").to_error("demo", "alice", 4)
    assert (err.schema_version, err.session, err.trainee, err.code, err.message, err.count) == (
        1, "demo", "alice", pb.ERROR_NON_UNIT_QUATERNION, "normalize", 4)


def test_encode_stamps_version_and_refuses_oversize() -> None:
    data = codec.encode(pb.Join(session="demo", trainee="alice"))
    assert pb.Join.FromString(data).schema_version == 1
    kept = codec.encode(pb.Join(schema_version=5))
    assert pb.Join.FromString(kept).schema_version == 5  # an explicit version is not overwritten
    with pytest.raises(ValueError, match="over the 4096-byte limit"):
        codec.encode(pb.Join(client_name="x" * 5000))
    assert len(codec.encode(pb.Join(client_name="x" * 5000), max_bytes=codec.MAX_OUTPUT_BYTES)) > 5000


def test_not_bytes_is_refused() -> None:
    r = rejection(decode(pb.HandlePose, 12345))  # type: ignore[arg-type]
    assert r.code == pb.ERROR_TRUNCATED and "not bytes" in r.message


def test_zenoh_zbytes_payload_is_accepted() -> None:
    import zenoh

    msg = good_pose()
    assert decode(pb.HandlePose, zenoh.ZBytes(msg.SerializeToString())) == msg


def test_docstring_examples_run() -> None:
    """Every docstring example of cocarry.protocol.codec is a test."""
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module("cocarry.protocol.codec"))
    assert result.attempted > 0 and result.failed == 0


def test_spec_states_the_numbers_the_code_uses() -> None:
    """protocol/SPEC.md quotes limits and timeouts; fail when the code moves and the SPEC does not."""
    from pathlib import Path

    from cocarry.server.config import CoreParams

    spec = Path(codec.__file__).with_name("SPEC.md").read_text(encoding="utf-8")
    p = CoreParams()
    quoted = [
        f"MAX_MESSAGE_BYTES = {codec.MAX_MESSAGE_BYTES}",
        "| |q| - 1 | ≤ 1e-3" if codec.QUATERNION_NORM_TOLERANCE == 1e-3 else "quaternion tolerance changed",
        f"|position| ≤ {codec.MAX_POSITION_M:g} m",
        f"±{codec.MAX_FORCE_N:g} N for force and ±{codec.MAX_TORQUE_NM:g} N m",
        f"at most {p.max_jump_m:g} m from the\nlast accepted pose",
        f"turn at most {p.max_rotation_jump_rad:g} rad ({math.degrees(p.max_rotation_jump_rad):.3g}°) from the last accepted pose",
        f"release timeout (default {p.release_timeout_s:g} s)",
        f"no input for {p.stale_after_s * 1000:g} ms",
        f"first {p.max_extrapolation_s * 1000:g} ms of silence",
        f"{p.rate_limit_factor:g} × nominal ({p.rate_limit_factor * p.nominal_rate_hz:g} Hz for VR, "
        f"{p.rate_limit_factor * p.real_nominal_rate_hz:g} Hz for robots), past a {p.burst:g}-message burst",
        f"at most every {p.error_interval_s:g} s",
        f"every {p.wrench_every_ticks} ticks ({1000 / p.wrench_every_ticks:g} Hz)",
        f"### SessionState (server → all, `.../state`, {p.state_rate_hz:g} Hz)",
    ]
    missing = [text for text in quoted if " ".join(text.split()) not in " ".join(spec.split())]
    assert not missing, f"SPEC.md no longer says: {missing}"


def test_huge_finite_values_are_out_of_range_not_called_infinite():
    """The finite check sums the values first (fast); a sum that overflows must not turn 1e308 into 'NaN or Inf'."""
    m = pb.HandlePose(schema_version=1)
    m.pose.position.x = m.pose.position.y = 1e308
    m.pose.orientation.w = 1.0
    assert validate_handle_pose(m).code == pb.ERROR_OUT_OF_RANGE
    m.pose.position.y = -math.inf
    assert validate_handle_pose(m).code == pb.ERROR_NOT_FINITE
    w = pb.MeasuredWrench(schema_version=1)
    w.wrench.force.x, w.wrench.torque.z = math.inf, -math.inf  # inf - inf = NaN in the sum: still called infinite
    assert validate_measured_wrench(w).code == pb.ERROR_NOT_FINITE
