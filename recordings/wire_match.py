"""Replayed outputs checked against the recorded messages in bulk: decoded values, compared bit for bit.

A two-trainee session publishes ~640 WrenchOuts and 60 SessionStates a simulated second. Replay's core
(:mod:`cocarry.recordings.replay_core`) keeps them as rows (``WrenchRows``, ``StateRows``); here a run
of recorded messages is **decoded** into the same columns and the two compared, floats as their bits
(so -0.0 and NaN payloads count), the recorded wall clock (``server_time_ns``) left out.

* **The columns come from the messages' descriptors** (:class:`Columns`): every scalar leaf of the
  message (``wrench.force.x``, ``trainees[1].proxy.orientation.w`` ...), numbered once; the field
  numbers and wire types are protobuf's own (``cocarry_pb2``), not written here.
* **The decoder is compiled** (:func:`_decode`, numba): it walks the wire format by that table. Why
  not protobuf's own parser: reading a message's fields through the Python API costs ~5 µs a
  WrenchOut and ~30 µs a SessionState (measured: ``python -m cocarry.recordings.wire_match``), which
  would halve replay's speed; decoding here costs well under 1 µs. What it does not take — an unknown
  field, another wire type, a bad length, more trainees than the session has — it leaves undecided,
  and replay then compares the slow way, message by message, naming the field
  (:mod:`cocarry.recordings.replay`).
* **The expected values are the core's rows**, turned into the same columns with numpy: the poses'
  quaternions by :func:`cocarry.protocol.frames.quaternions_of_rotations` (the one conversion the live
  server's SessionStates use), team and internal wrench by ``physics.team_and_internal_wrenches`` (the
  live path's function, row by row), names from the core.

Proto3 leaves a default (0, 0.0, "") unwritten, and a decoded absent field is 0 here too, so
"written as 0" and "not written" are equal: values are compared, not bytes.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from numba import njit

from ..protocol import cocarry_pb2 as pb
from ..protocol.frames import quaternions_of_rotations
from ..server.kernels import GENERATION_FLAG_W
from ..server.layout import STATE
from ..server.physics import team_and_internal_wrenches
from ..server.session import SCHEMA_VERSION, SessionCore
from .replay_core import StateRows, WrenchRows

# what a field is to the decoder (the table's kinds)
_UNKNOWN, _VARINT, _FIXED64, _FIXED32, _BYTES, _MESSAGE, _REPEATED_MESSAGE = 0, 1, 2, 3, 4, 5, 6
_KIND = {
    FieldDescriptor.TYPE_DOUBLE: _FIXED64, FieldDescriptor.TYPE_FIXED64: _FIXED64, FieldDescriptor.TYPE_SFIXED64: _FIXED64,
    FieldDescriptor.TYPE_FLOAT: _FIXED32, FieldDescriptor.TYPE_FIXED32: _FIXED32, FieldDescriptor.TYPE_SFIXED32: _FIXED32,
    FieldDescriptor.TYPE_STRING: _BYTES, FieldDescriptor.TYPE_BYTES: _BYTES,
    FieldDescriptor.TYPE_MESSAGE: _MESSAGE,
}  # fmt: skip   (every other type is a varint: ints, bools, enums; sint* are not used by cocarry.proto)
_WIRE_OF_KIND = np.array([-1, 0, 1, 5, 2, 2, 2], dtype=np.int64)
_MAX_DEPTH = 8


@dataclass(frozen=True)
class Columns:
    """A message type flattened to numbered columns, and the table :func:`_decode` walks.

    ``names[c]`` is column c's path; a string takes two columns (``<path>@at``, ``<path>@len``: where
    its bytes are in the blob); a repeated message ``<path>[]`` of at most ``repeats[path]`` elements
    takes ``<path>#count`` and that many blocks of its element's columns.

    >>> c = Columns.of(pb.Vec3.DESCRIPTOR)
    >>> c.names, c.index("y")
    (('x', 'y', 'z'), 1)
    """

    names: tuple[str, ...]
    kind: np.ndarray  # int64 (nodes, max field + 1): what each field number of each node is
    target: np.ndarray  # int64 (nodes, max field + 1): its column (scalars, strings), or child node (messages)
    repeat_count: np.ndarray  # int64 (nodes, max field + 1): a repeated message's count column
    repeat_max: np.ndarray  # int64 (nodes, max field + 1): the most elements it may have
    stride: np.ndarray  # int64 (nodes, 2): a repeated message's element: its columns, where element 0 begins

    @staticmethod
    def of(descriptor: Descriptor, repeats: dict[str, int] | None = None) -> "Columns":
        repeats = dict(repeats or {})
        nodes: list[dict[int, tuple[int, int, int, int]]] = []  # per node: field -> (kind, target, count column, max)
        strides: list[list[int]] = []  # per node: [columns of one element, where element 0 begins] (repeated only)

        def add(desc: Descriptor, prefix: str, out: list[str]) -> int:
            """The node of ``desc``; its columns appended to ``out``, its targets indices into ``out``."""
            node = len(nodes)
            nodes.append({})
            strides.append([0, 0])
            for f in desc.fields:
                path = prefix + f.name
                kind = _KIND.get(f.type, _VARINT)
                repeated = f.is_repeated
                if repeated and kind != _MESSAGE:
                    raise ValueError(f"{path}: repeated scalars are not decoded here")
                if kind == _MESSAGE and repeated:
                    if path not in repeats:
                        raise ValueError(f"{path}: say how many elements it may have (repeats={{{path!r}: n}})")
                    count_col = len(out)
                    out.append(path + "#count")
                    element: list[str] = []
                    child = add(f.message_type, path + "[].", element)  # its targets: indices into one element
                    strides[child] = [len(element), len(out)]
                    for i in range(repeats[path]):
                        out.extend(name.replace(path + "[].", f"{path}[{i}].", 1) for name in element)
                    nodes[node][f.number] = (_REPEATED_MESSAGE, child, count_col, repeats[path])
                elif kind == _MESSAGE:
                    nodes[node][f.number] = (_MESSAGE, add(f.message_type, path + ".", out), 0, 0)
                elif kind == _BYTES:
                    nodes[node][f.number] = (_BYTES, len(out), 0, 0)
                    out.extend([path + "@at", path + "@len"])
                else:
                    nodes[node][f.number] = (kind, len(out), 0, 0)
                    out.append(path)
            return node

        names: list[str] = []
        add(descriptor, "", names)
        width = 1 + max((max(n) if n else 0) for n in nodes)
        tables = np.zeros((4, len(nodes), width), np.int64)  # kind, target, count column, max
        for i, fields in enumerate(nodes):
            for number, entry in fields.items():
                tables[:, i, number] = entry
        return Columns(tuple(names), tables[0], tables[1], tables[2], tables[3], np.array(strides, np.int64))

    def index(self, name: str) -> int:
        """The column of ``name``."""
        return self._index()[name]

    def _index(self) -> dict[str, int]:
        index = self.__dict__.get("_by_name")
        if index is None:
            index = {name: c for c, name in enumerate(self.names)}
            object.__setattr__(self, "_by_name", index)  # (derived from the frozen names: a view, not state)
        return index

    def __len__(self) -> int:
        return len(self.names)


@njit(cache=True)
def _varint(buf, pos, end):  # noqa: ANN001, ANN202
    """(value, position after it), position -1 if it runs past ``end`` or over 10 bytes."""
    value = np.uint64(0)
    for k in range(10):
        if pos >= end:
            return value, -1
        b = buf[pos]
        pos += 1
        value |= np.uint64(b & 0x7F) << np.uint64(7 * k)
        if b < 0x80:
            return value, pos
    return value, -1


@njit(cache=True)
def _decode(blob, at, kind, target, repeat_count, repeat_max, stride, out):  # noqa: ANN001, ANN202
    """Each message ``blob[at[i]:at[i + 1]]`` into row i of ``out`` (uint64: varints as their 64 bits,
    doubles as their bits, strings as where and how long); ``ok[i]`` False where the table does not
    take the message (an unknown field, another wire type, a bad length, too many elements, nesting
    deeper than the table)."""
    m = at.shape[0] - 1
    ok = np.ones(m, dtype=np.bool_)
    ends = np.empty(_MAX_DEPTH, dtype=np.int64)
    nodes = np.empty(_MAX_DEPTH, dtype=np.int64)
    bases = np.empty(_MAX_DEPTH, dtype=np.int64)
    width = kind.shape[1]
    for i in range(m):
        row = out[i]
        row[:] = 0
        pos, depth = at[i], 0
        ends[0], nodes[0], bases[0] = at[i + 1], 0, 0
        good = True
        while good:
            if pos == ends[depth]:
                if depth == 0:
                    break
                depth -= 1
                continue
            tag, pos = _varint(blob, pos, ends[depth])
            if pos < 0:
                good = False
                break
            field = np.int64(tag >> np.uint64(3))
            wire = np.int64(tag & np.uint64(7))
            node = nodes[depth]
            if field <= 0 or field >= width or kind[node, field] == _UNKNOWN or _WIRE_OF_KIND[kind[node, field]] != wire:
                good = False
                break
            k = kind[node, field]
            col = bases[depth] + target[node, field]
            if k == _VARINT:
                value, pos = _varint(blob, pos, ends[depth])
                if pos < 0:
                    good = False
                    break
                row[col] = value
            elif k == _FIXED64 or k == _FIXED32:
                size = 8 if k == _FIXED64 else 4
                if pos + size > ends[depth]:
                    good = False
                    break
                value = np.uint64(0)
                for b in range(size):
                    value |= np.uint64(blob[pos + b]) << np.uint64(8 * b)
                row[col] = value
                pos += size
            else:
                n, pos = _varint(blob, pos, ends[depth])
                if pos < 0 or n > np.uint64(ends[depth] - pos):
                    good = False
                    break
                n = np.int64(n)
                if k == _BYTES:
                    row[col], row[col + 1] = np.uint64(pos), np.uint64(n)
                    pos += n
                    continue
                if depth + 1 >= _MAX_DEPTH:
                    good = False
                    break
                child = target[node, field]
                base = bases[depth]
                if k == _REPEATED_MESSAGE:
                    counter = bases[depth] + repeat_count[node, field]
                    j = np.int64(row[counter])
                    if j >= repeat_max[node, field]:
                        good = False
                        break
                    row[counter] = np.uint64(j + 1)
                    base = bases[depth] + stride[child, 1] + j * stride[child, 0]
                depth += 1
                ends[depth], nodes[depth], bases[depth] = pos + n, child, base
        ok[i] = good
    return ok


@njit(cache=True)
def _strings_equal(blob, decoded, col, expected, expected_at, which):  # noqa: ANN001, ANN202
    """Per row: whether the string decoded at column ``col`` is ``expected[expected_at[which[i]]:...]``."""
    m = decoded.shape[0]
    same = np.ones(m, dtype=np.bool_)
    for i in range(m):
        start, n = np.int64(decoded[i, col]), np.int64(decoded[i, col + 1])
        e0, e1 = expected_at[which[i]], expected_at[which[i] + 1]
        if n != e1 - e0:
            same[i] = False
            continue
        for b in range(n):
            if blob[start + b] != expected[e0 + b]:
                same[i] = False
                break
    return same


def _blob(parts: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """``parts`` concatenated, and where each starts (n + 1 offsets)."""
    at = np.zeros(len(parts) + 1, dtype=np.int64)
    np.cumsum(np.fromiter(map(len, parts), dtype=np.int64, count=len(parts)), out=at[1:])
    return np.frombuffer(b"".join(parts) or b"\0", dtype=np.uint8), at


def decode(columns: Columns, recorded: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the blob of ``recorded``, their columns (m, len(columns)) uint64, which ones the table took).

    >>> c = Columns.of(pb.Vec3.DESCRIPTOR)
    >>> _, values, ok = decode(c, [pb.Vec3(x=1.0, z=-0.0).SerializeToString()])
    >>> values.view(np.float64).tolist(), ok.tolist()
    ([[1.0, 0.0, -0.0]], [True])
    """
    blob, at = _blob(recorded)
    out = np.zeros((len(recorded), len(columns)), dtype=np.uint64)
    ok = _decode(blob, at, columns.kind, columns.target, columns.repeat_count, columns.repeat_max, columns.stride, out)
    return blob, out, ok


