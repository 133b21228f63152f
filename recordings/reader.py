"""Read cocarry MCAP recordings, tolerant of truncation and corruption.

A recording is one MCAP file or a set of parts ``<stem>-part0001.mcap`` ...
(see :mod:`cocarry.recordings.recorder`). The reader walks each file's records
sequentially (it never trusts the summary section, which a killed writer
never wrote) and:

* stops cleanly at a truncated tail (a writer killed with SIGKILL leaves a file
  ending inside a record): everything up to the last complete chunk is read,
  one ``truncated`` issue says where the file ends;
* reports a chunk whose CRC or compression is broken (``corrupt_chunk``, with
  its byte offset) and skips it, continuing with the next record;
* when a record's framing itself is broken (bad opcode or length) it searches
  forward for the next chunk whose CRC checks out and resumes there
  (``corrupt_record``); if there is none it stops (``unreadable_tail``).

Issues are collected in :attr:`Recording.issues`, never raised, so a grader or
replay can say "read 41.7 s of 42 s; chunk at offset 123456 corrupt".

The record parser is a small bounds-checked re-implementation of the MCAP
record layout (https://mcap.dev/spec) rather than mcap's StreamReader, because
we need the offset of every record and must survive garbage in the middle.

>>> # typical use
>>> # rec = Recording("run.mcap")
>>> # for m in rec.messages(prefixes=["/out/"]): msg = m.decode()
"""

from __future__ import annotations

import glob
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message
from numba import njit

from . import foxglove  # noqa: F401 - registers the foxglove types in the default pool
from ..protocol import cocarry_pb2  # noqa: F401 - registers cocarry.v1 in the default pool
from .recorder import PART_RE, part_path

try:
    import zstandard
except ImportError:  # pragma: no cover - a dependency of mcap here
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT = 0x06, 0x07, 0x08, 0x09
OP_METADATA, OP_DATA_END = 0x0C, 0x0F
KNOWN_OPCODES = frozenset(range(0x01, 0x10))
MAX_CHUNK_UNCOMPRESSED = 256 * 1024 * 1024
OPCODE_NAMES = {
    0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
    0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
    0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd",
}  # fmt: skip

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed_size, uncompressed_crc
_OPLEN = struct.Struct("<BQ")
_UNROUTED = object()  # a channel not looked up yet


class _Bad(Exception):
    """A record does not parse (out of bounds, bad UTF-8 ...)."""


@dataclass(frozen=True)
class ReadIssue:
    """Something wrong in a file; ``offset`` is the byte offset of the record."""

    path: str
    offset: int
    kind: str  # truncated | corrupt_chunk | corrupt_record | unreadable_tail | unknown_channel | bad_magic | empty
    detail: str

    def __str__(self) -> str:
        return f"{Path(self.path).name}@{self.offset}: {self.kind}: {self.detail}"


class RecordedMessage(NamedTuple):
    """One message as stored: raw protobuf bytes plus MCAP envelope.

    A NamedTuple rather than a frozen dataclass: a replay reads ~1000 of these
    per simulated second, and a tuple is built 3x faster.
    """

    topic: str
    schema: str  # protobuf full name, e.g. "cocarry.v1.SessionState"
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    part: int  # 1-based part number (1 for an unrotated file)

    def decode(self) -> Message:
        """Parse ``data`` into its protobuf class (by schema name)."""
        msg = message_class(self.schema)()
        msg.ParseFromString(self.data)
        return msg


_CLASS_CACHE: dict[str, type[Message]] = {}
_PRIVATE_POOL = descriptor_pool.DescriptorPool()


def message_class(schema_name: str, schema_data: bytes | None = None) -> type[Message]:
    """Protobuf class for a schema name: the imported one if known, else built
    from the recording's embedded FileDescriptorSet."""
    cls = _CLASS_CACHE.get(schema_name)
    if cls is not None:
        return cls
    try:
        desc = descriptor_pool.Default().FindMessageTypeByName(schema_name)
    except KeyError:
        if schema_data is None:
            raise KeyError(f"unknown message type {schema_name!r} and no embedded schema") from None
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        for fd in fds.file:
            try:
                _PRIVATE_POOL.Add(fd)
            except (TypeError, ValueError):
                pass  # already added
        desc = _PRIVATE_POOL.FindMessageTypeByName(schema_name)
    cls = message_factory.GetMessageClass(desc)
    _CLASS_CACHE[schema_name] = cls
    return cls


