"""Each flat record of the compiled path, declared once.

The compiled session step (:mod:`cocarry.server.kernels`) and the compiled input path
(:mod:`cocarry.recordings.compiled_inputs`) read and write plain float64 vectors: the physics state,
the constants of a session's model, one stretch's handle commands. Each is declared here, once, as
a :class:`FlatRecord`: its fields in order, their shapes in the symbols ``n`` (trainees) and ``nj``
(robot joints). Everything else comes from that one list, as MuJoCo's state sizes and bindings come
from ``mjxmacro.h``:

- Python reads and writes by name: :meth:`FlatRecord.size`, :meth:`FlatRecord.views`,
  :meth:`FlatRecord.pack` (dm_control's named views over flat arrays);
- numba reads by name: :mod:`cocarry.server.layout_accessors`, generated from these tables by
  :func:`accessor_source` and checked in (``tests/test_layout.py`` regenerates it and fails on any
  difference; ``python -m cocarry.server.layout`` writes it). Its ``<record>_views(buf, n, nj)``
  returns a named tuple of views, one per field and one per *stack*; its ``<RECORD>_<FIELD>``
  constants index a stack's members and a record's scalars.

A *stack* is a run of fields of one shape that the kernels also take as one array (leading axis:
the member): numba's reshape costs ~20 ns and every view a reference count, so the hot loops cut
few views and swap them whole.

>>> STATE.size(n=2, nj=6)
250
>>> v = STATE.views(np.zeros(STATE.size(n=2)), n=2)
>>> v.proxy_T.shape, v.P.shape, STATE.member("P", "handle_T")
((2, 4, 4), (3, 2, 4, 4), 2)
"""

from __future__ import annotations

import math
import sys
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

Dim = int | str  # a size, or a symbol: "n" trainees, "nj" joints


@dataclass(frozen=True)
class Field:
    """One field of a flat record: a name, a shape (ints and symbols; () a scalar), a meaning."""

    name: str
    shape: tuple[Dim, ...]
    doc: str = ""


@dataclass(frozen=True)
class Stack:
    """Consecutive fields of one shape, also viewed as one array ``(len(members), *shape)``."""

    name: str
    members: tuple[str, ...]
    shape: tuple[Dim, ...]
    doc: str = ""

    @property
    def fields(self) -> tuple[Field, ...]:
        return tuple(Field(m, self.shape, f"{self.doc} [{i}]") for i, m in enumerate(self.members))


def _size(shape: tuple[Dim, ...], dims: dict[str, int]) -> int:
    return math.prod(dims[d] if isinstance(d, str) else d for d in shape)


def _shape(shape: tuple[Dim, ...], dims: dict[str, int]) -> tuple[int, ...]:
    return tuple(dims[d] if isinstance(d, str) else d for d in shape)


@dataclass(frozen=True)
class FlatRecord:
    """A flat float64 record: its parts (fields and stacks) in order."""

    name: str
    parts: tuple[Field | Stack, ...]
    doc: str = ""

    @property
    def fields(self) -> tuple[Field, ...]:
        """Every field in order, a stack's members included."""
        out: list[Field] = []
        for p in self.parts:
            out.extend(p.fields if isinstance(p, Stack) else (p,))
        return tuple(out)

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def _dims(self, n: int, nj: int) -> dict[str, int]:
        return {"n": n, "nj": nj}

    def size(self, n: int = 0, nj: int = 6) -> int:
        """Float64 values in the record for n trainees, nj joints."""
        dims = self._dims(n, nj)
        return sum(_size(f.shape, dims) for f in self.fields)

    def slices(self, n: int = 0, nj: int = 6) -> dict[str, tuple[int, int, tuple[int, ...]]]:
        """Each field's (start, stop, shape) in the record."""
        dims, out, o = self._dims(n, nj), {}, 0
        for f in self.fields:
            k = _size(f.shape, dims)
            out[f.name] = (o, o + k, _shape(f.shape, dims))
            o += k
        return out

    def member(self, stack: str, field: str) -> int:
        """The index of ``field`` in ``stack``."""
        for p in self.parts:
            if isinstance(p, Stack) and p.name == stack:
                return p.members.index(field)
        raise KeyError(f"{self.name} has no stack {stack!r}")

    def views(self, buf: np.ndarray, n: int = 0, nj: int = 6) -> Any:
        """A named tuple of views of ``buf`` (each field, each stack; a scalar as a 1-element view)."""
        if buf.shape[-1] != self.size(n, nj):
            raise ValueError(f"{self.name}: a buffer of {buf.shape[-1]} values, the layout has {self.size(n, nj)} for n={n}, nj={nj}")
        dims, values, o = self._dims(n, nj), {}, 0
        for p in self.parts:
            if isinstance(p, Stack):
                k = _size(p.shape, dims)
                stack = buf[..., o : o + k * len(p.members)].reshape((*buf.shape[:-1], len(p.members), *_shape(p.shape, dims)))
                values[p.name] = stack
                for i, m in enumerate(p.members):
                    values[m] = stack[..., i, *(slice(None),) * len(p.shape)]
                o += k * len(p.members)
            else:
                k = _size(p.shape, dims)
                values[p.name] = buf[..., o : o + k].reshape((*buf.shape[:-1], *_shape(p.shape, dims))) if p.shape else buf[..., o : o + 1]
                o += k
        return _views_type(self)(**values)

    def pack(self, n: int = 0, nj: int = 6, out: np.ndarray | None = None, **values: Any) -> np.ndarray:
        """A record (or ``out``) with every field from ``values`` (by name; each is required)."""
        missing = set(self.field_names) - set(values)
        extra = set(values) - set(self.field_names)
        if missing or extra:
            raise ValueError(f"{self.name}: missing fields {sorted(missing)}, unknown fields {sorted(extra)}")
        buf = np.empty(self.size(n, nj)) if out is None else out
        for name, (start, stop, shape) in self.slices(n, nj).items():
            buf[start:stop] = np.asarray(values[name], dtype=float).reshape(-1) if shape else float(values[name])
        return buf

    def unpack(self, buf: np.ndarray, n: int = 0, nj: int = 6) -> dict[str, np.ndarray]:
        """Each field of ``buf`` by name (views; a scalar as a float)."""
        out: dict[str, Any] = {}
        for name, (start, stop, shape) in self.slices(n, nj).items():
            out[name] = buf[start:stop].reshape(shape) if shape else float(buf[start])
        return out


