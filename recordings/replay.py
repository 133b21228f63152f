"""Replay: re-simulate a recording and compare every output bit for bit.

A recording holds the session config (TOML, incl. the ``[runtime]`` table) and
every input exactly as received (``/in/...`` pb.RecordedInput with the tick
before which it took effect). :func:`replay` builds a fresh
:class:`cocarry.server.session.SessionCore` from that config, re-applies each
input at its ``apply_tick`` (in file order, which is the order the server
applied them) and compares each output the core produces with the recorded one
on the same topic: protobuf ``SerializeToString`` equality with
``server_time_ns`` cleared (the one field that is wall-clock). The first
difference is named by tick, topic and field path
(e.g. ``trainees[1].wrench.force.x``). The file is read once for both inputs
and outputs, and an output is first compared as bytes, carrying the recorded
``server_time_ns`` (see ``_Comparator._same_as_recorded``): the same verdict,
at a fraction of the cost of parsing and re-serializing both.

A clean recording is decided in bulk: the core keeps its WrenchOuts and SessionStates as
rows (``ReplayCore.collect_wrench_rows`` / ``collect_state_rows``, :mod:`cocarry.recordings.replay_core`) and runs the physics
only when its state is needed (``defer_physics``: the queued stretches in one compiled
call); :mod:`cocarry.recordings.wire_match` encodes the rows as protobuf does and compares
them with the recorded bytes in compiled loops. Anything else — a difference, a dropped
output, a refused physics step — replays the segment again message by message as above,
which decides and names it: the same verdict and counts either way.

Outputs are matched per topic by their MCAP sequence number (the per-topic
publication count stamped by the producer), so outputs the recorder dropped
are skipped, not mistaken for divergence. Dropped *inputs* make an exact
replay impossible; the result says so.

:func:`counterfactual` re-runs the same inputs with changed parameters
(``--set sensor.dt1=0.01``), writes a new recording and a comparison (JSON +
PNG of payload pose and wrench curves, original vs counterfactual).

:func:`iter_states` streams a recording's SessionStates (for dashboard playback).
"""

from __future__ import annotations

import math
import re
import time
import tomllib
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import Message

from ..protocol import cocarry_pb2 as pb
from .reader import ReadIssue, Recording, RecordedMessage, condition
from .recorder import CHECKPOINT_TOPIC, INPUT_PREFIX, OUTPUT_PREFIX, SessionRecorder, output_topic

CLEARED_FIELDS = ("server_time_ns",)
"""Fields set from the wall clock at publication; ignored by the comparison."""


# ------------------------------------------------------------------ diffing
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v!r} ({v.hex()})"
    if isinstance(v, Message):
        return "{" + str(v).replace("\n", " ").strip()[:200] + "}"
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    return repr(v)


def first_difference(a: Message, b: Message, prefix: str = "") -> tuple[str, str, str] | None:
    """First field (dotted path, by field number order) where two messages of
    the same type differ, with both values formatted; None if equal.

    Floats are compared bitwise (so -0.0 != 0.0 and NaN == NaN of the same bits).
    """
    fields = {f.number: f for f in a.DESCRIPTOR.fields}
    for number in sorted(fields):
        fd = fields[number]
        name = prefix + fd.name
        va, vb = getattr(a, fd.name), getattr(b, fd.name)
        if fd.is_repeated:
            for i in range(max(len(va), len(vb))):
                if i >= len(va) or i >= len(vb):
                    return f"{name}[{i}]", ("<missing>" if i >= len(va) else _fmt(va[i])), (
                        "<missing>" if i >= len(vb) else _fmt(vb[i])
                    )
                d = _diff_value(fd, va[i], vb[i], f"{name}[{i}]")
                if d is not None:
                    return d
        else:
            if fd.message_type is not None:
                has_a, has_b = a.HasField(fd.name), b.HasField(fd.name)
                if has_a != has_b:
                    return name, (_fmt(va) if has_a else "<unset>"), (_fmt(vb) if has_b else "<unset>")
            d = _diff_value(fd, va, vb, name)
            if d is not None:
                return d
    return None


def _diff_value(fd: Any, va: Any, vb: Any, name: str) -> tuple[str, str, str] | None:
    if fd.message_type is not None:
        return first_difference(va, vb, name + ".")
    if isinstance(va, float):
        if va.hex() != vb.hex():
            return name, _fmt(va), _fmt(vb)
        return None
    if va != vb:
        return name, _fmt(va), _fmt(vb)
    return None


def _stamp(msg: Message, names: tuple[str, ...], time_ns: int) -> bool:
    """Set the wall-clock fields ``names`` of ``msg`` to ``time_ns``; False if it does not fit them."""
    try:
        for name in names:
            setattr(msg, name, time_ns)
    except ValueError:  # a log time beyond int64
        return False
    return True


def _canonical(msg: Message) -> Message:
    for name in CLEARED_FIELDS:
        if name in msg.DESCRIPTOR.fields_by_name:
            msg.ClearField(name)
    return msg


# ----------------------------------------------------------------- results
@dataclass(frozen=True)
class Mismatch:
    """Where replay first diverged from the recording."""

    tick: int  # the output's tick field (core tick for messages without one)
    topic: str
    sequence: int  # per-topic publication number of the output
    field: str  # dotted path of the first differing field ("" if not a field difference)
    recorded: str
    replayed: str
    reason: str

    def __str__(self) -> str:
        where = f" field {self.field}:" if self.field else ""
        return f"tick {self.tick} topic {self.topic} #{self.sequence}:{where} {self.reason} (recorded {self.recorded}, replayed {self.replayed})"


@dataclass
class ReplayResult:
    ok: bool
    file: str
    ticks: int = 0
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    setup_seconds: float = 0.0  # part of wall_seconds before the first tick: config, build check, the core
    physics_seconds: float = 0.0  # time inside SessionCore (advance + submit)
    speed_x_real_time: float = 0.0
    inputs: int = 0
    outputs_recorded: int = 0
    outputs_compared: int = 0
    outputs_skipped_dropped: int = 0
    inputs_missing: int = 0  # dropped by the recorder: exact replay impossible
    checkpoints_verified: int = 0  # recorded core states reproduced exactly
    first_tick: int = 0  # where the replay started (a checkpoint's tick, or 0)
    segments: list[dict[str, Any]] = field(default_factory=list)  # one per process with jobs > 1
    start_failed: bool = False  # the segment's starting checkpoint could not be restored
    inputs_out_of_order: int = 0
    bulk: bool = False  # the WrenchOuts were compared in bulk (wire_match), not one message at a time
    inputs_compiled: int = 0  # inputs the core took on its compiled path (ReplayCore.take_recorded)
    mismatches: int = 0
    first_mismatch: Mismatch | None = None
    notes: list[str] = field(default_factory=list)
    issues: list[str] = field(default_factory=list)
    # how the files are (reader.condition): one closed, unbroken recording, or which parts are not
    verdict: str = ""  # IDENTICAL | DIVERGED | NOT EXACT | DAMAGED | NOT A RECORDING
    complete: bool = True  # every part closed (False: the server was killed; see notes for mcap recover)
    damaged: bool = False  # a chunk or record could not be read (see issues)
    outputs_lost_to_damage: int = 0  # outputs in the unreadable chunks (not dropped by the recorder)
    inputs_lost_to_damage: int = 0
    read_issues: list[ReadIssue] = field(default_factory=list)  # the segment's reader's (not in to_dict)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("read_issues", None)
        d["first_mismatch"] = None if self.first_mismatch is None else asdict(self.first_mismatch)
        d["first_mismatch_text"] = None if self.first_mismatch is None else str(self.first_mismatch)
        return d