# ------------------------------------------------------------ record parsing
def _str(buf: memoryview, pos: int, end: int) -> tuple[str, int]:
    if pos + 4 > end:
        raise _Bad("string length out of bounds")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end:
        raise _Bad("string out of bounds")
    try:
        return bytes(buf[pos : pos + n]).decode("utf-8"), pos + n
    except UnicodeDecodeError as exc:
        raise _Bad(f"bad UTF-8: {exc}") from None


def _map(buf: memoryview, pos: int, end: int) -> tuple[dict[str, str], int]:
    if pos + 4 > end:
        raise _Bad("map length out of bounds")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    stop = pos + n
    if stop > end:
        raise _Bad("map out of bounds")
    out: dict[str, str] = {}
    while pos < stop:
        k, pos = _str(buf, pos, stop)
        v, pos = _str(buf, pos, stop)
        out[k] = v
    return out, pos


def _parse_metadata(body: memoryview) -> tuple[str, dict[str, str]]:
    name, pos = _str(body, 0, len(body))
    data, _ = _map(body, pos, len(body))
    return name, data


def _parse_channel(body: memoryview) -> tuple[int, int, str, str]:
    end = len(body)
    if end < 4:
        raise _Bad("channel record too short")
    (cid,) = _U16.unpack_from(body, 0)
    (sid,) = _U16.unpack_from(body, 2)
    topic, pos = _str(body, 4, end)
    encoding, pos = _str(body, pos, end)
    return cid, sid, topic, encoding


def _parse_schema(body: memoryview) -> tuple[int, str, str, bytes]:
    end = len(body)
    if end < 2:
        raise _Bad("schema record too short")
    (sid,) = _U16.unpack_from(body, 0)
    name, pos = _str(body, 2, end)
    encoding, pos = _str(body, pos, end)
    if pos + 4 > end:
        raise _Bad("schema data length out of bounds")
    (n,) = _U32.unpack_from(body, pos)
    pos += 4
    if pos + n > end:
        raise _Bad("schema data out of bounds")
    return sid, name, encoding, bytes(body[pos : pos + n])


def _chunk_records(body: memoryview) -> tuple[bytes, int, int]:
    """Decompress and CRC-check a Chunk record; returns (records, start, end)."""
    end = len(body)
    if end < _CHUNK_HEAD.size:
        raise _Bad("chunk header too short")
    t_start, t_end, usize, ucrc = _CHUNK_HEAD.unpack_from(body, 0)
    compression, pos = _str(body, _CHUNK_HEAD.size, end)
    if pos + 8 > end:
        raise _Bad("chunk data length out of bounds")
    (n,) = _U64.unpack_from(body, pos)
    pos += 8
    if pos + n > end:
        raise _Bad(f"chunk data ({n} bytes) longer than its record")
    if usize > MAX_CHUNK_UNCOMPRESSED:
        raise _Bad(f"implausible uncompressed size {usize}")
    raw = body[pos : pos + n]
    try:
        if compression == "zstd":
            if zstandard is None:
                raise _Bad("zstd chunk but zstandard is not installed")
            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize)
        elif compression == "lz4":
            if lz4_frame is None:
                raise _Bad("lz4 chunk but lz4 is not installed")
            data = lz4_frame.decompress(bytes(raw))
        elif compression == "":
            data = bytes(raw)
        else:
            raise _Bad(f"unknown compression {compression!r}")
    except _Bad:
        raise
    except Exception as exc:  # noqa: BLE001 - any decompressor error means a corrupt chunk
        raise _Bad(f"{compression} decompression failed: {exc}") from None
    if len(data) != usize:
        raise _Bad(f"uncompressed size {len(data)} != recorded {usize}")
    if ucrc != 0:
        crc = zlib.crc32(data)
        if crc != ucrc:
            raise _Bad(f"CRC mismatch (stored {ucrc:#010x}, computed {crc:#010x})")
    return data, t_start, t_end