_VIEW_TYPES: dict[str, type] = {}


def _views_type(record: FlatRecord) -> type:
    names = [p.name for p in record.parts] + [m for p in record.parts if isinstance(p, Stack) for m in p.members]
    key = f"{record.name}:{','.join(names)}"
    if key not in _VIEW_TYPES:
        _VIEW_TYPES[key] = namedtuple(f"{record.name.title().replace('_', '')}Views", names)
    return _VIEW_TYPES[key]


# ---- the records -------------------------------------------------------------------------------

STATE = FlatRecord(
    "state",
    (
        Field("payload_T", (4, 4), "the payload's CoM frame in the station frame"),
        Field("payload_V", (6,), "its body twist (v, ω)"),
        Stack("W", ("wrench", "wrench_prev", "saturated"), ("n", 6), "each sensor's wrench, the tick before's, its limit flags (1.0/0.0)"),
        Stack("P", ("proxy_T", "ee_T", "handle_T"), ("n", 4, 4), "each proxy, end effector and handle command"),
        Stack("Q", ("q", "qd", "qdd", "current"), ("n", 6), "each robot's joints, rates, accelerations, armature currents"),
        Field("q_ref_hist", ("n", 3, 6), "each robot's last IK references, newest first"),
        Field("ik_singular", ("n",), "singular IK targets met, per robot (a count)"),
        Field("energy", ("n", 5), "each coupling's energy observer (kernels.ENERGY_*)"),
    ),
    "The physics state of the compiled step: these PhysicsState fields (tick and time apart; flags and counts as float64).",
)

CONSTANTS = FlatRecord(
    "constants",
    (
        Stack("rows", ("est_mass", "true_mass", "est_armature", "true_armature",
                       "est_damping", "est_La", "est_Ra", "est_kt", "est_emf", "est_decay",
                       "true_damping", "true_La", "true_Ra", "true_kt", "true_emf", "true_decay",
                       "kp", "kd", "ka"), ("nj",),
              "per joint: link masses and armatures of the estimated and true chains; their motors "
              "(damping, La, Ra, torque per amp, back EMF, current decay over a step); the gains"),  # fmt: skip
        Stack("vec3", ("est_placement", "true_placement", "est_com", "true_com"), ("nj", 3), "per joint: placement and CoM of each chain"),
        Stack("inertia", ("est_inertia", "true_inertia"), ("nj", 3, 3), "per joint: rotational inertia of each chain"),
        Stack("ends", ("est_ee_offset", "true_ee_offset", "est_gravity", "true_gravity"), (3,), "each chain's tool offset and gravity"),
        Stack("T4", ("T_sb", "T_bs", "T_lcp"), ("n", 4, 4), "per robot: station→base, base→station, payload CoM→proxy"),
        Stack("T6", ("G_p", "wrench_to_lc", "W_p"), ("n", 6, 6), "per sensor: the payload inertia seen at its proxy, Ad(T_p,lc)ᵀ, G_p⁻¹"),
        Field("limits", ("n", 6), "each sensor's wrench box"),
        Field("payload", (4,), "the payload's mass and principal inertia (Ix, Iy, Iz)"),
        Stack("scalars", ("min_cos", "dt1", "dt2", "t4", "alpha", "saturation_mode", "dt", "wrist_step"), (),
              "the IK's wrist-singularity cosine, the sensor's time constants, its smoothing, its saturation mode, the step, the wrist's largest step"),
    ),
    "The constants of a session's compiled step (SessionModel.fused_constants).",
)

