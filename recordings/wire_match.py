"""Replayed WrenchOuts checked against their recorded bytes in bulk (compiled, numba).

A two-trainee session publishes ~640 WrenchOuts a simulated second; building each
as a protobuf message to serialize and compare costs more than the physics that
made it. Replay instead hands a run of them here as columns (``session.WrenchRows``):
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

from dataclasses import dataclass

import numpy as np
from numba import njit

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.server.session import SCHEMA_VERSION, WrenchRows

_SERVER_TIME_TAG = (8 << 3) | 0  # WrenchOut.server_time_ns, a varint
_U64 = np.uint64


@dataclass(frozen=True)
class TraineeFields:
    """Each trainee's constant WrenchOut bytes: fields 1-3 (``head``) and field 9 (``frame``), concatenated."""

    head: np.ndarray  # uint8
    head_at: np.ndarray  # int64 (n + 1) offsets
    frame: np.ndarray
    frame_at: np.ndarray


def trainee_fields(schema_version: int, session: str, trainees: list[str], frames: list[str]) -> TraineeFields:
    """The constant fields, serialized by protobuf itself (so strings and their lengths are its own)."""
    heads = [pb.WrenchOut(schema_version=schema_version, session=session, trainee=t).SerializeToString() for t in trainees]
    tails = [pb.WrenchOut(frame=f).SerializeToString() for f in frames]

    def blob(parts: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
        at = np.zeros(len(parts) + 1, dtype=np.int64)
        at[1:] = np.cumsum([len(p) for p in parts])
        return np.frombuffer(b"".join(parts) or b"\0", dtype=np.uint8).copy(), at

    head, head_at = blob(heads)
    frame, frame_at = blob(tails)
    return TraineeFields(head, head_at, frame, frame_at)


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
def _put_vector3(buf: np.ndarray, pos: int, tag: int, b: np.ndarray, first: int) -> int:
    """A Vector3 submessage from bits b[first : first + 3] (its length fits one byte: at most 27)."""
    buf[pos] = tag
    start = pos + 2
    end = _put_double(buf, start, 0x09, b[first])
    end = _put_double(buf, end, 0x11, b[first + 1])
    end = _put_double(buf, end, 0x19, b[first + 2])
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
    if tick[i] != _U64(0):
        buf[pos] = 0x20
        pos = _put_varint(buf, pos + 1, tick[i])
    pos = _put_double(buf, pos, 0x29, sim_bits[i])
    if seq[i] != _U64(0):
        buf[pos] = 0x30
        pos = _put_varint(buf, pos + 1, seq[i])
    if client[i] != 0:
        buf[pos] = 0x38
        pos = _put_varint(buf, pos + 1, _U64(client[i]))  # two's complement: 10 bytes when negative
    server_time_at = pos
    for k in range(frame_at[s], frame_at[s + 1]):
        buf[pos] = frame[k]
        pos += 1
    buf[pos] = 0x52  # wrench: force and torque, always present
    start = pos + 2
    end = _put_vector3(buf, start, 0x0A, wrench_bits[i], 0)
    end = _put_vector3(buf, end, 0x12, wrench_bits[i], 3)
    buf[pos + 1] = end - start
    pos = end
    if saturation[i] != 0:
        buf[pos] = 0x58
        pos = _put_varint(buf, pos + 1, _U64(saturation[i]))
    if status[i] != 0:
        buf[pos] = 0x60
        pos = _put_varint(buf, pos + 1, _U64(status[i]))
    return pos, server_time_at


@njit(cache=True)
def _first_unequal(
    recorded: np.ndarray, recorded_at: np.ndarray, slot: np.ndarray, tick: np.ndarray, sim_bits: np.ndarray, seq: np.ndarray,
    client: np.ndarray, status: np.ndarray, wrench_bits: np.ndarray, saturation: np.ndarray,
    head: np.ndarray, head_at: np.ndarray, frame: np.ndarray, frame_at: np.ndarray,
) -> int:  # fmt: skip
    buf = np.empty(512, dtype=np.uint8)
    for i in range(slot.shape[0]):
        n, cut = _encode(i, buf, slot, tick, sim_bits, seq, client, status, wrench_bits, saturation, head, head_at, frame, frame_at)
        r0, r1 = recorded_at[i], recorded_at[i + 1]
        if r1 - r0 < n:
            return i
        for k in range(cut):
            if recorded[r0 + k] != buf[k]:
                return i
        q = r0 + cut
        if q < r1 and recorded[q] == _SERVER_TIME_TAG:  # the recorded wall clock: passed over
            q += 1
            while q < r1 and recorded[q] >= 0x80:
                q += 1
            q += 1
        if r1 - q != n - cut:
            return i
        for k in range(n - cut):
            if recorded[q + k] != buf[cut + k]:
                return i
    return -1


@njit(cache=True)
def _encode_all(
    slot: np.ndarray, tick: np.ndarray, sim_bits: np.ndarray, seq: np.ndarray, client: np.ndarray, status: np.ndarray,
    wrench_bits: np.ndarray, saturation: np.ndarray, head: np.ndarray, head_at: np.ndarray, frame: np.ndarray, frame_at: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    m = slot.shape[0]
    out = np.empty(m * 512, dtype=np.uint8)
    at = np.zeros(m + 1, dtype=np.int64)
    buf = np.empty(512, dtype=np.uint8)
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
    out, at = _encode_all(*_columns(rows), fields.head, fields.head_at, fields.frame, fields.frame_at)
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
    at = np.zeros(len(recorded) + 1, dtype=np.int64)
    at[1:] = np.cumsum([len(d) for d in recorded])
    blob = np.frombuffer(b"".join(recorded) or b"\0", dtype=np.uint8)
    return int(_first_unequal(blob, at, *_columns(rows), fields.head, fields.head_at, fields.frame, fields.frame_at))
