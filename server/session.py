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
from collections import Counter, deque
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin

from ..protocol import codec, frames, keys
from ..protocol import cocarry_pb2 as pb
from .config import RUNTIME_TABLE, CoreParams, SessionConfig, parse_session_toml, session_toml
from .outputs import StateRow, WrenchRow, saturation_mask

Outputs = list[tuple[str, "WrenchRow | StateRow | pb.Error"]]
"""What :meth:`SessionCore.advance` returns: (key, row) pairs in publication order."""
from . import kernels
from .layout import COMMANDS, STATE
from .spatial import RotationVectorBetween, TransInv

ROLE_OF_CONFIG = {"vr": pb.ROLE_VR_HANDLE, "real": pb.ROLE_REAL_ROBOT}
SCHEMA_VERSION = keys.SCHEMA_VERSION
_ACTIVE = pb.TRAINEE_STATUS_ACTIVE
_STALE = pb.TRAINEE_STATUS_STALE
_ZERO6 = np.zeros(6)
_ZERO6.setflags(write=False)
PHYSICS_ERRORS = (ValueError, ArithmeticError, np.linalg.LinAlgError)
"""What a refused physics step raises (the session pauses and reports it, never crashes)."""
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
    wrench_every_ticks: int = 0  # the periodic WrenchOut period its Join was granted; 0: the session's default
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
        self._derive()
        # keys, built once
        self.handle_keys = {s.name: keys.handle_key(session, s.name) for s in self.slots}
        self.proxy_frames = [f"proxy/{s.name}" for s in self.slots]  # WrenchOut.frame
        self._input_keys = {  # what _split_key makes of each trainee's input keys, looked up instead
            f"{keys.PREFIX}/{session}/{s.name}/{leaf}": (session, s.name, leaf)
            for s in self.slots for leaf in (keys.HANDLE, keys.MEASURED_WRENCH)
        }  # fmt: skip
        self.wrench_keys = {s.name: keys.wrench_key(session, s.name) for s in self.slots}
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
        self._run_late_physics()
        if self._state is None:
            self._state = self.model.unflatten(self._flat, self._physics_tick)
        return self._state

    @state.setter
    def state(self, value: Any) -> None:
        self._run_late_physics()  # (a subclass that runs physics late: what it queued runs before this state replaces it)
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
        # where the guard reads the payload's pose and twist in the flat state (by name, once: building every
        # field's view, STATE.views, cost the guard ~120 us a stretch, most of a quiet tick)
        at = STATE.slices(n=len(self.cfg.trainees))
        (t0, t1, t_shape), (v0, v1, _v_shape) = at["payload_T"], at["payload_V"]
        self._payload_p_index = np.arange(t0, t1).reshape(t_shape)[:3, 3].copy()  # the CoM position's entries
        self._payload_v_index = np.arange(v0, v1)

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
        every = self._granted_wrench_period(msg.wrench_rate_hz)
        if isinstance(every, str):
            return refuse(slot, trainee, pb.ERROR_OUT_OF_RANGE, every)
        slot.last_seq = None  # a (re)joining client may start its seq numbering again
        slot.wrench_every_ticks = every
        # (the rate bucket is left as it is: a Join must not buy a flood a fresh burst)
        granted = self.wrench_period(slot)
        return (
            pb.JoinReply(
                schema_version=SCHEMA_VERSION, accepted=True, reason="", config_toml=self.config_toml(),
                wrench_every_ticks=granted, wrench_rate_hz=self.wrench_rate_hz(granted),
            ),
            None,
        )

    def _granted_wrench_period(self, rate_hz: float) -> int | str:
        """The periodic WrenchOut period (ticks) a Join asking ``rate_hz`` is granted: 0 (the session's
        default) for 0, else the nearest whole number of ticks within ``runtime.wrench_every_ticks``'s
        range; a refusal naming the bound (str) for a rate outside it.

        At dt = 1 ms: 90 Hz -> 11 ticks (90.9 Hz); 1000 Hz -> 1; 1 Hz -> 1000; 0.5 Hz and NaN are refused."""
        from .config import RUNTIME_RANGES

        if rate_hz == 0.0:
            return 0
        low, high, _unit = RUNTIME_RANGES["wrench_every_ticks"]
        dt = self.cfg.dt
        fastest, slowest = 1.0 / (low * dt), 1.0 / (high * dt)
        if not (math.isfinite(rate_hz) and slowest * (1.0 - 1e-9) <= rate_hz <= fastest * (1.0 + 1e-9)):
            return (f"Join asks for {rate_hz!r} WrenchOuts per second; the periodic rate must be 0 (the session's default) "
                    f"or within [{slowest:g}, {fastest:g}] Hz (every {int(high)}..{int(low)} ticks of {dt:g} s)")  # fmt: skip
        return int(min(high, max(low, round(1.0 / (rate_hz * dt)))))

    def wrench_period(self, slot: _TraineeSlot) -> int:
        """The trainee's periodic WrenchOut period in ticks: its Join's grant, else the session's default."""
        return slot.wrench_every_ticks or self.params.wrench_every_ticks

    def wrench_rate_hz(self, period_ticks: int) -> float:
        """The periodic WrenchOut rate of a period in ticks, ``1 / (period dt)``: 11 ticks of 1 ms are 90.9 Hz."""
        return 1.0 / (period_ticks * self.cfg.dt)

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
        self._run_late_physics()  # a command may replace the model, the state or the kick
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
            if not s.wrench_every_ticks:  # written only when a Join was granted a rate: older checkpoints stay as they were
                del entry["wrench_every_ticks"]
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

    def advance(self, n_ticks: int) -> Outputs:
        """Run ``n_ticks`` physics ticks; return the outputs produced, in order, as (key, row) pairs
        (:mod:`cocarry.server.outputs`; ``server.messages.SessionMessages`` makes their messages).

        Pending Errors come first, then per tick: WrenchRow(s) and, on its
        schedule, the StateRow. While paused the physics does not step but
        ticks, timeouts and outputs go on.

        The compiled path runs every quiet stretch (no status change, SessionState or
        Error flush due before its last tick) in one call; its outputs are the same, tick
        for tick, as stepping one tick at a time (``tests/test_session_batching.py``).
        """
        out: Outputs = []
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

    def _advance_one(self, out: Outputs) -> None:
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
        st = self.state
        sim_time = float(st.time)
        self._wrench_stretch(out, self.tick, st.wrench[None], st.saturated[None], lambda _j: sim_time)

    def _physics_refused(self, out: Outputs, what: str) -> None:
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

        bound = self._wrench_bound
        if kernels.outputs_within(flat, wrenches, bound, self._payload_p_index, self._payload_v_index,
                                  env["position_m"], env["speed_m_s"], env["spin_rad_s"]):  # fmt: skip
            return None
        # which it was, in the user's terms (the rare path)
        if not (np.isfinite(flat).all() and np.isfinite(wrenches).all()):
            return "the physics state or a wrench is not finite (NaN or infinite)"
        over = np.abs(wrenches) > bound
        if over.any():
            _k, i, c = np.argwhere(over)[0]
            value = float(wrenches[_k, i, c])
            return (f"trainee {self.slots[i].name!r}'s wrench component {c} is {value:.4g}, outside its box ±{bound[i, c]:.4g} "
                    f"(N or N m)")  # fmt: skip
        p, V = flat[self._payload_p_index], flat[self._payload_v_index]
        reach = math.sqrt(float(p @ p))
        speed, spin = math.sqrt(float(V[:3] @ V[:3])), math.sqrt(float(V[3:] @ V[3:]))
        if reach > env["position_m"]:
            return f"the payload is {reach:.4g} m from the station origin (envelope {env['position_m']:g} m)"
        if speed > env["speed_m_s"]:
            return f"the payload moves at {speed:.4g} m/s (envelope {env['speed_m_s']:g} m/s)"
        if spin > env["spin_rad_s"]:
            return f"the payload turns at {spin:.4g} rad/s (envelope {env['spin_rad_s']:g} rad/s)"
        # (the compiled test and these differ only in the last bit of a sum: a payload on its envelope's edge)
        return (f"the payload is on the edge of its envelope ({reach:.6g} m of {env['position_m']:g}, {speed:.6g} m/s of "
                f"{env['speed_m_s']:g}, {spin:.6g} rad/s of {env['spin_rad_s']:g})")  # fmt: skip

    def _advance_compiled(self, k: int, out: Outputs) -> int:
        """``k`` quiet ticks in one :meth:`SessionModel.advance_flat` call, WrenchOuts from its traces;
        returns the ticks done (1 if the physics refused them: the session pauses, as in :meth:`_advance_one`)."""
        try:
            flat, wrenches, saturated = self.model.advance_flat(self._flat, self.tick, self._handle_commands(), k, self._jacobian_cache())
            fault = self._output_fault(flat, wrenches)
            if fault is not None:
                raise ArithmeticError(f"output guard: {fault}; nothing of it was published")
        except PHYSICS_ERRORS as exc:
            self._physics_refused(out, f"physics steps {self.tick}..{self.tick + k - 1} failed ({exc})")
            self._advance_one(out)  # paused now: the tick goes on without physics
            return 1
        phys0 = self._physics_tick
        self._flat, self._state, self._physics_tick = flat, None, phys0 + k
        dt = self.cfg.dt
        self._wrench_stretch(out, self.tick, wrenches, saturated, lambda j: (phys0 + j + 1) * dt)
        return k

    def _wrench_stretch(
        self, out: Outputs, tick0: int, wrenches: np.ndarray, saturated: np.ndarray,
        sim_time_of: Callable[[int], float],
    ) -> None:  # fmt: skip
        """The ticks ``tick0 + 1 ..`` of a stretch whose per-tick wrenches and flags are ``wrenches`` /
        ``saturated`` (k, n, 6): the WrenchOuts due in it (``sim_time_of(j)``: tick j's simulated time);
        the core's tick ends at its last. (Replay's core keeps them as rows: ``recordings.replay_core``.)"""
        for j in self._wrench_ticks(tick0, wrenches.shape[0]):
            self.tick = tick0 + j + 1
            self._wrench_outputs(out, wrenches[j].tolist(), saturated[j].tolist(), sim_time_of(j))
        self.tick = tick0 + wrenches.shape[0]

    def _run_late_physics(self) -> None:
        """Run any physics queued to run late, before its state is read or replaced. The live core runs it
        at once (nothing to do); replay's core (``recordings.replay_core.ReplayCore``) defers it."""


    def _wrench_ticks(self, tick0: int, k: int) -> tuple[int, ...]:
        """The j of a stretch of ``k`` ticks from ``tick0`` whose tick ``tick0 + j + 1`` may have WrenchOuts
        due: the first (prompt answers) and the periodic ones (only those are visited)."""
        periods = {self.wrench_period(s) for s in self.slots}
        if len(periods) > 1:  # trainees granted different rates: the union of their ticks
            return tuple(sorted({0}.union(*(self._periodic_ticks(tick0, k, every) for every in periods))))
        return (0, *self._periodic_ticks(tick0, k, periods.pop() if periods else self.params.wrench_every_ticks))

    @staticmethod
    def _periodic_ticks(tick0: int, k: int, every: int) -> range:
        """The j > 0 of a stretch of ``k`` ticks from ``tick0`` with ``tick0 + j + 1`` a multiple of ``every``.

        >>> list(SessionCore._periodic_ticks(10, 12, 4))  # ticks 12 and 16 (j = 1 is tick 12, j = 5 tick 16)
        [1, 5, 9]
        """
        first_periodic = every - 1 - tick0 % every  # the j with tick0 + j + 1 a multiple of every
        return range(first_periodic or every, k, every)

    def _due_wrench_slots(self) -> list[_TraineeSlot]:
        """The trainees whose WrenchOut is due at the current tick (a prompt answer is given with it)."""
        tick, promptly = self.tick, self.params.answer_promptly
        due = [s for s in self.slots if tick % self.wrench_period(s) == 0 or (promptly and s.answer_pending)]
        for s in due:
            s.answer_pending = False
        return due

    def _wrench_outputs(self, out: Outputs, wrench: list, saturated: list, sim_time: float) -> None:
        """The WrenchOuts due at the current tick, from that tick's wrenches and flags (per trainee, as lists)."""
        for s in self._due_wrench_slots():
            out.append((self.wrench_keys[s.name], self._wrench_row(s, wrench[s.index], saturated[s.index], sim_time)))


    def _scheduled_outputs(self, out: Outputs) -> None:
        """The SessionState and throttled Errors due at the current tick."""
        slot_no = self._state_slot_at(self.tick)
        if slot_no > self._state_slot:
            self._state_slot = slot_no
            self._state_due(out)
        if self._error_pending and self.tick % self._error_ticks == 0:
            self._flush_errors(out, force_due=True)

    def _state_due(self, out: Outputs) -> None:
        """The SessionState of the current tick, due on the schedule (replay's core keeps it as a row)."""
        out.append((self.state_key, self.state_row()))

    def _states_end_stretches(self) -> bool:
        """Whether a compiled stretch stops at each SessionState due (replay's core, deferring its physics,
        runs on past them: it shows each as a row of the state in the middle of the stretch)."""
        return True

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
        if self._states_end_stretches():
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

    def _flush_errors(self, out: Outputs, force_due: bool) -> None:
        for err in self._errors:
            out.append((self.error_key, err))
        self._errors.clear()
        if force_due and self._error_pending:
            for throttle_key, err in list(self._error_pending.items()):
                if self.tick - self._error_last_tick.get(throttle_key, -10**12) >= self._error_ticks:
                    self._error_last_tick[throttle_key] = self.tick
                    del self._error_pending[throttle_key]
                    out.append((self.error_key, err))

    # ---- outputs, as rows (server/outputs.py; server/messages.py makes the messages) ------------------
    def _wrench_row(self, s: _TraineeSlot, wrench: list, saturated: list, sim_time: float) -> WrenchRow:
        """The trainee's WrenchOut at the current tick, from its wrench [f, τ] and saturation flags then."""
        return WrenchRow(
            s.index, self.tick, sim_time, s.last_seq or 0, s.last_client_time_ns, saturation_mask(saturated), s.status, wrench,
            self.state.proxy_T[s.index].copy() if s.role == "real" else None,
        )  # fmt: skip

    def state_row(self) -> StateRow:
        """The SessionState of the current tick, as a row."""
        self._run_late_physics()
        if self.model.fused:
            flat, sim_time = self._flat, self._physics_tick * self.model.dt
        else:
            flat, sim_time = self.model.flatten(self.state), float(self.state.time)
        slots = tuple((s.status, s.last_seq or 0) for s in self.slots)
        return StateRow(self.tick, sim_time, self.paused, self.recording, flat, self.model.wrench_to_lc, slots)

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
                wrench_rate_hz=self.wrench_rate_hz(self.wrench_period(s)),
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
