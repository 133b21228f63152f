"""Replayed WrenchOuts checked against their recorded bytes in bulk (compiled, numba).

A two-trainee session publishes ~640 WrenchOuts a simulated second; building each
as a protobuf message to serialize and compare costs more than the physics that
made it. Replay instead hands a run of them here as columns (``replay_core.WrenchRows``):
each is encoded the way protobuf's own serializer writes a ``pb.WrenchOut`` (fields
in number order, proto3 defaults left out by their bits, so -0.0 is written;
``wrench`` and its ``force``/``torque`` always present) and compared with the
recorded bytes, skipping the recorded ``server_time_ns`` (field 8, the wall clock).

Equal bytes mean equal messages; anything else — a value, another serializer's
field order, unknown fields — is not decided here: replay then compares the slow
way, which names the field (:mod:`cocarry.recordings.replay`). The encoding is held
to ``SerializeToString`` by ``tests/test_wire_match.py``.

Only VR trainees' WrenchOuts come here (a real robot's also carry ``proxy_command``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from ..protocol import cocarry_pb2 as pb
from ..server import physics
from ..server.kernels import GENERATION_FLAG_W, drop_stale_cache
from ..server.physics import team_and_internal_compiled
from ..server.session import SCHEMA_VERSION
from .replay_core import WrenchRows

_SERVER_TIME_TAG = (8 << 3) | 0  # WrenchOut.server_time_ns, a varint
_U64 = np.uint64


@dataclass(frozen=True)
class TraineeFields:
    """Each trainee's constant WrenchOut bytes: fields 1-3 (``head``) and field 9 (``frame``), concatenated."""

    head: np.ndarray  # uint8
    head_at: np.ndarray  # int64 (n + 1) offsets
    frame: np.ndarray
    frame_at: np.ndarray

    @property
    def max_bytes(self) -> int:
        """An upper bound of one encoded WrenchOut: the longest constant fields and every other at its longest
        (tick, seq, client time and flags 11 bytes each, sim_time 9, the wrench 62)."""
        return int(np.diff(self.head_at).max() + np.diff(self.frame_at).max()) + 5 * 11 + 9 + 62 + 16


def trainee_fields(schema_version: int, session: str, trainees: list[str], frames: list[str]) -> TraineeFields:
    """The constant fields, serialized by protobuf itself (so strings and their lengths are its own)."""
    heads = [pb.WrenchOut(schema_version=schema_version, session=session, trainee=t).SerializeToString() for t in trainees]
    tails = [pb.WrenchOut(frame=f).SerializeToString() for f in frames]

    head, head_at = _blob(heads)
    frame, frame_at = _blob(tails)
    return TraineeFields(head.copy(), head_at, frame.copy(), frame_at)


@njit(cache=True, inline="always")
def _put_varint(buf: np.ndarray, pos: int, value: np.uint64) -> int:
    v = _U64(value)
    while v >= _U64(0x80):
        buf[pos] = (v & _U64(0x7F)) | _U64(0x80)
        v = v >> _U64(7)
        pos += 1
    buf[pos] = v
    return pos + 1


@njit(cache=True, inline="always")
def _put_double(buf: np.ndarray, pos: int, tag: int, bits: np.uint64) -> int:
    """A double field (its tag, then the 8 bytes little-endian), left out when its bits are 0."""
    if bits == _U64(0):
        return pos
    buf[pos] = tag
    pos += 1
    for k in range(8):
        buf[pos + k] = (bits >> _U64(8 * k)) & _U64(0xFF)
    return pos + 8


@njit(cache=True, inline="always")
def _put_varint_field(buf: np.ndarray, pos: int, tag: int, value: np.uint64) -> int:
    """A varint field (its tag, then the value), left out when the value is 0 (proto3's default)."""
    if value == _U64(0):
        return pos
    buf[pos] = tag
    return _put_varint(buf, pos + 1, value)


