"""Replay's session core: :class:`ReplayCore`, the live ``SessionCore`` with the fast path of a replay.

Replay knows every input ahead. Three things make it run ~60-100x real time (``cocarry bench replay``):

* **Deferred physics** (:meth:`ReplayCore.defer_physics`): most of what an input does needs no physics
  state, so the core runs ahead of the physics, queueing each quiet stretch's commands, and runs the
  queue in one compiled call (``SessionModel.advance_flat_batch``) when something needs the state (a
  grip, a command, a checkpoint, the rows).
* **Compiled inputs** (:meth:`ReplayCore.take_recorded`): runs of common inputs (an accepted, in-order
  pose of a tracked handle) and the ticks between them go through one compiled call
  (:mod:`cocarry.recordings.compiled_inputs`), which stops at anything else for the Python path.
* **Outputs as rows** (:meth:`ReplayCore.collect_wrench_rows`, :meth:`ReplayCore.collect_state_rows`):
  WrenchOuts and SessionStates kept as columns (:class:`WrenchRows`, :class:`StateRows`) that replay
  compares with the recording in bulk (:mod:`cocarry.recordings.wire_match`), not as messages.

The outputs and the state are the same, byte for byte, as the live core's (``tests/test_session_batching.py``,
``tests/test_compiled_inputs.py``). The live core knows nothing of this: it offers three hooks
(``_wrench_stretch``, ``_state_due``, ``_run_late_physics``, with ``_states_end_stretches``), and this
class overrides them. The compiled input path reads and writes the flat records of ``server/layout.py``
(``SLOT``, ``INPUT_PARAMS``, ``STRETCH``, ``WRENCH_ROW``, ``STATE_ROW``) by name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..protocol import codec, keys
from ..protocol import cocarry_pb2 as pb
from ..server import layout
from ..server.layout import COMMANDS
from ..server.physics import pack_commands
from ..server.messages import SessionMessages, wrench_out_message
from ..server.outputs import SATURATION_BITS, StateRow
from ..server.session import PHYSICS_ERRORS, SessionCore, _keep_last_second
from . import compiled_inputs as ci

_SATURATION_BIT_ARRAY = np.array(SATURATION_BITS, dtype=np.int64)


def saturation_masks(saturated: np.ndarray) -> np.ndarray:
    """SATURATION_BITS masks of rows of six flags.

    >>> saturation_masks(np.array([[True, False, False, False, False, True]])).tolist()
    [33]
    """
    return (np.asarray(saturated, dtype=np.int64) * _SATURATION_BIT_ARRAY).sum(axis=-1)


class DeferredPhysicsError(RuntimeError):
    """A physics step refused while deferred (:meth:`ReplayCore.defer_physics`): the core ran ahead of it."""


@dataclass(frozen=True)
class WrenchRows:
    """A run of VR trainees' WrenchOuts as columns, in publication order (row i of each array is one).

    ``wrench`` is [f, τ] per row, ``saturation`` the SaturationBit mask, ``seq`` / ``client_time_ns``
    the ``answers_seq`` / ``answers_client_time_ns``; the per-trainee constant fields are the
    session core's (:func:`wrench_out_message` of :meth:`message` gives the full message).
    """

    slot: np.ndarray  # int64, the trainee's index
    tick: np.ndarray  # uint64
    sim_time: np.ndarray  # float64
    seq: np.ndarray  # uint64
    client_time_ns: np.ndarray  # int64
    status: np.ndarray  # int64
    wrench: np.ndarray  # float64 (m, 6)
    saturation: np.ndarray  # int64

    def __len__(self) -> int:
        return int(self.slot.shape[0])

    def take(self, rows: np.ndarray) -> "WrenchRows":
        """The rows at ``rows`` (indices), in that order."""
        return WrenchRows(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))

    def message(self, i: int, session: str, trainee: str, frame: str) -> pb.WrenchOut:
        """Row ``i`` as the core builds it (server_time_ns 0)."""
        return wrench_out_message(
            session, trainee, frame, int(self.tick[i]), float(self.sim_time[i]), int(self.seq[i]), int(self.client_time_ns[i]),
            int(self.saturation[i]), int(self.status[i]), self.wrench[i].tolist(),
        )  # fmt: skip


@dataclass(frozen=True)
class StateRows:
    """A run of SessionStates as what they are built from (row i of each array is one), in publication order.

    ``flat``: the flat physics state (``SessionModel.flatten``) at each, ``wrench_to_lc`` the model's
    map of trainee wrenches to the payload (for the team and internal wrenches); ``status`` /
    ``last_seq`` per trainee. Built by :meth:`ReplayCore.take_state_rows` for replay's bulk comparison.
    """

    tick: np.ndarray  # uint64 (m,)
    sim_time: np.ndarray  # float64
    paused: np.ndarray  # bool
    recording: np.ndarray  # bool
    flat: np.ndarray  # float64 (m, F)
    wrench_to_lc: np.ndarray  # float64 (m, N, 6, 6)
    status: np.ndarray  # int64 (m, N)
    last_seq: np.ndarray  # uint64 (m, N)

    def __len__(self) -> int:
        return int(self.tick.shape[0])

    def take(self, rows: np.ndarray) -> "StateRows":
        """The rows at ``rows`` (indices), in that order."""
        return StateRows(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))

    def rows(self) -> list[tuple]:
        """The rows as the tuples ``SessionCore`` collects (tick, sim_time, paused, recording, flat,
        wrench_to_lc, ((status, last_seq) per trainee))."""
        return [
            (int(self.tick[i]), float(self.sim_time[i]), bool(self.paused[i]), bool(self.recording[i]), self.flat[i],
             self.wrench_to_lc[i], tuple(zip(self.status[i].tolist(), self.last_seq[i].tolist())))  # fmt: skip
            for i in range(len(self))
        ]


@dataclass(frozen=True)
class InputBatch:
    """Recorded inputs in order, with the columns :meth:`ReplayCore.take_recorded` reads
    (:meth:`ReplayCore.input_batch` builds it): ``slot_of`` is the VR trainee whose handle key an
    input came on (-1 for any other key), ``payload`` all payloads back to back, input i's at
    ``offsets[i]:offsets[i + 1]``."""

    recs: list  # pb.RecordedInput
    apply_tick: np.ndarray  # int64
    slot_of: np.ndarray  # int64
    receive_ns: np.ndarray  # int64
    payload: np.ndarray  # uint8
    offsets: np.ndarray  # int64 (len(recs) + 1,)

class ReplayCore(SessionCore):
    """A :class:`SessionCore` for replay: the live core, plus deferred physics, compiled inputs and
    outputs as rows (each switched on by its method; off, it is the live core exactly)."""

    # deferred physics (defer_physics): stretches not run yet, as (tick, k, packed commands, trace index,
    # the list a SessionState row holds its flat state in, or None); class defaults, so the live core's
    # __init__ (which sets the state) sees them
    _deferred: list[tuple[int, int, np.ndarray, int, list | None]] | None = None
    _wrench_rows: list[tuple[int, int, float, int, int, int, int]] | None = None  # (collect_wrench_rows)
    _state_rows: list[tuple | StateRows | pb.SessionState] | None = None  # SessionStates as rows (collect_state_rows)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._messages = SessionMessages.of(self)  # (SessionStates the compiled path cannot make rows of)
        self.inputs_compiled = 0  # inputs take_recorded applied on the compiled path (not core state)
        self._wrench_blocks: list[tuple[np.ndarray, ...]] = []  # runs of rows as columns, before the tuples
        self._wrench_traces: list[tuple[np.ndarray, np.ndarray]] = []  # (wrenches, saturated) the rows index
        self._wrench_trace_rows = 0
        self._packed: tuple[int, np.ndarray | None] = (-1, None)  # (commands version, pack_commands of them)
        # what the compiled input path compares a pose's session and trainee names with, and its keys
        self._handle_key_slots = {key: self._by_name[trainee].index for key, (_, trainee, leaf) in self._input_keys.items()
                                  if leaf == keys.HANDLE and self._by_name[trainee].role == "vr"}  # fmt: skip
        self._session_bytes = np.frombuffer(self.session.encode(), dtype=np.uint8)
        names = [s.name.encode() for s in self.slots]
        self._trainee_lengths = np.array([len(b) for b in names], dtype=np.int64)
        self._trainee_bytes = np.zeros((len(names), max(1, *self._trainee_lengths)), dtype=np.uint8)
        for i, b in enumerate(names):
            self._trainee_bytes[i, : len(b)] = np.frombuffer(b, dtype=np.uint8)

    # ---- the live core's hooks ------------------------------------------------------------
    def _run_late_physics(self) -> None:
        if self._deferred:
            self._settle()

    def _states_end_stretches(self) -> bool:
        return self._deferred is None

    def _advance_compiled(self, k: int, out: list) -> int:
        if self._deferred is not None:
            return self._defer_compiled(k)
        return super()._advance_compiled(k, out)

    def _wrench_stretch(self, out: list, tick0: int, wrenches: np.ndarray, saturated: np.ndarray, sim_time_of: Any) -> None:
        if self._wrench_rows is None:
            return super()._wrench_stretch(out, tick0, wrenches, saturated, sim_time_of)
        base = self._add_wrench_trace(wrenches, saturated)
        for j in self._wrench_ticks(tick0, wrenches.shape[0]):
            self.tick = tick0 + j + 1
            self._wrench_rows_due(base + j, sim_time_of(j))
        self.tick = tick0 + wrenches.shape[0]

    def _state_due(self, out: list) -> None:
        rows = self._state_rows
        if rows is None:
            super()._state_due(out)
        elif self.model.fused:
            assert not self._deferred, "_defer_compiled makes the rows of the SessionStates due inside its stretch"
            slots = tuple((s.status, s.last_seq or 0) for s in self.slots)
            rows.append((self.tick, self._physics_tick * self.model.dt, self.paused, self.recording, self._flat, self.model.wrench_to_lc, slots))
        else:
            rows.append(self._messages.session_state(self.state_row()))

    # ---- deferred physics ------------------------------------------------------------
    def defer_physics(self) -> None:
        """Run the compiled physics only when its state is needed (for replay). Needs
        :meth:`collect_wrench_rows` and :meth:`collect_state_rows` first (outputs that carry the
        state are then built after it is known). A step the physics refuses raises
        :class:`DeferredPhysicsError` where the state is next needed: the core cannot take
        back what it ran ahead (replay then replays without deferring)."""
        if self._wrench_rows is None or self._state_rows is None:
            raise ValueError("defer_physics() needs collect_wrench_rows() and collect_state_rows() first")
        if self._deferred is None:
            self._deferred = []

    def _defer_compiled(self, k: int) -> int:
        """:meth:`_advance_compiled`, the physics queued (its traces and end state come with :meth:`_settle`).

        The SessionStates due inside the stretch are rows here (the stretch was not cut for them,
        :meth:`_quiet_ticks`): each ends a piece of the queued stretch, whose end state it shows."""
        c = self._handle_commands()
        version, packed = self._packed
        if version != self._commands_version or packed is None:
            packed = pack_commands(c)
            self._packed = (self._commands_version, packed)
        phys0, tick0 = self._physics_tick, self.tick
        dt = self.cfg.dt
        end, start, queue, traces = tick0 + k, tick0, self._deferred, self._wrench_traces
        slots = None
        while True:
            t = self._next_state_tick()
            if t > end:
                break
            if slots is None:  # no status changes inside a stretch: the same for all of them
                slots = tuple((s.status, s.last_seq or 0) for s in self.slots)
            flat: list = []  # the state after tick t, once the queue has run
            traces.append(None)  # filled in by _settle
            queue.append((start, t - start, packed, len(traces) - 1, flat))
            self.tick, start = t, t
            self._state_slot = self._state_slot_at(t)
            self._state_rows.append((t, (phys0 + t - tick0) * dt, self.paused, self.recording, flat, self.model.wrench_to_lc, slots))
        if start < end:
            traces.append(None)
            queue.append((start, end - start, packed, len(traces) - 1, None))
        self._state, self._physics_tick = None, phys0 + k
        base = self._wrench_trace_rows
        self._wrench_trace_rows += k
        for j in self._wrench_ticks(tick0, k):
            self.tick = tick0 + j + 1
            self._wrench_rows_due(base + j, (phys0 + j + 1) * dt)
        self.tick = end
        return k

    def _settle(self) -> None:
        """Run the queued stretches (one compiled call): the flat state, the rows' traces and end states."""
        queue = self._deferred
        if not queue:
            return
        self._deferred = []
        ticks = np.array([e[0] for e in queue], dtype=np.int64)
        ks = np.array([e[1] for e in queue], dtype=np.int64)
        try:
            flats, wrenches, saturated = self.model.advance_flat_batch(self._flat, ticks, np.stack([e[2] for e in queue]), ks, self._jacobian_cache())
        except PHYSICS_ERRORS as exc:
            raise DeferredPhysicsError(f"physics steps {ticks[0]}..{ticks[-1] + ks[-1] - 1} failed ({exc}) while deferred") from exc
        row = 0
        for s, (_tick, k, _packed, trace, holder) in enumerate(queue):
            self._wrench_traces[trace] = (wrenches[row : row + k], saturated[row : row + k])
            row += k
            if holder is not None:
                holder.append(flats[s])
        self._flat, self._state = flats[-1], None

    # ---- compiled inputs ---------------------------------------------------------------
    def input_batch(self, recs: list[pb.RecordedInput]) -> InputBatch:
        """Recorded inputs, in order, as :meth:`take_recorded` reads them."""
        handle_slots = self._handle_key_slots
        ticks = np.array([r.apply_tick for r in recs], dtype=np.int64)
        if ticks.size > 1 and np.any(ticks[1:] < ticks[:-1]):
            raise ValueError("input_batch(): the recorded inputs are not in the order of their apply ticks")
        lengths = [len(r.payload) for r in recs]
        offsets = np.zeros(len(recs) + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        return InputBatch(
            recs=recs,
            apply_tick=ticks,
            slot_of=np.array([handle_slots.get(r.key, -1) for r in recs], dtype=np.int64),
            receive_ns=np.array([r.receive_time_ns for r in recs], dtype=np.int64),
            payload=np.frombuffer(b"".join([r.payload for r in recs]), dtype=np.uint8),
            offsets=offsets,
        )

    @property
    def takes_recorded(self) -> bool:
        """Whether :meth:`take_recorded` can take inputs now: the physics deferred, running, no Error due."""
        return (self._deferred is not None and not self.paused and not self._errors and not self._error_pending
                and self.model.fused)  # fmt: skip

    def take_recorded(self, batch: InputBatch, start: int, max_ticks: int = 1 << 62) -> int:
        """Apply ``batch``'s inputs from ``start`` on as far as the compiled path goes, running the ticks
        up to each (at most ``max_ticks`` of them); returns the index of the first input not applied.
        Stopped short of its tick (``tick < batch.apply_tick[i]``) only by ``max_ticks`` (call again);
        at its tick, the input is the Python path's (:meth:`apply_recorded` it). The same state and
        outputs as :meth:`advance` and :meth:`apply_recorded` input by input (``tests/test_compiled_inputs.py``)."""

        n_inputs = len(batch.recs)
        i = start
        tick0 = self.tick
        while i < n_inputs and self.takes_recorded and self.tick - tick0 < max_ticks:
            if batch.apply_tick[i] < self.tick:
                raise ValueError(f"recorded input for tick {batch.apply_tick[i]} applied at tick {self.tick}")
            taken, (i, why) = i, self._take_recorded_once(batch, i, max_ticks - (self.tick - tick0))
            self.inputs_compiled += i - taken
            if why != ci.STOP_FULL:
                break
        return i

    def _take_recorded_once(self, batch: InputBatch, start: int, max_ticks: int) -> tuple[int, int]:
        n = len(self.slots)
        span = min(int(batch.apply_tick[-1]) - self.tick, max_ticks) + 1
        inputs = len(batch.recs) - start
        states = min(span, int(span * self.cfg.dt * self.params.state_rate_hz)) + 2  # (at most one a tick)
        st_cap = inputs + states + 4
        w_cap = n * (inputs + span // min(self.wrench_period(s) for s in self.slots) + 2)
        slots = self._compiled_slots()
        stretches, st_packed = np.empty(st_cap, dtype=layout.STRETCH), np.empty((st_cap, COMMANDS.size(n=n)))
        wrench_rows, state_rows = np.empty(w_cap, dtype=layout.WRENCH_ROW), np.empty(states, dtype=layout.STATE_ROW)
        s_status, s_seq = np.empty((states, n), dtype=np.int64), np.empty((states, n), dtype=np.uint64)
        state_slot = np.array([self._state_slot], dtype=np.int64)
        tick0 = self.tick
        i, tick, n_st, n_w, n_s, why = ci.run_handle_poses(
            batch.apply_tick, batch.slot_of, batch.receive_ns, batch.payload, batch.offsets, start, tick0,
            self._session_bytes, self._trainee_bytes, self._trainee_lengths, self._compiled_params(max_ticks), slots,
            self._kick, state_slot, stretches, st_packed, wrench_rows, state_rows, s_status, s_seq,
        )  # fmt: skip
        self._sync_compiled_slots(slots, batch, start, i)
        self._state_slot = int(state_slot[0])
        if tick > tick0:
            if self._deferred:
                self._settle()
            try:
                flats, wrenches, saturated = self.model.advance_flat_batch(
                    self._flat, stretches["tick"][:n_st], st_packed[:n_st], stretches["ticks"][:n_st], self._jacobian_cache())
            except PHYSICS_ERRORS as exc:
                raise DeferredPhysicsError(f"physics steps {tick0}..{tick - 1} failed ({exc}) while deferred") from exc
            dt = self.cfg.dt
            offset = self._physics_tick - tick0
            self._wrench_rows_as_block()
            base = self._wrench_trace_rows
            self._wrench_traces.append((wrenches, saturated))
            self._wrench_trace_rows += tick - tick0
            if n_w:
                w = wrench_rows[:n_w]
                w_ticks = w["tick"]
                self._wrench_blocks.append((
                    w["slot"].copy(), w_ticks.astype(np.uint64), (w_ticks + offset) * dt, w["seq"].copy(), w["client_time_ns"].copy(),
                    w["status"].copy(), w["trace_row"] + base,
                ))  # fmt: skip
            if n_s:
                s_ticks, wrench_to_lc = state_rows["tick"][:n_s].copy(), self.model.wrench_to_lc
                self._state_rows.append(StateRows(
                    tick=s_ticks.astype(np.uint64), sim_time=(s_ticks + offset) * dt, paused=np.zeros(n_s, dtype=bool),
                    recording=np.full(n_s, self.recording), flat=flats[state_rows["stretch"][:n_s]],
                    wrench_to_lc=np.broadcast_to(wrench_to_lc, (n_s, *wrench_to_lc.shape)), status=s_status[:n_s],
                    last_seq=s_seq[:n_s],
                ))  # fmt: skip
            self._flat, self._state = flats[-1], None
            self._physics_tick += tick - tick0
            self.tick = tick
        self._commands_stale.update(range(n))
        return i, why

    def _compiled_slots(self) -> np.ndarray:
        """The slots as :func:`compiled_inputs.run_handle_poses` takes them (:data:`layout.SLOT`, a copy)."""
        slots = np.zeros(len(self.slots), dtype=layout.SLOT)
        for s, row in zip(self.slots, slots, strict=True):
            for name in ("accepted", "status", "needs_anchor", "last_client_time_ns", "last_receive_time_ns", "answer_pending",
                         "tokens", "bucket_tick", "bucket_time_ns", "raw_time", "velocity", "omega", "grip"):  # fmt: skip
                row[name] = getattr(s, name)
            row["last_seq"], row["has_seq"] = s.last_seq or 0, s.last_seq is not None
            row["last_input_tick"], row["has_input_tick"] = s.last_input_tick or 0, s.last_input_tick is not None
            row["has_raw"] = s.raw_T is not None
            row["raw_T"] = s.raw_T if s.raw_T is not None else np.eye(4)
            row["raw_quat"] = s.raw_quat if s.raw_quat is not None else (1.0, 0.0, 0.0, 0.0)
            row["last_appended_ns"] = s.receive_times[-1] if s.receive_times else -(2**63)
            row["wrench_every_ticks"] = self.wrench_period(s)
        return slots

    def _sync_compiled_slots(self, slots: np.ndarray, batch: InputBatch, start: int, stop: int) -> None:
        """Write back what :func:`compiled_inputs.run_handle_poses` changed of the slots (inputs ``start:stop`` taken)."""
        taken = batch.slot_of[start:stop]
        for s, row in zip(self.slots, slots, strict=True):
            if row["status"] == pb.TRAINEE_STATUS_RELEASED and s.status != row["status"]:  # let go (_update_status)
                s.measured = np.zeros(6)
            s.status, s.needs_anchor, s.answer_pending = int(row["status"]), bool(row["needs_anchor"]), bool(row["answer_pending"])
            s.last_seq = int(row["last_seq"]) if row["has_seq"] else None
            mine = batch.receive_ns[start:stop][taken == s.index]
            if not mine.size:
                continue
            s.accepted = int(row["accepted"])
            s.last_input_tick = int(row["last_input_tick"]) if row["has_input_tick"] else None
            s.last_client_time_ns, s.last_receive_time_ns = int(row["last_client_time_ns"]), int(row["last_receive_time_ns"])
            s.tokens, s.bucket_tick, s.bucket_time_ns = float(row["tokens"]), int(row["bucket_tick"]), int(row["bucket_time_ns"])
            s.raw_T, s.raw_quat, s.raw_time = row["raw_T"].copy(), row["raw_quat"].tolist(), float(row["raw_time"])
            s.velocity, s.omega = row["velocity"].copy(), row["omega"].copy()
            s.receive_times.extend(mine.tolist())  # (the compiled path took them in order: one cut at the end)
            _keep_last_second(s.receive_times)

    def _compiled_params(self, max_ticks: int) -> np.ndarray:
        """The limits and rates :func:`compiled_inputs.run_handle_poses` applies (:data:`layout.INPUT_PARAMS`)."""
        p = self.params
        params = np.zeros(1, dtype=layout.INPUT_PARAMS)
        values = dict(
            dt=self.cfg.dt, max_jump_m=p.max_jump_m, max_extrapolation_speed=p.max_extrapolation_speed,
            max_extrapolation_rate=p.max_extrapolation_rate, burst=p.burst, refill_per_s=self._refill_per_s["vr"],
            max_extrapolation_s=p.max_extrapolation_s, state_rate_hz=p.state_rate_hz,
            quaternion_tolerance=codec.QUATERNION_NORM_TOLERANCE, max_position_m=codec.MAX_POSITION_M,
            max_rotation_jump_rad=p.max_rotation_jump_rad, stale_ticks=self._stale_ticks, release_ticks=self._release_ticks,
            answer_promptly=p.answer_promptly, kick_until=self._kick_until,
            max_message_bytes=codec.MAX_MESSAGE_BYTES, max_ticks=max_ticks,
        )  # fmt: skip
        for name in layout.INPUT_PARAMS.names:  # (every field set: a KeyError if the table grows without this)
            params[0][name] = values[name]
        return params

    # ---- outputs as rows ---------------------------------------------------------------
    def collect_wrench_rows(self) -> None:
        """From now on keep the WrenchOuts as columns for :meth:`take_wrench_rows` instead of
        returning them from :meth:`advance` (everything else still comes as messages).

        For replay, which compares ~640 a simulated second with the recorded bytes in bulk
        (``recordings/wire_match.py``). VR trainees only: a real robot's WrenchOut carries more.
        """
        if any(s.role != "vr" for s in self.slots):
            raise ValueError("collect_wrench_rows() needs every trainee virtual (a real robot's WrenchOut carries proxy_command)")
        if self._wrench_rows is None:
            self._wrench_rows = []

    @property
    def wrench_rows_pending(self) -> int:
        """WrenchOuts collected and not yet taken."""
        return len(self._wrench_rows or ()) + sum(b[0].shape[0] for b in self._wrench_blocks)

    def _wrench_rows_as_block(self) -> None:
        """The rows collected as tuples, appended to the blocks as columns (the order kept)."""
        rows = self._wrench_rows
        if rows:
            slot, tick, sim_time, seq, client, status, trace_row = zip(*rows)
            self._wrench_blocks.append((
                np.array(slot, dtype=np.int64), np.array(tick, dtype=np.uint64), np.array(sim_time, dtype=np.float64),
                np.array(seq, dtype=np.uint64), np.array(client, dtype=np.int64), np.array(status, dtype=np.int64),
                np.array(trace_row, dtype=np.int64),
            ))  # fmt: skip
            rows.clear()

    def take_wrench_rows(self) -> WrenchRows | None:
        """The WrenchOuts collected since the last call, in publication order (None if there are none)."""
        if not self._wrench_rows and not self._wrench_blocks:
            return None
        if self._deferred:
            self._settle()
        self._wrench_rows_as_block()
        blocks = self._wrench_blocks
        slots, tick, sim_time, seq, client, status, at = (
            blocks[0] if len(blocks) == 1 else [np.concatenate(c) for c in zip(*blocks)]
        )
        wrenches = np.concatenate([w for w, _ in self._wrench_traces])
        saturated = np.concatenate([f for _, f in self._wrench_traces])
        self._wrench_blocks, self._wrench_traces, self._wrench_trace_rows = [], [], 0
        return WrenchRows(
            slot=slots, tick=tick, sim_time=sim_time, seq=seq, client_time_ns=client, status=status,
            wrench=wrenches[at, slots], saturation=saturation_masks(saturated[at, slots]),
        )  # fmt: skip

    def _add_wrench_trace(self, wrenches: np.ndarray, saturated: np.ndarray) -> int:
        """Keep one stretch's per-tick wrenches and flags for the rows; returns the row its first tick is."""
        self._wrench_traces.append((wrenches, saturated))
        base = self._wrench_trace_rows
        self._wrench_trace_rows += wrenches.shape[0]
        return base

    def _wrench_rows_due(self, trace_row: int, sim_time: float) -> None:
        """:meth:`_wrench_outputs` as rows: those due at the current tick, its wrenches at ``trace_row``."""
        rows = self._wrench_rows
        for s in self._due_wrench_slots():
            rows.append((s.index, self.tick, sim_time, s.last_seq or 0, s.last_client_time_ns, s.status, trace_row))

    def collect_state_rows(self) -> None:
        """From now on keep the SessionStates as :class:`StateRows` for :meth:`take_state_rows` instead of
        returning them from :meth:`advance` (for replay's bulk comparison; the compiled path only)."""
        if not self.model.fused:
            raise ValueError("collect_state_rows() needs the compiled path (every trainee virtual, spherical wrists, inertial frame)")
        if self._state_rows is None:
            self._state_rows = []

    def take_state_rows(self) -> StateRows | list[pb.SessionState] | None:
        """The SessionStates collected since the last call (None if none). As messages instead if the
        model stopped running the compiled path meanwhile (a live parameter change can do that)."""
        rows = self._state_rows
        if not rows:
            return None
        if self._deferred:
            self._settle()
        self._state_rows = []
        # rows are tuples (a row made while the physics was deferred holds the flat state in a list
        # _settle filled), runs of them as StateRows (take_recorded), or messages
        rows = [(*r[:4], r[4][0] if isinstance(r[4], list) else r[4], *r[5:]) if isinstance(r, tuple) else r for r in rows]
        if any(isinstance(r, pb.SessionState) for r in rows):
            tuples = [t for r in rows for t in (r.rows() if isinstance(r, StateRows) else [r])]
            return [r if isinstance(r, pb.SessionState) else self._state_message(r) for r in tuples]
        blocks: list[StateRows] = []
        run: list[tuple] = []
        for r in [*rows, None]:
            if isinstance(r, tuple):
                run.append(r)
                continue
            if run:
                blocks.append(self._state_rows_of(run))
                run = []
            if r is not None:
                blocks.append(r)
        if len(blocks) == 1:
            return blocks[0]
        return StateRows(*(np.concatenate([getattr(b, f.name) for b in blocks]) for f in dataclasses.fields(StateRows)))

    def _state_rows_of(self, rows: list[tuple]) -> StateRows:
        """Collected row tuples as columns."""
        tick, sim_time, paused, recording, flat, wrench_to_lc, slots = zip(*rows)
        slots = np.array(slots, dtype=object).reshape(len(rows), len(self.slots), 2)
        return StateRows(
            tick=np.array(tick, dtype=np.uint64), sim_time=np.array(sim_time, dtype=np.float64), paused=np.array(paused, dtype=bool),
            recording=np.array(recording, dtype=bool), flat=np.stack(flat), wrench_to_lc=np.stack(wrench_to_lc),
            status=slots[:, :, 0].astype(np.int64), last_seq=slots[:, :, 1].astype(np.uint64),
        )  # fmt: skip

    def _state_message(self, row: tuple) -> pb.SessionState:
        """A collected row as its SessionState message."""
        return self._messages.session_state(StateRow(*row))

    def state_messages(self, rows: StateRows) -> list[pb.SessionState]:
        """The SessionStates of ``rows``, as the live core builds them (server_time_ns 0)."""
        return [self._state_message(r) for r in rows.rows()]
