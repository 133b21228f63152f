"""What a session core publishes, as rows: the core's output vocabulary, without protobuf.

``SessionCore.advance`` returns ``(key, row)`` pairs: a :class:`WrenchRow` per trainee answered or due,
a :class:`StateRow` on the SessionState schedule, and the core's Errors (``pb.Error``: text the core
composes and counts, and checkpoints as they are). The adapters make the messages: the runtime
publishes :mod:`cocarry.server.messages`'s, the recorder records those, and replay compares its rows
with the recorded messages decoded (:mod:`cocarry.recordings.wire_match`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SATURATION_BITS = (1, 2, 4, 8, 16, 32)  # SaturationBit values in wrench order [fx fy fz tx ty tz]


def saturation_mask(flags: list) -> int:
    """SATURATION_BITS of one trainee's six saturation flags (truthy: at its limit).

    >>> saturation_mask([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    33
    """
    mask = 0
    for bit, flag in zip(SATURATION_BITS, flags):
        if flag:
            mask |= bit
    return mask


@dataclass(frozen=True, slots=True)
class WrenchRow:
    """One trainee's WrenchOut: the wrench it applies to the payload at a tick, and what it answers."""

    trainee: int  # the trainee's index in the session
    tick: int
    sim_time: float  # s
    answers_seq: int  # seq of the latest HandlePose used (0: none yet)
    answers_client_time_ns: int
    saturation: int  # SaturationBit mask
    status: int  # TraineeStatus
    wrench: list[float]  # [f, τ] at and in the proxy frame
    proxy_command: np.ndarray | None = None  # a real robot's proxy pose (4x4, station frame); None for VR


@dataclass(frozen=True, slots=True)
class StateRow:
    """One SessionState: the flat physics state it shows (``server/layout.py`` STATE) and the rest."""

    tick: int
    sim_time: float  # s
    paused: bool
    recording: bool
    flat: np.ndarray  # layout.STATE of the session's trainee count (read only)
    wrench_to_lc: np.ndarray  # (n, 6, 6): each trainee's wrench to the payload CoM (team and internal wrench)
    trainees: tuple[tuple[int, int], ...]  # per trainee (status, last_seq)