# ------------------------------------------------------------- part scanner
_FOUND, _END, _CHANNEL_OR_SCHEMA, _BAD_HEADER, _BAD_RECORD = 0, 1, 2, 3, 4


@njit(cache=True)
def _count_messages(records: np.ndarray, pos: int, targets: np.ndarray, remaining: int) -> tuple[int, int, int]:
    """Walk a chunk's records from ``pos`` past ``remaining`` Message records on the channels
    ``targets``: (where the next one starts, 0, _FOUND); or stop at a Channel or Schema record
    (its position, the count left, _CHANNEL_OR_SCHEMA), at the end (_END), or at broken framing."""
    size = records.shape[0]
    while pos < size:
        if pos + 9 > size:
            return pos, remaining, _BAD_HEADER
        op = records[pos]
        length = 0
        for k in range(8):
            length |= np.int64(records[pos + 1 + k]) << (8 * k)
        start = pos + 9
        if length < 0 or length > size - start:  # (a corrupt length near 2**64 must not wrap the sum)
            return pos, remaining, _BAD_RECORD
        end = start + length
        if op == OP_MESSAGE and length >= 2:
            cid = np.int64(records[start]) | (np.int64(records[start + 1]) << 8)
            for t in targets:
                if t == cid:
                    if remaining == 0:
                        return pos, 0, _FOUND
                    remaining -= 1
                    break
        elif op == OP_CHANNEL or op == OP_SCHEMA:
            return pos, remaining, _CHANNEL_OR_SCHEMA
        pos = end
    return pos, remaining, _END


def preload_compiled() -> None:
    """Load the reader's compiled code (numba's cache) now: a process about to fork workers that
    read from a checkpoint on calls this once, instead of each worker loading it."""
    _count_messages(np.frombuffer(b"", dtype=np.uint8), 0, np.zeros(1, dtype=np.int64), 0)


def _learn(st: "_PartState", op: int, records: bytes | memoryview, start: int, end: int) -> None:
    """Note the Channel or Schema record ``records[start:end]`` found inside a chunk."""
    if op == OP_CHANNEL:
        cid, sid, topic, _enc = _parse_channel(memoryview(records)[start:end])
        st.add_channel(cid, topic, sid)
    else:
        sid, name, _enc, sdata = _parse_schema(memoryview(records)[start:end])
        st.add_schema(sid, name, sdata)


@dataclass
class _PartState:
    index: int
    path: Path
    schemas: dict[int, tuple[str, bytes]] = field(default_factory=dict)
    channels: dict[int, tuple[str, int]] = field(default_factory=dict)  # id -> (topic, schema_id)
    channel_schema_names: dict[int, str] = field(default_factory=dict)  # from cocarry.channel metadata
    reported_unknown: set[int] = field(default_factory=set)
    complete: bool = False
    # channel id -> (topic, schema name) of a wanted channel, None for one filtered out;
    # cleared whenever a schema or channel is declared, so it never goes stale
    routes: dict[int, tuple[str, str] | None] = field(default_factory=dict)

    def add_schema(self, sid: int, name: str, data: bytes) -> None:
        self.schemas.setdefault(sid, (name, data))
        self.routes.clear()

    def add_channel(self, cid: int, topic: str, sid: int) -> None:
        self.channels.setdefault(cid, (topic, sid))
        self.routes.clear()


