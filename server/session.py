"""SessionCore: the pure, deterministic, tick-based heart of one training session.

Everything the server decides lives here, and nothing here touches the network,
the wall clock or a global RNG. The runtime (``server/runtime.py``) feeds raw
bytes in with the wall-clock time it received them, advances the core by whole
physics ticks, and publishes what comes out. Replay (``recordings/``) feeds the
same recorded bytes in at the same ticks and gets the same outputs, bit for
bit (``server_time_ns`` is left 0 here; the runtime stamps it on publication).

Per trainee the core keeps the latest accepted input and decides, tick by tick,
what the physics sees:

* VR trainee: the latest accepted handle pose, extrapolated for at most
  ``max_extrapolation_s`` (50 ms) with the velocity of the last two samples
  (see :meth:`_TraineeSlot.command_at`), then held.
* Real-robot trainee: the latest measured wrench, held.
* Status: WAITING (nothing accepted yet), ACTIVE (an input within
  ``stale_after_s``), STALE (held / extrapolated), RELEASED (silent for more
  than ``release_timeout_s``: ``handle_active`` False, zero wrench). When poses
  return after a release (or a reset) the trainee is *re-anchored*: the first
  new pose is mapped onto the pose the physics holds now, so the grip resumes
  without a jump (like letting go of a box and grabbing it again where it is).
  The grasp is a fixed offset in the hand's frame: ``command = raw · grip`` with
  ``grip = first⁻¹ · held``, so the handle moves as the hand does (by the same
  station-frame displacement, whatever the controller's yaw when it grabbed) and
  turns with it, about the hand.

All times are counted in ticks of ``cfg.dt`` since the last accepted input, so
replay is exact. Stateful rejections (``codec`` does the stateless ones):

* ERROR_RATE_LIMITED: token bucket per trainee (refill ``rate_limit_factor`` x
  nominal rate, ``burst`` tokens). Elapsed time for the refill is the receive-time
  difference (recorded with each input), ticks x dt without receive times, so a
  server that falls behind real time does not start rejecting honest clients.
* ERROR_STALE_SEQUENCE: ``seq`` not greater than the last accepted one
  (a Join, or a release, lets a restarted client start its numbering again).
* ERROR_POSE_JUMP: a handle more than ``max_jump_m`` from the last accepted one.
* ERROR_ROTATION_JUMP: a handle turned more than ``max_rotation_jump_rad`` from the
  last accepted one (checked after ERROR_POSE_JUMP).
* ERROR_UNKNOWN_TRAINEE, ERROR_UNKNOWN_SESSION (key or payload naming another
  session), ERROR_WRONG_ROLE (a measured wrench from a VR trainee or a handle
  pose from a real robot).

Every rejection is counted by (trainee, reason) and announced as a ``pb.Error``
carrying the running count; announcements of one (trainee, reason) are spaced
at least ``error_interval_s`` apart (the count in the next one includes the
ones in between), so a flood of junk cannot turn into a flood of errors.

Outputs (from :meth:`SessionCore.advance`): a WrenchOut per trainee every
``wrench_every_ticks`` ticks (4 -> 250 Hz) and, with ``answer_promptly``, also
on the tick right after a new input was applied (so a pose is answered within
one tick instead of waiting up to 4); a SessionState at ``state_rate_hz`` (60 Hz)
on a tick schedule; the pending Errors.

Team and internal wrench (SessionState) come from the physics model's one
definition (``SessionModel.team_wrench`` / ``internal_wrench``): each trainee's
wrench ``F_pi`` (at and in its proxy frame) is mapped to the payload CoM,
``F_i' = Ad(T_{p_i,lc})^T F_pi`` (linear first); team ``= sum_i F_i'``;
internal = half the component-wise sum of ``|F_i' - team/N|``, signed like
trainee 1's remainder, i.e. exactly ``(F_1' - F_2') / 2`` for two trainees.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from collections import Counter, deque
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin
from google.protobuf.message import Message

from ..protocol import codec, frames, keys
from ..protocol import cocarry_pb2 as pb
from . import layout
from .config import SessionConfig, check_runtime_values
from .layout import COMMANDS, STATE
from .spatial import RotationVectorBetween, TransInv

ROLE_OF_CONFIG = {"vr": pb.ROLE_VR_HANDLE, "real": pb.ROLE_REAL_ROBOT}
SATURATION_BITS = (1, 2, 4, 8, 16, 32)  # SaturationBit values in wrench order [fx fy fz tx ty tz]
_SATURATION_BIT_ARRAY = np.array(SATURATION_BITS, dtype=np.int64)
SCHEMA_VERSION = keys.SCHEMA_VERSION
_ACTIVE = pb.TRAINEE_STATUS_ACTIVE
_STALE = pb.TRAINEE_STATUS_STALE
_ZERO6 = np.zeros(6)
_ZERO6.setflags(write=False)
PHYSICS_ERRORS = (ValueError, ArithmeticError, np.linalg.LinAlgError)
"""What a refused physics step raises (the session pauses and reports it, never crashes)."""
RUNTIME_TABLE = "runtime"
"""Name of the TOML table holding :class:`CoreParams` next to a SessionConfig."""
TASK_TABLE = "task"
"""Name of a session TOML's table describing its task for grading (target ...): recorded with the session, not physics."""


def session_task(text: str) -> dict:
    """The ``[task]`` table of a session TOML ({} if none; the TOML's errors are parse_session_toml's)."""
    try:
        task = tomllib.loads(text).get(TASK_TABLE, {})
    except tomllib.TOMLDecodeError:
        return {}
    return task if isinstance(task, dict) else {}


class DeferredPhysicsError(RuntimeError):
    """A physics step refused while deferred (:meth:`SessionCore.defer_physics`): the core ran ahead of it."""