# -------------------------------------------------------------- core access
def _parse_value(text: str) -> Any:
    """``--set`` value: TOML scalar/array if it parses (0.01, 3, true, [1,2,3]), else the string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["sensor.dt1=0.01", ...]`` -> {"sensor.dt1": 0.01}; ValueError on a malformed item."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = _parse_value(value.strip())
    return out


def make_core(config_toml: str, session: str, overrides: dict[str, Any] | None = None) -> Any:  # replay_core.ReplayCore (imported when needed: the physics is heavy)
    """Replay's session core for a recording's config, optionally with overrides
    (``runtime.*`` keys go to the core parameters, the rest to the physics config)."""
    from ..server.config import parse_session_toml
    from .replay_core import ReplayCore

    cfg, params = parse_session_toml(config_toml)
    overrides = dict(overrides or {})
    physics = {k: v for k, v in overrides.items() if not k.startswith("runtime.")}
    if physics:
        cfg = cfg.with_overrides(physics)
    for key, value in overrides.items():
        if key.startswith("runtime."):
            params = params.with_value(key[len("runtime.") :], value)
    return ReplayCore(cfg, session, params)


def _input_applier(core: Any) -> Callable[[pb.RecordedInput], None]:
    """How ``core`` re-applies a recorded input (looked up once, not per input)."""
    apply_recorded = getattr(core, "apply_recorded", None)
    if apply_recorded is not None:
        return apply_recorded

    def apply(rec: pb.RecordedInput) -> None:  # a core without apply_recorded
        if rec.key.endswith("/control"):
            core.command(rec.payload, rec.receive_time_ns)
        else:
            core.submit(rec.key, rec.payload, rec.receive_time_ns)

    return apply


class _RecordingStreams:
    """One pass over a recording's inputs, checkpoints and outputs, consumed as two streams.

    Replay takes events (inputs and checkpoints) in file order and reads outputs
    ahead of them (to find the counterpart of each replayed one); reading the file
    once and buffering whatever the other stream has not taken yet halves the
    reading cost. The buffers stay short because the file holds both in production
    order. ``from_checkpoint`` = n starts the streams at checkpoint #n: what comes before it is
    passed over unread (file order is production order, so it is all an earlier segment's).
    """

    def __init__(self, recording: Recording, from_checkpoint: int | None = None) -> None:
        start_at = None if from_checkpoint is None else (CHECKPOINT_TOPIC, from_checkpoint)
        self._messages = recording.messages(prefixes=[INPUT_PREFIX, OUTPUT_PREFIX, CHECKPOINT_TOPIC], start_at=start_at)
        self._events: deque[RecordedMessage] = deque()
        self._outputs: deque[RecordedMessage] = deque()

    def next_output(self) -> RecordedMessage | None:
        """The next recorded output, None at the end of the recording."""
        if self._outputs:
            return self._outputs.popleft()
        for m in self._messages:
            if m.topic.startswith(OUTPUT_PREFIX):
                return m
            else:
                self._events.append(m)
        return None

    def events(self) -> Iterator[RecordedMessage]:
        """The recorded inputs and checkpoints, in file order."""
        while True:
            if self._events:
                yield self._events.popleft()
                continue
            m = next(self._messages, None)
            if m is None:
                return
            if not m.topic.startswith(OUTPUT_PREFIX):
                yield m
            else:
                self._outputs.append(m)


def _output_tick(msg: Message, default: int) -> int:
    return int(msg.tick) if "tick" in msg.DESCRIPTOR.fields_by_name else default


INPUT_RUN = 256
"""Recorded inputs handed to the core at once when its physics is deferred (``ReplayCore.take_recorded``)."""

RUN_TICKS = 4096
"""The most ticks the core runs in one ``take_recorded`` call: the outputs in between are compared
before it goes on (a long silence between two inputs is not held in memory all at once)."""

LOOKAHEAD = 20000
"""Recorded outputs read ahead, at most, looking for the counterpart of a replayed one.
File order is production order, so a counterpart more than this far ahead means
the replay produced something the recording does not have."""


class _Bail(Exception):
    """The bulk comparison met something it leaves to the message-by-message one (a difference,
    a dropped output): the segment is replayed again that way, which decides and names it."""


class _Comparator:
    """Pairs replayed outputs with recorded ones, per topic, by sequence number.

    ``produced``: outputs per topic published before the replay's start (a checkpoint's
    ``output_sequences``); the replay's first output on a topic is number ``produced + 1``.
    ``bulk``: raise :class:`_Bail` instead of handling anything but equal outputs.
    """

    def __init__(
        self, next_recorded: Callable[[], RecordedMessage | None], result: ReplayResult, keep_going: bool,
        produced: dict[str, int] | None = None, bulk: bool = False,
    ) -> None:  # fmt: skip
        self.bulk = bulk
        self._next_recorded = next_recorded  # the next recorded output, None at the end
        self._exhausted = False
        self._pending: dict[str, deque[RecordedMessage]] = {}
        self._produced: dict[str, int] = dict(produced or {})
        self._topics: dict[str, str] = {}  # output key -> recording topic
        # per output type: its CLEARED_FIELDS and a message to parse recorded ones into (see _same_as_recorded)
        self._wall_clock: dict[type[Message], tuple[tuple[str, ...], Message]] = {}
        self.result = result
        self.keep_going = keep_going

    def produced(self) -> dict[str, int]:
        """Outputs per topic so far (a checkpoint's ``output_sequences`` at the same point)."""
        return dict(self._produced)

    def _pull_until(self, topic: str, count: int = 1) -> bool | None:
        """Read recorded outputs until ``topic`` has ``count`` pending: True; False if
        the recording ended; None if not within LOOKAHEAD more (a divergence)."""
        q = self._pending.get(topic)
        pulled = 0
        while q is None or len(q) < count:
            if self._exhausted:
                return False
            if pulled >= LOOKAHEAD:
                return None
            pulled += 1
            m = self._next_recorded()
            if m is None:
                self._exhausted = True
                return False
            self.result.outputs_recorded += 1
            self._pending.setdefault(m.topic, deque()).append(m)
            q = self._pending.get(topic)
        return True

    def drain_recorded(self) -> None:
        while not self._exhausted:
            m = self._next_recorded()
            if m is None:
                self._exhausted = True
                break
            self.result.outputs_recorded += 1
            self._pending.setdefault(m.topic, deque()).append(m)

    def pending_queues(self) -> list[deque[RecordedMessage]]:
        return list(self._pending.values())

    def pending_count(self) -> int:
        return sum(len(q) for q in self._pending.values())

    def feed(self, key: str, msg: Message, core_tick: int) -> bool:
        """Compare one replayed output; False once we should stop."""
        topic = self._topics.get(key)
        if topic is None:
            topic = self._topics[key] = output_topic(key)
        seq = self._produced.get(topic, 0) + 1
        self._produced[topic] = seq
        queue = self._pending.get(topic)
        if not queue:
            found = self._pull_until(topic)
            if found is None:
                return self._mismatch(
                    Mismatch(_output_tick(msg, core_tick), topic, seq, "", "<absent>", _fmt(msg),
                             f"replay produced an output the recording does not have (none within {LOOKAHEAD} recorded outputs)")  # fmt: skip
                )
            if not found:
                return True  # the recording ended before this output: not a divergence
            queue = self._pending[topic]
        head = queue[0]
        if head.sequence < seq:  # recorded more than once? treat as a divergence
            queue.popleft()
            return self._mismatch(Mismatch(core_tick, topic, head.sequence, "", "duplicate", "-", "recorded sequence repeats"))
        if head.sequence > seq:
            if self.bulk:
                raise _Bail
            self.result.outputs_skipped_dropped += 1  # this output was dropped by the recorder
            return True
        queue.popleft()
        if self._same_as_recorded(msg, head):
            self.result.outputs_compared += 1
            return True
        return self._compare_canonical(msg, head, topic, seq, core_tick)

    def feed_wrench_rows(self, rows: Any, topics: list[str], fields: Any) -> None:
        """Compare a run of replayed WrenchOuts (``replay_core.WrenchRows``; ``topics`` per trainee index)
        with their recorded counterparts in one compiled pass; anything but equal bytes: :class:`_Bail`."""
        from .wire_match import first_unequal

        slots = rows.slot
        rows_of_topic = {topics[t]: np.flatnonzero(slots == t).tolist() for t in range(len(topics))}
        recorded, unanswered = self._recorded_for({t: r for t, r in rows_of_topic.items() if r}, len(rows))
        if unanswered:
            rows = rows.take(np.setdiff1d(np.arange(len(rows)), unanswered))
        if recorded and first_unequal(rows, recorded, fields) >= 0:
            raise _Bail
        self.result.outputs_compared += len(recorded)

    def feed_state_rows(self, rows: Any, key: str, fields: Any) -> None:
        """:meth:`feed_wrench_rows` for SessionStates (``replay_core.StateRows``, or messages: fed one by one)."""
        from .wire_match import states_first_unequal

        if isinstance(rows, list):
            for msg in rows:
                self.feed(key, msg, int(msg.tick))
            return
        recorded, unanswered = self._recorded_for({output_topic(key): list(range(len(rows)))}, len(rows))
        if unanswered:
            rows = rows.take(np.setdiff1d(np.arange(len(rows)), unanswered))
        if recorded and states_first_unequal(rows, recorded, fields) >= 0:
            raise _Bail
        self.result.outputs_compared += len(recorded)

    def _recorded_for(self, rows_of_topic: dict[str, list[int]], m: int) -> tuple[list[bytes], list[int]]:
        """The recorded counterparts of ``m`` replayed outputs, ``rows_of_topic[t]`` those on topic t (in
        order), as a list in row order; and the rows the recording ended before (as in :meth:`feed`: not
        a divergence). A gap in the sequence numbers, or no counterpart within LOOKAHEAD: :class:`_Bail`."""
        recorded: list[Any] = [None] * m
        unanswered: list[int] = []
        for topic, rows in rows_of_topic.items():
            need = len(rows)
            queue = self._pending.get(topic)
            if queue is None or len(queue) < need:
                if self._pull_until(topic, need) is None:
                    raise _Bail
                queue = self._pending.get(topic) or deque()
            first = self._produced.get(topic, 0) + 1
            self._produced[topic] = first + need - 1
            heads = [queue.popleft() for _ in range(min(need, len(queue)))]
            if any(h.sequence != first + j for j, h in enumerate(heads)):
                raise _Bail
            for i, h in zip(rows, heads):
                recorded[i] = h.data
            unanswered.extend(rows[len(heads) :])
        if unanswered:
            unanswered.sort()
            recorded = [d for d in recorded if d is not None]
        return recorded, unanswered

    def _same_as_recorded(self, msg: Message, head: RecordedMessage) -> bool:
        """Whether ``msg``, given the recorded wall-clock fields (CLEARED_FIELDS), serializes to ``head.data``.

        The common case, made cheap. Equal bytes mean equal messages, so True is
        exact; False may still be equal (e.g. another serializer's field order),
        which :meth:`_compare_canonical` decides. The runtime stamps
        ``server_time_ns`` with the time it records the output at, so the log
        time is tried before parsing the recorded message for the value.
        """
        cls = type(msg)
        known = self._wall_clock.get(cls)
        if known is None:
            names = tuple(n for n in CLEARED_FIELDS if n in cls.DESCRIPTOR.fields_by_name)
            known = self._wall_clock[cls] = (names, cls())
        names, recorded = known
        data = head.data
        if names and _stamp(msg, names, head.log_time_ns) and msg.SerializeToString() == data:
            return True
        if names:
            try:
                recorded.ParseFromString(data)
            except Exception:  # noqa: BLE001 - reported by _compare_canonical
                return False
            for name in names:
                setattr(msg, name, getattr(recorded, name))
        return msg.SerializeToString() == data

    def _compare_canonical(self, msg: Message, head: RecordedMessage, topic: str, seq: int, core_tick: int) -> bool:
        """Both messages with CLEARED_FIELDS cleared, compared by serialization; a difference is named."""
        rec_msg = type(msg)()
        try:
            rec_msg.ParseFromString(head.data)
        except Exception as exc:  # noqa: BLE001 - a bad record is a divergence, not a crash
            return self._mismatch(Mismatch(core_tick, topic, seq, "", "<unparsable>", "-", f"recorded message does not parse: {exc}"))
        self.result.outputs_compared += 1
        replayed = _canonical(msg)  # the core's own fresh message: clearing in place is fine
        if _canonical(rec_msg).SerializeToString() == replayed.SerializeToString():
            return True
        tick = _output_tick(rec_msg, core_tick)
        if head.schema and head.schema != msg.DESCRIPTOR.full_name:
            return self._mismatch(Mismatch(tick, topic, seq, "", head.schema, msg.DESCRIPTOR.full_name, "message type differs"))
        diff = first_difference(rec_msg, replayed)
        if diff is None:  # equal fields but different bytes (unknown fields?)
            return self._mismatch(Mismatch(tick, topic, seq, "", "<bytes>", "<bytes>", "serializations differ"))
        path, va, vb = diff
        return self._mismatch(Mismatch(tick, topic, seq, path, va, vb, "value differs"))

    def _mismatch(self, mm: Mismatch) -> bool:
        if self.bulk:
            raise _Bail
        r = self.result
        r.mismatches += 1
        if r.first_mismatch is None:
            r.first_mismatch = mm
        return self.keep_going


def _inputs_absent(recording: Recording) -> int:
    """Inputs the recorder counted as published but the file does not hold (its final stats)."""
    stats = recording.last_stats
    if stats is None or not stats["final"]:
        return 0
    return sum(max(0, int(v.get("published", 0)) - int(v.get("recorded", 0)))
               for t, v in stats["topics"].items() if t.startswith(INPUT_PREFIX))  # fmt: skip


def _first_part(recording: Recording) -> int:
    """The part number of the first file read (1 unless the recording's earlier parts are missing)."""
    found = recording.metadata_named("cocarry.session")
    try:
        return int(found[0].get("part", "1")) if found else 1
    except ValueError:
        return 1


def _start_tick(recording: Recording) -> int:
    try:
        return int(recording.user_metadata.get("start_tick", "0"))
    except ValueError:
        return 0


# ------------------------------------------------------------ checkpoints
@dataclass(frozen=True)
class CheckpointInfo:
    """Where a recording's ``/checkpoint`` number ``index`` (0-based, file order) stands."""

    index: int
    tick: int
    inputs_before: int  # inputs published before it, all topics
    outputs_before: int


def checkpoints(recording: Recording) -> list[CheckpointInfo]:
    """The recording's checkpoints in file order (ticks and stream positions; not their states)."""
    out = []
    for i, m in enumerate(recording.messages(topics=[CHECKPOINT_TOPIC])):
        try:
            cp = pb.Checkpoint.FromString(m.data)
        except Exception:  # noqa: BLE001 - an unreadable checkpoint is no boundary
            continue
        out.append(CheckpointInfo(i, int(cp.tick), sum(cp.input_sequences.values()), sum(cp.output_sequences.values())))
    return out


def _first_difference_json(a: str, b: str) -> str:
    """Dotted path of the first difference of two checkpoint JSON texts ("" if none found)."""
    import json

    def walk(x: Any, y: Any, path: str) -> str | None:
        if isinstance(x, dict) and isinstance(y, dict):
            for k in list(x) + [k for k in y if k not in x]:
                found = walk(x.get(k), y.get(k), f"{path}.{k}" if path else k)
                if found is not None:
                    return found
            return None
        if isinstance(x, list) and isinstance(y, list):
            for i in range(max(len(x), len(y))):
                found = walk(x[i] if i < len(x) else None, y[i] if i < len(y) else None, f"{path}[{i}]")
                if found is not None:
                    return found
            return None
        return None if (x == y or (x != x and y != y)) else path

    try:
        return walk(json.loads(a), json.loads(b), "") or ""
    except ValueError:
        return ""


# ------------------------------------------------------------------- replay
@dataclass(frozen=True)
class _Segment:
    """Replay from checkpoint ``start`` (None: the session start) to checkpoint ``stop``
    (None: the end of the recording), verifying every checkpoint on the way."""

    start: int | None
    stop: int | None


BULK_ROWS = 512
"""WrenchOuts collected before they are compared in bulk (and at every checkpoint and the end)."""


def _replay_segment(
    path: str | Path,
    segment: _Segment,
    keep_going: bool,
    progress: Callable[[int], None] | None,
    max_extra_ticks: int,
    fresh_core: Any = None,
) -> ReplayResult:
    """One segment's replay; the counts in its result are its own (see :func:`replay`).
    ``fresh_core``: an unused core of the recording's config, for a segment from the session start
    (or, in a forked worker, whose model a segment from a checkpoint may take over).

    Its outputs are compared in bulk first, the physics deferred until its state is needed;
    whatever that leaves undecided (any difference, a dropped output, a physics step refused)
    replays the segment again message by message, whose result is the one returned: the same
    verdict, counts and first mismatch either way.
    """
    from .replay_core import DeferredPhysicsError

    if progress is not None:  # a second pass must not take the progress bar back
        report, furthest = progress, [0]

        def progress(ticks: int) -> None:
            if ticks > furthest[0]:
                furthest[0] = ticks
                report(ticks)

    try:
        return _replay_segment_once(path, segment, keep_going, progress, max_extra_ticks, fresh_core, bulk=True)
    except (_Bail, DeferredPhysicsError):
        return _replay_segment_once(path, segment, keep_going, progress, max_extra_ticks, None, bulk=False)


def _replay_segment_once(
    path: str | Path,
    segment: _Segment,
    keep_going: bool,
    progress: Callable[[int], None] | None,
    max_extra_ticks: int,
    fresh_core: Any,
    bulk: bool,
) -> ReplayResult:
    from ..server.messages import SessionMessages
    from ..server.session import SCHEMA_VERSION
    from .replay_core import ReplayCore

    recording = Recording(path)
    result = ReplayResult(ok=False, file=str(path))
    session = recording.session
    start_cp: pb.Checkpoint | None = None
    streams = _RecordingStreams(recording, segment.start)
    events = streams.events()
    cp_index = -1
    if segment.start is not None:  # the starting state; the streams go on from where it stood
        m = next(events, None)
        if m is None or m.topic != CHECKPOINT_TOPIC:
            result.notes.append(f"checkpoint #{segment.start} not found in the recording")
            result.read_issues = list(recording.issues)
            return result
        try:
            start_cp = pb.Checkpoint.FromString(m.data)
            # a forked worker may take over the unused core's model (its own copy): no second build
            model = fresh_core.model if fresh_core is not None else None
            core = ReplayCore.from_checkpoint(start_cp.config_toml, session, start_cp.core_json, model=model)
        except Exception as exc:  # noqa: BLE001 - an unusable checkpoint is reported, never crashed on
            result.notes.append(f"checkpoint #{segment.start} cannot be replayed from ({type(exc).__name__}: {exc})")
            result.start_failed = True
            return result
        cp_index = segment.start
        out_before = dict(start_cp.output_sequences)
    else:
        core = fresh_core if fresh_core is not None else make_core(recording.config_toml, session)
        out_before = {}
    t_start = time.perf_counter()
    first_tick = core.tick
    bulk = bulk and all(s.role == "vr" for s in core.slots)
    make = SessionMessages.of(core)  # the messages of the core's output rows
    comparator = _Comparator(streams.next_output, result, keep_going, out_before, bulk=bulk)
    if bulk:
        from .wire_match import state_fields, wrench_fields
        from ..server.session import ROLE_OF_CONFIG

        core.collect_wrench_rows()
        names = [s.name for s in core.slots]
        wrench_topics = [output_topic(core.wrench_keys[name]) for name in names]
        wrench_expected = wrench_fields(session, names, core.proxy_frames)
        if core.model.fused:
            core.collect_state_rows()
            core.defer_physics()
            state_expected = state_fields(session, names, [ROLE_OF_CONFIG[s.role] for s in core.slots])
        result.bulk = True
    apply = _input_applier(core)
    physics_s = 0.0
    last_seq: dict[str, int] = dict(start_cp.input_sequences) if start_cp is not None else {}

    def compare_rows() -> None:
        """The WrenchOuts and SessionStates collected so far, compared in bulk (before counts are read)."""
        if bulk:
            rows = core.take_wrench_rows()
            if rows is not None:
                comparator.feed_wrench_rows(rows, wrench_topics, wrench_expected)
            states = core.take_state_rows()
            if states is not None:
                comparator.feed_state_rows(states, core.state_key, state_expected)

    def run_to(tick: int) -> bool:
        nonlocal physics_s
        while core.tick < tick:
            n = min(tick - core.tick, 250)
            t0 = time.perf_counter()
            outs = core.advance(n)
            physics_s += time.perf_counter() - t0
            for key, msg in make.messages(outs):
                if not comparator.feed(key, msg, core.tick):
                    return False
            if bulk and core.wrench_rows_pending >= BULK_ROWS:  # (SessionStates come ~10 times fewer)
                compare_rows()
            if progress is not None:
                progress(core.tick - first_tick)  # ticks done in this segment
        return True

    def check(cp: pb.Checkpoint, index: int) -> bool:
        """The core at a recorded checkpoint: same state, same outputs and inputs so far."""
        recorded = dict(cp.output_sequences)
        if cp.tick < core.tick:
            return comparator._mismatch(Mismatch(int(cp.tick), CHECKPOINT_TOPIC, index + 1, "tick", str(cp.tick), str(core.tick),
                                                 f"checkpoint #{index} is for a tick the replay has passed"))  # fmt: skip
        while core.tick < cp.tick:  # in steps, so a checkpoint with a wrong tick is found out, not run to
            if not run_to(min(int(cp.tick), core.tick + 250)):
                return False
            compare_rows()
            produced = comparator.produced()
            if any(n > recorded.get(t, 0) for t, n in produced.items()):
                return comparator._mismatch(Mismatch(core.tick, CHECKPOINT_TOPIC, index + 1, "tick", str(cp.tick), "-",
                                                     f"the replay produced more outputs than were published before checkpoint #{index} "
                                                     f"before reaching its tick"))  # fmt: skip
        for topic, count in cp.input_sequences.items():  # inputs dropped right before it leave no gap after it
            if last_seq.get(topic, 0) < count:
                result.inputs_missing += count - last_seq.get(topic, 0)
                result.notes.append(f"{topic}: inputs {last_seq.get(topic, 0) + 1}..{count} missing from the recording "
                                    f"(dropped): exact replay impossible")  # fmt: skip
                last_seq[topic] = count
        compare_rows()
        produced = comparator.produced()
        if any(produced.get(t, 0) != recorded.get(t, 0) for t in set(produced) | set(recorded)):
            counts = ", ".join(f"{t} {recorded.get(t, 0)}/{produced.get(t, 0)}" for t in sorted(set(produced) | set(recorded))
                               if produced.get(t, 0) != recorded.get(t, 0))  # fmt: skip
            return comparator._mismatch(Mismatch(int(cp.tick), CHECKPOINT_TOPIC, index + 1, "", "", "",
                                                 f"outputs before checkpoint #{index} (recorded/replayed): {counts}"))  # fmt: skip
        replayed = core.checkpoint_json()
        if replayed != cp.core_json or core.config_toml() != cp.config_toml:
            where = _first_difference_json(cp.core_json, replayed) if replayed != cp.core_json else "config_toml"
            return comparator._mismatch(Mismatch(int(cp.tick), CHECKPOINT_TOPIC, index + 1, where, "(recorded state)", "(replayed state)",
                                                 f"core state differs at checkpoint #{index}"))  # fmt: skip
        result.checkpoints_verified += 1
        return True

    # Deferred, the core takes runs of inputs at once (ReplayCore.take_recorded): those read and not applied yet.
    runs = bulk and core.model.fused
    waiting: list[pb.RecordedInput] = []

    def apply_waiting() -> bool:
        """The inputs read and not applied yet, applied (the compiled path where it goes, else one by one)."""
        nonlocal physics_s
        if not waiting:
            return True
        batch = core.input_batch(waiting)
        i, n = 0, len(waiting)
        while True:
            t0 = time.perf_counter()
            tick = core.tick
            i = core.take_recorded(batch, i, max_ticks=RUN_TICKS)
            physics_s += time.perf_counter() - t0
            if core.wrench_rows_pending >= BULK_ROWS:
                compare_rows()
            if progress is not None:
                progress(core.tick - first_tick)
            if i == n:
                break
            if core.tick > tick and core.tick < batch.apply_tick[i]:
                continue  # stopped for RUN_TICKS: the outputs so far compared, on
            rec = waiting[i]
            if not run_to(rec.apply_tick):
                return False
            t0 = time.perf_counter()
            apply(rec)
            physics_s += time.perf_counter() - t0
            i += 1
        waiting.clear()
        return True

    stopped = False  # at a mismatch (keep_going False) or an out-of-order input
    reached_stop = False
    for m in events:
        if m.topic == CHECKPOINT_TOPIC:
            if not apply_waiting():
                stopped = True
                break
            cp_index += 1
            try:
                cp = pb.Checkpoint.FromString(m.data)
            except Exception as exc:  # noqa: BLE001 - a bad record is reported, not crashed on
                result.notes.append(f"checkpoint #{cp_index} does not parse ({exc}); not verified")
                if cp_index == segment.stop:  # the next segment cannot start from it either: it says so
                    reached_stop = True
                    break
                continue
            if not check(cp, cp_index):
                stopped = True
                break
            if cp_index == segment.stop:
                reached_stop = True
                # outputs read ahead past the checkpoint are the next segment's: not counted here
                stop_counts = dict(cp.output_sequences)
                result.outputs_recorded -= sum(1 for q in comparator.pending_queues() for o in q
                                               if o.sequence > stop_counts.get(o.topic, 0))  # fmt: skip
                break
            continue
        prev = last_seq.get(m.topic, 0)
        if m.sequence != prev + 1:
            result.inputs_missing += max(0, m.sequence - prev - 1)
            result.notes.append(
                f"{m.topic}: inputs {prev + 1}..{m.sequence - 1} missing from the recording (dropped): exact replay impossible"
            )
        last_seq[m.topic] = m.sequence
        rec = pb.RecordedInput.FromString(m.data)
        result.inputs += 1
        if runs:
            if rec.apply_tick < (waiting[-1].apply_tick if waiting else core.tick):
                raise _Bail  # out of order: the message-by-message replay says so
            waiting.append(rec)
            if len(waiting) >= INPUT_RUN and not apply_waiting():
                stopped = True
                break
            continue
        if rec.apply_tick < core.tick:
            if bulk:
                raise _Bail
            result.inputs_out_of_order += 1
            result.notes.append(
                f"input #{result.inputs} ({rec.key}) has apply_tick {rec.apply_tick} < current tick {core.tick}: "
                "recorded out of order"
            )
            stopped = not keep_going
            if stopped:
                break
            continue
        if not run_to(rec.apply_tick):
            stopped = True
            break
        t0 = time.perf_counter()
        apply(rec)
        physics_s += time.perf_counter() - t0
    if not stopped and not reached_stop and not apply_waiting():
        stopped = True
    if not stopped and not reached_stop:
        # run on until every recorded output has a counterpart (the session ran
        # past its last input), but not forever
        compare_rows()
        comparator.drain_recorded()
        pending_ticks = [_tick_of(m) for q in comparator.pending_queues() for m in q]
        last_tick = max(pending_ticks, default=core.tick)
        ran = not comparator.pending_count() or run_to(last_tick)
        compare_rows()
        if not ran:
            pass  # stopped at a mismatch
        elif comparator.pending_count():
            limit = last_tick + max_extra_ticks  # outputs without a tick field (errors) may come later
            while comparator.pending_count() and core.tick < limit:
                if not run_to(min(limit, core.tick + 10)):
                    break
                compare_rows()
        compare_rows()
        left = comparator.pending_count()
        if left and result.first_mismatch is None:
            head = next(q[0] for q in comparator.pending_queues() if q)
            comparator._mismatch(
                Mismatch(_tick_of(head), head.topic, head.sequence, "", "present", "<never produced>",
                         f"{left} recorded outputs were never produced by the replay")  # fmt: skip
            )
    result.ticks = int(core.tick)
    result.inputs_compiled = getattr(core, "inputs_compiled", 0)
    result.first_tick = int(start_cp.tick) if start_cp is not None else 0
    result.sim_seconds = (result.ticks - result.first_tick) * core.cfg.dt
    result.physics_seconds = physics_s
    result.wall_seconds = time.perf_counter() - t_start
    result.ok = result.first_mismatch is None and result.inputs_missing == 0 and result.inputs_out_of_order == 0
    result.read_issues = list(recording.issues)
    return result


def _plan_segments(n_checkpoints: int, first: int | None, jobs: int) -> list[_Segment]:
    """Cut the replay at up to ``jobs - 1`` of the ``n_checkpoints`` checkpoints after ``first``
    (None: from the session start, where checkpoint #0 stands), evenly: the recorder takes them
    at a fixed interval, so equal counts are equal stretches of simulated time. (A worker starts
    ~10 ms after this process: it forks, passes over the records before its checkpoint and restores
    it; this process pays its set-up before the fork, about as much.)"""
    start = 0 if first is None else first
    if jobs <= 1 or n_checkpoints - start < 2:
        return [_Segment(first, None)]
    span = n_checkpoints - 1 - start + 0.5  # intervals between them, and half a one after the last
    cuts = sorted({min(n_checkpoints - 1, max(start + 1, start + round(span * j / jobs))) for j in range(1, jobs)})
    bounds = [first, *cuts]
    return [_Segment(a, b) for a, b in zip(bounds, [*cuts, None])]


def _checkpoint_count(recording: Recording) -> int:
    """How many checkpoints the recording holds: its final stats say so without reading the chunks;
    a recording that was not closed (a crash) is counted by reading them."""
    stats = recording.last_stats
    if stats is not None and stats["final"] and not recording.issues:
        entry = stats["topics"].get(CHECKPOINT_TOPIC)
        if not entry:
            return 0
        if len(recording.paths) == 1:  # one file, perhaps one part of a rotated recording: its own count
            return int(entry.get("recorded_in_part", entry["recorded"]))
        if _first_part(recording) == 1:  # all the parts: the count over them
            return int(entry["recorded"])
    return len(checkpoints(recording))


def _segment_child(
    path: str, segment: _Segment, slot: int, keep_going: bool, max_extra_ticks: int, send: Any, done: Any, fresh_core: Any
) -> None:  # fmt: skip
    """A forked worker: replay one segment, send its result (or the exception) back. ``fresh_core``: its
    copy of the parent's unused core (whose model it may take over)."""
    def report(ticks: int) -> None:
        done[slot] = ticks

    try:
        send.send(_replay_segment(path, segment, keep_going, report, max_extra_ticks, fresh_core))
    except BaseException as exc:  # noqa: BLE001 - the parent re-raises it
        send.send(exc)
    finally:
        send.close()


def _merge(plan: list[_Segment], parts: list[ReplayResult], into: ReplayResult) -> None:
    """Sum the segments' counts into ``into``; the earliest segment's mismatch is the first."""
    for r in parts:
        for name in ("inputs", "outputs_recorded", "outputs_compared", "outputs_skipped_dropped", "inputs_missing",
                     "inputs_out_of_order", "mismatches", "checkpoints_verified", "physics_seconds", "inputs_compiled"):  # fmt: skip
            setattr(into, name, getattr(into, name) + getattr(r, name))
        if into.first_mismatch is None and r.first_mismatch is not None:
            into.first_mismatch = r.first_mismatch
        into.notes.extend(r.notes)
        into.read_issues.extend(r.read_issues)
    into.bulk = all(r.bulk for r in parts)
    into.first_tick = parts[0].first_tick
    into.ticks = max(r.ticks for r in parts)
    into.sim_seconds = sum(r.sim_seconds for r in parts)
    into.segments = [
        {"from_checkpoint": seg.start, "to_checkpoint": seg.stop, "first_tick": r.first_tick, "last_tick": r.ticks,
         "wall_seconds": r.wall_seconds, "ok": r.ok}  # fmt: skip
        for seg, r in zip(plan, parts)
    ]


def replay(
    path: str | Path,
    keep_going: bool = False,
    progress: Callable[[int, int], None] | None = None,
    max_extra_ticks: int = 2000,
    jobs: int = 1,
) -> ReplayResult:
    """Re-simulate ``path`` and compare (see module docstring).

    Every recorded checkpoint on the way must be reproduced exactly (state and
    output counts), so a replay may also start from one: a recording that began
    mid-session replays from its first checkpoint. With ``jobs`` > 1 the replay
    is cut at checkpoints into segments replayed side by side in forked
    processes; each segment ends by reproducing the checkpoint the next starts
    from, so the verdict is that of one straight replay (and, stopping at the first
    divergence, its counts; with ``keep_going`` a divergence does not carry across
    a cut, each segment starting from the recorded state, so later mismatches may
    count fewer). A checkpoint that cannot be restored makes it one pass again.

    ``progress(ticks_done, ticks_hint)`` is called now and then. After the
    last input the core runs on until every recorded output was matched (at
    most ``max_extra_ticks`` past the last recorded output tick).
    """
    recording = Recording(path)
    result = ReplayResult(ok=False, file=str(path))
    t_wall = time.perf_counter()
    try:
        config_toml, session = recording.config_toml, recording.session
    except ValueError as exc:
        cond = condition(recording)
        result.notes.append(f"{path} is not an MCAP file, so not a cocarry recording" if cond["not_mcap"] else str(exc))
        result.issues = cond["issues"]
        result.verdict = "NOT A RECORDING"
        return result
    refusal = physics_version_refusal(recording)
    if refusal:
        result.notes.append(refusal)
        return result
    start_tick = _start_tick(recording)
    first_part = _first_part(recording)
    late = start_tick != 0 or first_part > 1  # begun mid-session, or the earlier parts are missing
    n_checkpoints = _checkpoint_count(recording) if jobs > 1 or late else 0
    first: int | None = None
    if late:
        where = f"starts at tick {start_tick}" if first_part == 1 else f"begins with part {first_part} (earlier parts missing)"
        if n_checkpoints:
            first = 0
            result.notes.append(f"recording {where}: replayed from its first checkpoint")
        else:
            result.notes.append(f"recording {where}, not at the session start, and has no checkpoint: exact replay needs the whole session")
    plan = _plan_segments(n_checkpoints, first, max(1, int(jobs)))
    build_notes: list[str] = []
    if len(plan) == 1:
        _compare_builds(recording, build_notes)
        done = [_replay_segment(path, plan[0], keep_going, (lambda t: progress(t, 0)) if progress else None, max_extra_ticks)]
        result.setup_seconds = time.perf_counter() - t_wall - done[0].wall_seconds
    else:
        fresh = make_core(config_toml, session)  # loads the compiled step once, before the fork, for every worker
        result.setup_seconds = time.perf_counter() - t_wall
        # the build is compared while the workers finish (it decides nothing)
        done = _run_parallel(str(path), plan, keep_going, max_extra_ticks, progress, fresh, lambda: _compare_builds(recording, build_notes))
        if any(r.start_failed for r in done[1:]):  # a cut at a checkpoint that cannot be restored: no cut
            result.notes.extend(n for r in done[1:] if r.start_failed for n in r.notes)
            result.notes.append("replayed again in one pass, without cuts")
            plan = [_Segment(first, None)]
            done = [_replay_segment(path, plan[0], keep_going, (lambda t: progress(t, 0)) if progress else None, max_extra_ticks)]
        if not keep_going:  # a straight pass stops at the first divergence: so do the counts
            stop = next((i for i, r in enumerate(done) if r.first_mismatch is not None or r.inputs_out_of_order), None)
            if stop is not None:
                plan, done = plan[: stop + 1], done[: stop + 1]
    result.notes.extend(build_notes)
    _merge(plan, done, result)
    absent = _inputs_absent(recording) if first is None else 0  # (a late start's file lacks the earlier ones by design)
    if absent > result.inputs_missing:  # e.g. dropped right before a divergence the replay stopped at
        result.notes.append(f"the recording's stats count {absent} published inputs that are not in the file: exact replay impossible")
        result.inputs_missing = absent
    result.wall_seconds = time.perf_counter() - t_wall
    result.speed_x_real_time = result.sim_seconds / result.wall_seconds if result.wall_seconds > 0 else math.inf
    _report_condition(recording, result)
    if result.outputs_compared == 0:
        result.notes.append("no output was compared (empty recording?)")
    result.ok = (
        all(r.ok for r in done)
        and result.first_mismatch is None
        and result.inputs_missing == 0
        and result.outputs_compared > 0
        and (not late or first is not None)
        and not result.damaged
    )
    exact_possible = not (result.inputs_missing or result.inputs_out_of_order)
    result.verdict = ("IDENTICAL" if result.ok else "DAMAGED" if result.damaged
                      else "DIVERGED" if result.first_mismatch is not None and exact_possible else "NOT EXACT")  # fmt: skip
    return result


_MISSING_INPUTS = re.compile(r"^(?P<topic>/in/\S+): inputs (?P<a>\d+)\.\.(?P<b>\d+) missing from the recording \(dropped\)")


def _report_condition(recording: Recording, result: ReplayResult) -> None:
    """The files' condition in ``result`` (issues, complete, damaged); with damage, the outputs and
    inputs the unreadable chunks held are counted as lost there, not as dropped by the recorder
    (only what the recorder's own stats count as dropped is)."""
    cond = condition(recording, result.read_issues)
    result.issues = cond["issues"]
    result.complete = cond["complete"]
    result.damaged = cond["damaged"]
    if result.damaged:
        stats = recording.last_stats
        dropped = {t: int(v.get("dropped", 0)) for t, v in (stats or {}).get("topics", {}).items()}
        out_dropped = sum(n for t, n in dropped.items() if t.startswith(OUTPUT_PREFIX))
        lost_out = max(0, result.outputs_skipped_dropped - out_dropped)
        result.outputs_lost_to_damage = lost_out
        result.outputs_skipped_dropped -= lost_out
        notes = []
        for note in result.notes:
            m = _MISSING_INPUTS.match(note)
            if m is not None and dropped.get(m["topic"], 0) == 0:
                result.inputs_lost_to_damage += int(m["b"]) - int(m["a"]) + 1
                note = (f"{m['topic']}: inputs {m['a']}..{m['b']} not readable (in the damaged part of the file; "
                        "the recorder dropped none): exact replay impossible")  # fmt: skip
            notes.append(note)
        result.notes = [cond["summary"] + f" ({result.outputs_lost_to_damage} outputs, {result.inputs_lost_to_damage} inputs)", *notes]
    elif cond["summary"]:
        result.notes.append(cond["summary"])
    elif result.issues:
        result.notes.append("the recording has read issues (see issues): outputs after them may not match")


def _run_parallel(
    path: str, plan: list[_Segment], keep_going: bool, max_extra_ticks: int, progress: Callable[[int, int], None] | None,
    fresh_core: Any, meanwhile: Callable[[], None] = lambda: None,
) -> list[ReplayResult]:
    """Segment 0 in this process, the others in forked children (which inherit the loaded
    compiled step); results in plan order. ``meanwhile`` runs here after segment 0, before
    the children are waited for."""
    import multiprocessing

    try:
        ctx = multiprocessing.get_context("fork")
    except ValueError:  # no fork on this platform: one segment after the other
        meanwhile()
        return [_replay_segment(path, seg, keep_going, None, max_extra_ticks) for seg in plan]
    done = ctx.Array("q", len(plan), lock=False)  # ticks replayed per segment, for the progress bar
    from .reader import preload_compiled

    preload_compiled()  # what only the workers call, loaded once here rather than in each
    children = []
    for slot, seg in enumerate(plan[1:], start=1):
        recv, send = ctx.Pipe(duplex=False)
        child = ctx.Process(target=_segment_child, args=(path, seg, slot, keep_going, max_extra_ticks, send, done, fresh_core), daemon=True)
        child.start()
        send.close()
        children.append((child, recv))

    def report(ticks: int) -> None:
        done[0] = ticks
        if progress is not None:
            progress(sum(done), 0)

    results = [_replay_segment(path, plan[0], keep_going, report, max_extra_ticks, fresh_core)]
    meanwhile()
    for slot, (child, recv) in enumerate(children, start=1):
        try:
            answer = recv.recv()
        except EOFError:
            answer = f"the replay worker for segment {slot} died (exit code {child.exitcode})"
        child.join()
        if not isinstance(answer, ReplayResult):  # reported, like any other reason a replay is not exact
            failed = ReplayResult(ok=False, file=path)
            failed.notes.append(answer if isinstance(answer, str) else
                                f"the replay worker for segment {slot} failed: {type(answer).__name__}: {answer}")  # fmt: skip
            answer = failed
        results.append(answer)
    return results


def physics_version_refusal(recording: Recording) -> str | None:
    """Why this build cannot replay ``recording`` exactly, if its physics version is not this one's
    (recordings made before versions were recorded are version 1)."""
    from ..server.physics import PHYSICS_VERSION

    try:
        then = recording.build.get("physics_version", "1")
    except ValueError:
        return None
    if then == str(PHYSICS_VERSION):
        return None
    return (f"recorded with physics version {then}; this build runs physics version {PHYSICS_VERSION}, whose "
            "outputs differ for the same inputs, so it cannot be replayed exactly. Replay it with the cocarry "
            "release that recorded it (its cocarry.build metadata names the packages); grading it needs no replay.")


def _compare_builds(recording: Recording, notes: list[str]) -> None:
    """Note what differs between the recording's build and this one (a likely cause of divergence)."""
    from .recorder import build_fingerprint

    try:
        then = recording.build
    except ValueError:
        return
    now = build_fingerprint()
    changed = [k for k in sorted(set(then) | set(now)) if k not in ("platform",) and then.get(k) != now.get(k)]
    if "simulation_source_sha256" in changed and "simulation_source_sha256" not in then:
        changed.remove("simulation_source_sha256")  # recorded before the digest existed: unknown
    elif "simulation_source_sha256" in changed:
        notes.append("the simulation source (server physics/session, protocol codec) changed since this was recorded: "
                     "divergence is expected")  # fmt: skip
        changed.remove("simulation_source_sha256")
    if changed:
        notes.append("build differs from the recording's: " + ", ".join(f"{k} {then.get(k)} -> {now.get(k)}" for k in changed))


def _tick_of(m: RecordedMessage) -> int:
    try:
        msg = m.decode()
    except Exception:  # noqa: BLE001
        return 0
    return _output_tick(msg, 0)


# -------------------------------------------------------------- playback
def iter_states(path: str | Path) -> Iterator[tuple[int, pb.SessionState]]:
    """(log_time_ns, SessionState) of a recording in order, for dashboard playback."""
    for m in Recording(path).messages():
        if m.schema == "cocarry.v1.SessionState" and m.topic.startswith(OUTPUT_PREFIX):
            st = pb.SessionState()
            st.ParseFromString(m.data)
            yield m.log_time_ns, st


# ---------------------------------------------------------- counterfactual
def resimulate_to_recording(
    path: str | Path,
    out_path: str | Path,
    overrides: dict[str, Any],
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Re-run ``path``'s inputs on a core with ``overrides`` and record the
    result to ``out_path`` (inputs as re-judged by the new core, its outputs)."""
    recording = Recording(path)
    config_toml, session = recording.config_toml, recording.session
    from ..server.messages import SessionMessages

    core = make_core(config_toml, session, overrides)
    make = SessionMessages.of(core)
    new_toml = core.config_toml() if hasattr(core, "config_toml") else config_toml
    first_ns = next((m.log_time_ns for m in recording.messages()), 0)
    dt_ns = core.cfg.dt * 1e9
    last_out_tick = 0
    for m in recording.messages(prefixes=[OUTPUT_PREFIX]):
        if m.schema in ("cocarry.v1.SessionState", "cocarry.v1.WrenchOut"):
            last_out_tick = max(last_out_tick, _tick_of(m))
    meta = {"counterfactual_of": str(path), "overrides": repr(overrides)}
    inputs = 0
    with SessionRecorder(out_path, session, new_toml, metadata=meta) as rec:

        def run_to(tick: int) -> None:
            while core.tick < tick:
                outs = core.advance(min(250, tick - core.tick))
                t_ns = int(first_ns + core.tick * dt_ns)
                for key, msg in make.messages(outs):
                    rec.write_output(key, msg, t_ns)
                if progress is not None:
                    progress(core.tick, last_out_tick)

        for original in (pb.RecordedInput.FromString(m.data) for m in recording.messages(prefixes=[INPUT_PREFIX])):
            run_to(original.apply_tick)
            # re-submit through the new core: it re-judges the input and we record its verdict
            if original.key.endswith("/control"):
                _reply, new_rec = core.command(original.payload, original.receive_time_ns)
            elif original.key.endswith("/join") and hasattr(core, "join"):
                _reply, new_rec = core.join(original.key, original.payload, original.receive_time_ns)
            else:
                new_rec = core.submit(original.key, original.payload, original.receive_time_ns)
            rec.write_input(new_rec)
            inputs += 1
        run_to(max(last_out_tick, core.tick))
    return {"path": str(out_path), "ticks": int(core.tick), "inputs": inputs, "config_toml": new_toml}


def state_series(path: str | Path) -> dict[str, Any]:
    """Arrays of a recording's SessionStates: t, payload position, per-trainee force."""
    import numpy as np

    t, pos, forces, names = [], [], [], None
    for _ns, st in iter_states(path):
        t.append(st.sim_time)
        p = st.payload_pose.position
        pos.append((p.x, p.y, p.z))
        names = names or [tr.trainee for tr in st.trainees]
        forces.append([(tr.wrench.force.x, tr.wrench.force.y, tr.wrench.force.z) for tr in st.trainees])
    return {
        "t": np.array(t),
        "position": np.array(pos).reshape(-1, 3),
        "force": np.array(forces).reshape(len(t), len(names or []), 3),
        "trainees": names or [],
    }


def counterfactual(
    path: str | Path,
    overrides: dict[str, Any],
    out_dir: str | Path,
    plot: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """What-if re-simulation: new recording + comparison JSON/PNG in ``out_dir``."""
    import json

    import numpy as np

    from .metrics import json_safe

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = Path(path).name.removesuffix(".mcap")
    cf_path = out_dir / f"{stem}.counterfactual.mcap"
    t0 = time.perf_counter()
    info = resimulate_to_recording(path, cf_path, overrides, progress)
    wall = time.perf_counter() - t0
    a, b = state_series(path), state_series(cf_path)
    n = min(len(a["t"]), len(b["t"]))
    dpos = np.linalg.norm(a["position"][:n] - b["position"][:n], axis=1) if n else np.zeros(0)
    report: dict[str, Any] = {
        "original": str(path),
        "counterfactual": str(cf_path),
        "overrides": overrides,
        "ticks": info["ticks"],
        "wall_seconds": wall,
        "states_compared": n,
        "payload_position_max_difference_m": float(dpos.max()) if n else None,
        "payload_position_final_difference_m": float(dpos[-1]) if n else None,
        "final_payload_position": {
            "original": a["position"][n - 1].tolist() if n else None,
            "counterfactual": b["position"][n - 1].tolist() if n else None,
        },
        "peak_force_n": {},
    }
    for i, name in enumerate(a["trainees"]):
        fa = np.linalg.norm(a["force"][:n, i], axis=1) if n else np.zeros(0)
        fb = np.linalg.norm(b["force"][:n, i], axis=1) if n and i < b["force"].shape[1] else np.zeros(0)
        report["peak_force_n"][name] = {
            "original": float(fa.max()) if fa.size else None,
            "counterfactual": float(fb.max()) if fb.size else None,
        }
    if plot and n:
        png = out_dir / f"{stem}.counterfactual.png"
        _plot_counterfactual(a, b, n, overrides, png)
        report["plot"] = str(png)
    json_path = out_dir / f"{stem}.counterfactual.json"
    report["json"] = str(json_path)
    json_path.write_text(json.dumps(json_safe(report), indent=2, sort_keys=True))
    return report


def _plot_counterfactual(a: dict, b: dict, n: int, overrides: dict[str, Any], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    label = ", ".join(f"{k}={v}" for k, v in overrides.items())
    for j, axis in enumerate("xyz"):
        axes[0].plot(a["t"][:n], a["position"][:n, j], color=f"C{j}", label=f"{axis} original")
        axes[0].plot(b["t"][:n], b["position"][:n, j], color=f"C{j}", ls="--", label=f"{axis} {label}")
    axes[0].set_ylabel("payload position (m)")
    axes[0].legend(fontsize=7, ncol=2)
    for i, name in enumerate(a["trainees"]):
        axes[1].plot(a["t"][:n], np.linalg.norm(a["force"][:n, i], axis=1), color=f"C{i}", label=f"{name} original")
        if i < b["force"].shape[1]:
            axes[1].plot(b["t"][:n], np.linalg.norm(b["force"][:n, i], axis=1), color=f"C{i}", ls="--", label=f"{name} {label}")
    axes[1].set_ylabel("|force| (N)")
    axes[1].set_xlabel("sim time (s)")
    axes[1].legend(fontsize=7)
    fig.suptitle(f"counterfactual: {label}")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
