"""Decoding and stateless validation of wire messages.

Every payload on a cocarry key is one serialized protobuf message of
``cocarry.v1`` (see ``cocarry.proto``). The server never trusts bytes: it calls
:func:`decode` and then :func:`validate_handle_pose` /
:func:`validate_measured_wrench`, and turns any :class:`Rejection` into a
counted ``pb.Error`` instead of raising. Stateful checks (sequence order, pose
jumps, flood/rate limits) live in the server's ``SessionCore``, not here.

Example:
    >>> from cocarry.protocol import cocarry_pb2 as pb
    >>> msg = pb.HandlePose(schema_version=1, session="demo", trainee="alice", seq=1)
    >>> msg.pose.orientation.w = 1.0
    >>> out = decode(pb.HandlePose, msg.SerializeToString())
    >>> validate_handle_pose(out) is None
    True
    >>> decode(pb.HandlePose, b"\\xff\\xff").code == pb.ERROR_TRUNCATED
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

from google.protobuf.message import DecodeError, Message

from . import cocarry_pb2 as pb
from .keys import SCHEMA_VERSION

MAX_MESSAGE_BYTES = 4096
"""Largest accepted payload. A HandlePose is ~100 bytes; 4 KiB leaves room for
long names and a SessionState with a handful of trainees, and bounds the work a
flood of junk can cause. It applies to everything a client sends (and so to
what the server decodes)."""

MAX_OUTPUT_BYTES = 65536
"""Limit clients use when decoding what the server sends: a SessionState grows
with the number of trainees (~300 bytes each), so it may exceed
MAX_MESSAGE_BYTES in big sessions."""

QUATERNION_NORM_TOLERANCE = 1e-3
"""Accepted | |q| - 1 |. Float32 clients (Unity) are well inside this."""

MAX_POSITION_M = 100.0
"""Largest accepted |position| of a handle in the station frame (a station
module is ~10 m; 100 m is unmistakably a bug, e.g. millimetres sent as metres)."""

MAX_FORCE_N = 5000.0
"""Largest accepted |force| component of a MeasuredWrench (beyond any
practical 6-axis sensor range)."""

MAX_TORQUE_NM = 1000.0
"""Largest accepted |torque| component of a MeasuredWrench."""

M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class Rejection:
    """Why a message was refused.

    ``code`` is a ``pb.ErrorCode`` value; ``message`` says what went wrong and
    what the sender should do about it.

    >>> r = Rejection(pb.ERROR_OVERSIZED, "too big")
    >>> r.name
    'ERROR_OVERSIZED'
    """

    code: int
    message: str

    @property
    def name(self) -> str:
        """Symbolic name of the code, e.g. ``"ERROR_NOT_FINITE"``."""
        return pb.ErrorCode.Name(self.code)

    def to_error(self, session: str = "", trainee: str = "", count: int = 0) -> pb.Error:
        """The ``pb.Error`` the server broadcasts for this rejection.

        >>> Rejection(pb.ERROR_TRUNCATED, "cut").to_error("demo", "alice", 3).count
        3
        """
        return pb.Error(
            schema_version=SCHEMA_VERSION,
            session=session,
            trainee=trainee,
            code=self.code,
            message=self.message,
            count=count,
        )


_VERSIONED: dict[type, bool] = {}  # message type -> whether it carries schema_version


def decode(
    message_type: type[M], data: bytes | bytearray | memoryview, max_bytes: int = MAX_MESSAGE_BYTES
) -> M | Rejection:
    """Parse ``data`` (bytes-like or a ``zenoh.ZBytes``) as ``message_type``, or say why not.

    Checks, in order: size (> ``max_bytes`` -> ERROR_OVERSIZED), protobuf
    parse (empty, truncated or garbage bytes -> ERROR_TRUNCATED), and, for messages
    that carry one, ``schema_version == 1`` (else ERROR_WRONG_SCHEMA_VERSION).

    >>> decode(pb.Join, pb.Join(schema_version=2).SerializeToString()).name
    'ERROR_WRONG_SCHEMA_VERSION'
    """
    type_name = message_type.DESCRIPTOR.full_name
    if type(data) is not bytes:  # (the common case, bytes, needs none of this)
        if hasattr(data, "to_bytes") and not isinstance(data, (bytes, bytearray, memoryview, int)):
            data = data.to_bytes()  # a zenoh.ZBytes payload
        if not isinstance(data, (bytes, bytearray, memoryview)):
            # bytes(12345) would silently make 12345 zero bytes: refuse anything not bytes-like
            return Rejection(pb.ERROR_TRUNCATED, f"{type_name}: payload is not bytes; send the serialized protobuf message")
        data = bytes(data)
    if not data:
        return Rejection(
            pb.ERROR_TRUNCATED,
            f"{type_name}: empty payload; put the serialized message in the Zenoh payload (not an attachment)",
        )
    if len(data) > max_bytes:
        return Rejection(
            pb.ERROR_OVERSIZED,
            f"{type_name}: payload larger than the {max_bytes}-byte limit; send one message per sample and keep names short",
        )
    try:
        msg = message_type.FromString(data)
    except (DecodeError, ValueError) as exc:  # upb raises DecodeError; keep ValueError for safety
        return Rejection(
            pb.ERROR_TRUNCATED,
            f"{type_name}: {len(data)} bytes do not parse as protobuf ({exc}); the payload was truncated or "
            f"is not a serialized {type_name}: send exactly the bytes of SerializeToString()/ToByteArray()",
        )
    versioned = _VERSIONED.get(message_type)
    if versioned is None:
        versioned = _VERSIONED[message_type] = "schema_version" in message_type.DESCRIPTOR.fields_by_name
    if versioned:
        version = msg.schema_version  # type: ignore[attr-defined]
        if version != SCHEMA_VERSION:
            hint = " (field missing: set it)" if version == 0 else ""
            return Rejection(
                pb.ERROR_WRONG_SCHEMA_VERSION,
                f"{type_name}: schema_version {version}{hint}, this server speaks {SCHEMA_VERSION}; "
                f"set schema_version = {SCHEMA_VERSION} and use a client built from cocarry/v1 cocarry.proto",
            )
    return msg


def _all_finite(*values: float) -> bool:
    """No NaN or Inf among ``values`` (a finite sum says so at once; huge finite values overflow it)."""
    return math.isfinite(sum(values)) or all(math.isfinite(v) for v in values)


def validate_handle_pose(msg: pb.HandlePose) -> Rejection | None:
    """Stateless checks of a decoded HandlePose; None if it is acceptable.

    ERROR_TRUNCATED if the pose is absent (a cut at a field boundary parses),
    ERROR_NOT_FINITE for NaN/Inf, ERROR_NON_UNIT_QUATERNION if
    | |q| - 1 | > 1e-3, ERROR_OUT_OF_RANGE if |position| > 100 m.

    >>> m = pb.HandlePose(schema_version=1)
    >>> validate_handle_pose(m).name
    'ERROR_TRUNCATED'
    """
    if not msg.HasField("pose"):
        return Rejection(
            pb.ERROR_TRUNCATED,
            "HandlePose has no pose (message truncated or pose never set); fill pose.position and pose.orientation",
        )
    p, q = msg.pose.position, msg.pose.orientation
    if not _all_finite(p.x, p.y, p.z, q.w, q.x, q.y, q.z):
        return Rejection(
            pb.ERROR_NOT_FINITE,
            f"HandlePose seq {msg.seq}: pose contains NaN or Inf "
            f"(position {p.x}, {p.y}, {p.z}; orientation {q.w}, {q.x}, {q.y}, {q.z}); "
            f"when tracking is lost send the last good pose with tracking_valid = false",
        )
    norm = math.sqrt(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return Rejection(
            pb.ERROR_NON_UNIT_QUATERNION,
            f"HandlePose seq {msg.seq}: |orientation| = {norm:.6g}, must be 1 within {QUATERNION_NORM_TOLERANCE:g}; "
            f"normalize the quaternion (w, x, y, z) before sending (all zeros means orientation was not set)",
        )
    distance = math.sqrt(p.x * p.x + p.y * p.y + p.z * p.z)
    if distance > MAX_POSITION_M:
        return Rejection(
            pb.ERROR_OUT_OF_RANGE,
            f"HandlePose seq {msg.seq}: position is {distance:.6g} m from the station origin, limit {MAX_POSITION_M:g} m; "
            f"send metres (not millimetres) in the station frame (right-handed, z up)",
        )
    return None


def validate_measured_wrench(msg: pb.MeasuredWrench) -> Rejection | None:
    """Stateless checks of a decoded MeasuredWrench; None if it is acceptable.

    ERROR_TRUNCATED if the wrench is absent, ERROR_NOT_FINITE for NaN/Inf,
    ERROR_OUT_OF_RANGE if a force component exceeds 5000 N or a torque
    component 1000 N m.

    >>> m = pb.MeasuredWrench(schema_version=1)
    >>> m.wrench.force.x = 1e6
    >>> validate_measured_wrench(m).name
    'ERROR_OUT_OF_RANGE'
    """
    if not msg.HasField("wrench"):
        return Rejection(
            pb.ERROR_TRUNCATED,
            "MeasuredWrench has no wrench (message truncated or wrench never set); fill wrench.force and wrench.torque",
        )
    f, t = msg.wrench.force, msg.wrench.torque
    force = (f.x, f.y, f.z)
    torque = (t.x, t.y, t.z)
    if not _all_finite(*force, *torque):
        return Rejection(
            pb.ERROR_NOT_FINITE,
            f"MeasuredWrench seq {msg.seq}: wrench contains NaN or Inf (force {force}, torque {torque}); "
            f"check the force sensor driver and send only finite readings",
        )
    worst_force = max(abs(v) for v in force)
    worst_torque = max(abs(v) for v in torque)
    if worst_force > MAX_FORCE_N or worst_torque > MAX_TORQUE_NM:
        return Rejection(
            pb.ERROR_OUT_OF_RANGE,
            f"MeasuredWrench seq {msg.seq}: |force| component {worst_force:.6g} N (limit {MAX_FORCE_N:g}) or "
            f"|torque| component {worst_torque:.6g} N m (limit {MAX_TORQUE_NM:g}) out of range; "
            f"send newtons and newton-metres, force first then torque",
        )
    return None


def encode(msg: Message, max_bytes: int = MAX_MESSAGE_BYTES) -> bytes:
    """Serialize ``msg``, stamping ``schema_version`` if the sender left it 0.

    Raises ``ValueError`` if the result would exceed ``max_bytes`` (so a
    sender learns at the source, not from a remote rejection). The server
    encodes its outputs with ``max_bytes=MAX_OUTPUT_BYTES``.

    >>> len(encode(pb.Join(session="demo", trainee="alice"))) > 0
    True
    """
    if "schema_version" in msg.DESCRIPTOR.fields_by_name and msg.schema_version == 0:  # type: ignore[attr-defined]
        msg.schema_version = SCHEMA_VERSION  # type: ignore[attr-defined]
    data = msg.SerializeToString()
    if len(data) > max_bytes:
        raise ValueError(f"{msg.DESCRIPTOR.full_name} serializes to {len(data)} bytes, over the {max_bytes}-byte limit")
    return data