COMMANDS = FlatRecord(
    "commands",
    (
        Field("active", ("n",), "whether each handle holds (1.0/0.0)"),
        Field("grip", ("n", 4, 4), "each grasp, fixed in the hand's frame"),
        Field("raw_T", ("n", 4, 4), "each raw handle pose"),
        Field("velocity", ("n", 3), "its velocity (station frame), m/s"),
        Field("omega", ("n", 3), "its rate (the raw pose's body frame), rad/s"),
        Field("since_tick", ("n",), "the tick of each raw pose (exact in a float64 below 2**53)"),
        Field("max_extrapolation_s", ()),
        Field("kick", (6,), "a wrench at the payload CoM, payload frame"),
        Field("kick_until", (), "the tick the kick ends at"),
    ),
    "One stretch's handle commands (physics.HandleCommands' fields), a row of SessionModel.advance_flat_batch.",
)

JACOBIANS = FlatRecord(
    "jacobians",
    (
        Field("valid", (), "1.0 once the row holds a robot's Jacobians"),
        Field("q", ("nj",), "the joints they are for"),
        Field("qd", ("nj",), "and the rates"),
        Field("J", (6, "nj"), "the body Jacobian there"),
        Field("Jd", (6, "nj"), "its time derivative"),
    ),
    "One robot's row of the compiled step's Jacobian cache (SessionModel.jacobian_cache): the last call's end.",
)

SCRATCH = FlatRecord(
    "scratch",
    (
        Stack("Js", ("J", "Jd", "J_new", "Jd_new"), ("n", 6, "nj"), "each robot's Jacobian and its rate, at this tick's start and end"),
        Stack("ML", ("M", "L"), ("nj", "nj"), "a robot's joint-space inertia and its factor"),
        Stack("vj", ("tau", "tau_rate", "jerk", "acc"), ("nj",), "a robot's joint torques, their rate, the jerk demand, the plant's torque"),
        Stack("refs", ("q_ref", "qd_ref", "qdd_ref", "qddd_ref", "F_tip_rate", "V_E", "gaps"), ("n", 6),
              "the IK references and their derivatives, the tip load's rate, the end effectors' twists, the sensors' gaps"),
        Field("S4", (5, 4, 4), "4×4 scratch"),
        Field("S6", (15, 6), "6-vector scratch"),
        Field("kick_off", (6,), "zeros: the kick once it has ended"),
    ),
    "The scratch of one call of kernels.session_ticks_batch (one allocation).",
)

RECORDS = (STATE, CONSTANTS, COMMANDS, JACOBIANS, SCRATCH)

# ---- records of mixed types: numpy structured dtypes, which numba reads by field name -------------------
# (of fixed size, so one compilation serves every session; ``rec[i].field`` in numba and numpy alike)

INPUT_PARAMS = np.dtype([
    ("dt", np.float64), ("max_jump_m", np.float64), ("max_extrapolation_speed", np.float64),
    ("max_extrapolation_rate", np.float64), ("burst", np.float64), ("refill_per_s", np.float64),
    ("max_extrapolation_s", np.float64), ("state_rate_hz", np.float64), ("quaternion_tolerance", np.float64),
    ("max_position_m", np.float64), ("max_rotation_jump_rad", np.float64),
    ("stale_ticks", np.int64), ("release_ticks", np.int64),
    ("answer_promptly", np.bool_), ("kick_until", np.int64), ("max_message_bytes", np.int64), ("max_ticks", np.int64),
])  # fmt: skip
"""The session's limits and rates as ``compiled_inputs.run_handle_poses`` takes them (one element)."""

