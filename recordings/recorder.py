"""MCAP session recorder: every input as received, every output, the config.

Layout of a recording (one MCAP file, or several "parts" when rotating):

* no MCAP profile (the header's profile is the empty string, which the spec reads as
  "none"): the two well-known profiles are ROS 1's and ROS 2's, and this is neither; the
  file names its writer in the header's library (``cocarry-recorder/1``) and its layout
  in the ``cocarry.session`` metadata (``format_version``). Protobuf schemas embedded
  (FileDescriptorSet per message type, schema encoding ``protobuf``), so any MCAP tool
  can decode it; message encoding ``protobuf``.
* log times never go backwards within a file (what ``mcap doctor`` and readers in
  strict log-time order expect): a message whose time is earlier than the latest
  written (an input received on another thread a moment before the output just
  recorded) is logged at the latest time; its own time stays in its publish time
  and, for an input, in ``RecordedInput.receive_time_ns``. The order of the file is
  the order the server applied inputs and produced outputs, which replay follows.
* topics: ``/in/<leaf>`` pb.RecordedInput (leaf = last key segment: handle,
  measured_wrench, control, ...), ``/out/<session>/<trainee>/wrench``
  pb.WrenchOut, ``/out/<session>/state`` pb.SessionState,
  ``/out/<session>/error`` pb.Error, and for Foxglove ``/tf``
  (foxglove.FrameTransforms) and ``/scene`` (foxglove.SceneUpdate) derived from
  each SessionState; ``/checkpoint`` pb.Checkpoint, the whole session core (at
  the recording's start and every ``checkpoint_interval_s``; replay reproduces
  each and can start from one). The MCAP ``sequence`` of a message is its per-topic
  publication count (1-based) stamped by the producer, so gaps = drops.
* metadata records: ``cocarry.session`` (session, part, schema version, start
  time), ``cocarry.config`` (the session config TOML), ``cocarry.build`` (build
  fingerprint), ``cocarry.user`` (caller's metadata), ``cocarry.channel`` (one
  per channel: id/topic/schema - a copy of the Channel record kept outside the
  chunks so a reader can still decode later chunks if the chunk holding the
  Channel record is corrupted), and ``cocarry.stats`` (per topic published /
  recorded / dropped) after every flush and at close (``final = "true"``).
  A chunk that fills up (``chunk_size``) is written between flushes, without a
  stats record after it, so in a file the server did not close the last stats may
  lag its last chunk by up to ``flush_interval_s``: there the sequence numbers are
  the proof of completeness (a gap in a topic's sequence is a message lost, none
  is none), the stats only say what the recorder dropped before it.

Durability: messages go into an MCAP chunk (compressed, CRC'd) of about
``chunk_size`` bytes. At least every ``flush_interval_s`` the current chunk is
closed and written, and the file object flushed to the OS, so a process killed
with SIGKILL loses at most that much (``fsync=True`` also survives a machine
crash, at a cost). :mod:`cocarry.recordings.reader` reads such a file up to
its last complete chunk.

Threading: :class:`SessionRecorder` is not thread-safe; use it from one
thread. The runtime must never call it from the physics loop: it feeds a
:class:`RecorderThread` (bounded queue, ``put`` never blocks, drops counted
per topic and written into the file).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import platform
import queue
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from google.protobuf.message import Message
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from ..protocol import cocarry_pb2 as pb
from ..protocol.keys import SCHEMA_VERSION
from . import foxglove as fg

log = logging.getLogger("cocarry.recorder")

PROFILE = ""  # no profile: see the module docstring
LIBRARY = "cocarry-recorder/1"
RECORDING_FORMAT_VERSION = "1"
KEY_PREFIX = "cocarry/v1/"
TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
INPUT_PREFIX = "/in/"
OUTPUT_PREFIX = "/out/"
CHECKPOINT_TOPIC = "/checkpoint"
PART_RE = re.compile(r"^(?P<stem>.*)-part(?P<index>\d{4})\.mcap$")

FINGERPRINT_PACKAGES = (
    "cocarry",
    "numpy",
    "scipy",
    "pin",
    "eclipse-zenoh",
    "mcap",
    "mcap-protobuf-support",
    "protobuf",
    "foxglove-schemas-protobuf",
)

_LEAF_SAFE = re.compile(r"[^A-Za-z0-9_]")


def input_topic(key: str) -> str:
    """MCAP topic of a RecordedInput that arrived on Zenoh ``key``.

    >>> input_topic("cocarry/v1/s1/alice/handle")
    '/in/handle'
    >>> input_topic("garbage!")
    '/in/garbage_'
    """
    leaf = key.rstrip("/").rsplit("/", 1)[-1] if key else ""
    leaf = _LEAF_SAFE.sub("_", leaf)[:64]
    return INPUT_PREFIX + (leaf or "unknown")


def output_topic(key: str) -> str:
    """MCAP topic of an output published on Zenoh ``key``.

    >>> output_topic("cocarry/v1/s1/alice/wrench")
    '/out/s1/alice/wrench'
    """
    return OUTPUT_PREFIX + (key[len(KEY_PREFIX) :] if key.startswith(KEY_PREFIX) else key.lstrip("/"))


def output_key(topic: str) -> str:
    """Inverse of :func:`output_topic`."""
    if not topic.startswith(OUTPUT_PREFIX):
        raise ValueError(f"not an output topic: {topic!r}")
    return KEY_PREFIX + topic[len(OUTPUT_PREFIX) :]


def part_path(path: str | os.PathLike[str], index: int) -> Path:
    """``run.mcap`` -> ``run-part0001.mcap`` for index 1."""
    p = Path(path)
    stem = p.name[:-5] if p.name.endswith(".mcap") else p.name
    return p.with_name(f"{stem}-part{index:04d}.mcap")


SIMULATION_MODULES = (
    "cocarry.server.config",
    "cocarry.server.spatial",
    "cocarry.server.robot",
    "cocarry.server.physics",
    "cocarry.server.session",
    "cocarry.protocol.codec",
    "cocarry.protocol.frames",
    "cocarry.protocol.cocarry_pb2",
)
"""Modules whose source decides every output bit; hashed into the fingerprint so
replay can tell "the code changed since recording" from a real divergence."""


def simulation_source_digest() -> str:
    """sha256 over the source files of :data:`SIMULATION_MODULES` (without importing them)."""
    h = hashlib.sha256()
    for name in SIMULATION_MODULES:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        origin = getattr(spec, "origin", None)
        h.update(name.encode() + b"\0")
        if origin and os.path.isfile(origin):
            with open(origin, "rb") as f:
                h.update(f.read())
        else:
            h.update(b"<missing>")
    return h.hexdigest()


def build_fingerprint() -> dict[str, str]:
    """Versions of the packages that determine the simulation, a digest of the
    simulation's own source, plus platform."""
    from ..server.physics import PHYSICS_VERSION

    out: dict[str, str] = {"simulation_source_sha256": simulation_source_digest(), "physics_version": str(PHYSICS_VERSION)}
    for name in FINGERPRINT_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["python"] = sys.version.split()[0]
    out["python_implementation"] = platform.python_implementation()
    out["platform"] = platform.platform()
    out["machine"] = platform.machine()
    return out