@njit(cache=True, inline="always")
def _put_vec3(buf: np.ndarray, pos: int, tag: int, b: np.ndarray, ix: int, iy: int, iz: int) -> int:
    """A Vec3 submessage of the doubles whose bits are b[ix], b[iy], b[iz] (its length fits one byte: at most 27)."""
    buf[pos] = tag
    start = pos + 2
    end = _put_double(buf, start, 0x09, b[ix])
    end = _put_double(buf, end, 0x11, b[iy])
    end = _put_double(buf, end, 0x19, b[iz])
    buf[pos + 1] = end - start
    return end


@njit(cache=True)
def _put_six(buf: np.ndarray, pos: int, tag: int, b: np.ndarray, o: int) -> int:
    """A Wrench or Twist submessage (two Vec3s, fields 1 and 2) of the doubles whose bits are b[o:o+6]."""
    buf[pos] = tag
    start = pos + 2
    end = _put_vec3(buf, start, 0x0A, b, o, o + 1, o + 2)
    end = _put_vec3(buf, end, 0x12, b, o + 3, o + 4, o + 5)
    buf[pos + 1] = end - start
    return end


@njit(cache=True)
def _encode(
    i: int, buf: np.ndarray, slot: np.ndarray, tick: np.ndarray, sim_bits: np.ndarray, seq: np.ndarray, client: np.ndarray,
    status: np.ndarray, wrench_bits: np.ndarray, saturation: np.ndarray,
    head: np.ndarray, head_at: np.ndarray, frame: np.ndarray, frame_at: np.ndarray,
) -> tuple[int, int]:  # fmt: skip
    """Row ``i`` without its server_time_ns into ``buf``: (its length, where field 8 would go)."""
    s = slot[i]
    pos = 0
    for k in range(head_at[s], head_at[s + 1]):
        buf[pos] = head[k]
        pos += 1
    pos = _put_varint_field(buf, pos, 0x20, tick[i])
    pos = _put_double(buf, pos, 0x29, sim_bits[i])
    pos = _put_varint_field(buf, pos, 0x30, seq[i])
    pos = _put_varint_field(buf, pos, 0x38, _U64(client[i]))  # two's complement: 10 bytes when negative
    server_time_at = pos
    for k in range(frame_at[s], frame_at[s + 1]):
        buf[pos] = frame[k]
        pos += 1
    pos = _put_six(buf, pos, 0x52, wrench_bits[i], 0)  # wrench: force and torque, always present
    pos = _put_varint_field(buf, pos, 0x58, _U64(saturation[i]))
    pos = _put_varint_field(buf, pos, 0x60, _U64(status[i]))
    return pos, server_time_at


@njit(cache=True)
def _first_unequal(
    recorded: np.ndarray, recorded_at: np.ndarray, slot: np.ndarray, tick: np.ndarray, sim_bits: np.ndarray, seq: np.ndarray,
    client: np.ndarray, status: np.ndarray, wrench_bits: np.ndarray, saturation: np.ndarray,
    head: np.ndarray, head_at: np.ndarray, frame: np.ndarray, frame_at: np.ndarray, buf: np.ndarray,
) -> int:  # fmt: skip
    for i in range(slot.shape[0]):
        n, cut = _encode(i, buf, slot, tick, sim_bits, seq, client, status, wrench_bits, saturation, head, head_at, frame, frame_at)
        if not _equal_but_wall_clock(recorded, recorded_at[i], recorded_at[i + 1], buf, n, cut, _SERVER_TIME_TAG):
            return i
    return -1