def _bits(values: Any) -> np.ndarray:
    return np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)


def _ints(values: Any) -> np.ndarray:
    return np.asarray(values).astype(np.int64).view(np.uint64)  # (two's complement, as a varint carries it)


@dataclass(frozen=True)
class Expected:
    """What a session's outputs must carry besides the rows: the decoded columns, the strings per row
    kind (``strings[name]``: the names that column may hold, concatenated), the columns not compared."""

    columns: Columns
    strings: dict[str, tuple[np.ndarray, np.ndarray]]  # column path -> (bytes, offsets) of its candidates
    skipped: frozenset[str]

    def first_unequal(self, recorded: list[bytes], expected: np.ndarray, string_choice: dict[str, np.ndarray]) -> int:
        """Index of the first recorded message whose decoded columns are not ``expected`` (-1: none)."""
        blob, decoded, ok = decode(self.columns, recorded)
        ignored = [c for c, name in enumerate(self.columns.names) if name in self.skipped or name.endswith(("@at", "@len"))]
        strings = decoded[:, ignored].copy()  # (the string columns, for _strings_equal)
        decoded[:, ignored] = expected[:, ignored]  # not compared as numbers
        bad = ~ok | (decoded != expected).any(axis=1)
        decoded[:, ignored] = strings
        for path, (candidates, at) in self.strings.items():
            col = self.columns.index(path + "@at")
            bad |= ~_strings_equal(blob, decoded, col, candidates, at, string_choice[path])
        hits = np.flatnonzero(bad)
        return int(hits[0]) if hits.size else -1


