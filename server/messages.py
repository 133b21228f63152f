"""The session's output rows as protobuf messages: the adapter between the core and the wire.

:class:`SessionMessages` makes the ``pb.WrenchOut`` / ``pb.SessionState`` of the core's
:class:`~cocarry.server.outputs.WrenchRow` / :class:`~cocarry.server.outputs.StateRow` (server_time_ns
0: the runtime stamps it when it publishes). Built field by field from Python floats rather than
through the checked ``frames`` functions: a 2-trainee session makes ~700 a simulated second, and the
bytes are the same (tests/test_frames.py, tests/test_session_core.py).

>>> from cocarry.server.config import default_session_toml
>>> from cocarry.server.session import SessionCore
>>> core = SessionCore.from_toml(default_session_toml(2), "demo")
>>> make = SessionMessages.of(core)
>>> [type(make.message(row)).__name__ for _key, row in core.advance(17)][-1]
'SessionState'
"""

from __future__ import annotations

from typing import Any

import numpy as np
from google.protobuf.message import Message

from ..protocol import cocarry_pb2 as pb
from ..protocol import frames
from ..protocol.keys import SCHEMA_VERSION
from .kernels import GENERATION_FLAG_W
from .layout import STATE
from .outputs import StateRow, WrenchRow, saturation_mask
from .physics import team_and_internal_wrench
from .session import ROLE_OF_CONFIG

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


_STATE_FIELDS = ("payload_T", "payload_V", "proxy_T", "ee_T", "handle_T", "wrench", "saturated", "energy")


class SessionMessages:
    """The messages of one session's rows: its name, and its trainees' names, roles and proxy frames."""

    def __init__(self, session: str, trainees: list[str], roles: list[str], frames: list[str]) -> None:
        self.session = session
        self.trainees = list(trainees)
        self.roles = [ROLE_OF_CONFIG[r] for r in roles]
        self.frames = list(frames)  # WrenchOut.frame per trainee
        # where a SessionState's fields are in the flat state (layout.STATE, by name), once: STATE.views
        # builds every field's view, which costs more than the message at 60 Hz
        slices = STATE.slices(n=len(trainees))
        self._at = {name: slices[name] for name in _STATE_FIELDS}

    def _field(self, flat: np.ndarray, name: str) -> np.ndarray:
        start, stop, shape = self._at[name]
        return flat[start:stop].reshape(shape)

    @classmethod
    def of(cls, core: Any) -> "SessionMessages":
        """The messages of ``core``'s session (a SessionCore: its trainees never change)."""
        return cls(core.session, [s.name for s in core.slots], [s.role for s in core.slots], core.proxy_frames)

    def message(self, item: WrenchRow | StateRow | Message) -> Message:
        """The message of one output of ``SessionCore.advance`` (an Error is one already)."""
        if isinstance(item, WrenchRow):
            return self.wrench_out(item)
        if isinstance(item, StateRow):
            return self.session_state(item)
        return item

    def messages(self, outputs: list[tuple[str, Any]]) -> list[tuple[str, Message]]:
        """``SessionCore.advance``'s outputs as (key, message) pairs, in order."""
        return [(key, self.message(item)) for key, item in outputs]

    def wrench_out(self, row: WrenchRow) -> pb.WrenchOut:
        i = row.trainee
        msg = wrench_out_message(
            self.session, self.trainees[i], self.frames[i], row.tick, row.sim_time, row.answers_seq, row.answers_client_time_ns,
            row.saturation, row.status, row.wrench,
        )  # fmt: skip
        if row.proxy_command is not None:
            frames.fill_pose_unchecked(msg.proxy_command, row.proxy_command)
        return msg

    def session_state(self, row: StateRow) -> pb.SessionState:
        """The SessionState of ``row``: the flat state read by name (``layout.STATE``)."""
        n = len(self.trainees)
        payload_T, payload_V, proxy_T, ee_T, handle_T, wrench, saturated, energy = (self._field(row.flat, f) for f in _STATE_FIELDS)
        msg = pb.SessionState(
            schema_version=SCHEMA_VERSION, session=self.session, tick=row.tick, sim_time=row.sim_time, paused=row.paused,
            recording=row.recording,
        )  # fmt: skip
        team, internal = team_and_internal_wrench(row.wrench_to_lc, wrench)
        # every pose's quaternion in one call (payload, then proxies, end effectors, handles), and its position
        poses = np.concatenate([payload_T[None], proxy_T, ee_T, handle_T])
        quaternions = frames.quaternions_of_rotations(poses[:, :3, :3]).tolist()
        positions = poses[:, :3, 3].tolist()
        frames.fill_pose_parts_unchecked(msg.payload_pose, positions[0], quaternions[0])
        frames.fill_twist_unchecked(msg.payload_twist, payload_V)
        frames.fill_wrench_unchecked(msg.team_wrench, team)
        frames.fill_wrench_unchecked(msg.internal_wrench, internal)
        wrenches, saturated, energies = wrench.tolist(), saturated.tolist(), energy.tolist()
        for i, (status, last_seq) in enumerate(row.trainees):
            # the coupling's passivity observer (kernels.ENERGY_*, in column order)
            to_payload, from_payload, from_hand, stored, balance_rate = energies[i]
            trainee = msg.trainees.add(
                trainee=self.trainees[i],
                role=self.roles[i],
                status=status,
                saturation=saturation_mask(saturated[i]),
                last_seq=last_seq,
                energy_to_payload_j=to_payload,
                energy_from_payload_j=from_payload,
                energy_from_hand_j=from_hand,
                energy_stored_j=stored,
                energy_balance_rate_w=balance_rate,
                generating_energy=balance_rate < -GENERATION_FLAG_W,
            )
            frames.fill_pose_parts_unchecked(trainee.proxy, positions[1 + i], quaternions[1 + i])
            frames.fill_pose_parts_unchecked(trainee.end_effector, positions[1 + n + i], quaternions[1 + n + i])
            frames.fill_pose_parts_unchecked(trainee.handle, positions[1 + 2 * n + i], quaternions[1 + 2 * n + i])
            w = trainee.wrench
            w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z = wrenches[i]
        return msg