@dataclass(frozen=True)
class CoreParams:
    """Server-side session behaviour that is not physics (rates, timeouts, limits).

    Stored in the ``[runtime]`` table of a session TOML (see
    :func:`parse_session_toml`), so a recording's config reproduces it.
    """

    wrench_every_ticks: int = 4  # WrenchOut period in ticks (4 x 1 ms = 250 Hz)
    state_rate_hz: float = 60.0  # SessionState rate (tick-based schedule)
    answer_promptly: bool = True  # also send a WrenchOut on the tick after a new input
    max_extrapolation_s: float = 0.05  # extrapolate a pose at most this far, then hold it
    max_extrapolation_speed: float = 2.0  # m/s cap on the extrapolation velocity
    max_extrapolation_rate: float = 6.0  # rad/s cap on the extrapolation angular velocity
    stale_after_s: float = 0.03  # ACTIVE -> STALE after this silence (~3 VR frames)
    release_timeout_s: float = 0.5  # STALE -> RELEASED (zero wrench) after this silence
    max_jump_m: float = 0.5  # largest handle displacement between two accepted samples
    # Largest handle rotation between two accepted samples. A hand turning a held handle fast
    # (~10 rad/s, more than a wrist does while carrying) turns it 0.33 rad between two samples at
    # 30 Hz, 0.11 rad at 90 Hz; a tracking flip (an axis swapped or mirrored, a controller
    # mistaken for the other) turns it by 90° (1.57 rad) or 180° in one sample. 1 rad lies well
    # between. Like max_jump_m it compares with the last accepted pose, however old (a pose after
    # a tracking gap included); a trainee refused for it is re-anchored after release_timeout_s.
    max_rotation_jump_rad: float = 1.0
    nominal_rate_hz: float = 90.0  # expected VR pose rate
    real_nominal_rate_hz: float = 250.0  # expected real-robot measured-wrench rate
    rate_limit_factor: float = 3.0  # sustained rate above factor x nominal is rejected
    burst: float = 30.0  # token-bucket depth (messages): absorbs network bunching
    error_interval_s: float = 0.1  # min spacing of Error broadcasts per (trainee, reason)
    reanchor: bool = True  # map the first pose after WAITING/RELEASED/reset onto the held pose
    recording: bool = False  # initial value of SessionState.recording (runtime sets it)

    def __post_init__(self) -> None:
        if not (isinstance(self.wrench_every_ticks, int) and self.wrench_every_ticks >= 1):
            raise ValueError(f"runtime.wrench_every_ticks must be an integer >= 1, got {self.wrench_every_ticks!r}")
        positive = (
            "state_rate_hz",
            "stale_after_s",
            "release_timeout_s",
            "max_jump_m",
            "nominal_rate_hz",
            "real_nominal_rate_hz",
            "rate_limit_factor",
            "error_interval_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"runtime.{name} must be a positive finite number, got {value!r}")
        for name in ("max_extrapolation_s", "max_extrapolation_speed", "max_extrapolation_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"runtime.{name} must be >= 0, got {value!r}")
        if not (math.isfinite(self.burst) and self.burst >= 1):
            raise ValueError(f"runtime.burst must be >= 1 message, got {self.burst!r}")
        value = self.max_rotation_jump_rad
        if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 < value <= math.pi):
            raise ValueError(f"runtime.max_rotation_jump_rad must be a finite angle in (0, π] rad, got {value!r}")
        if self.stale_after_s > self.release_timeout_s:
            raise ValueError("runtime.stale_after_s must not exceed runtime.release_timeout_s")
        check_runtime_values(dataclasses.asdict(self))  # the ranges, with the config's (server/config.py)

    def with_value(self, name: str, value: Any) -> "CoreParams":
        """A copy with one field replaced (``ValueError`` on an unknown name or bad value)."""
        known = {f.name: f for f in dataclasses.fields(self)}
        if name not in known:
            raise ValueError(f"unknown config key 'runtime.{name}'; known: {sorted(known)}")
        old = getattr(self, name)
        if isinstance(old, bool):
            if value not in (0, 1):  # (True, False, 0, 1, 0.0, 1.0)
                raise ValueError(f"runtime.{name} is a flag: 0 (false) or 1 (true), got {value!r}")
            value = bool(value)
        elif isinstance(old, int):
            if not (math.isfinite(float(value)) and float(value) == int(value)):
                raise ValueError(f"runtime.{name} must be an integer, got {value!r}")
            value = int(value)
        else:
            value = float(value)
        return dataclasses.replace(self, **{name: value})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "CoreParams":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config key(s) {sorted('runtime.' + k for k in unknown)}")
        return cls(**data)


def parse_session_toml(text: str) -> tuple[SessionConfig, CoreParams]:
    """Split a session TOML into the physics config and the ``[runtime]`` table.

    >>> cfg, params = parse_session_toml(session_toml(*parse_session_toml(default_session_toml())))
    >>> params.wrench_every_ticks
    4
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"session config is not valid TOML: {exc}") from exc
    runtime = data.pop(RUNTIME_TABLE, {})
    if not isinstance(runtime, dict):
        raise ValueError("[runtime] must be a table")
    if not isinstance(data.pop(TASK_TABLE, {}), dict):  # (see session_task)
        raise ValueError("[task] must be a table")
    return SessionConfig.from_dict(data), CoreParams.from_dict(runtime)


def session_toml(cfg: SessionConfig, params: CoreParams) -> str:
    """The TOML of a session: the physics config plus a ``[runtime]`` table."""
    import tomli_w

    data = cfg.to_dict()
    data[RUNTIME_TABLE] = params.to_dict()
    return tomli_w.dumps(data)


def default_session_toml(n_trainees: int = 2) -> str:
    """TOML of ``default_config(n_trainees)`` with default runtime parameters."""
    from .config import default_config

    return session_toml(default_config(n_trainees=n_trainees), CoreParams())


def _rejection_name(code: int) -> str:
    return pb.ErrorCode.Name(code)


def _checkpoint_text(capture: dict[str, Any]) -> str:
    """The canonical JSON of a :meth:`SessionCore._checkpoint_capture` (pure: any thread may write it)."""
    def plain(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, Counter):
            return sorted(value.items())
        return value

    data = dict(capture)
    data["slots"] = [{name: plain(value) for name, value in slot.items()} for slot in capture["slots"]]
    for name in ("kick", "robot_bases", "robot_bases_inverse", "session_rejected"):
        data[name] = plain(capture[name])
    # insertion order kept: it is the order pending Errors are flushed in
    data["errors"] = [e.SerializeToString().hex() for e in capture["errors"]]
    data["error_last_tick"] = [[n, c, t] for (n, c), t in capture["error_last_tick"].items()]
    data["error_pending"] = [[n, c, e.SerializeToString().hex()] for (n, c), e in capture["error_pending"].items()]
    data["physics"] = {k: v.tolist() for k, v in capture["physics"].to_arrays().items()}
    return json.dumps(data, separators=(",", ":"))


def wrench_out_message(
    session: str, trainee: str, frame: str, tick: int, sim_time: float, answers_seq: int, answers_client_time_ns: int,
    saturation: int, status: int, wrench: list[float],
) -> pb.WrenchOut:  # fmt: skip
    """A WrenchOut (server_time_ns 0, no proxy_command) from its fields; ``wrench`` = [f, τ].

    >>> wrench_out_message("s", "a", "proxy/a", 7, 0.007, 3, 0, 0, 1, [1.0, 0, 0, 0, 0, 0]).wrench.force.x
    1.0
    """
    msg = pb.WrenchOut(
        schema_version=SCHEMA_VERSION, session=session, trainee=trainee, tick=tick, sim_time=sim_time, answers_seq=answers_seq,
        answers_client_time_ns=answers_client_time_ns, frame=frame, saturation=saturation, status=status,
    )  # fmt: skip
    f, t = msg.wrench.force, msg.wrench.torque
    f.x, f.y, f.z, t.x, t.y, t.z = wrench
    return msg


def saturation_masks(saturated: np.ndarray) -> np.ndarray:
    """SATURATION_BITS masks of rows of six flags.

    >>> saturation_masks(np.array([[True, False, False, False, False, True]])).tolist()
    [33]
    """
    return (np.asarray(saturated, dtype=np.int64) * _SATURATION_BIT_ARRAY).sum(axis=-1)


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
    ``last_seq`` per trainee. Built by :meth:`SessionCore.take_state_rows` for replay's bulk comparison.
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
    """Recorded inputs in order, with the columns :meth:`SessionCore.take_recorded` reads
    (:meth:`SessionCore.input_batch` builds it): ``slot_of`` is the VR trainee whose handle key an
    input came on (-1 for any other key), ``payload`` all payloads back to back, input i's at
    ``offsets[i]:offsets[i + 1]``."""

    recs: list  # pb.RecordedInput
    apply_tick: np.ndarray  # int64
    slot_of: np.ndarray  # int64
    receive_ns: np.ndarray  # int64
    payload: np.ndarray  # uint8
    offsets: np.ndarray  # int64 (len(recs) + 1,)


def _keep_last_second(times: deque) -> None:
    """Drop the receive times (ns) more than a second before the newest: the rate's window, and small checkpoints.

    >>> t = deque([0, 500_000_000, 1_200_000_000]); _keep_last_second(t); list(t)
    [500000000, 1200000000]
    """
    newest = times[-1]
    while newest - times[0] > 1_000_000_000:
        times.popleft()


@dataclass
class _TraineeSlot:
    """Mutable per-trainee bookkeeping of a SessionCore (internal)."""

    index: int
    name: str
    role: str  # "vr" | "real"
    last_seq: int | None = None
    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)  # ErrorCode -> count
    status: int = pb.TRAINEE_STATUS_WAITING
    last_input_tick: int | None = None  # tick of the last accepted fresh input
    # VR pose samples: raw pose (station frame), its time (s) for the velocity estimate
    raw_T: np.ndarray | None = None
    raw_quat: list[float] | None = None  # its unit quaternion (w, x, y, z), for the rotation rate
    raw_time: float = 0.0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s, station frame
    omega: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad/s, body frame of the handle
    grip: np.ndarray = field(default_factory=lambda: np.eye(4))  # command = raw @ grip (fixed in the hand's frame)
    needs_anchor: bool = True
    measured: np.ndarray = field(default_factory=lambda: np.zeros(6))
    last_client_time_ns: int = 0
    last_receive_time_ns: int = 0
    answer_pending: bool = False
    # token bucket
    tokens: float = 0.0
    bucket_tick: int = 0
    bucket_time_ns: int = 0
    receive_times: deque = field(default_factory=lambda: deque(maxlen=4096))

    def command_at(self, tick: int, dt: float, params: CoreParams) -> np.ndarray:
        """Handle command for the physics at ``tick``: the boundedly extrapolated raw pose, gripped
        (``T · grip``: the grasp is a fixed offset in the hand's frame).

        Extrapolation: position ``p + v h``, orientation ``R exp([ω] h)`` with
        ``h = min(age, max_extrapolation_s)``, ``v``/``ω`` from the last two
        accepted samples (client timestamps when usable, else their ticks).
        """
        assert self.raw_T is not None and self.last_input_tick is not None
        h = min((tick - self.last_input_tick) * dt, params.max_extrapolation_s)
        T = self.raw_T
        if h > 0.0 and (self.velocity.any() or self.omega.any()):
            T = T.copy()
            T[:3, 3] += self.velocity * h
            T[:3, :3] = T[:3, :3] @ pin.exp3(self.omega * h)
        return T @ self.grip


class SessionCore:
    """One session's state machine around the physics: pure, deterministic, tick-based.

    ``submit``/``command``/``join`` take raw bytes plus their receive time and
    return the ``pb.RecordedInput`` to record (``apply_tick`` = the tick before
    which it took effect); ``advance(n)`` runs ``n`` ticks and returns
    ``[(key, message), ...]``.
    """

    def __init__(self, cfg: SessionConfig, session: str, params: CoreParams | None = None, model: Any = None) -> None:
        """``model``: a SessionModel of ``cfg`` to take instead of building one (this core owns it then)."""
        from .physics import SessionModel, StepInputs

        keys.check_name(session, "session")
        for t in cfg.trainees:
            keys.check_name(t.name, "trainee")
        self.session = session
        self.cfg = cfg
        self.params = params or CoreParams()
        self._config_toml: tuple[Any, Any, str] = (None, None, "")  # (cfg, params, session_toml of them)
        self._inputs_cls = StepInputs
        if model is not None and model.cfg != cfg:
            raise ValueError("SessionCore(model=...): the model was built for another config")
        self.model = model if model is not None else SessionModel(cfg)
        self._jacobians: tuple[SessionModel | None, Any] = (None, None)  # (model, its Jacobian cache): _jacobian_cache
        # deferred physics (defer_physics): stretches not run yet, as (tick, k, packed commands, trace index,
        # the list a SessionState row holds its flat state in, or None)
        self._deferred: list[tuple[int, int, np.ndarray, int, list | None]] | None = None
        self.state = self.model.initial_state()
        self._commands: Any = None  # HandleCommands of the compiled path
        self._commands_stale: set[int] = set()  # slots whose row in it is out of date
        self._commands_version = 0  # counts the changes _handle_commands makes to them
        self._kick_source: Any = None  # the self._kick the commands' kick copies
        self.tick = 0
        self.paused = False
        self.recording = self.params.recording
        self.slots = [_TraineeSlot(i, t.name, t.role) for i, t in enumerate(cfg.trainees)]
        self._by_name = {s.name: s for s in self.slots}
        for s in self.slots:
            s.tokens = self.params.burst
        self.session_rejected: Counter = Counter()  # ErrorCode -> count, session level
        self.commands_applied = 0
        self._kick = np.zeros(6)
        self._kick_until = 0
        self._errors: list[pb.Error] = []
        self._error_last_tick: dict[tuple[str, int], int] = {}
        self._error_pending: dict[tuple[str, int], pb.Error] = {}
        self._state_slot = 0  # index of the last SessionState in the 60 Hz schedule
        self.inputs_compiled = 0  # inputs take_recorded applied on the compiled path (not core state)
        self._derive()
        # keys, built once
        self.handle_keys = {s.name: keys.handle_key(session, s.name) for s in self.slots}
        self.proxy_frames = [f"proxy/{s.name}" for s in self.slots]  # WrenchOut.frame
        # WrenchOuts kept as columns instead of messages (collect_wrench_rows; replay compares them in bulk)
        self._wrench_rows: list[tuple[int, int, float, int, int, int, int]] | None = None
        self._wrench_blocks: list[tuple[np.ndarray, ...]] = []  # runs of rows as columns, before the tuples above
        self._wrench_traces: list[tuple[np.ndarray, np.ndarray]] = []  # (wrenches, saturated) the rows index
        self._wrench_trace_rows = 0
        self._state_rows: list[tuple | StateRows | pb.SessionState] | None = None  # SessionStates as rows (collect_state_rows)
        self._packed: tuple[int, np.ndarray | None] = (-1, None)  # (commands version, pack_commands of them)
        self._input_keys = {  # what _split_key makes of each trainee's input keys, looked up instead
            f"{keys.PREFIX}/{session}/{s.name}/{leaf}": (session, s.name, leaf)
            for s in self.slots for leaf in (keys.HANDLE, keys.MEASURED_WRENCH)
        }  # fmt: skip
        self.wrench_keys = {s.name: keys.wrench_key(session, s.name) for s in self.slots}
        self._handle_key_slots = {key: self._by_name[trainee].index for key, (_, trainee, leaf) in self._input_keys.items()
                                  if leaf == keys.HANDLE and self._by_name[trainee].role == "vr"}  # fmt: skip
        self._session_bytes = np.frombuffer(session.encode(), dtype=np.uint8)
        names = [s.name.encode() for s in self.slots]
        self._trainee_lengths = np.array([len(b) for b in names], dtype=np.int64)
        self._trainee_bytes = np.zeros((len(names), max(1, *self._trainee_lengths)), dtype=np.uint8)
        for i, b in enumerate(names):
            self._trainee_bytes[i, : len(b)] = np.frombuffer(b, dtype=np.uint8)
        self.state_key = keys.state_key(session)
        self.error_key = keys.error_key(session)
        self.control_key = keys.control_key(session)

    # ---- the physics state ---------------------------------------------------------
    # A session whose model runs the compiled path (model.fused) keeps its physics state flat
    # (SessionModel.flatten) and advances it many ticks per call; the PhysicsState is built
    # from it only when something reads ``state`` (outputs on the 60 Hz schedule, status, anchoring).
    @property
    def state(self) -> Any:  # physics.PhysicsState
        """The physics state after the last tick (read only: nothing may write into its arrays)."""
        if self._deferred:
            self._settle()
        if self._state is None:
            self._state = self.model.unflatten(self._flat, self._physics_tick)
        return self._state

    @state.setter
    def state(self, value: Any) -> None:
        if self._deferred:
            self._settle()  # what was queued ran before this state replaces it
        self._state = value
        self._physics_tick = value.tick
        self._flat = self.model.flatten(value) if self.model.fused else None

    # ---- construction helpers ---------------------------------------------------
    @classmethod
    def from_toml(cls, text: str, session: str, model: Any = None) -> "SessionCore":
        """A core from a session TOML (physics config + optional ``[runtime]`` table); ``model`` as in the constructor."""
        cfg, params = parse_session_toml(text)
        return cls(cfg, session, params, model=model)

    def config_toml(self) -> str:
        """The full session TOML this core runs (physics config + ``[runtime]``)."""
        cfg, params, text = self._config_toml
        if cfg is not self.cfg or params is not self.params:  # (both frozen: a change replaces them)
            text = session_toml(self.cfg, self.params)
            self._config_toml = (self.cfg, self.params, text)
        return text

    def _derive(self) -> None:
        """Recompute everything derived from ``cfg``/``params`` (after set_parameter)."""
        dt = self.cfg.dt
        p = self.params
        self._next_state_memo = (-1, 0)  # (state slot, the tick _next_state_tick found for it)
        self._stale_ticks = max(1, round(p.stale_after_s / dt))
        self._release_ticks = max(1, round(p.release_timeout_s / dt))
        self._error_ticks = max(1, round(p.error_interval_s / dt))
        self._refill_per_s = {
            "vr": p.rate_limit_factor * p.nominal_rate_hz,
            "real": p.rate_limit_factor * p.real_nominal_rate_hz,
        }
        self._roles = np.array([ROLE_OF_CONFIG[t.role] for t in self.cfg.trainees])
        # The output guard's bound on each trainee's wrench: its box, or the largest it had in this session (the t3
        # filter after the box lets a wrench decay into a box narrowed live, so it stays within the widest one).
        from .config import OUTPUT_ENVELOPE

        boxes = np.array([t.limits * (1 + 1e-6) + 1e-6 if t.role == "vr" else np.full(6, OUTPUT_ENVELOPE["wrench"]) for t in self.cfg.trainees])
        old = getattr(self, "_wrench_bound", None)
        self._wrench_bound = boxes if old is None or old.shape != boxes.shape else np.maximum(old, boxes)

    # ---- inputs -----------------------------------------------------------------
    @property
    def trainee_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.slots)

    def _record(self, key: str, payload: bytes, receive_time_ns: int, rejection: int | None) -> pb.RecordedInput:
        return pb.RecordedInput(
            schema_version=SCHEMA_VERSION,
            key=key,
            apply_tick=self.tick,
            receive_time_ns=int(receive_time_ns),
            payload=payload,
            accepted=rejection is None,
            rejection=rejection or pb.ERROR_UNSPECIFIED,
        )

    def _reject(self, slot: _TraineeSlot | None, trainee: str, code: int, message: str) -> int:
        """Count a rejection and queue (or defer) its Error broadcast. Returns ``code``."""
        if slot is not None:
            slot.rejected[code] += 1
            count = slot.rejected[code]
            throttle_key = (slot.name, code)
        else:
            self.session_rejected[code] += 1
            count = self.session_rejected[code]
            throttle_key = ("", code)  # one throttle for all unknown names: bounded memory
        err = pb.Error(
            schema_version=SCHEMA_VERSION, session=self.session, trainee=trainee, code=code, message=message, count=count
        )
        last = self._error_last_tick.get(throttle_key)
        if last is None or self.tick - last >= self._error_ticks:
            self._error_last_tick[throttle_key] = self.tick
            self._error_pending.pop(throttle_key, None)
            self._errors.append(err)
        else:
            self._error_pending[throttle_key] = err  # latest count wins; sent when the interval is over
        return code

    def count_rejection(self, trainee: str, code: int, message: str) -> None:
        """Count a rejection decided outside the core (e.g. the runtime's queue overflow)."""
        self._reject(self._by_name.get(trainee), trainee, code, message)

    def _split_key(self, key: str) -> tuple[str, str, str] | None:
        parts = key.split("/") if isinstance(key, str) else []
        if len(parts) != 5 or f"{parts[0]}/{parts[1]}" != keys.PREFIX:
            return None
        return parts[2], parts[3], parts[4]

    def _take_token(self, slot: _TraineeSlot, receive_time_ns: int) -> bool:
        # One clock per refill: the receive times when there are (the wall clock), else ticks. A larger of
        # the two per message would add up their jitter and let a flood through faster than the rate.
        if receive_time_ns > 0 and slot.bucket_time_ns > 0:
            elapsed = max(0, receive_time_ns - slot.bucket_time_ns) * 1e-9  # (none for a clock stepped back)
        else:
            elapsed = (self.tick - slot.bucket_tick) * self.cfg.dt
        slot.tokens = min(self.params.burst, slot.tokens + elapsed * self._refill_per_s[slot.role])
        slot.bucket_tick = self.tick
        if receive_time_ns > slot.bucket_time_ns:
            slot.bucket_time_ns = receive_time_ns
        if slot.tokens < 1.0:
            return False
        slot.tokens -= 1.0
        return True

    def submit(self, key: str, payload: bytes, receive_time_ns: int) -> pb.RecordedInput:
        """Decode, validate and (if accepted) apply one client message before the next tick.

        ``key`` is the Zenoh key it arrived on (``.../<trainee>/handle`` or
        ``.../<trainee>/measured_wrench``). Never raises on bad input.
        """
        payload = bytes(payload)
        code = self._submit(key, payload, receive_time_ns)
        return self._record(key, payload, receive_time_ns, code)

    def _submit(self, key: str, payload: bytes, receive_time_ns: int) -> int | None:
        parts = self._input_keys.get(key) or self._split_key(key)  # a trainee's own keys are known
        if parts is None or parts[0] != self.session:
            where = parts[0] if parts else key
            return self._reject(
                None, "", pb.ERROR_UNKNOWN_SESSION, f"key {key!r} is not an input of session {self.session!r} ({where})"
            )
        _session, trainee, leaf = parts
        slot = self._by_name.get(trainee)
        if slot is None:
            return self._reject(
                None,
                trainee[:64],
                pb.ERROR_UNKNOWN_TRAINEE,
                f"session {self.session!r} has no trainee {trainee[:64]!r}; configured: {', '.join(self.trainee_names)}",
            )
        if leaf not in (keys.HANDLE, keys.MEASURED_WRENCH):
            return self._reject(slot, trainee, pb.ERROR_BAD_COMMAND, f"key {key!r}: clients publish only handle or measured_wrench")
        slot.receive_times.append(receive_time_ns)
        _keep_last_second(slot.receive_times)
        if not self._take_token(slot, receive_time_ns):
            nominal = self.params.nominal_rate_hz if slot.role == "vr" else self.params.real_nominal_rate_hz
            return self._reject(
                slot,
                trainee,
                pb.ERROR_RATE_LIMITED,
                f"trainee {trainee!r} sends faster than {self.params.rate_limit_factor:g} x {nominal:g} Hz "
                f"(burst {self.params.burst:g}); send one sample per tracker frame",
            )
        if leaf == keys.HANDLE:
            return self._submit_handle(slot, payload, receive_time_ns)
        return self._submit_measured(slot, payload, receive_time_ns)

    def _check_common(self, slot: _TraineeSlot, msg: Any, kind: str) -> int | None:
        if msg.session and msg.session != self.session:
            return self._reject(
                slot, slot.name, pb.ERROR_UNKNOWN_SESSION,
                f"{kind} names session {msg.session[:64]!r} but arrived on session {self.session!r}'s key",
            )
        if msg.trainee and msg.trainee != slot.name:
            return self._reject(
                slot, slot.name, pb.ERROR_UNKNOWN_TRAINEE,
                f"{kind} names trainee {msg.trainee[:64]!r} but arrived on {slot.name!r}'s key; publish on your own key",
            )
        if slot.last_seq is not None and msg.seq <= slot.last_seq:
            return self._reject(
                slot, slot.name, pb.ERROR_STALE_SEQUENCE,
                f"{kind} seq {msg.seq} is not after the last accepted seq {slot.last_seq} (late, duplicated or "
                f"reordered); seq must increase strictly (send a Join after a restart)",
            )
        return None

    def _decode_input(
        self, slot: _TraineeSlot, payload: bytes, message_type: type, role: str, wrong_role: str, validate: Any
    ) -> Any:
        """The decoded, validated, in-sequence message, or the rejection code (an int).
        ``wrong_role``: the refusal for a trainee of another role, ``{name}`` its name (formatted only then)."""
        msg = codec.decode(message_type, payload)
        if isinstance(msg, codec.Rejection):
            return self._reject(slot, slot.name, msg.code, msg.message)
        if slot.role != role:
            return self._reject(slot, slot.name, pb.ERROR_WRONG_ROLE, wrong_role.format(name=repr(slot.name)))
        bad = validate(msg)
        if bad is not None:
            return self._reject(slot, slot.name, bad.code, bad.message)
        code = self._check_common(slot, msg, message_type.DESCRIPTOR.name)
        return msg if code is None else code

    @staticmethod
    def _mark_accepted(slot: _TraineeSlot, msg: Any, receive_time_ns: int) -> None:
        slot.last_seq = msg.seq
        slot.accepted += 1
        slot.last_client_time_ns = msg.client_time_ns
        slot.last_receive_time_ns = receive_time_ns

    def _mark_fresh(self, slot: _TraineeSlot) -> None:
        slot.last_input_tick = self.tick
        slot.status = pb.TRAINEE_STATUS_ACTIVE
        slot.answer_pending = True
        self._commands_stale.add(slot.index)  # a new pose (and velocity, maybe grip) to hold

    def _submit_handle(self, slot: _TraineeSlot, payload: bytes, receive_time_ns: int) -> int | None:
        msg = self._decode_input(
            slot, payload, pb.HandlePose, "vr",
            "trainee {name} is a real robot: publish MeasuredWrench on measured_wrench, not HandlePose",
            codec.validate_handle_pose,
        )
        if isinstance(msg, int):
            return msg
        T, quat = frames.pose_to_matrix_quaternion_unchecked(msg.pose)  # validate_handle_pose checked the quaternion
        position = msg.pose.position
        fresh = msg.tracking_valid
        if slot.raw_T is not None and not slot.needs_anchor:  # displacement from the last accepted pose
            last = slot.raw_T[:3, 3].tolist()
            dx, dy, dz = position.x - last[0], position.y - last[1], position.z - last[2]
        if fresh and slot.raw_T is not None and not slot.needs_anchor:
            jump = math.sqrt(dx * dx + dy * dy + dz * dz)
            if jump > self.params.max_jump_m:
                return self._reject(
                    slot, slot.name, pb.ERROR_POSE_JUMP,
                    f"HandlePose seq {msg.seq} moved {jump:.3g} m from the last accepted pose (limit "
                    f"{self.params.max_jump_m:g} m per sample); check tracking, or stop sending for "
                    f"{self.params.release_timeout_s:g} s to be re-anchored",
                )
            # the rotation from the last accepted pose (its frame): the jump check and the velocity
            # estimate; compiled_inputs.run_handle_poses computes the same floats the same way
            wx, wy, wz = RotationVectorBetween(slot.raw_quat, quat)
            turn = math.sqrt(wx * wx + wy * wy + wz * wz)
            if turn > self.params.max_rotation_jump_rad:
                return self._reject(
                    slot, slot.name, pb.ERROR_ROTATION_JUMP,
                    f"HandlePose seq {msg.seq} turned {math.degrees(turn):.3g}° from the last accepted pose "
                    f"(limit {math.degrees(self.params.max_rotation_jump_rad):.3g}° per sample); check tracking "
                    f"(a flipped or swapped axis?), or stop sending for {self.params.release_timeout_s:g} s to be re-anchored",
                )
        self._mark_accepted(slot, msg, receive_time_ns)
        if not fresh:
            # Tracker lost the handle: the message proves the client is alive but carries
            # no usable pose, so the pose is held and the release timer keeps running.
            return None
        sample_time = msg.client_time_ns * 1e-9 if msg.client_time_ns > 0 else self.tick * self.cfg.dt
        if slot.raw_T is not None and not slot.needs_anchor:
            dt_s = sample_time - slot.raw_time
            if msg.client_time_ns <= 0 or not (1e-4 <= dt_s <= 0.25):
                dt_s = (self.tick - (slot.last_input_tick or 0)) * self.cfg.dt
            if 1e-4 <= dt_s <= 0.25:
                # in Python floats: a pose a trainee sends is worth ~10 numpy calls otherwise
                v = [dx / dt_s, dy / dt_s, dz / dt_s]
                w = [wx / dt_s, wy / dt_s, wz / dt_s]
                speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
                rate = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
                if speed > self.params.max_extrapolation_speed:
                    scale = self.params.max_extrapolation_speed / speed
                    v = [c * scale for c in v]
                if rate > self.params.max_extrapolation_rate:
                    scale = self.params.max_extrapolation_rate / rate
                    w = [c * scale for c in w]
                slot.velocity, slot.omega = np.array(v), np.array(w)
            else:
                slot.velocity, slot.omega = np.zeros(3), np.zeros(3)
        else:
            slot.velocity, slot.omega = np.zeros(3), np.zeros(3)
        if slot.needs_anchor:
            if self.params.reanchor:
                hold_T = self.model.hold_inputs(self.state).handle_T[slot.index]
                slot.grip = TransInv(T) @ hold_T  # the grasp, in the hand's frame: T @ grip = hold_T
            else:
                slot.grip = np.eye(4)
            slot.needs_anchor = False
        slot.raw_T, slot.raw_quat = T, list(quat)
        slot.raw_time = sample_time
        self._mark_fresh(slot)
        return None

    def _submit_measured(self, slot: _TraineeSlot, payload: bytes, receive_time_ns: int) -> int | None:
        msg = self._decode_input(
            slot, payload, pb.MeasuredWrench, "real",
            "trainee {name} is a VR trainee: its wrench comes from the virtual force sensor, so it "
            "publishes HandlePose on handle, never MeasuredWrench",
            codec.validate_measured_wrench,
        )
        if isinstance(msg, int):
            return msg
        self._mark_accepted(slot, msg, receive_time_ns)
        slot.measured = frames.msg_to_wrench(msg.wrench)
        self._mark_fresh(slot)
        return None

    def join(self, key: str, payload: bytes, receive_time_ns: int) -> tuple[pb.JoinReply, pb.RecordedInput]:
        """Answer a Join on ``.../<trainee>/join``. Accepting resets the trainee's seq numbering."""
        payload = bytes(payload)
        reply, code = self._join(key, payload)
        return reply, self._record(key, payload, receive_time_ns, code)

    def _join(self, key: str, payload: bytes) -> tuple[pb.JoinReply, int | None]:
        def refuse(slot: _TraineeSlot | None, trainee: str, code: int, reason: str) -> tuple[pb.JoinReply, int]:
            self._reject(slot, trainee, code, reason)
            return pb.JoinReply(schema_version=SCHEMA_VERSION, accepted=False, reason=reason), code

        parts = self._split_key(key)
        if parts is None or parts[0] != self.session or parts[2] != keys.JOIN:
            return refuse(None, "", pb.ERROR_UNKNOWN_SESSION, f"{key!r} is not a join key of session {self.session!r}")
        trainee = parts[1]
        slot = self._by_name.get(trainee)
        if slot is None:
            return refuse(
                None, trainee[:64], pb.ERROR_UNKNOWN_TRAINEE,
                f"session {self.session!r} has no trainee {trainee[:64]!r}; configured: {', '.join(self.trainee_names)}",
            )
        msg = codec.decode(pb.Join, payload)
        if isinstance(msg, codec.Rejection):
            return refuse(slot, trainee, msg.code, msg.message)
        if msg.session and msg.session != self.session:
            return refuse(slot, trainee, pb.ERROR_UNKNOWN_SESSION, f"Join names session {msg.session[:64]!r}, key says {self.session!r}")
        if msg.trainee and msg.trainee != trainee:
            return refuse(slot, trainee, pb.ERROR_UNKNOWN_TRAINEE, f"Join names trainee {msg.trainee[:64]!r}, key says {trainee!r}")
        expected = ROLE_OF_CONFIG[slot.role]
        if msg.role not in (pb.ROLE_UNSPECIFIED, expected):
            return refuse(
                slot, trainee, pb.ERROR_WRONG_ROLE,
                f"trainee {trainee!r} is configured as {pb.Role.Name(expected)}, the Join says "
                f"{pb.Role.Name(msg.role) if msg.role in pb.Role.values() else f'role {msg.role} (no such role)'}",
            )
        slot.last_seq = None  # a (re)joining client may start its seq numbering again
        # (the rate bucket is left as it is: a Join must not buy a flood a fresh burst)
        return (
            pb.JoinReply(schema_version=SCHEMA_VERSION, accepted=True, reason="", config_toml=self.config_toml()),
            None,
        )

    def command(self, cmd_bytes: bytes, receive_time_ns: int) -> tuple[pb.CommandReply, pb.RecordedInput]:
        """Apply an instructor Command (pause/resume/reset/set_parameter/kick/start|stop_recording)."""
        payload = bytes(cmd_bytes)
        ok, message, code = self._apply_command(payload)
        reply = pb.CommandReply(schema_version=SCHEMA_VERSION, ok=ok, message=message)
        return reply, self._record(self.control_key, payload, receive_time_ns, None if ok else (code or pb.ERROR_BAD_COMMAND))

    def _apply_command(self, payload: bytes) -> tuple[bool, str, int | None]:
        """:meth:`_command`, a refusal counted and announced."""
        ok, message, code = self._command(payload)
        if not ok and code is not None:
            self._reject(None, "", code, message)
        return ok, message, code

    def _command(self, payload: bytes) -> tuple[bool, str, int | None]:
        if self._deferred:
            self._settle()  # a command may replace the model, the state or the kick: the queue runs first
        cmd = codec.decode(pb.Command, payload)
        if isinstance(cmd, codec.Rejection):
            return False, cmd.message, cmd.code
        if cmd.session and cmd.session != self.session:
            return False, f"Command for session {cmd.session[:64]!r} sent to {self.session!r}", pb.ERROR_UNKNOWN_SESSION
        action = cmd.WhichOneof("action")
        if action is None:
            return False, "Command has no action: set one of pause, resume, reset, set_parameter, kick, start_recording, stop_recording", pb.ERROR_BAD_COMMAND
        self.commands_applied += 1
        if action == "pause":
            self.paused = True
            return True, f"paused at tick {self.tick}", None
        if action == "resume":
            if self.paused and self.params.reanchor:
                self._regrab()
            self.paused = False
            return True, f"resumed at tick {self.tick}", None
        if action == "reset":
            self._reset()
            return True, f"reset at tick {self.tick}", None
        if action == "set_parameter":
            return self._set_parameter(cmd.set_parameter.key, cmd.set_parameter.value)
        if action == "kick":
            return self._apply_kick(cmd.kick)
        if action == "start_recording":
            self.recording = True
            return True, "recording requested", None
        if action == "stop_recording":
            self.recording = False
            return True, "recording stop requested", None
        return False, f"unsupported action {action!r}", pb.ERROR_BAD_COMMAND  # pragma: no cover (proto grew)

    def _regrab(self) -> None:
        """Re-grip every held handle on its proxy: hands moved during a pause must not yank the payload."""
        self._commands_stale.update(range(len(self.slots)))
        for s in self.slots:
            if s.role == "vr" and s.raw_T is not None:
                s.grip = TransInv(s.raw_T) @ self.state.proxy_T[s.index]
                s.velocity, s.omega = np.zeros(3), np.zeros(3)

    def _reset(self) -> None:
        self.state = self.model.initial_state()
        self._commands_stale.update(range(len(self.slots)))
        self._kick = np.zeros(6)
        self._kick_until = 0
        for s in self.slots:
            # keep seq/counters (the clients keep running); the next pose re-anchors on the new hold pose
            s.needs_anchor = True
            s.raw_T = s.raw_quat = None
            s.velocity, s.omega = np.zeros(3), np.zeros(3)
            s.measured = np.zeros(6)
            s.last_input_tick = None
            s.status = pb.TRAINEE_STATUS_WAITING

    def _set_parameter(self, key: str, value: float) -> tuple[bool, str, int | None]:
        if not math.isfinite(value):
            return False, f"set_parameter {key}: value {value!r} is not finite", pb.ERROR_BAD_COMMAND
        if key == RUNTIME_TABLE + ".recording":
            return False, f"set_parameter {key}: use the start_recording / stop_recording commands", pb.ERROR_BAD_COMMAND
        if key.startswith(RUNTIME_TABLE + "."):
            try:
                self.params = self.params.with_value(key[len(RUNTIME_TABLE) + 1 :], value)
            except (TypeError, ValueError) as exc:
                return False, f"set_parameter {key} = {value!r} refused: {exc}", pb.ERROR_BAD_COMMAND
            self._derive()
            return True, f"{key} = {value!r}", None
        if key == "dt" or key == "seed" or key.endswith(".name") or key.endswith(".role"):
            return False, f"set_parameter {key}: cannot change during a session (restart it with a new config)", pb.ERROR_BAD_COMMAND
        try:
            new_cfg = self.cfg.with_overrides({key: value})
            new_model = self.model.with_config(new_cfg)  # keeps the robot bases
        except Exception as exc:  # noqa: BLE001 - any refusal of the physics is reported, never raised
            return False, f"set_parameter {key} = {value!r} refused: {exc}", pb.ERROR_BAD_COMMAND
        self.cfg = new_cfg
        self.model = new_model
        self._derive()
        return True, f"{key} = {value!r}", None

    def _apply_kick(self, kick: pb.Kick) -> tuple[bool, str, int | None]:
        w = frames.msg_to_wrench(kick.wrench)
        if not (np.all(np.isfinite(w)) and math.isfinite(kick.duration)):
            return False, "kick: wrench and duration must be finite", pb.ERROR_NOT_FINITE
        if not 0.0 < kick.duration <= 10.0:
            return False, f"kick: duration {kick.duration!r} s must be in (0, 10]", pb.ERROR_BAD_COMMAND
        if np.max(np.abs(w[:3])) > 1e5 or np.max(np.abs(w[3:])) > 1e5:
            return False, "kick: components beyond 1e5 N / 1e5 N m", pb.ERROR_OUT_OF_RANGE
        self._kick = w
        self._kick_until = self.tick + max(1, round(kick.duration / self.cfg.dt))
        return True, f"kick for {kick.duration:g} s from tick {self.tick}", None

    def apply_recorded(self, rec: pb.RecordedInput) -> None:
        """Re-apply a recorded input at the current tick (replay: advance to ``rec.apply_tick`` first);
        as :meth:`submit`, :meth:`command` or :meth:`join`, without the record and reply they return."""
        if rec.apply_tick != self.tick:
            raise ValueError(f"recorded input for tick {rec.apply_tick} applied at tick {self.tick}; advance first")
        if rec.key == self.control_key:
            self._apply_command(rec.payload)
        elif rec.key.endswith("/" + keys.JOIN):
            self._join(rec.key, rec.payload)
        else:
            self._submit(rec.key, rec.payload, rec.receive_time_ns)

    # ---- checkpoints ----------------------------------------------------------------
    # Everything the core's future outputs depend on, as canonical JSON: Python's float repr
    # round-trips float64 exactly, so equal states give equal text and a restored core goes on
    # bit for bit as the original would (tests/test_checkpoint.py).
    def checkpoint_json(self) -> str:
        """The whole core state (physics, slots, throttles, schedule) as canonical JSON.

        Take it between ticks, with the inputs of the tick to come not yet applied
        (the runtime takes it right after :meth:`advance`).
        """
        return _checkpoint_text(self._checkpoint_capture())

    def checkpoint(self) -> pb.Checkpoint:
        """A :class:`pb.Checkpoint` of the core now (the recorder adds the stream positions)."""
        return self.checkpoint_later()()

    def checkpoint_later(self) -> Callable[[], pb.Checkpoint]:
        """:meth:`checkpoint` of the core as it is now, made when called: the capture copies what
        changes in place (tens of µs); the JSON (milliseconds for many trainees) can then be
        written off the physics thread, by the recorder's."""
        capture, cfg, params = self._checkpoint_capture(), self.cfg, self.params
        session, tick = self.session, self.tick

        def make() -> pb.Checkpoint:
            return pb.Checkpoint(
                schema_version=SCHEMA_VERSION, session=session, tick=tick,
                config_toml=session_toml(cfg, params), core_json=_checkpoint_text(capture),
            )  # fmt: skip

        return make

    def _checkpoint_capture(self) -> dict[str, Any]:
        """The state :func:`_checkpoint_text` writes, with copies of everything that changes in place
        (the physics state and the slots' arrays are replaced, never written, so they are shared)."""
        slots = []
        for s in self.slots:
            entry = dict(vars(s))
            entry["rejected"], entry["receive_times"] = Counter(s.rejected), list(s.receive_times)
            slots.append(entry)
        return {
            "tick": self.tick,
            "paused": self.paused,
            "recording": self.recording,
            "commands_applied": self.commands_applied,
            "kick": self._kick,
            "kick_until": self._kick_until,
            "state_slot": self._state_slot,
            "session_rejected": Counter(self.session_rejected),
            "errors": list(self._errors),  # Errors are made once and never changed
            "error_last_tick": dict(self._error_last_tick),
            "error_pending": dict(self._error_pending),
            "robot_bases": self.model.T_bs,  # and their inverses, as computed at the session start
            "robot_bases_inverse": self.model.T_sb,
            "physics": self.state,
            "slots": slots,
        }

    @classmethod
    def from_checkpoint(cls, config_toml: str, session: str, core_json: str, model: Any = None) -> "SessionCore":
        """The core :meth:`checkpoint_json` described, under the session TOML in force then. ``model``: a
        SessionModel of that config to take over (its robot bases are set as the checkpoint says), or None."""
        from .physics import PhysicsState

        if model is not None and model.cfg != parse_session_toml(config_toml)[0]:
            model = None  # a live parameter change since: built afresh
        core = cls.from_toml(config_toml, session, model=model)
        data = json.loads(core_json)
        T_bs, T_sb = np.array(data["robot_bases"], dtype=float), np.array(data["robot_bases_inverse"], dtype=float)
        if not (np.array_equal(T_bs, core.model.T_bs) and np.array_equal(T_sb, core.model.T_sb)):
            core.model.T_bs, core.model.T_sb = T_bs, T_sb  # bases are kept from the session start
            core.model = core.model.with_config(core.cfg)
        core.tick = int(data["tick"])
        core.paused = bool(data["paused"])
        core.recording = bool(data["recording"])
        core.commands_applied = int(data["commands_applied"])
        core._kick = np.array(data["kick"], dtype=float)
        core._kick_until = int(data["kick_until"])
        core._state_slot = int(data["state_slot"])
        core.session_rejected = Counter(dict((int(c), n) for c, n in data["session_rejected"]))
        core._errors = [pb.Error.FromString(bytes.fromhex(h)) for h in data["errors"]]
        core._error_last_tick = {(n, int(c)): int(t) for n, c, t in data["error_last_tick"]}
        core._error_pending = {(n, int(c)): pb.Error.FromString(bytes.fromhex(h)) for n, c, h in data["error_pending"]}
        phys = data["physics"]
        arrays = {k: np.array(v) for k, v in phys.items()}
        arrays["saturated"] = arrays["saturated"].astype(bool)
        arrays["ik_singular"] = arrays["ik_singular"].astype(np.int64)
        core.state = PhysicsState.from_arrays(arrays)
        defaults = _TraineeSlot(0, "", "vr")
        for s, entry in zip(core.slots, data["slots"]):
            for name, value in entry.items():
                if not hasattr(defaults, name):  # e.g. "anchor": the grasp before it was kept in the hand's frame
                    raise ValueError(f"checkpoint slot field {name!r} is unknown here (a checkpoint of another server version)")
                old = getattr(defaults, name)
                if isinstance(old, np.ndarray) or name == "raw_T":
                    value = None if value is None else np.array(value, dtype=float)
                elif isinstance(old, Counter):
                    value = Counter(dict((int(c), n) for c, n in value))
                elif isinstance(old, deque):
                    value = deque(value, maxlen=old.maxlen)
                setattr(s, name, value)
        core._commands_stale.update(range(len(core.slots)))
        return core

    # ---- ticks ------------------------------------------------------------------
    def _update_status(self) -> None:
        for s in self.slots:
            if s.last_input_tick is None:
                continue
            age = self.tick - s.last_input_tick
            if age > self._release_ticks:
                status = pb.TRAINEE_STATUS_RELEASED
                if s.status != status:
                    s.needs_anchor = True
                    s.last_seq = None  # a restarted client may number from scratch
                    s.measured = np.zeros(6)
            elif age > self._stale_ticks:
                status = pb.TRAINEE_STATUS_STALE
            else:
                status = pb.TRAINEE_STATUS_ACTIVE
            if s.status != status:
                s.status = status
                self._commands_stale.add(s.index)  # held or let go

    def _step_inputs(self):  # noqa: ANN202 - physics.StepInputs
        """What the physics sees this tick: held/extrapolated commands, activity, measured wrenches, kick."""
        n = len(self.slots)
        handle_T = self.state.proxy_T.copy()  # inactive trainees: the physics' own hold pose
        active = np.zeros(n, dtype=bool)
        measured = np.zeros((n, 6))
        dt = self.cfg.dt
        for s in self.slots:
            if s.status != _ACTIVE and s.status != _STALE:
                continue
            if s.role == "vr":
                if s.raw_T is None:
                    continue
                handle_T[s.index] = s.command_at(self.tick, dt, self.params)
            else:
                measured[s.index] = s.measured
            active[s.index] = True
        kick = self._kick if self.tick < self._kick_until else _ZERO6
        return self._inputs_cls(handle_T=handle_T, handle_active=active, measured_wrench=measured, kick_wrench=kick)

    def advance(self, n_ticks: int) -> list[tuple[str, Message]]:
        """Run ``n_ticks`` physics ticks; return the outputs produced, in order.

        Pending Errors come first, then per tick: WrenchOut(s) and, on its
        schedule, the SessionState. While paused the physics does not step but
        ticks, timeouts and outputs go on.

        The compiled path runs every quiet stretch (no status change, SessionState or
        Error flush due before its last tick) in one call; its outputs are the same, tick
        for tick, as stepping one tick at a time (``tests/test_session_batching.py``).
        """
        out: list[tuple[str, Message]] = []
        if self._errors:
            self._flush_errors(out, force_due=False)
        remaining = int(n_ticks)
        while remaining > 0:
            self._update_status()
            if self.model.fused and not self.paused:
                k = self._advance_compiled(self._quiet_ticks(remaining), out)
            else:
                k = 1
                self._advance_one(out)
            remaining -= k
            self._scheduled_outputs(out)
        return out

    def _advance_one(self, out: list[tuple[str, Message]]) -> None:
        """One tick through :meth:`SessionModel.step` (and none while paused)."""
        if not self.paused:
            try:
                new = self.model.step(self.state, self._step_inputs())
                fault = self._output_fault(self.model.flatten(new), new.wrench[None])
                if fault is not None:
                    raise ArithmeticError(f"output guard: {fault}; nothing of it was published")
                self.state = new
            except PHYSICS_ERRORS as exc:
                self._physics_refused(out, f"physics step {self.tick} failed ({exc})")
        self.tick += 1
        st = self.state
        if self._wrench_rows is None:
            self._wrench_outputs(out, st.wrench.tolist(), st.saturated.tolist(), float(st.time))
        else:
            self._wrench_rows_due(self._add_wrench_trace(st.wrench[None], st.saturated[None]), float(st.time))

    def _physics_refused(self, out: list[tuple[str, Message]], what: str) -> None:
        """The physics refused to step (a bug or an impossible state): keep the last good state,
        pause, and say so; the instructor can reset."""
        self.paused = True
        self._reject(None, "", pb.ERROR_UNSPECIFIED, f"{what}; session paused, send reset (then resume)")
        self._flush_errors(out, force_due=False)

    def _jacobian_cache(self) -> np.ndarray:
        """The robots' Jacobians at the end of the last compiled call (``SessionModel.jacobian_cache``),
        kept with the model they belong to: a new model (a parameter change) starts a new cache."""
        model, cache = self._jacobians
        if model is not self.model:
            cache = self.model.jacobian_cache()
            self._jacobians = (self.model, cache)
        return cache

    def _output_fault(self, flat: np.ndarray, wrenches: np.ndarray) -> str | None:
        """Why a stretch's physics must not be published (None: it may). The output guard: every
        number finite, each trainee's wrench inside its saturation box (a real robot's: inside
        config.OUTPUT_ENVELOPE), the payload inside the envelope's reach and speeds. Checked on every
        stretch before any of it becomes a WrenchOut or a SessionState (a few µs)."""
        from .config import OUTPUT_ENVELOPE as env

        if not (np.isfinite(flat).all() and np.isfinite(wrenches).all()):
            return "the physics state or a wrench is not finite (NaN or infinite)"
        bound = self._wrench_bound
        over = np.abs(wrenches) > bound
        if over.any():
            _k, i, c = np.argwhere(over)[0]
            value = float(wrenches[_k, i, c])
            return (f"trainee {self.slots[i].name!r}'s wrench component {c} is {value:.4g}, outside its box ±{bound[i, c]:.4g} "
                    f"(N or N m)")  # fmt: skip
        state = STATE.views(flat, n=self.model.n)
        T, V = state.payload_T, state.payload_V
        reach = math.sqrt(T[0, 3] * T[0, 3] + T[1, 3] * T[1, 3] + T[2, 3] * T[2, 3])
        speed, spin = math.sqrt(float(V[:3] @ V[:3])), math.sqrt(float(V[3:] @ V[3:]))
        if reach > env["position_m"]:
            return f"the payload is {reach:.4g} m from the station origin (envelope {env['position_m']:g} m)"
        if speed > env["speed_m_s"]:
            return f"the payload moves at {speed:.4g} m/s (envelope {env['speed_m_s']:g} m/s)"
        if spin > env["spin_rad_s"]:
            return f"the payload turns at {spin:.4g} rad/s (envelope {env['spin_rad_s']:g} rad/s)"
        return None

    def _advance_compiled(self, k: int, out: list[tuple[str, Message]]) -> int:
        """``k`` quiet ticks in one :meth:`SessionModel.advance_flat` call, WrenchOuts from its traces;
        returns the ticks done (1 if the physics refused them: the session pauses, as in :meth:`_advance_one`)."""
        if self._deferred is not None:
            return self._defer_compiled(k)
        try:
            flat, wrenches, saturated = self.model.advance_flat(self._flat, self.tick, self._handle_commands(), k, self._jacobian_cache())
            fault = self._output_fault(flat, wrenches)
            if fault is not None:
                raise ArithmeticError(f"output guard: {fault}; nothing of it was published")
        except PHYSICS_ERRORS as exc:
            self._physics_refused(out, f"physics steps {self.tick}..{self.tick + k - 1} failed ({exc})")
            self._advance_one(out)  # paused now: the tick goes on without physics
            return 1
        phys0, tick0 = self._physics_tick, self.tick
        self._flat, self._state, self._physics_tick = flat, None, phys0 + k
        dt = self.cfg.dt
        rows = self._wrench_rows is not None
        base = self._add_wrench_trace(wrenches, saturated) if rows else 0
        for j in self._wrench_ticks(tick0, k):
            self.tick = tick0 + j + 1
            if rows:
                self._wrench_rows_due(base + j, (phys0 + j + 1) * dt)
            else:
                self._wrench_outputs(out, wrenches[j].tolist(), saturated[j].tolist(), (phys0 + j + 1) * dt)
        self.tick = tick0 + k
        return k

    # ---- deferred physics ---------------------------------------------------------------
    # Replay knows every input ahead, and most of what an input does needs no physics state: the
    # core can run ahead of the physics, queueing each quiet stretch's commands, and run the queue
    # in one compiled call when something needs the state (a grip, a command, a checkpoint,
    # the rows). The outputs are the same, byte for byte (tests/test_session_batching.py).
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
            from .physics import pack_commands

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

    # ---- compiled inputs (replay) ---------------------------------------------------------
    # With the physics deferred, replay hands the core runs of recorded inputs: the common ones (an
    # accepted, in-order pose of a tracked handle) and the ticks between them go through one compiled
    # call (server/compiled_inputs.py), which stops at anything else for the Python path to take.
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
        from . import compiled_inputs as ci

        n_inputs = len(batch.recs)
        i = start
        tick0 = self.tick
        while i < n_inputs and self.takes_recorded and self.tick - tick0 < max_ticks:
            if batch.apply_tick[i] < self.tick:
                raise ValueError(f"recorded input for tick {batch.apply_tick[i]} applied at tick {self.tick}")
            taken, (i, why) = i, self._take_recorded_once(batch, i, max_ticks - (self.tick - tick0), ci)
            self.inputs_compiled += i - taken
            if why != ci.STOP_FULL:
                break
        return i

    def _take_recorded_once(self, batch: InputBatch, start: int, max_ticks: int, ci: Any) -> tuple[int, int]:
        n = len(self.slots)
        span = min(int(batch.apply_tick[-1]) - self.tick, max_ticks) + 1
        inputs = len(batch.recs) - start
        states = min(span, int(span * self.cfg.dt * self.params.state_rate_hz)) + 2  # (at most one a tick)
        st_cap = inputs + states + 4
        w_cap = n * (inputs + span // max(1, self.params.wrench_every_ticks) + 2)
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
            wrench_every_ticks=p.wrench_every_ticks, answer_promptly=p.answer_promptly, kick_until=self._kick_until,
            max_message_bytes=codec.MAX_MESSAGE_BYTES, max_ticks=max_ticks,
        )  # fmt: skip
        for name in layout.INPUT_PARAMS.names:  # (every field set: a KeyError if the table grows without this)
            params[0][name] = values[name]
        return params

    def _wrench_ticks(self, tick0: int, k: int) -> tuple[int, ...]:
        """The j of a stretch of ``k`` ticks from ``tick0`` whose tick ``tick0 + j + 1`` may have WrenchOuts
        due: the first (prompt answers) and the periodic ones (only those are visited)."""
        every = self.params.wrench_every_ticks
        first_periodic = every - 1 - tick0 % every  # the j with tick0 + j + 1 a multiple of every
        return (0, *range(first_periodic or every, k, every))

    def _due_wrench_slots(self) -> list[_TraineeSlot]:
        """The trainees whose WrenchOut is due at the current tick (a prompt answer is given with it)."""
        periodic = self.tick % self.params.wrench_every_ticks == 0
        promptly = self.params.answer_promptly
        due = [s for s in self.slots if periodic or (promptly and s.answer_pending)]
        for s in due:
            s.answer_pending = False
        return due

    def _wrench_outputs(self, out: list[tuple[str, Message]], wrench: list, saturated: list, sim_time: float) -> None:
        """The WrenchOuts due at the current tick, from that tick's wrenches and flags (per trainee, as lists)."""
        for s in self._due_wrench_slots():
            out.append((self.wrench_keys[s.name], self._wrench_out(s, wrench[s.index], saturated[s.index], sim_time)))

    # ---- WrenchOuts as columns ---------------------------------------------------------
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
        tick, sim_time, paused, recording, flat, wrench_to_lc, slots = row
        return self._session_state_of(tick, sim_time, paused, recording, flat.tolist(), wrench_to_lc, slots)

    def _scheduled_outputs(self, out: list[tuple[str, Message]]) -> None:
        """The SessionState and throttled Errors due at the current tick."""
        slot_no = self._state_slot_at(self.tick)
        if slot_no > self._state_slot:
            self._state_slot = slot_no
            rows = self._state_rows
            if rows is None:
                out.append((self.state_key, self.session_state()))
            elif self.model.fused:
                assert not self._deferred, "_defer_compiled makes the rows of the SessionStates due inside its stretch"
                slots = tuple((s.status, s.last_seq or 0) for s in self.slots)
                rows.append((self.tick, self._physics_tick * self.model.dt, self.paused, self.recording, self._flat, self.model.wrench_to_lc, slots))
            else:
                rows.append(self.session_state())
        if self._error_pending and self.tick % self._error_ticks == 0:
            self._flush_errors(out, force_due=True)

    def _state_slot_at(self, tick: int) -> int:
        """Index of the SessionState schedule slot ``tick`` falls in (one is due when it grows)."""
        return math.floor(tick * self.cfg.dt * self.params.state_rate_hz + 1e-9)

    def _next_state_tick(self) -> int:
        """The first tick after the current one whose schedule slot is past the last SessionState's
        (found from the rate, then checked with :meth:`_state_slot_at` itself: the same rounding)."""
        memo_slot, memo_tick = self._next_state_memo
        if memo_slot == self._state_slot and memo_tick > self.tick:
            return memo_tick  # still the first such tick after now (_derive forgets it when the rate changes)
        slot = self._state_slot
        # (the rate's bounds, config.RUNTIME_RANGES, keep the estimate within a tick or two of the answer;
        # past a few steps the search jumps back to the estimate's neighbourhood instead of walking)
        t = max(self.tick + 1, math.ceil((slot + 1) / (self.cfg.dt * self.params.state_rate_hz)))
        for _ in range(8):
            if not (t > self.tick + 1 and self._state_slot_at(t - 1) > slot):
                break
            t -= 1
        else:
            t = self.tick + 1  # (unreachable inside the bounds) walk forward from the next tick
        for _ in range(1 << 20):
            if self._state_slot_at(t) > slot:
                break
            t += 1
        self._next_state_memo = (slot, t)
        return t

    def _quiet_ticks(self, limit: int) -> int:
        """How many ticks from now (at most ``limit``) run with nothing but WrenchOuts in between:
        no trainee changes status before the last, and the next SessionState or Error flush is
        due at the last tick at the earliest."""
        tick, k = self.tick, limit
        for s in self.slots:  # status at tick t follows from the age t − last_input_tick
            if s.last_input_tick is None:
                continue
            age = tick - s.last_input_tick
            if age <= self._stale_ticks:
                k = min(k, self._stale_ticks + 1 - age)
            elif age <= self._release_ticks:
                k = min(k, self._release_ticks + 1 - age)
        if self._deferred is None:  # (deferred, a stretch goes on past SessionStates: _defer_compiled)
            due = self._next_state_tick() - tick  # the next SessionState (60 Hz: within 17 ticks)
            if 1 <= due < k:
                k = due
        if self._error_pending:
            k = min(k, self._error_ticks - tick % self._error_ticks)
        return max(1, k)

    def _handle_commands(self) -> Any:  # physics.HandleCommands
        """Each slot's hold/extrapolation for the compiled path (rows rebuilt for the slots marked stale:
        a fresh pose, a status change, a re-grab or a reset)."""
        c = self._commands
        if (not self._commands_stale and c is not None and self._kick is self._kick_source
                and c.kick_until == self._kick_until and c.max_extrapolation_s == self.params.max_extrapolation_s):
            return c  # nothing changed since the last stretch (the common case)
        self._commands_version += 1
        n = len(self.slots)
        if c is None or c.active.shape[0] != n:
            from .physics import HandleCommands

            c = self._commands = HandleCommands(  # (active, grip, raw_T: positional, whatever the grip field is named)
                np.zeros(n, dtype=bool), np.tile(np.eye(4), (n, 1, 1)), np.tile(np.eye(4), (n, 1, 1)),
                velocity=np.zeros((n, 3)), omega=np.zeros((n, 3)), since_tick=np.zeros(n, dtype=np.int64),
                max_extrapolation_s=0.0, kick=np.zeros(6), kick_until=0,
            )  # fmt: skip
            self._commands_stale.update(range(n))
        for i in self._commands_stale:
            slot = self.slots[i]
            active = (slot.status == _ACTIVE or slot.status == _STALE) and slot.role == "vr" and slot.raw_T is not None
            c.active[i] = active
            if active:
                c.grip[i], c.raw_T[i], c.velocity[i], c.omega[i] = slot.grip, slot.raw_T, slot.velocity, slot.omega
                c.since_tick[i] = slot.last_input_tick
        self._commands_stale.clear()
        if (c.kick_until, c.max_extrapolation_s) != (self._kick_until, self.params.max_extrapolation_s) or self._kick is not self._kick_source:
            # a command changed the kick or the extrapolation limit (self._kick is replaced, never written)
            self._kick_source = self._kick
            c = self._commands = dataclasses.replace(c, max_extrapolation_s=self.params.max_extrapolation_s, kick=self._kick.copy(), kick_until=self._kick_until)
        return c

    def _flush_errors(self, out: list[tuple[str, Message]], force_due: bool) -> None:
        for err in self._errors:
            out.append((self.error_key, err))
        self._errors.clear()
        if force_due and self._error_pending:
            for throttle_key, err in list(self._error_pending.items()):
                if self.tick - self._error_last_tick.get(throttle_key, -10**12) >= self._error_ticks:
                    self._error_last_tick[throttle_key] = self.tick
                    del self._error_pending[throttle_key]
                    out.append((self.error_key, err))

    # ---- output messages ----------------------------------------------------------
    # Built field by field from Python floats (frames.fill_*_unchecked) rather than
    # through the checked frames.* functions: a 2-trainee session builds ~700 of
    # these per simulated second, and the bytes are the same (tests/test_frames.py, tests/test_session_core.py).
    @staticmethod
    def _saturation_mask(saturated: list) -> int:
        """SATURATION_BITS of one trainee's six flags."""
        mask = 0
        for bit, flag in zip(SATURATION_BITS, saturated):
            if flag:
                mask |= bit
        return mask

    def _wrench_out(self, s: _TraineeSlot, wrench: list, saturated: list, sim_time: float) -> pb.WrenchOut:
        """The trainee's WrenchOut at the current tick, from its wrench [f, τ] and saturation flags then."""
        msg = wrench_out_message(
            self.session, s.name, self.proxy_frames[s.index], self.tick, sim_time, s.last_seq or 0, s.last_client_time_ns,
            self._saturation_mask(saturated) if any(saturated) else 0, s.status, wrench,
        )  # fmt: skip
        if s.role == "real":
            frames.fill_pose_unchecked(msg.proxy_command, self.state.proxy_T[s.index])
        return msg

    def session_state(self) -> pb.SessionState:
        """The SessionState of the current tick (server_time_ns 0)."""
        if self._deferred:
            self._settle()
        # from one list of Python floats of the whole flat state (the fields at model.flat_offsets):
        # a 2-trainee session sends 60 of these a second, and per-array conversions cost more
        if self.model.fused:
            values, sim_time = self._flat.tolist(), self._physics_tick * self.model.dt
        else:
            values, sim_time = self.model.flatten(self.state).tolist(), float(self.state.time)
        slots = tuple((s.status, s.last_seq or 0) for s in self.slots)
        return self._session_state_of(self.tick, sim_time, self.paused, self.recording, values, self.model.wrench_to_lc, slots)

    def _session_state_of(
        self, tick: int, sim_time: float, paused: bool, recording: bool, values: list[float], wrench_to_lc: np.ndarray,
        slots: tuple[tuple[int, int], ...],
    ) -> pb.SessionState:  # fmt: skip
        """A SessionState from a flat physics state's values and each trainee's (status, last_seq)."""
        from .kernels import GENERATION_FLAG_W
        from .physics import team_and_internal_wrench

        at = self.model.flat_offsets
        msg = pb.SessionState(
            schema_version=SCHEMA_VERSION,
            session=self.session,
            tick=tick,
            sim_time=sim_time,
            paused=paused,
            recording=recording,
        )
        n = len(self.slots)
        wrench = np.array(values[at["wrench"] : at["wrench"] + 6 * n]).reshape(n, 6)
        team, internal = team_and_internal_wrench(wrench_to_lc, wrench)
        frames.fill_pose_flat_unchecked(msg.payload_pose, values, at["payload_T"])
        frames.fill_twist_unchecked(msg.payload_twist, np.array(values[at["payload_V"] : at["payload_V"] + 6]))
        frames.fill_wrench_unchecked(msg.team_wrench, team)
        frames.fill_wrench_unchecked(msg.internal_wrench, internal)
        for s, (status, last_seq) in zip(self.slots, slots):
            i = s.index
            flags = values[at["saturated"] + 6 * i : at["saturated"] + 6 * i + 6]
            e = at["energy"] + 5 * i  # the coupling's passivity observer (kernels.ENERGY_*, in column order)
            to_payload, from_payload, from_hand, stored, balance_rate = values[e : e + 5]
            trainee = msg.trainees.add(
                trainee=s.name,
                role=ROLE_OF_CONFIG[s.role],
                status=status,
                saturation=self._saturation_mask(flags),
                last_seq=last_seq,
                energy_to_payload_j=to_payload,
                energy_from_payload_j=from_payload,
                energy_from_hand_j=from_hand,
                energy_stored_j=stored,
                energy_balance_rate_w=balance_rate,
                generating_energy=balance_rate < -GENERATION_FLAG_W,
            )
            frames.fill_pose_flat_unchecked(trainee.proxy, values, at["proxy_T"] + 16 * i)
            frames.fill_pose_flat_unchecked(trainee.end_effector, values, at["ee_T"] + 16 * i)
            frames.fill_pose_flat_unchecked(trainee.handle, values, at["handle_T"] + 16 * i)
            w = trainee.wrench
            frames.fill_six_flat_unchecked(w.force, w.torque, values, at["wrench"] + 6 * i)
        return msg

    def status(self) -> pb.Status:
        """The Status fields the core knows (the runtime adds server_id, overruns, rates, latency)."""
        msg = pb.Status(
            schema_version=SCHEMA_VERSION,
            session=self.session,
            tick=self.tick,
            sim_time=float(self.state.time),
            paused=self.paused,
            recording=self.recording,
        )
        for s in self.slots:
            report = pb.TraineeStatusReport(
                trainee=s.name,
                role=ROLE_OF_CONFIG[s.role],
                status=s.status,
                receive_rate_hz=self._receive_rate(s),
                accepted=s.accepted,
            )
            for code, count in sorted(s.rejected.items()):
                report.rejected.append(pb.RejectCount(reason=_rejection_name(code), count=count))
            msg.trainees.append(report)
        for code, count in sorted(self.session_rejected.items()):
            msg.rejected.append(pb.RejectCount(reason=_rejection_name(code), count=count))
        return msg

    @staticmethod
    def _receive_rate(s: _TraineeSlot) -> float:
        """Messages per second over the last second of receive times (accepted or not)."""
        times = s.receive_times
        if len(times) < 2:
            return 0.0
        _keep_last_second(times)
        span = (times[-1] - times[0]) * 1e-9
        return (len(times) - 1) / span if span > 0 else 0.0

    def rejected_count(self, trainee: str | None, code: int) -> int:
        """How many inputs of ``trainee`` (None: session level) were rejected with ``code``."""
        if trainee is None:
            return self.session_rejected[code]
        return self._by_name[trainee].rejected[code]

    def last_receive_time_ns(self, trainee: str) -> int:
        """Receive time of the input the trainee's WrenchOut currently answers (for latency)."""
        return self._by_name[trainee].last_receive_time_ns