def _candidates(names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    data = [n.encode() for n in names]
    at = np.zeros(len(data) + 1, dtype=np.int64)
    at[1:] = np.cumsum([len(d) for d in data])
    return np.frombuffer(b"".join(data) or b"\0", dtype=np.uint8).copy(), at


_WRENCH_OUT = Columns.of(pb.WrenchOut.DESCRIPTOR)


def wrench_fields(session: str, trainees: list[str], frames: list[str]) -> Expected:
    """What a session's VR WrenchOuts carry besides their rows: its name, the trainees' names and frames."""
    strings = {"session": _candidates([session]), "trainee": _candidates(trainees), "frame": _candidates(frames)}
    return Expected(_WRENCH_OUT, strings, frozenset({"server_time_ns"}))


def wrench_columns(rows: WrenchRows, fields: Expected) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The decoded columns ``rows`` must give (and which candidate string each row's strings are)."""
    c = fields.columns
    e = np.zeros((len(rows), len(c)), dtype=np.uint64)
    e[:, c.index("schema_version")] = SCHEMA_VERSION
    e[:, c.index("tick")] = rows.tick
    e[:, c.index("sim_time")] = _bits(rows.sim_time)
    e[:, c.index("answers_seq")] = rows.seq
    e[:, c.index("answers_client_time_ns")] = _ints(rows.client_time_ns)
    for k, name in enumerate(("wrench.force.x", "wrench.force.y", "wrench.force.z", "wrench.torque.x", "wrench.torque.y", "wrench.torque.z")):
        e[:, c.index(name)] = _bits(rows.wrench[:, k])
    e[:, c.index("saturation")] = rows.saturation
    e[:, c.index("status")] = rows.status
    slot = np.asarray(rows.slot, dtype=np.int64)
    return e, {"session": np.zeros(len(rows), dtype=np.int64), "trainee": slot, "frame": slot}


def first_unequal(rows: WrenchRows, recorded: list[bytes], fields: Expected) -> int:
    """Index of the first row whose recorded WrenchOut decodes to other values (its server_time_ns
    aside), or that the decoder leaves to the slow path; -1 if none.

    >>> f = wrench_fields("s", ["a"], ["proxy/a"])
    >>> r = WrenchRows(np.array([0]), np.array([5], np.uint64), np.array([0.005]), np.array([3], np.uint64),
    ...                np.array([0]), np.array([1]), np.zeros((1, 6)), np.array([0]))
    >>> m = r.message(0, "s", "a", "proxy/a"); m.server_time_ns = 1_700_000_000_000_000_000
    >>> first_unequal(r, [m.SerializeToString()], f)
    -1
    >>> m.wrench.force.x = -0.0
    >>> first_unequal(r, [m.SerializeToString()], f)
    0
    """
    if len(recorded) != len(rows):
        raise ValueError(f"{len(rows)} rows but {len(recorded)} recorded messages")
    expected, choice = wrench_columns(rows, fields)
    return fields.first_unequal(recorded, expected, choice)


# ---- SessionState ------------------------------------------------------------------
_POSES = (("proxy", "proxy_T"), ("end_effector", "ee_T"), ("handle", "handle_T"))
_ENERGY = ("energy_to_payload_j", "energy_from_payload_j", "energy_from_hand_j", "energy_stored_j", "energy_balance_rate_w")
_SIX = (".force.x", ".force.y", ".force.z", ".torque.x", ".torque.y", ".torque.z")
_TWIST = (".linear.x", ".linear.y", ".linear.z", ".angular.x", ".angular.y", ".angular.z")


@dataclass(frozen=True)
class StateFields:
    """What a session's SessionStates carry besides their rows (the :class:`Expected` of its size, the
    trainees' roles), and where each block of values goes: ``blocks[name]``, column indices shaped as
    the values they take (so one assignment fills a block for every row)."""

    expected: Expected
    roles: tuple[int, ...]
    blocks: dict[str, np.ndarray]

    @property
    def columns(self) -> Columns:
        return self.expected.columns


def state_fields(session: str, trainees: list[str], roles: list[int]) -> StateFields:
    """The session's name and trainees' names and roles, and its SessionState columns (``len(trainees)`` of them)."""
    n = len(trainees)
    columns = Columns.of(pb.SessionState.DESCRIPTOR, {"trainees": n})
    c = columns.index
    strings = {"session": _candidates([session]), **{f"trainees[{t}].trainee": _candidates([trainees[t]]) for t in range(n)}}
    trainee = [f"trainees[{t}]." for t in range(n)]
    pose_paths = ["payload_pose"] + [p + name for name, _ in _POSES for p in trainee]  # in quaternions_of_rotations order
    blocks = {
        "scalars": np.array([c(name) for name in ("tick", "sim_time", "paused", "recording")]),
        "position": np.array([[c(f"{path}.position.{a}") for a in "xyz"] for path in pose_paths]),
        "orientation": np.array([[c(f"{path}.orientation.{a}") for a in "wxyz"] for path in pose_paths]),
        "payload_twist": np.array([c("payload_twist" + s) for s in _TWIST]),
        "team_wrench": np.array([c("team_wrench" + s) for s in _SIX]),
        "internal_wrench": np.array([c("internal_wrench" + s) for s in _SIX]),
        "wrench": np.array([[c(p + "wrench" + s) for s in _SIX] for p in trainee]),
        "energy": np.array([[c(p + name) for name in _ENERGY] for p in trainee]),
        **{key: np.array([c(p + key) for p in trainee]) for key in ("role", "status", "last_seq", "saturation", "generating_energy")},
    }
    return StateFields(Expected(columns, strings, frozenset({"server_time_ns"})), tuple(roles), blocks)


def state_columns(rows: StateRows, fields: StateFields) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The decoded columns the SessionStates of ``rows`` must give."""
    c, b = fields.columns, fields.blocks
    m, n = len(rows), len(fields.roles)
    e = np.zeros((m, len(c)), dtype=np.uint64)
    s = STATE.views(np.ascontiguousarray(rows.flat, dtype=np.float64), n=n)  # fields (m, ...) by name
    e[:, c.index("schema_version")] = SCHEMA_VERSION
    e[:, c.index("trainees#count")] = n
    e[:, b["scalars"]] = np.stack([rows.tick.astype(np.uint64), _bits(rows.sim_time), rows.paused, rows.recording], axis=1)
    # every pose as the live server converts it: one quaternions_of_rotations call
    poses = np.concatenate([s.payload_T[:, None], s.proxy_T, s.ee_T, s.handle_T], axis=1)  # (m, 1 + 3n, 4, 4)
    e[:, b["position"]] = _bits(poses[:, :, :3, 3])
    e[:, b["orientation"]] = _bits(quaternions_of_rotations(poses[..., :3, :3]))
    e[:, b["payload_twist"]] = _bits(s.payload_V)
    team, internal = team_and_internal_wrenches(rows.wrench_to_lc, s.wrench)
    e[:, b["team_wrench"]] = _bits(team)
    e[:, b["internal_wrench"]] = _bits(internal)
    e[:, b["wrench"]] = _bits(s.wrench)
    e[:, b["energy"]] = _bits(s.energy)
    e[:, b["role"]] = np.array(fields.roles, dtype=np.uint64)
    e[:, b["status"]] = rows.status
    e[:, b["last_seq"]] = rows.last_seq
    e[:, b["saturation"]] = ((s.saturated != 0.0) * (1 << np.arange(6))).sum(axis=-1)  # SATURATION_BITS, in wrench order
    e[:, b["generating_energy"]] = s.energy[:, :, 4] < -GENERATION_FLAG_W
    zeros = np.zeros(m, dtype=np.int64)
    return e, {"session": zeros, **{f"trainees[{t}].trainee": zeros for t in range(n)}}


def states_first_unequal(rows: StateRows, recorded: list[bytes], fields: StateFields) -> int:
    """Index of the first row whose recorded SessionState decodes to other values (server_time_ns aside), -1 if none."""
    if len(recorded) != len(rows):
        raise ValueError(f"{len(rows)} rows but {len(recorded)} recorded messages")
    expected, choice = state_columns(rows, fields)
    return fields.expected.first_unequal(recorded, expected, choice)


def warm_up() -> None:
    """Compile (or load from numba's cache) the bulk comparison, as replay calls it (set-up calls this,
    so no first replay pays for compilation): a few ticks of a default session, compared with themselves."""
    from . import compiled_inputs, reader
    from ..server.session import ROLE_OF_CONFIG
    from ..server.config import default_session_toml
    from .replay_core import ReplayCore

    compiled_inputs.drop_stale_caches()
    core = ReplayCore.from_toml(default_session_toml(2), "warmup")
    core.collect_wrench_rows()
    core.collect_state_rows()
    core.defer_physics()
    core.advance(20)
    names = [s.name for s in core.slots]
    wrench_expected = wrench_fields(core.session, names, core.proxy_frames)
    fields = state_fields(core.session, names, [ROLE_OF_CONFIG[s.role] for s in core.slots])
    rows, states = core.take_wrench_rows(), core.take_state_rows()
    wrench_outs = [rows.message(i, core.session, names[rows.slot[i]], core.proxy_frames[rows.slot[i]]).SerializeToString() for i in range(len(rows))]
    assert first_unequal(rows, wrench_outs, wrench_expected) == -1
    session_states = [m.SerializeToString() for m in core.state_messages(states)]
    assert states_first_unequal(states, session_states, fields) == -1
    reader.preload_compiled()


def _measure(seconds: float = 10.0) -> dict[str, float]:
    """µs per recorded message: protobuf's own parser and field reads against :func:`decode` (the
    figures in this module's docstring; ``python -m cocarry.recordings.wire_match``)."""
    from ..server.session import ROLE_OF_CONFIG
    from ..server.config import default_session_toml
    from .replay_core import ReplayCore

    core = ReplayCore.from_toml(default_session_toml(2), "measure")
    core.collect_wrench_rows()
    core.collect_state_rows()
    core.advance(int(seconds / core.cfg.dt))
    names = [s.name for s in core.slots]
    rows, states = core.take_wrench_rows(), core.take_state_rows()
    wrench_outs = [rows.message(i, core.session, names[rows.slot[i]], core.proxy_frames[rows.slot[i]]).SerializeToString() for i in range(len(rows))]
    session_states = [m.SerializeToString() for m in core.state_messages(states)]
    w_fields = wrench_fields(core.session, names, core.proxy_frames)
    s_fields = state_fields(core.session, names, [ROLE_OF_CONFIG[s.role] for s in core.slots])

    def protobuf_wrench(data: bytes) -> tuple:
        m = pb.WrenchOut.FromString(data)
        f, t = m.wrench.force, m.wrench.torque
        return (m.schema_version, m.session, m.trainee, m.tick, m.sim_time, m.answers_seq, m.answers_client_time_ns, m.frame,
                f.x, f.y, f.z, t.x, t.y, t.z, m.saturation, m.status)  # fmt: skip

    def protobuf_state(data: bytes) -> list:
        m = pb.SessionState.FromString(data)
        out = [m.tick, m.sim_time, m.paused, m.recording, m.payload_pose.position.x, m.payload_pose.orientation.w]
        for tr in m.trainees:
            for pose in (tr.proxy, tr.end_effector, tr.handle):
                p, q = pose.position, pose.orientation
                out += [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
            w = tr.wrench
            out += [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z, tr.energy_stored_j, tr.status]
        return out

    def best(fn: Any, repeats: int = 5) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    first_unequal(rows, wrench_outs, w_fields)
    states_first_unequal(states, session_states, s_fields)
    return {
        "wrench_outs": len(wrench_outs),
        "session_states": len(session_states),
        "wrench_out_us_protobuf": best(lambda: [protobuf_wrench(d) for d in wrench_outs]) / len(wrench_outs) * 1e6,
        "wrench_out_us_compiled": best(lambda: first_unequal(rows, wrench_outs, w_fields)) / len(wrench_outs) * 1e6,
        "session_state_us_protobuf": best(lambda: [protobuf_state(d) for d in session_states]) / len(session_states) * 1e6,
        "session_state_us_compiled": best(lambda: states_first_unequal(states, session_states, s_fields)) / len(session_states) * 1e6,
    }


if __name__ == "__main__":  # pragma: no cover - a measurement for the docs, not a command
    import json

    json.dump(_measure(), sys.stdout)
    print()