@dataclass
class _TopicCounts:
    recorded: int = 0  # written to the file (all parts)
    recorded_in_part: int = 0
    last_sequence: int = 0


@dataclass
class _Part:
    index: int
    path: Path
    stream: Any
    writer: Writer
    schema_ids: dict[str, int] = field(default_factory=dict)
    channel_ids: dict[str, int] = field(default_factory=dict)
    first_log_time_ns: int | None = None
    last_log_time_ns: int = 0  # the latest log time written: none goes below it (module docstring)


SourceCounts = Callable[[], tuple[Mapping[str, int], Mapping[str, int]]]


class SessionRecorder:
    """Write one session to MCAP (see module docstring for the layout).

    ``rotate_bytes`` / ``rotate_duration_s`` split a long session into parts
    ``<stem>-part0001.mcap``, ``-part0002`` ... (each a complete MCAP with the
    config and build metadata); without rotation the file is ``path`` itself.
    Once a recording carries checkpoints (``/checkpoint``, as the server's do), a
    part that is due to end ends just before the next checkpoint, which becomes the
    first message of the next part: every part then replays on its own, from its
    first message (a part runs over its size or duration by up to one checkpoint
    interval). A recording without checkpoints rotates at the first message due.
    ``foxglove=True`` derives /tf and /scene from every SessionState written.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        session: str,
        config_toml: str,
        metadata: dict[str, str] | None = None,
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 1.0,
        rotate_bytes: int | None = None,
        rotate_duration_s: float | None = None,
        compression: str = "zstd",
        fsync: bool = False,
        foxglove: bool = True,
        payload_size: tuple[float, float, float] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if rotate_bytes is not None and rotate_bytes < 4096:
            raise ValueError(f"rotate_bytes must be >= 4096, got {rotate_bytes}")
        if rotate_duration_s is not None and rotate_duration_s <= 0:
            raise ValueError(f"rotate_duration_s must be > 0, got {rotate_duration_s}")
        try:
            self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
                compression
            ]
        except KeyError:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}") from None
        self.path = Path(path)
        self.session = session
        self.config_toml = config_toml
        self.user_metadata = {str(k): str(v) for k, v in (metadata or {}).items()}
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.rotate_bytes = rotate_bytes
        self.rotate_duration_s = rotate_duration_s
        self.fsync = fsync
        self.foxglove = foxglove
        self.payload_size = payload_size if payload_size is not None else fg.payload_size_from_toml(config_toml)
        self._clock = clock
        self._rotating = rotate_bytes is not None or rotate_duration_s is not None
        self._checkpointed = False  # a checkpoint was written: rotate only at checkpoints from now on
        self._counts: dict[str, _TopicCounts] = {}
        self._source_counts: SourceCounts | None = None
        self._dropped: dict[str, int] = {}
        self._published: dict[str, int] = {}
        self._paths: list[Path] = []
        self._closed = False
        self._flushes = 0
        self._flush_s_total = 0.0
        self._flush_s_max = 0.0
        self._write_s_total = 0.0
        self._messages = 0
        self._bytes_closed_parts = 0
        self._started_ns = time.time_ns()
        self._part: _Part | None = None
        self._open_part(1)
        self._last_flush = self._clock()

    # ------------------------------------------------------------------ parts
    def _open_part(self, index: int) -> None:
        path = part_path(self.path, index) if self._rotating else self.path
        path.parent.mkdir(parents=True, exist_ok=True)
        stream = open(path, "wb")  # noqa: SIM115 - lives as long as the part
        writer = Writer(stream, chunk_size=self.chunk_size, compression=self._compression)
        writer.start(profile=PROFILE, library=LIBRARY)
        self._part = _Part(index=index, path=path, stream=stream, writer=writer)
        self._paths.append(path)
        for c in self._counts.values():
            c.recorded_in_part = 0
        writer.add_metadata(
            "cocarry.session",
            {
                "session": self.session,
                "part": str(index),
                "format_version": RECORDING_FORMAT_VERSION,
                "schema_version": str(SCHEMA_VERSION),
                "started_ns": str(self._started_ns),
                "part_started_ns": str(time.time_ns()),
                "previous_part": self._paths[-2].name if len(self._paths) > 1 else "",
            },
        )
        writer.add_metadata("cocarry.config", {"toml": self.config_toml})
        writer.add_metadata("cocarry.build", build_fingerprint())
        if self.user_metadata:
            writer.add_metadata("cocarry.user", self.user_metadata)
        # make the header and metadata durable right away: a session killed in
        # its first second still leaves a file that names its config
        stream.flush()

    def _close_part(self, final: bool) -> None:
        part = self._part
        assert part is not None
        self._write_stats(final=final)
        part.writer.finish()
        part.stream.flush()
        if self.fsync:
            os.fsync(part.stream.fileno())
        self._bytes_closed_parts += part.stream.tell()
        part.stream.close()
        self._part = None

    def _maybe_rotate(self, log_time_ns: int, topic: str) -> None:
        part = self._part
        assert part is not None
        if topic == CHECKPOINT_TOPIC:
            self._checkpointed = True
        elif self._checkpointed:
            return  # wait for the next checkpoint: it will begin the next part
        if part.first_log_time_ns is None:
            return  # nothing in this part yet (a checkpoint that opens it)
        too_big = self.rotate_bytes is not None and part.stream.tell() >= self.rotate_bytes
        too_long = (
            self.rotate_duration_s is not None
            and part.first_log_time_ns is not None
            and log_time_ns - part.first_log_time_ns >= self.rotate_duration_s * 1e9
        )
        if too_big or too_long:
            self._close_part(final=False)
            self._open_part(part.index + 1)

    # --------------------------------------------------------------- channels
    def _channel(self, topic: str, message_type: type[Message]) -> int:
        part = self._part
        assert part is not None
        channel_id = part.channel_ids.get(topic)
        if channel_id is not None:
            return channel_id
        type_name = message_type.DESCRIPTOR.full_name
        schema_id = part.schema_ids.get(type_name)
        if schema_id is None:
            schema_id = part.writer.register_schema(
                name=type_name,
                encoding=SchemaEncoding.Protobuf,
                data=build_file_descriptor_set(message_type).SerializeToString(),
            )
            part.schema_ids[type_name] = schema_id
        channel_id = part.writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
        )
        part.channel_ids[topic] = channel_id
        part.writer.add_metadata(
            "cocarry.channel",
            {"id": str(channel_id), "topic": topic, "schema": type_name, "encoding": MessageEncoding.Protobuf},
        )
        return channel_id

    # ----------------------------------------------------------------- writes
    def write(
        self,
        topic: str,
        message: Message,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Record ``message`` on ``topic``.

        ``sequence`` is the per-topic publication count (1-based) if the
        producer keeps one (RecorderThread does); otherwise the recorder counts.
        Writing a SessionState on an ``/out/.../state`` topic also writes the
        Foxglove /tf and /scene messages for it (``foxglove=True``).
        """
        self.write_serialized(
            topic, type(message), message.SerializeToString(), log_time_ns, publish_time_ns, sequence
        )
        if self.foxglove and isinstance(message, pb.SessionState) and topic.startswith(OUTPUT_PREFIX):
            self.write(TF_TOPIC, fg.frame_transforms(message, log_time_ns), log_time_ns, publish_time_ns)
            self.write(
                SCENE_TOPIC, fg.scene_update(message, self.payload_size, log_time_ns), log_time_ns, publish_time_ns
            )

    def write_serialized(
        self,
        topic: str,
        message_type: type[Message],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Record already-serialized bytes of ``message_type`` (no re-encoding)."""
        if self._closed:
            raise RuntimeError(f"recorder for {self.path} is closed")
        t0 = time.perf_counter()
        if self._rotating:
            self._maybe_rotate(int(log_time_ns), topic)
        part = self._part
        assert part is not None
        channel_id = self._channel(topic, message_type)
        counts = self._counts.get(topic)
        if counts is None:
            counts = self._counts[topic] = _TopicCounts()
        seq = counts.last_sequence + 1 if sequence is None else int(sequence)
        counts.last_sequence = max(counts.last_sequence, seq)
        publish_time = int(log_time_ns if publish_time_ns is None else publish_time_ns)
        log_time = int(log_time_ns)
        if log_time < part.last_log_time_ns:
            log_time = part.last_log_time_ns
        part.last_log_time_ns = log_time
        part.writer.add_message(
            channel_id=channel_id,
            log_time=log_time,
            data=data,
            publish_time=publish_time,
            # MCAP sequence is uint32; a 1 kHz topic wraps after ~50 days
            sequence=seq & 0xFFFFFFFF,
        )
        counts.recorded += 1
        counts.recorded_in_part += 1
        self._messages += 1
        if part.first_log_time_ns is None:
            part.first_log_time_ns = log_time
        self._write_s_total += time.perf_counter() - t0
        self.maybe_flush()

    def write_input(self, recorded: pb.RecordedInput, log_time_ns: int | None = None, sequence: int | None = None) -> None:
        """Record an input exactly as the server received it (topic /in/<leaf>)."""
        t = recorded.receive_time_ns if log_time_ns is None else log_time_ns
        self.write(input_topic(recorded.key), recorded, t, recorded.receive_time_ns, sequence)

    def write_output(self, key: str, message: Message, log_time_ns: int, sequence: int | None = None) -> None:
        """Record an output published on Zenoh ``key`` (topic /out/...)."""
        self.write(output_topic(key), message, log_time_ns, sequence=sequence)

    # -------------------------------------------------------------- durability
    def set_source_counts(self, source: SourceCounts | None) -> None:
        """Callable giving (published, dropped) per topic from the producer side
        (a RecorderThread); read at every flush and at close."""
        self._source_counts = source

    def maybe_flush(self) -> bool:
        """Flush if ``flush_interval_s`` has passed since the last flush."""
        if self._clock() - self._last_flush >= self.flush_interval_s:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the current chunk and hand all bytes to the OS (see module doc)."""
        if self._closed:
            return
        part = self._part
        assert part is not None
        t0 = time.perf_counter()
        part.writer.flush()  # finalizes the open chunk + its message index, flushes the stream
        self._write_stats(final=False)
        part.stream.flush()
        if self.fsync:
            os.fsync(part.stream.fileno())
        dt = time.perf_counter() - t0
        self._flushes += 1
        self._flush_s_total += dt
        self._flush_s_max = max(self._flush_s_max, dt)
        self._last_flush = self._clock()

    def _topic_table(self) -> dict[str, dict[str, int]]:
        if self._source_counts is not None:
            published, dropped = self._source_counts()
            self._published = dict(published)
            self._dropped = dict(dropped)
        table: dict[str, dict[str, int]] = {}
        for topic in sorted(set(self._counts) | set(self._published) | set(self._dropped)):
            c = self._counts.get(topic, _TopicCounts())
            dropped = int(self._dropped.get(topic, 0))
            # without a producer-side count, what we saw is what was published
            published = int(self._published.get(topic, max(c.last_sequence, c.recorded + dropped)))
            table[topic] = {
                "published": published,
                "recorded": c.recorded,
                "recorded_in_part": c.recorded_in_part,
                "dropped": dropped,
                "in_flight": max(0, published - c.recorded - dropped),
            }
        return table

    def _write_stats(self, final: bool) -> None:
        part = self._part
        assert part is not None
        part.writer.add_metadata(
            "cocarry.stats",
            {
                "final": "true" if final else "false",
                "part": str(part.index),
                "messages": str(self._messages),
                "topics": json.dumps(self._topic_table(), sort_keys=True),
                "wall_ns": str(time.time_ns()),
            },
        )

    def close(self) -> None:
        """Write the final stats, the MCAP summary and footer; idempotent."""
        if self._closed:
            return
        self._close_part(final=True)
        self._closed = True

    # ------------------------------------------------------------------ info
    @property
    def paths(self) -> list[Path]:
        """Files written so far (one per part)."""
        return list(self._paths)

    @property
    def closed(self) -> bool:
        return self._closed

    def stats(self) -> dict[str, Any]:
        """Counters for status pages and benchmarks."""
        bytes_now = self._bytes_closed_parts + (self._part.stream.tell() if self._part is not None else 0)
        return {
            "path": str(self.path),
            "paths": [str(p) for p in self._paths],
            "parts": len(self._paths),
            "messages": self._messages,
            "bytes": bytes_now,
            "flushes": self._flushes,
            "flush_s_total": self._flush_s_total,
            "flush_s_max": self._flush_s_max,
            "write_s_total": self._write_s_total,
            "topics": self._topic_table(),
            "closed": self._closed,
        }

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------- threading
@dataclass(frozen=True)
class _Item:
    topic: str
    message: Message
    log_time_ns: int
    publish_time_ns: int | None
    sequence: int


_STOP = object()


@dataclass(frozen=True)
class _LazyCheckpoint:
    """A checkpoint queued unmade: the physics thread only captured the state."""

    make: Callable[[], pb.Checkpoint]
    published: dict[str, int]  # per topic, when it was queued

    def build(self) -> pb.Checkpoint:
        checkpoint = self.make()
        for topic, count in self.published.items():
            if topic.startswith(INPUT_PREFIX):
                checkpoint.input_sequences[topic] = count
            elif topic.startswith(OUTPUT_PREFIX):
                checkpoint.output_sequences[topic] = count
        return checkpoint


def _made(message: Any) -> Message:
    """The message to write for a queued one (a lazy checkpoint is made now)."""
    return message.build() if isinstance(message, _LazyCheckpoint) else message


class RecorderThread:
    """Background writer in front of a :class:`SessionRecorder`.

    ``put`` / ``put_input`` / ``put_output`` never block: they stamp the
    message's per-topic sequence number (its publication count), then offer it
    to a bounded queue; when the queue is full the message is dropped and
    counted. The thread writes, flushes on time even when idle, and at
    ``stop()`` drains the queue and closes the file, whose final
    ``cocarry.stats`` then satisfies published = recorded + dropped per topic.
    A recorder that fails (disk full ...) stops writing; later messages count
    as dropped and ``error`` says why.
    """

    def __init__(self, recorder: SessionRecorder, max_queue: int = 20000, name: str = "cocarry-recorder") -> None:
        if max_queue <= 0:
            raise ValueError(f"max_queue must be > 0, got {max_queue}")
        self.recorder = recorder
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max_queue)
        self._lock = threading.Lock()
        self._published: dict[str, int] = {}
        self._dropped: dict[str, int] = {}
        self._stopping = False
        self.error: BaseException | None = None
        self._idle_timeout = min(0.1, recorder.flush_interval_s / 4)
        recorder.set_source_counts(self._snapshot)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> RecorderThread:
        self._thread.start()
        return self

    def _snapshot(self) -> tuple[dict[str, int], dict[str, int]]:
        with self._lock:
            return dict(self._published), dict(self._dropped)

    def put(self, topic: str, message: Message, log_time_ns: int, publish_time_ns: int | None = None) -> bool:
        """Queue a message; False if it was dropped (queue full, stopped, failed)."""
        with self._lock:
            return self._put_locked(topic, message, log_time_ns, publish_time_ns)

    def _put_locked(self, topic: str, message: Message, log_time_ns: int, publish_time_ns: int | None) -> bool:
        seq = self._published.get(topic, 0) + 1
        self._published[topic] = seq
        if not self._stopping and self.error is None:
            try:
                self._queue.put_nowait(_Item(topic, message, log_time_ns, publish_time_ns, seq))
                return True
            except queue.Full:
                pass
        self._dropped[topic] = self._dropped.get(topic, 0) + 1
        return False

    def put_checkpoint(self, make: Callable[[], pb.Checkpoint], log_time_ns: int) -> bool:
        """Queue a :class:`pb.Checkpoint` (``make`` builds it, on this recorder's thread: see
        ``SessionCore.checkpoint_later``), stamped with how many inputs and outputs of each topic
        were published before now (its place in the streams, which replay starts or stops at)."""
        with self._lock:
            counts = dict(self._published)
            return self._put_locked(CHECKPOINT_TOPIC, _LazyCheckpoint(make, counts), log_time_ns, None)

    def put_input(self, recorded: pb.RecordedInput) -> bool:
        """Queue a RecordedInput. Call in the same order as SessionCore.submit
        (replay re-applies inputs in file order within a tick)."""
        return self.put(input_topic(recorded.key), recorded, recorded.receive_time_ns, recorded.receive_time_ns)

    def put_output(self, key: str, message: Message, log_time_ns: int) -> bool:
        """Queue an output published on Zenoh ``key``."""
        return self.put(output_topic(key), message, log_time_ns)

    def _run(self) -> None:
        rec = self.recorder
        while True:
            try:
                item = self._queue.get(timeout=self._idle_timeout)
            except queue.Empty:
                if self.error is None:
                    try:
                        rec.maybe_flush()
                    except BaseException as exc:  # noqa: BLE001 - reported via .error
                        self.error = exc
                continue
            if item is _STOP:
                return
            if self.error is not None:
                with self._lock:
                    self._dropped[item.topic] = self._dropped.get(item.topic, 0) + 1
                continue
            try:
                self._write(item)
            except BaseException as exc:  # noqa: BLE001 - reported via .error
                self.error = exc
                with self._lock:
                    self._dropped[item.topic] = self._dropped.get(item.topic, 0) + 1

    def _write(self, item: _Item) -> None:
        """Write one queued message; a checkpoint that cannot be made is dropped and counted (the
        recording goes on without it: replay then just has one fewer place to start from)."""
        try:
            message = _made(item.message)
        except Exception:  # noqa: BLE001 - logged and counted, never the end of the recording
            log.exception("checkpoint for %s could not be made; dropped", item.topic)
            with self._lock:
                self._dropped[item.topic] = self._dropped.get(item.topic, 0) + 1
            return
        self.recorder.write(item.topic, message, item.log_time_ns, item.publish_time_ns, item.sequence)

    def stop(self, timeout: float | None = 30.0) -> dict[str, Any]:
        """Drain the queue, close the recording, return its stats."""
        with self._lock:
            self._stopping = True
        if self._thread.is_alive():
            self._queue.put(_STOP)  # blocking put: the thread is draining
            self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"recorder thread did not drain within {timeout} s")
        # never started (or died): write what is still queued from this thread
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is _STOP:
                continue
            if self.error is None:
                try:
                    self._write(item)
                    continue
                except BaseException as exc:  # noqa: BLE001
                    self.error = exc
            with self._lock:
                self._dropped[item.topic] = self._dropped.get(item.topic, 0) + 1
        try:
            self.recorder.close()
        except BaseException as exc:  # noqa: BLE001
            if self.error is None:
                self.error = exc
        stats = self.recorder.stats()
        stats["error"] = None if self.error is None else repr(self.error)
        stats["queue_max"] = self._queue.maxsize
        return stats

    def stats(self) -> dict[str, Any]:
        published, dropped = self._snapshot()
        return {
            "queued": self._queue.qsize(),
            "published": sum(published.values()),
            "dropped": sum(dropped.values()),
            "error": None if self.error is None else repr(self.error),
        }

    def __enter__(self) -> RecorderThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def open_recorder(request: Any) -> RecorderThread:
    """A recording started for the server (``TrainingServer(open_recorder=open_recorder)``): the MCAP file of
    ``request`` (a ``server.runtime.RecordingRequest``) written on its own thread. Raises OSError or ValueError
    when the file cannot be made."""
    recorder = SessionRecorder(
        request.path,
        request.session,
        request.config_toml,
        metadata=request.metadata,
        payload_size=request.payload_size,
        rotate_bytes=request.rotate_bytes,
        rotate_duration_s=request.rotate_duration_s,
    )
    return RecorderThread(recorder, max_queue=request.max_queue).start()