SLOT = np.dtype([
    ("last_seq", np.uint64), ("has_seq", np.bool_), ("accepted", np.int64), ("status", np.int64),
    ("last_input_tick", np.int64), ("has_input_tick", np.bool_), ("needs_anchor", np.bool_), ("has_raw", np.bool_),
    ("last_client_time_ns", np.int64), ("last_receive_time_ns", np.int64), ("answer_pending", np.bool_),
    ("wrench_every_ticks", np.int64), ("tokens", np.float64), ("bucket_tick", np.int64), ("bucket_time_ns", np.int64), ("last_appended_ns", np.int64),
    ("raw_T", np.float64, (4, 4)), ("raw_quat", np.float64, (4,)), ("raw_time", np.float64),
    ("velocity", np.float64, (3,)), ("omega", np.float64, (3,)), ("grip", np.float64, (4, 4)),
])  # fmt: skip
"""One trainee's input state as ``compiled_inputs.run_handle_poses`` reads and updates it (the session
core's ``_TraineeSlot`` fields; ``has_*`` say whether the optional field before is set; ``last_appended_ns``
is the newest receive time in the rate window; ``wrench_every_ticks`` is the trainee's periodic WrenchOut
period, its Join's grant or the session's default)."""

STRETCH = np.dtype([("tick", np.int64), ("ticks", np.int64)])
"""A stretch of ticks with one set of handle commands: its first tick and how many."""

WRENCH_ROW = np.dtype([
    ("slot", np.int64), ("tick", np.int64), ("trace_row", np.int64), ("seq", np.uint64), ("client_time_ns", np.int64),
    ("status", np.int64),
])  # fmt: skip
"""A WrenchOut due: whose, at which tick, the trace row of its tick, the pose it answers, the trainee's status."""

STATE_ROW = np.dtype([("tick", np.int64), ("stretch", np.int64)])
"""A SessionState due: its tick and the stretch whose end state it shows."""


# ---- the numba accessors, generated --------------------------------------------------------------

GENERATED = Path(__file__).with_name("layout_accessors.py")


def _expr(shape: tuple[Dim, ...]) -> str:
    return " * ".join(str(d) for d in shape) if shape else "1"


def _tuple(shape: tuple[Dim, ...]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def accessor_source() -> str:
    """The source of :mod:`cocarry.server.layout_accessors` for :data:`RECORDS`."""
    lines = [
        '"""Generated by ``python -m cocarry.server.layout`` from :mod:`cocarry.server.layout`. Do not edit:',
        'change the table there and regenerate (``tests/test_layout.py`` fails on any difference)."""',
        "",
        "# fmt: off",
        "# ruff: noqa",
        "from collections import namedtuple",
        "",
        "from numba import njit",
        "",
    ]
    for rec in RECORDS:
        up = rec.name.upper()
        names = [p.name for p in rec.parts]
        lines.append(f"{rec.name.title().replace('_', '')}Views = namedtuple({rec.name.title().replace('_', '') + 'Views'!r}, {names!r})")
        lines.append(f'"""{rec.doc}"""')
        lines.append("")
        for p in rec.parts:
            if isinstance(p, Stack):
                for i, m in enumerate(p.members):
                    lines.append(f"{up}_{m.upper()} = {i}  # {rec.name}.{p.name}[{i}]")
        lines.append("")
        lines.append("")
        lines.append('@njit(cache=True, inline="always")')
        lines.append(f"def {rec.name}_size(n, nj):  # noqa: ARG001")
        terms = []
        for p in rec.parts:
            k = _expr(p.shape)
            terms.append(f"{len(p.members)} * {k}" if isinstance(p, Stack) else k)
        lines.append(f'    """Float64 values in a {rec.name} record."""')
        lines.append(f"    return {' + '.join(terms)}")
        lines.append("")
        lines.append("")
        lines.append('@njit(cache=True, inline="always")')
        lines.append(f"def {rec.name}_views(buf, n, nj):  # noqa: ARG001")
        lines.append(f'    """Named views of a flat {rec.name} record (:data:`cocarry.server.layout.{up}`)."""')
        lines.append("    o = 0")
        for p in rec.parts:
            k = _expr(p.shape)
            if isinstance(p, Stack):
                total = f"{len(p.members)} * {k}"
                shape = _tuple((len(p.members), *p.shape))
            else:
                total = k
                shape = _tuple(p.shape) if p.shape else None
            if shape is None:
                lines.append(f"    {p.name} = buf[o : o + 1]")
            else:
                lines.append(f"    {p.name} = buf[o : o + {total}].reshape({shape})")
            lines.append(f"    o += {total}")
        lines.append(f"    return {rec.name.title().replace('_', '')}Views({', '.join(names)})")
        lines.append("")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check``, compare) :mod:`cocarry.server.layout_accessors`."""
    args = sys.argv[1:] if argv is None else argv
    source = accessor_source()
    if "--check" in args:
        same = GENERATED.is_file() and GENERATED.read_text() == source
        print(f"{GENERATED.name}: {'up to date' if same else 'stale: run python -m cocarry.server.layout'}")
        return 0 if same else 1
    GENERATED.write_text(source)
    print(f"wrote {GENERATED}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