@njit(cache=True, inline="always")
def _equal_but_wall_clock(recorded: np.ndarray, r0: int, r1: int, buf: np.ndarray, n: int, cut: int, tag: int) -> bool:
    """Whether recorded[r0:r1] is buf[:n] with, at ``cut``, perhaps a varint field ``tag`` (the wall clock) more."""
    if r1 - r0 < n:
        return False
    for k in range(cut):
        if recorded[r0 + k] != buf[k]:
            return False
    q = r0 + cut
    if q < r1 and recorded[q] == tag:  # the recorded wall clock: passed over
        q += 1
        while q < r1 and recorded[q] >= 0x80:
            q += 1
        q += 1
    if r1 - q != n - cut:
        return False
    for k in range(n - cut):
        if recorded[q + k] != buf[cut + k]:
            return False
    return True


def _blob(parts: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """``parts`` concatenated, and where each starts (n + 1 offsets)."""
    at = np.zeros(len(parts) + 1, dtype=np.int64)
    at[1:] = np.cumsum([len(p) for p in parts])
    return np.frombuffer(b"".join(parts) or b"\0", dtype=np.uint8), at


@njit(cache=True)
def _encode_all(
    slot: np.ndarray, tick: np.ndarray, sim_bits: np.ndarray, seq: np.ndarray, client: np.ndarray, status: np.ndarray,
    wrench_bits: np.ndarray, saturation: np.ndarray, head: np.ndarray, head_at: np.ndarray, frame: np.ndarray, frame_at: np.ndarray,
    buf: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    m = slot.shape[0]
    out = np.empty(m * buf.shape[0], dtype=np.uint8)
    at = np.zeros(m + 1, dtype=np.int64)
    for i in range(m):
        n, _ = _encode(i, buf, slot, tick, sim_bits, seq, client, status, wrench_bits, saturation, head, head_at, frame, frame_at)
        out[at[i] : at[i] + n] = buf[:n]
        at[i + 1] = at[i] + n
    return out, at


def _columns(rows: WrenchRows) -> tuple[np.ndarray, ...]:
    wrench = np.ascontiguousarray(rows.wrench, dtype=np.float64)
    sim_time = np.ascontiguousarray(rows.sim_time, dtype=np.float64)
    return (
        np.ascontiguousarray(rows.slot, dtype=np.int64), np.ascontiguousarray(rows.tick, dtype=np.uint64), sim_time.view(np.uint64),
        np.ascontiguousarray(rows.seq, dtype=np.uint64), np.ascontiguousarray(rows.client_time_ns, dtype=np.int64),
        np.ascontiguousarray(rows.status, dtype=np.int64), wrench.view(np.uint64), np.ascontiguousarray(rows.saturation, dtype=np.int64),
    )  # fmt: skip


def encode_wrench_outs(rows: WrenchRows, fields: TraineeFields) -> list[bytes]:
    """Each row's serialization with server_time_ns left out (0), as ``SerializeToString`` gives it.

    >>> f = trainee_fields(SCHEMA_VERSION, "s", ["a"], ["proxy/a"])
    >>> r = WrenchRows(np.array([0]), np.array([5], np.uint64), np.array([0.005]), np.array([3], np.uint64),
    ...                np.array([0]), np.array([1]), np.zeros((1, 6)), np.array([0]))
    >>> encode_wrench_outs(r, f)[0] == r.message(0, "s", "a", "proxy/a").SerializeToString()
    True
    """
    out, at = _encode_all(*_columns(rows), fields.head, fields.head_at, fields.frame, fields.frame_at, np.empty(fields.max_bytes, dtype=np.uint8))
    data = out.tobytes()
    return [data[at[i] : at[i + 1]] for i in range(len(rows))]


def first_unequal(rows: WrenchRows, recorded: list[bytes], fields: TraineeFields) -> int:
    """Index of the first row whose encoding differs from ``recorded[i]`` (its server_time_ns aside), -1 if none.

    >>> f = trainee_fields(SCHEMA_VERSION, "s", ["a"], ["proxy/a"])
    >>> r = WrenchRows(np.array([0]), np.array([5], np.uint64), np.array([0.005]), np.array([3], np.uint64),
    ...                np.array([0]), np.array([1]), np.zeros((1, 6)), np.array([0]))
    >>> m = r.message(0, "s", "a", "proxy/a"); m.server_time_ns = 1_700_000_000_000_000_000
    >>> first_unequal(r, [m.SerializeToString()], f)
    -1
    """
    if len(recorded) != len(rows):
        raise ValueError(f"{len(rows)} rows but {len(recorded)} recorded messages")
    blob, at = _blob(recorded)
    buf = np.empty(fields.max_bytes, dtype=np.uint8)
    return int(_first_unequal(blob, at, *_columns(rows), fields.head, fields.head_at, fields.frame, fields.frame_at, buf))


# ---- SessionState ------------------------------------------------------------------
_STATE_SERVER_TIME_TAG = (5 << 3) | 0  # SessionState.server_time_ns


@dataclass(frozen=True)
class StateFields:
    """Constant SessionState bytes: fields 1-2 (``head``), and per trainee its TraineeState fields 1-2
    (``trainee``, concatenated at ``trainee_at``); ``offsets``: where payload_T, payload_V, proxy_T,
    ee_T, handle_T, wrench, saturated and energy start in the flat state."""

    head: np.ndarray
    trainee: np.ndarray
    trainee_at: np.ndarray
    offsets: np.ndarray

    @property
    def max_trainee_bytes(self) -> int:
        """An upper bound of one encoded TraineeState: the longest name and role, status, saturation and
        last_seq 11 bytes each, three poses 69 bytes each, a wrench 62, five energy doubles 9 bytes each
        and the generating flag 2."""
        return int(np.diff(self.trainee_at).max()) + 3 * 11 + 3 * 69 + 62 + 5 * 9 + 2 + 16

    def max_bytes(self, n_trainees: int) -> int:
        """An upper bound of one encoded SessionState (tick 11 bytes, sim_time 9, the flags 4, the payload's
        pose 69 and twist 62, two wrenches 62 each, each TraineeState with its tag and length 4 more)."""
        return int(self.head.shape[0]) + 11 + 9 + 4 + 69 + 62 + 2 * 62 + n_trainees * (self.max_trainee_bytes + 4) + 16


def state_fields(schema_version: int, session: str, trainees: list[str], roles: list[int], flat_offsets: dict[str, int]) -> StateFields:
    """The constant fields, serialized by protobuf itself."""
    head = pb.SessionState(schema_version=schema_version, session=session).SerializeToString()
    parts = [pb.TraineeState(trainee=t, role=r).SerializeToString() for t, r in zip(trainees, roles)]
    at = np.zeros(len(parts) + 1, dtype=np.int64)
    at[1:] = np.cumsum([len(p) for p in parts])
    names = ("payload_T", "payload_V", "proxy_T", "ee_T", "handle_T", "wrench", "saturated", "energy")
    return StateFields(
        np.frombuffer(head, dtype=np.uint8).copy(), np.frombuffer(b"".join(parts), dtype=np.uint8).copy(), at,
        np.array([flat_offsets[n] for n in names], dtype=np.int64),
    )  # fmt: skip


@njit(cache=True, inline="always")
def _sqrt_max0(v: float) -> float:
    """math.sqrt(max(v, 0.0)) as Python computes it (max keeps its first argument unless 0.0 > v)."""
    if 0.0 > v:
        v = 0.0
    return math.sqrt(v)


@njit(cache=True)
def _quaternion_of_rows(m: np.ndarray, o: int, q: np.ndarray) -> bool:
    """``frames._quaternion_of_rows``: the same operations in the same order, into ``q``; False where
    that function falls back to numpy (degenerate or non-finite rotations: left to the slow path)."""
    m00, m01, m02 = m[o], m[o + 1], m[o + 2]
    m10, m11, m12 = m[o + 4], m[o + 5], m[o + 6]
    m20, m21, m22 = m[o + 8], m[o + 9], m[o + 10]
    trace = m00 + m11 + m22
    if trace >= m00 and trace >= m11 and trace >= m22:
        s = 2.0 * _sqrt_max0(1.0 + trace)
        if not s > 0.0:
            return False
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * _sqrt_max0(1.0 + m00 - m11 - m22)
        if not s > 0.0:
            return False
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 >= m22:
        s = 2.0 * _sqrt_max0(1.0 + m11 - m00 - m22)
        if not s > 0.0:
            return False
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * _sqrt_max0(1.0 + m22 - m00 - m11)
        if not s > 0.0:
            return False
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not (0.0 < norm < math.inf):
        return False
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    q[0], q[1], q[2], q[3] = w + 0.0, x + 0.0, y + 0.0, z + 0.0
    return True


@njit(cache=True)
def _put_pose(buf: np.ndarray, pos: int, tag: int, m: np.ndarray, mb: np.ndarray, o: int, q: np.ndarray, qb: np.ndarray) -> int:
    """A Pose submessage of the row-major 4x4 at m[o:o+16] (``mb``: m's bits; ``qb``: the bits of the
    scratch quaternion ``q``); -1 if its rotation is left to the slow path."""
    if not _quaternion_of_rows(m, o, q):
        return -1
    buf[pos] = tag
    start = pos + 2
    end = _put_vec3(buf, start, 0x0A, mb, o + 3, o + 7, o + 11)
    buf[end] = 0x12
    qs = end + 2
    qe = _put_double(buf, qs, 0x09, qb[0])
    qe = _put_double(buf, qe, 0x11, qb[1])
    qe = _put_double(buf, qe, 0x19, qb[2])
    qe = _put_double(buf, qe, 0x21, qb[3])
    buf[end + 1] = qe - qs
    buf[pos + 1] = qe - start
    return qe


@njit(cache=True)
def _encode_state(
    i: int, buf: np.ndarray, tick: np.ndarray, sim_time: np.ndarray, paused: np.ndarray, recording: np.ndarray, flat: np.ndarray,
    wrench_to_lc: np.ndarray, status: np.ndarray, last_seq: np.ndarray, head: np.ndarray, trainee: np.ndarray,
    trainee_at: np.ndarray, offsets: np.ndarray, ts: np.ndarray,
) -> tuple[int, int]:  # fmt: skip
    """Row ``i`` without its server_time_ns: (its length, where field 5 would go); length -1 if a
    rotation is left to the slow path. ``buf`` and ``ts`` (one TraineeState, its length not known
    before it is written) are :meth:`StateFields.max_bytes` and ``max_trainee_bytes`` long."""
    m = flat[i]
    mb = m.view(np.uint64)  # the doubles' bits, as written
    n = status.shape[1]
    q = np.empty(4)
    qb = q.view(np.uint64)
    pos = 0
    for k in range(head.shape[0]):
        buf[pos] = head[k]
        pos += 1
    pos = _put_varint_field(buf, pos, 0x18, tick[i])
    pos = _put_double(buf, pos, 0x21, sim_time[i : i + 1].view(np.uint64)[0])
    cut = pos
    if paused[i]:
        buf[pos], buf[pos + 1] = 0x30, 1
        pos += 2
    pos = _put_pose(buf, pos, 0x3A, m, mb, offsets[0], q, qb)
    if pos < 0:
        return -1, 0
    pos = _put_six(buf, pos, 0x42, mb, offsets[1])
    w_at, s_at, e_at = offsets[5], offsets[6], offsets[7]
    for t in range(n):
        tp = 0
        for k in range(trainee_at[t], trainee_at[t + 1]):
            ts[tp] = trainee[k]
            tp += 1
        tp = _put_varint_field(ts, tp, 0x18, _U64(status[i, t]))
        for field, base in ((0x22, offsets[2]), (0x2A, offsets[3]), (0x32, offsets[4])):
            tp = _put_pose(ts, tp, field, m, mb, base + 16 * t, q, qb)
            if tp < 0:
                return -1, 0
        tp = _put_six(ts, tp, 0x3A, mb, w_at + 6 * t)
        mask = 0
        for c in range(6):
            if m[s_at + 6 * t + c] != 0.0:
                mask |= 1 << c
        tp = _put_varint_field(ts, tp, 0x40, _U64(mask))
        tp = _put_varint_field(ts, tp, 0x48, last_seq[i, t])
        e = e_at + 5 * t  # the energy observer: fields 10-14 (doubles), 15 (generating, a bool)
        for c in range(5):
            tp = _put_double(ts, tp, 0x51 + 8 * c, mb[e + c])
        if m[e + 4] < -GENERATION_FLAG_W:
            ts[tp], ts[tp + 1] = 0x78, 1
            tp += 2
        buf[pos] = 0x4A
        pos = _put_varint(buf, pos + 1, _U64(tp))
        buf[pos : pos + tp] = ts[:tp]
        pos += tp
    team, internal = team_and_internal_compiled(wrench_to_lc[i], m[w_at : w_at + 6 * n].copy().reshape(n, 6))
    pos = _put_six(buf, pos, 0x52, team.view(np.uint64), 0)
    pos = _put_six(buf, pos, 0x5A, internal.view(np.uint64), 0)
    if recording[i]:
        buf[pos], buf[pos + 1] = 0x60, 1
        pos += 2
    return pos, cut


def _state_columns(rows: Any) -> tuple[np.ndarray, ...]:
    return (
        np.ascontiguousarray(rows.tick, dtype=np.uint64), np.ascontiguousarray(rows.sim_time, dtype=np.float64),
        np.ascontiguousarray(rows.paused, dtype=np.bool_), np.ascontiguousarray(rows.recording, dtype=np.bool_),
        np.ascontiguousarray(rows.flat, dtype=np.float64), np.ascontiguousarray(rows.wrench_to_lc, dtype=np.float64),
        np.ascontiguousarray(rows.status, dtype=np.int64), np.ascontiguousarray(rows.last_seq, dtype=np.uint64),
    )  # fmt: skip


def _state_buffers(fields: StateFields, n_trainees: int) -> tuple[np.ndarray, np.ndarray]:
    return np.empty(fields.max_bytes(n_trainees), dtype=np.uint8), np.empty(fields.max_trainee_bytes, dtype=np.uint8)


@njit(cache=True)
def _states_first_unequal(
    recorded: np.ndarray, recorded_at: np.ndarray, buf: np.ndarray, tick: np.ndarray, sim_time: np.ndarray, paused: np.ndarray,
    recording: np.ndarray, flat: np.ndarray, wrench_to_lc: np.ndarray, status: np.ndarray, last_seq: np.ndarray,
    head: np.ndarray, trainee: np.ndarray, trainee_at: np.ndarray, offsets: np.ndarray, ts: np.ndarray,
) -> int:  # fmt: skip
    for i in range(tick.shape[0]):
        n, cut = _encode_state(i, buf, tick, sim_time, paused, recording, flat, wrench_to_lc, status, last_seq, head, trainee, trainee_at, offsets, ts)
        if n < 0 or not _equal_but_wall_clock(recorded, recorded_at[i], recorded_at[i + 1], buf, n, cut, _STATE_SERVER_TIME_TAG):
            return i
    return -1


@njit(cache=True)
def _encode_states(
    buf: np.ndarray, tick: np.ndarray, sim_time: np.ndarray, paused: np.ndarray, recording: np.ndarray, flat: np.ndarray,
    wrench_to_lc: np.ndarray, status: np.ndarray, last_seq: np.ndarray, head: np.ndarray, trainee: np.ndarray,
    trainee_at: np.ndarray, offsets: np.ndarray, ts: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    m = tick.shape[0]
    out = np.empty(m * buf.shape[0], dtype=np.uint8)
    at = np.zeros(m + 1, dtype=np.int64)
    for i in range(m):
        n, _ = _encode_state(i, buf, tick, sim_time, paused, recording, flat, wrench_to_lc, status, last_seq, head, trainee, trainee_at, offsets, ts)
        if n < 0:
            at[i + 1] = at[i]
            continue
        out[at[i] : at[i] + n] = buf[:n]
        at[i + 1] = at[i] + n
    return out, at


def encode_session_states(rows: Any, fields: StateFields) -> list[bytes | None]:
    """Each row's SessionState serialized as protobuf does, server_time_ns 0 (None where a rotation
    is degenerate: that is left to the slow path)."""
    cols = _state_columns(rows)
    buf, ts = _state_buffers(fields, cols[6].shape[1])
    out, at = _encode_states(buf, *cols, fields.head, fields.trainee, fields.trainee_at, fields.offsets, ts)
    data = out.tobytes()
    return [data[at[i] : at[i + 1]] or None for i in range(len(rows))]


def states_first_unequal(rows: Any, recorded: list[bytes], fields: StateFields) -> int:
    """Index of the first row whose encoding differs from ``recorded[i]`` (server_time_ns aside), -1 if none."""
    if len(recorded) != len(rows):
        raise ValueError(f"{len(rows)} rows but {len(recorded)} recorded messages")
    blob, at = _blob(recorded)
    cols = _state_columns(rows)
    buf, ts = _state_buffers(fields, cols[6].shape[1])
    return int(_states_first_unequal(blob, at, buf, *cols, fields.head, fields.trainee, fields.trainee_at, fields.offsets, ts))


def quaternion_of_matrix(m: np.ndarray) -> tuple[float, float, float, float] | None:
    """The compiled ``frames._quaternion_of_rows`` of a 4x4 (row-major) transform; None where that
    function falls back to numpy (the slow path decides those).

    >>> quaternion_of_matrix(np.eye(4))
    (1.0, 0.0, 0.0, 0.0)
    """
    q = np.empty(4)
    ok = _quaternion_of_rows(np.ascontiguousarray(m, dtype=np.float64).ravel(), 0, q)
    return tuple(q.tolist()) if ok else None


def warm_up() -> None:
    """Compile (or load from numba's cache) the bulk comparison, as replay calls it (set-up calls this,
    so no first replay pays for compilation): a few ticks of a default session, compared with themselves."""
    from . import compiled_inputs, reader
    from ..server.session import ROLE_OF_CONFIG, default_session_toml
    from .replay_core import ReplayCore

    drop_stale_caches()
    compiled_inputs.drop_stale_caches()
    core = ReplayCore.from_toml(default_session_toml(2), "warmup")
    core.collect_wrench_rows()
    core.collect_state_rows()
    core.defer_physics()
    core.advance(20)
    names = [s.name for s in core.slots]
    wrench_fields = trainee_fields(SCHEMA_VERSION, core.session, names, core.proxy_frames)
    fields = state_fields(SCHEMA_VERSION, core.session, names, [ROLE_OF_CONFIG[s.role] for s in core.slots], core.model.flat_offsets)
    rows, states = core.take_wrench_rows(), core.take_state_rows()
    assert first_unequal(rows, encode_wrench_outs(rows, wrench_fields), wrench_fields) == -1
    assert states_first_unequal(states, encode_session_states(states, fields), fields) == -1
    reader.preload_compiled()


def drop_stale_caches() -> bool:
    """Drop the encoders' cached machine code if :mod:`cocarry.server.physics` changed since (``_encode_state``
    compiles ``physics.team_and_internal_compiled`` into itself; numba checks only this file). :func:`warm_up` calls it."""
    try:
        return drop_stale_cache(Path(_encode_state._cache._cache_path), Path(physics.__file__), "wire_match.*.nb[ic]",
                                "wire_match.physics-sha256")  # fmt: skip
    except (AttributeError, OSError):  # another numba, or no writable cache folder
        return False