class Recording:
    """A recording on disk: one file or its rotated parts.

    ``path`` may be the file, any of its parts, or the un-suffixed base name of
    a rotated recording (``run.mcap`` when ``run-part0001.mcap`` ... exist);
    ``all_parts=False`` reads just the one file given.
    """

    def __init__(self, path: str | os.PathLike[str], all_parts: bool = True) -> None:
        if all_parts:
            self.paths = find_parts(path)
        elif Path(path).is_file():
            self.paths = [Path(path)]
        else:
            raise FileNotFoundError(f"no recording file at {path}")
        self.issues: list[ReadIssue] = []
        self._issue_keys: set[tuple[str, int, str]] = set()
        self._metadata: list[tuple[int, str, dict[str, str]]] | None = None
        self.complete_parts: dict[int, bool] = {}

    # ---------------------------------------------------------------- issues
    def _issue(self, path: Path, offset: int, kind: str, detail: str) -> None:
        key = (str(path), offset, kind)
        if key not in self._issue_keys:
            self._issue_keys.add(key)
            self.issues.append(ReadIssue(str(path), offset, kind, detail))

    @property
    def total_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.paths)

    # ------------------------------------------------------------- low level
    def _records(self, st: _PartState, buf: memoryview, progress: Callable[[int], None] | None) -> Iterator[tuple[int, int, memoryview]]:
        """Top-level (offset, opcode, body) records of one file, with resync."""
        size = len(buf)
        if size < len(MAGIC) or bytes(buf[: len(MAGIC)]) != MAGIC:
            self._issue(st.path, 0, "bad_magic", "not an MCAP file (bad magic)")
            return
        pos = len(MAGIC)
        prev = pos  # start of the last record accepted: if its length was corrupt, resync from there
        reported = pos
        while pos < size:
            if pos + 9 > size:
                self._issue(st.path, pos, "truncated", f"file ends inside a record header ({size - pos} of 9 bytes)")
                return
            op, length = _OPLEN.unpack_from(buf, pos)
            end = pos + 9 + length
            plausible_op = op in KNOWN_OPCODES or op >= 0x80
            if plausible_op and end <= size:
                yield pos, op, buf[pos + 9 : end]
                if op == OP_FOOTER:
                    st.complete = bytes(buf[end : end + len(MAGIC)]) == MAGIC
                    if not st.complete:
                        self._issue(st.path, end, "truncated", "footer not followed by the closing magic")
                    if progress is not None:
                        progress(size - reported)
                    return
                prev, pos = pos, end
                if progress is not None:
                    progress(pos - reported)
                    reported = pos
                continue
            # framing broken here: either the writer died inside this record
            # (truncation) or a byte of the framing got corrupted
            nxt = self._resync(buf, prev + 1)
            if nxt is not None and nxt < pos:
                self._issue(st.path, prev, "corrupt_record", f"record at {prev} overran the chunk at {nxt}")
            name = OPCODE_NAMES.get(op, f"opcode {op:#04x}")
            if nxt is None:
                if plausible_op:
                    self._issue(
                        st.path, pos, "truncated",
                        f"file ends inside a {name} record ({size - pos - 9} of {length} bytes present)",
                    )  # fmt: skip
                else:
                    self._issue(st.path, pos, "unreadable_tail", f"invalid {name}; no valid chunk after it")
                if progress is not None:
                    progress(size - reported)
                return
            self._issue(
                st.path, pos, "corrupt_record",
                f"broken record framing ({name}, length {length}); skipped {nxt - pos} bytes to the chunk at {nxt}",
            )  # fmt: skip
            prev = pos = nxt

    def _resync(self, buf: memoryview, start: int) -> int | None:
        """Offset of the next Chunk record at or after ``start`` whose CRC checks."""
        raw = buf.obj if isinstance(buf.obj, bytes) else bytes(buf)
        size = len(buf)
        pos = start
        while True:
            pos = raw.find(b"\x06", pos)
            if pos < 0 or pos + 9 > size:
                return None
            (length,) = _U64.unpack_from(buf, pos + 1)
            if pos + 9 + length <= size and length >= _CHUNK_HEAD.size + 12:
                try:
                    _, _, _ = _chunk_records(buf[pos + 9 : pos + 9 + length])
                    (usize_crc,) = _U32.unpack_from(buf, pos + 9 + 24)
                    if usize_crc != 0:  # only a CRC-validated chunk is proof of resync
                        return pos
                except (_Bad, struct.error):
                    pass
            pos += 1

    def _open(self, path: Path) -> bytes | None:
        # whole file in memory: recordings are compressed (tens of MB per hour)
        # and plain bytes keep slices valid after the file is closed
        data = path.read_bytes()
        if not data:
            self._issue(path, 0, "empty", "file is empty")
            return None
        return data

    def _scan(
        self,
        want_messages: bool,
        progress: Callable[[int], None] | None = None,
        wanted: Callable[[str], bool] | None = None,
        skip: list | None = None,
    ) -> Iterator[Any]:
        """With ``want_messages`` the RecordedMessages (on topics ``wanted`` accepts,
        default all) of all parts, else their metadata records as (part, name, dict)
        without decoding any chunk."""
        for index, path in enumerate(self.paths, start=1):
            st = _PartState(index=index, path=path)
            data = self._open(path)
            if data is None:
                self.complete_parts[index] = False
                continue
            buf = memoryview(data)
            try:
                for offset, op, body in self._records(st, buf, progress):
                    try:
                        if op == OP_CHUNK:
                            records = self._chunk(st, offset, body) if want_messages else None
                            if records is not None:
                                yield from self._walk(st, offset, records, wanted, skip)
                        elif op == OP_METADATA:
                            name, data = _parse_metadata(body)
                            if name == "cocarry.channel":
                                self._note_channel_metadata(st, data)
                            if not want_messages:
                                yield index, name, data
                        elif op == OP_SCHEMA:
                            sid, name, _enc, sdata = _parse_schema(body)
                            st.add_schema(sid, name, sdata)
                        elif op == OP_CHANNEL:
                            cid, sid, topic, _enc = _parse_channel(body)
                            st.add_channel(cid, topic, sid)
                        elif op == OP_MESSAGE and want_messages:  # outside any chunk: walk the one record
                            yield from self._walk(st, offset, buf[offset : offset + 9 + len(body)], wanted, skip)
                    except (_Bad, struct.error) as exc:
                        kind = "corrupt_chunk" if op == OP_CHUNK else "corrupt_record"
                        self._issue(path, offset, kind, f"{OPCODE_NAMES.get(op, op)}: {exc}; skipped")
            finally:
                self.complete_parts[index] = st.complete

    def _note_channel_metadata(self, st: _PartState, data: dict[str, str]) -> None:
        try:
            cid = int(data["id"])
        except (KeyError, ValueError):
            return
        st.channel_schema_names[cid] = data.get("schema", "")
        if cid not in st.channels and "topic" in data:
            st.channels[cid] = (data["topic"], -1)
        st.routes.clear()

    def _chunk(self, st: _PartState, offset: int, body: memoryview) -> bytes | None:
        """The records of a Chunk, None (and an issue) if it is corrupt."""
        try:
            return _chunk_records(body)[0]
        except (_Bad, struct.error) as exc:
            self._issue(st.path, offset, "corrupt_chunk", f"{exc}; chunk skipped")
            return None

    def _skip(self, st: _PartState, offset: int, records: bytes | memoryview, skip: list) -> int:
        """Pass over ``records`` until message number ``skip[1]`` (0-based) on topic ``skip[0]``,
        keeping only channels and schemas; returns where that message starts (``skip[1]`` set to
        -1) or the end, with ``skip[1]`` counted down by the ones passed.

        Compiled (:func:`_count_messages`, a parallel replay's worker passes over half the file
        before its segment), back here for each Channel or Schema record to learn it."""
        array = np.frombuffer(records, dtype=np.uint8)
        pos, size = 0, len(records)
        while pos < size:
            targets = np.array([cid for cid, ch in st.channels.items() if ch[0] == skip[0]], dtype=np.int64)
            pos, skip[1], status = _count_messages(array, pos, targets, skip[1])
            if status == _FOUND:
                skip[1] = -1
                return pos
            if status == _BAD_HEADER:
                raise _Bad(f"chunk at {offset}: inner record header out of bounds")
            if status == _BAD_RECORD:
                raise _Bad(f"chunk at {offset}: inner record out of bounds")
            if status == _CHANNEL_OR_SCHEMA:
                op, length = _OPLEN.unpack_from(records, pos)
                _learn(st, op, records, pos + 9, pos + 9 + length)
                pos += 9 + length
        return pos

    def _walk(
        self, st: _PartState, offset: int, records: bytes | memoryview, wanted: Callable[[str], bool] | None,
        skip: list | None = None,
    ) -> Iterator[RecordedMessage]:
        """The wanted messages among ``records`` (a chunk's content, or one top-level Message
        record); ``offset`` names it in issues. With ``skip`` = [topic, n], records before the
        n-th message on ``topic`` are passed over (see :meth:`_skip`).

        The reader's hot loop: one pass per record, message records decoded inline.
        """
        unpack_record, unpack_message = _OPLEN.unpack_from, _MSG_HEAD.unpack_from
        routes, part = st.routes, st.index  # add_channel/add_schema clear routes in place
        pos, size = 0, len(records)
        if skip is not None and skip[1] >= 0:
            pos = self._skip(st, offset, records, skip)
        while pos < size:
            if pos + 9 > size:
                raise _Bad(f"chunk at {offset}: inner record header out of bounds")
            op, length = unpack_record(records, pos)
            start = pos + 9
            end = start + length
            if end > size:
                raise _Bad(f"chunk at {offset}: inner record out of bounds")
            if op == OP_MESSAGE:
                if length < _MSG_HEAD.size:
                    raise _Bad("message record too short")
                cid, seq, log_t, pub_t = unpack_message(records, start)
                route = routes.get(cid, _UNROUTED)
                if route is _UNROUTED:
                    route = self._route(st, offset, cid, wanted)
                if route is not None:
                    data = bytes(records[start + _MSG_HEAD.size : end])  # no copy when records is bytes
                    yield RecordedMessage(route[0], route[1], log_t, pub_t, seq, data, part)
            elif op == OP_CHANNEL or op == OP_SCHEMA:
                _learn(st, op, records, start, end)
            pos = end

    def _route(self, st: _PartState, offset: int, cid: int, wanted: Callable[[str], bool] | None) -> tuple[str, str] | None:
        """(topic, schema name) of channel ``cid`` if its messages are wanted, else None (cached once known)."""
        ch = st.channels.get(cid)
        if ch is None:
            if cid not in st.reported_unknown:
                st.reported_unknown.add(cid)
                self._issue(st.path, offset, "unknown_channel", f"messages on undeclared channel {cid} skipped")
            return None  # not cached: the channel may still be declared
        topic, sid = ch
        schema = st.schemas.get(sid, (st.channel_schema_names.get(cid, ""), b""))[0]
        route = (topic, schema) if wanted is None or wanted(topic) else None
        st.routes[cid] = route
        return route

    # ------------------------------------------------------------- public API
    def messages(
        self,
        topics: Iterable[str] | None = None,
        prefixes: Iterable[str] | None = None,
        progress: Callable[[int], None] | None = None,
        start_at: tuple[str, int] | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in file order (= write order), optionally filtered by exact
        topic and/or topic prefix. ``progress(n_bytes)`` is called as bytes are read.
        ``start_at = (topic, n)``: begin with the n-th (0-based) message on ``topic``, passing over
        what comes before at a fraction of the cost of reading it (nothing if there is none)."""
        topic_set = set(topics) if topics is not None else None
        prefix_tuple = tuple(prefixes) if prefixes is not None else None

        def wanted(topic: str) -> bool:  # asked once per channel, not per message
            return (topic_set is not None and topic in topic_set) or (
                prefix_tuple is not None and topic.startswith(prefix_tuple)
            )

        everything = topic_set is None and prefix_tuple is None
        skip = None if start_at is None else [start_at[0], int(start_at[1])]
        return self._scan(True, progress, None if everything else wanted, skip)

    def decoded(self, topics: Iterable[str] | None = None, prefixes: Iterable[str] | None = None) -> Iterator[tuple[RecordedMessage, Message]]:
        """(envelope, decoded protobuf) pairs; see :meth:`messages`."""
        for m in self.messages(topics, prefixes):
            yield m, m.decode()

    @property
    def metadata(self) -> list[tuple[int, str, dict[str, str]]]:
        """All metadata records as (part, name, data), in file order (cached)."""
        if self._metadata is None:
            self._metadata = list(self._scan(False))
        return self._metadata

    def metadata_named(self, name: str) -> list[dict[str, str]]:
        return [d for _p, n, d in self.metadata if n == name]

    def _first(self, name: str) -> dict[str, str]:
        found = self.metadata_named(name)
        if not found:
            raise ValueError(f"{self.paths[0]}: no {name!r} metadata (not a cocarry recording, or its start is corrupt)")
        return found[0]

    @property
    def config_toml(self) -> str:
        return self._first("cocarry.config")["toml"]

    @property
    def session(self) -> str:
        return self._first("cocarry.session")["session"]

    @property
    def build(self) -> dict[str, str]:
        return self._first("cocarry.build")

    @property
    def user_metadata(self) -> dict[str, str]:
        found = self.metadata_named("cocarry.user")
        return found[0] if found else {}

    @property
    def last_stats(self) -> dict[str, Any] | None:
        """The last ``cocarry.stats`` record: {"final": bool, "topics": {...}}."""
        found = self.metadata_named("cocarry.stats")
        if not found:
            return None
        last = found[-1]
        try:
            topics = json.loads(last.get("topics", "{}"))
        except json.JSONDecodeError:
            topics = {}
        return {"final": last.get("final") == "true", "part": int(last.get("part", "0") or 0), "topics": topics}

    def summary(self, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
        """One full pass: per-topic counts, time span, sequence gaps, and the
        drop accounting check ``published == recorded + dropped`` against the
        recorder's final stats (or its last flush stats when truncated)."""
        per_topic: dict[str, dict[str, Any]] = {}
        seqs: dict[str, list[int]] = {}
        t_min = t_max = None
        for m in self.messages(progress=progress):
            d = per_topic.setdefault(m.topic, {"schema": m.schema, "recorded": 0})
            d["recorded"] += 1
            seqs.setdefault(m.topic, []).append(m.sequence)
            t_min = m.log_time_ns if t_min is None else min(t_min, m.log_time_ns)
            t_max = m.log_time_ns if t_max is None else max(t_max, m.log_time_ns)
        for topic, s in seqs.items():
            unique = sorted(set(s))
            per_topic[topic]["first_sequence"] = unique[0]
            per_topic[topic]["last_sequence"] = unique[-1]
            per_topic[topic]["missing_sequences"] = unique[-1] - len(unique)
            per_topic[topic]["duplicate_sequences"] = len(s) - len(unique)
        stats = self.last_stats
        problems: list[str] = []
        if stats is None:
            problems.append("no cocarry.stats record: drop accounting not possible")
        else:
            for topic, st in sorted(stats["topics"].items()):
                rec_file = per_topic.get(topic, {}).get("recorded", 0)
                d = per_topic.setdefault(topic, {"schema": "", "recorded": 0})
                d.update(published=st.get("published"), dropped=st.get("dropped"), stats_recorded=st.get("recorded"))
                if stats["final"]:
                    if st.get("recorded") != rec_file:
                        problems.append(f"{topic}: final stats say {st.get('recorded')} recorded, file holds {rec_file}")
                    if st.get("published") != rec_file + st.get("dropped", 0):
                        problems.append(
                            f"{topic}: published {st.get('published')} != recorded {rec_file} + dropped {st.get('dropped')}"
                        )
                elif rec_file < st.get("recorded", 0):
                    problems.append(f"{topic}: last flush stats say {st.get('recorded')} recorded, file holds {rec_file}")
        return {
            "paths": [str(p) for p in self.paths],
            "complete": all(self.complete_parts.get(i, False) for i in range(1, len(self.paths) + 1)),
            "final_stats": bool(stats and stats["final"]),
            "duration_s": 0.0 if t_min is None else (t_max - t_min) / 1e9,
            "messages": sum(d["recorded"] for d in per_topic.values()),
            "topics": per_topic,
            "accounting_ok": not problems,
            "accounting_problems": problems,
            "issues": [str(i) for i in self.issues],
        }


DAMAGE_KINDS = frozenset({"corrupt_chunk", "corrupt_record", "unreadable_tail", "unknown_channel"})
"""Issue kinds that mean part of the file could not be read (data lost inside it)."""
NOT_MCAP_KINDS = frozenset({"bad_magic", "empty"})
"""Issue kinds that mean the file is no MCAP file at all."""


def recover_command(path: str | os.PathLike[str]) -> str:
    """The MCAP CLI command that rewrites an unclosed file with its index (summary) again.

    >>> recover_command("rec/run.mcap")
    'mcap recover rec/run.mcap -o rec/run.recovered.mcap'
    """
    p = Path(path)
    stem = p.name[:-5] if p.name.endswith(".mcap") else p.name
    return f"mcap recover {p} -o {p.with_name(stem + '.recovered.mcap')}"


def condition(recording: Recording, issues: Iterable[ReadIssue] | None = None) -> dict[str, Any]:
    """What is wrong with a recording's files, for replay and grade to report: call after reading
    its messages (the chunks are checked as they are read).

    ``complete``: every part was closed (summary and footer written); a part that was not (the
    server killed) reads up to its last complete chunk, and the MCAP CLI's ``mcap recover`` rewrites
    it indexed. ``damage``: the issues that lost data inside a file (a corrupt chunk ...), each
    with its byte offset. ``not_mcap``: a file that is no MCAP file. ``summary``: one line, or "".
    ``issues``: those met by other readers of the same files (a replay's segments), with this one's.
    """
    seen: set[tuple[str, int, str]] = set()
    met: list[ReadIssue] = []
    for i in [*recording.issues, *(issues or ())]:
        if (i.path, i.offset, i.kind) not in seen:
            seen.add((i.path, i.offset, i.kind))
            met.append(i)
    for i in range(1, len(recording.paths) + 1):
        if i not in recording.complete_parts:  # not scanned yet (cheap: no chunk is decoded)
            recording.metadata  # noqa: B018
            break
    incomplete = [str(p) for i, p in enumerate(recording.paths, start=1) if not recording.complete_parts.get(i, False)]
    damage = [i for i in met if i.kind in DAMAGE_KINDS]
    not_mcap = [i for i in met if i.kind in NOT_MCAP_KINDS]
    lines: list[str] = []
    if damage:
        corrupt = sum(1 for i in damage if i.kind == "corrupt_chunk")
        what = f"{corrupt} corrupt chunk(s)" if corrupt == len(damage) else f"{len(damage)} damaged record(s)"
        first = damage[0]
        lines.append(f"the recording is damaged: {what}, the first in {Path(first.path).name} at byte {first.offset} "
                     f"({first.detail}); what they held could not be read")  # fmt: skip
    if incomplete and not not_mcap:
        names = ", ".join(Path(p).name for p in incomplete)
        lines.append(f"the recording was not closed ({names}: the server was killed or crashed?): read up to its last "
                     f"complete chunk; to index it again (other MCAP tools need that): {recover_command(incomplete[0])}")  # fmt: skip
    return {
        "complete": not incomplete,
        "incomplete_parts": incomplete,
        "damaged": bool(damage),
        "damage": [str(i) for i in damage],
        "not_mcap": bool(not_mcap),
        "issues": [str(i) for i in met],
        "summary": "; ".join(lines),
    }


def find_parts(path: str | os.PathLike[str]) -> list[Path]:
    """Files of a recording, in part order (see :class:`Recording`)."""
    p = Path(path)
    m = PART_RE.match(p.name)
    if m is not None:
        stem = m.group("stem")
    elif p.is_file():
        return [p]
    else:
        stem = p.name[:-5] if p.name.endswith(".mcap") else p.name
    parts = sorted(p.parent.glob(f"{glob.escape(stem)}-part[0-9][0-9][0-9][0-9].mcap"))
    if not parts:
        if p.is_file():
            return [p]
        raise FileNotFoundError(f"no recording at {p} (nor parts {part_path(p, 1).name} ...)")
    return parts


def read_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> tuple[list[RecordedMessage], list[ReadIssue]]:
    """Convenience: all (filtered) messages and the issues met."""
    rec = Recording(path)
    msgs = list(rec.messages(topics))
    return msgs, rec.issues
