"""Compiled dynamics of the virtual robot's serial chain (numba), held equal to Pinocchio by the tests.

Pinocchio builds the model (:func:`cocarry.server.robot.build_model`) and stays the
reference; :class:`ChainArrays` reads that model into plain arrays and the kernels
here redo its algorithms in one compiled call, so a whole session step runs without
leaving compiled code (a Pinocchio call from Python costs 2–3 µs; the step needs
five per robot). Scope: a serial chain whose joints are prismatic or revolute about
a principal axis of their frame, placed by translations only — the 3P3R robot.

Algorithms (Featherstone, *Rigid Body Dynamics Algorithms*, ch. 5; motion vectors
``[v, ω]``, forces ``[f, τ]``, each in its body's frame, Pinocchio's LOCAL):

* :func:`InverseDynamics` — RNEA, ``τ = M(q) q̈ + c(q, q̇) + g(q)`` with the armature
  (reflected rotor inertia) on the diagonal, as Pinocchio's ``rnea``.
* :func:`InverseDynamicsRate` — ``τ`` and its time derivative along a trajectory,
  ``τ̇ = ∂τ/∂q q̇ + ∂τ/∂v q̈ + M q⃛``, in the same RNEA pass: every velocity, acceleration
  and force is carried beside its time derivative (forward mode, by hand), so ``τ̇`` is
  exact to rounding with no finite difference. This is the one directional derivative
  the inverse system needs, in place of the two 6×6 partials Pinocchio's
  ``computeRNEADerivatives`` returns.
* :func:`MassMatrix` — CRBA, ``M(q)`` + armature (Pinocchio's ``crba``).
* :func:`ForwardDynamics` — ``q̈ = M⁻¹(τ − c − g)`` by the Articulated-Body Algorithm
  (ch. 7), O(n) with no matrix to factorise, armature in ``D_i = Sᵀ I^A S + armature``: Pinocchio's ``aba``.
* :func:`FrameJacobian` / :func:`FrameJacobianRate` — the body Jacobian of the end
  frame (Pinocchio's ``computeFrameJacobian(..., LOCAL)``) and its time derivative
  ``dJ/dt`` (``getFrameJacobianTimeVariation(..., LOCAL)``), analytic.

The hot kernels keep 3-vectors in tuples (registers, not workspace traffic), compute
each joint's cos/sin once per pass, and take a turn about a principal axis as the
two-component rotation it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
import pinocchio as pin
from numba import njit

PRISMATIC, REVOLUTE = 0, 1

_JOINT_KINDS = {
    "JointModelPX": (PRISMATIC, 0), "JointModelPY": (PRISMATIC, 1), "JointModelPZ": (PRISMATIC, 2),
    "JointModelRX": (REVOLUTE, 0), "JointModelRY": (REVOLUTE, 1), "JointModelRZ": (REVOLUTE, 2),
}  # fmt: skip



@dataclass(frozen=True)
class ChainArrays:
    """A serial chain as arrays the kernels take (joint i's parent is joint i − 1).

    ``placement[i]``: origin of joint i's frame in its parent's (no rotation);
    ``mass``, ``com`` (in the joint frame) and ``inertia`` (3×3 about the CoM) per body;
    ``armature``: reflected rotor inertia per joint; ``ee_offset``: the end frame in the
    last joint's frame; ``gravity``: linear gravity of the base frame.
    """

    kind: np.ndarray  # (n,) int64: PRISMATIC | REVOLUTE
    axis: np.ndarray  # (n,) int64: 0 x, 1 y, 2 z
    placement: np.ndarray  # (n, 3)
    mass: np.ndarray  # (n,)
    com: np.ndarray  # (n, 3)
    inertia: np.ndarray  # (n, 3, 3)
    armature: np.ndarray  # (n,)
    ee_offset: np.ndarray  # (3,)
    gravity: np.ndarray  # (3,)

    @classmethod
    def from_pinocchio(cls, model: pin.Model, frame: str) -> "ChainArrays":
        """Read a Pinocchio model (a chain of 1-DOF principal-axis joints) and its end frame.

        >>> from cocarry.server.config import RobotConfig
        >>> from cocarry.server.robot import build_model
        >>> ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee").kind.tolist()
        [0, 0, 0, 1, 1, 1]
        """
        kinds, axes = [], []
        for i in range(1, model.njoints):
            name = model.joints[i].shortname()
            if name not in _JOINT_KINDS or model.parents[i] != i - 1:
                raise ValueError(f"joint {model.names[i]!r} ({name}): ChainArrays takes a chain of PX..RZ joints")
            if not np.array_equal(model.jointPlacements[i].rotation, np.eye(3)):
                raise ValueError(f"joint {model.names[i]!r}: placements must be translations only")
            kind, axis = _JOINT_KINDS[name]
            kinds.append(kind)
            axes.append(axis)
        f = model.frames[model.getFrameId(frame)]
        if f.parentJoint != model.njoints - 1 or not np.array_equal(f.placement.rotation, np.eye(3)):
            raise ValueError(f"frame {frame!r} must sit on the last joint, translated only")
        bodies = [model.inertias[i] for i in range(1, model.njoints)]
        return cls(
            kind=np.array(kinds, dtype=np.int64),
            axis=np.array(axes, dtype=np.int64),
            placement=np.array([model.jointPlacements[i].translation for i in range(1, model.njoints)]),
            mass=np.array([b.mass for b in bodies]),
            com=np.array([b.lever for b in bodies]),
            inertia=np.array([b.inertia for b in bodies]),
            armature=np.array(model.armature, dtype=float),
            ee_offset=np.array(f.placement.translation),
            gravity=np.array(model.gravity.linear),
        )

    def args(self) -> tuple[np.ndarray, ...]:
        """The arrays in the kernels' argument order."""
        return (self.kind, self.axis, self.placement, self.mass, self.com, self.inertia, self.armature, self.ee_offset, self.gravity)


# ---- 3-vectors as tuples (numba keeps them in registers), spatial vectors as (linear, angular) pairs
# A numba call that passes arrays costs two reference counts per array (numba cannot prune them
# across a call), ~1.5 µs a robot a tick here; so whatever takes arrays, the passes and the
# ``*_into`` entry points included, is inlined by numba into its caller (``session_ticks``). The
# pure tuple helpers stay plain functions: LLVM inlines them, and numba-level inlining of them all
# would triple the compile time.


# (whole-index reads and writes: a row view would cost a reference count per use)


@njit(cache=True, inline="always")
def _get(a, i, o):  # noqa: ANN001, ANN202
    """a[i, o : o + 3] as a tuple."""
    return (a[i, o], a[i, o + 1], a[i, o + 2])


@njit(cache=True, inline="always")
def _put(a, i, o, x):  # noqa: ANN001, ANN202
    a[i, o], a[i, o + 1], a[i, o + 2] = x[0], x[1], x[2]


@njit(cache=True, inline="always")
def _sget(a, i, o):  # noqa: ANN001, ANN202
    """The spatial vector a[i, o : o + 6]."""
    return _get(a, i, o), _get(a, i, o + 3)


@njit(cache=True, inline="always")
def _sput(a, i, o, X):  # noqa: ANN001, ANN202
    _put(a, i, o, X[0])
    _put(a, i, o + 3, X[1])


@njit(cache=True)
def _add(a, b):  # noqa: ANN001, ANN202
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True)
def _sub(a, b):  # noqa: ANN001, ANN202
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True)
def _scale(x, a):  # noqa: ANN001, ANN202
    return (x * a[0], x * a[1], x * a[2])


@njit(cache=True)
def _dot(a, b):  # noqa: ANN001, ANN202
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _cross(a, b):  # noqa: ANN001, ANN202
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _mat_vec(A, i, x):  # noqa: ANN001, ANN202
    """A[i] x."""
    return (
        A[i, 0, 0] * x[0] + A[i, 0, 1] * x[1] + A[i, 0, 2] * x[2],
        A[i, 1, 0] * x[0] + A[i, 1, 1] * x[1] + A[i, 1, 2] * x[2],
        A[i, 2, 0] * x[0] + A[i, 2, 1] * x[1] + A[i, 2, 2] * x[2],
    )


@njit(cache=True)
def _axis(k, x):  # noqa: ANN001, ANN202
    """x e_k."""
    if k == 0:
        return (x, 0.0, 0.0)
    if k == 1:
        return (0.0, x, 0.0)
    return (0.0, 0.0, x)


@njit(cache=True)
def _component(x, k):  # noqa: ANN001, ANN202
    """x[k], without a run-time tuple index (and its bounds check)."""
    if k == 0:
        return x[0]
    if k == 1:
        return x[1]
    return x[2]


@njit(cache=True)
def _rot(k, c, s, x):  # noqa: ANN001, ANN202
    """R x for R the turn (cos, sin) = (c, s) about axis k; (c, −s) gives Rᵀ x."""
    if k == 0:
        return (x[0], c * x[1] - s * x[2], s * x[1] + c * x[2])
    if k == 1:
        return (c * x[0] + s * x[2], x[1], c * x[2] - s * x[0])
    return (c * x[0] - s * x[1], s * x[0] + c * x[1], x[2])


@njit(cache=True)
def _sadd(x, y):  # noqa: ANN001, ANN202
    return _add(x[0], y[0]), _add(x[1], y[1])


@njit(cache=True, inline="always")
def _joint(kind, k, placement, i, q):  # noqa: ANN001, ANN202
    """(c, s, p): joint i's turn about axis k ((1, 0) if prismatic) and its origin in the parent."""
    p = _get(placement, i, 0)
    if kind == PRISMATIC:
        return 1.0, 0.0, _add(p, _axis(k, q))
    return math.cos(q), math.sin(q), p


@njit(cache=True)
def _motion(kind, k, x):  # noqa: ANN001, ANN202
    """S x: the joint's motion subspace times x."""
    zero = (0.0, 0.0, 0.0)
    if kind == PRISMATIC:
        return _axis(k, x), zero
    return zero, _axis(k, x)


@njit(cache=True)
def _along(kind, k, F):  # noqa: ANN001, ANN202
    """Sᵀ F: the joint's component of a force (or of a motion, the same index)."""
    return _component(F[0] if kind == PRISMATIC else F[1], k)


@njit(cache=True)
def _to_child(kind, k, c, s, p, V):  # noqa: ANN001, ANN202
    """X V = [Rᵀ (v + ω × p), Rᵀ ω]: a motion in the parent's frame seen in the child's."""
    v = _add(V[0], _cross(V[1], p))
    if kind == PRISMATIC:  # R = 1
        return v, V[1]
    return _rot(k, c, -s, v), _rot(k, c, -s, V[1])


@njit(cache=True)
def _to_parent(kind, k, c, s, p, F):  # noqa: ANN001, ANN202
    """Xᵀ F = [R f, R τ + p × R f]: a force in the child's frame seen in the parent's."""
    if kind == PRISMATIC:
        return F[0], _add(F[1], _cross(p, F[0]))
    f = _rot(k, c, s, F[0])
    return f, _add(_rot(k, c, s, F[1]), _cross(p, f))


@njit(cache=True)
def _cross_motion(V, X):  # noqa: ANN001, ANN202
    """[v, ω] ×m [x, y] = [ω × x + v × y, ω × y]."""
    return _add(_cross(V[1], X[0]), _cross(V[0], X[1])), _cross(V[1], X[1])


@njit(cache=True)
def _cross_force(V, F):  # noqa: ANN001, ANN202
    """[v, ω] ×f [f, τ] = [ω × f, ω × τ + v × f]."""
    return _cross(V[1], F[0]), _add(_cross(V[1], F[1]), _cross(V[0], F[0]))


@njit(cache=True)
def _cross_axis(x, k, a):  # noqa: ANN001, ANN202
    """x × (a e_k), without the multiplications by zero."""
    if k == 0:
        return (0.0, x[2] * a, -x[1] * a)
    if k == 1:
        return (-x[2] * a, 0.0, x[0] * a)
    return (x[1] * a, -x[0] * a, 0.0)


@njit(cache=True)
def _cross_motion_joint(kind, k, V, x):  # noqa: ANN001, ANN202
    """V ×m S x: [ω × e_k x, 0] (prismatic) or [v × e_k x, ω × e_k x] (revolute)."""
    if kind == PRISMATIC:
        return _cross_axis(V[1], k, x), (0.0, 0.0, 0.0)
    return _cross_axis(V[0], k, x), _cross_axis(V[1], k, x)


@njit(cache=True)
def _joint_cross_force(kind, k, x, F):  # noqa: ANN001, ANN202
    """S x ×f F: [0, e_k x × f] (prismatic) or [e_k x × f, e_k x × τ] (revolute)."""
    if kind == PRISMATIC:
        return (0.0, 0.0, 0.0), _cross_axis(F[0], k, -x)
    return _cross_axis(F[0], k, -x), _cross_axis(F[1], k, -x)


@njit(cache=True, inline="always")
def _inertia_times(m, c, inertia, i, X):  # noqa: ANN001, ANN202
    """I X for body i (m, CoM c, I_c = inertia[i] about the CoM): [m (x + y × c), I_c y + c × m (x + y × c)]."""
    h = _scale(m, _add(X[0], _cross(X[1], c)))
    return h, _add(_mat_vec(inertia, i, X[1]), _cross(c, h))


# per-joint rows of the workspace: the joint (c, s, p), then two spatial vectors and the ABA's U, D, u
_C, _S, _P, _X1, _X2, _U, _D, _UU = 0, 1, 2, 5, 11, 17, 23, 24
_ROW = 25


@njit(cache=True)
def Workspace(n, dtype):  # noqa: ANN001, ANN201, N802
    """Scratch for the ``*_into`` kernels, allocated once and reused across calls and ticks: one
    row of 25 per joint. Real whatever ``dtype`` asks (the rate passes once took a complex step,
    and callers may still ask for complex128)."""
    return np.zeros((n, _ROW))


# ---- RNEA and its time derivative ----------------------------------------------------------


@njit(cache=True, inline="always")
def _rnea_rate(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, rows, tau, rate):  # noqa: ANN001, ANN202
    """RNEA into ``tau`` and, carried beside every quantity, its time derivative into ``rate``.

    Forward: V = X V_p + S q̇, A = X A_p + S q̈ + V × S q̇ (A = dV/dt in body coordinates), and
    Ȧ = X Ȧ_p + (X A_p + A) × S q̇ + V × S q̈ + S q⃛, from Ẋ = −(S q̇)× X; F = I A + V ×f I V,
    Ḟ = I Ȧ + A ×f I V + V ×f I A. Backward: F_p += Xᵀ F, Ḟ_p += Xᵀ (Ḟ + S q̇ ×f F).
    """
    n = q.shape[0]
    zero = (0.0, 0.0, 0.0)
    V = (zero, zero)
    A = ((-gravity[0], -gravity[1], -gravity[2]), zero)  # gravity as an upward acceleration of the base
    Ad = (zero, zero)
    for i in range(n):
        kd, k = kind[i], axis[i]
        c, s, p = _joint(kd, k, placement, i, q[i])
        XA = _to_child(kd, k, c, s, p, A)
        V = _sadd(_to_child(kd, k, c, s, p, V), _motion(kd, k, qd[i]))
        A = _sadd(_sadd(XA, _motion(kd, k, qdd[i])), _cross_motion_joint(kd, k, V, qd[i]))
        Ad = _sadd(
            _sadd(_to_child(kd, k, c, s, p, Ad), _cross_motion_joint(kd, k, _sadd(XA, A), qd[i])),
            _sadd(_cross_motion_joint(kd, k, V, qdd[i]), _motion(kd, k, qddd[i])),
        )
        m, cm = mass[i], _get(com, i, 0)
        IV, IA = _inertia_times(m, cm, inertia, i, V), _inertia_times(m, cm, inertia, i, A)
        F = _sadd(IA, _cross_force(V, IV))
        Fd = _sadd(_inertia_times(m, cm, inertia, i, Ad), _sadd(_cross_force(A, IV), _cross_force(V, IA)))
        rows[i, _C], rows[i, _S] = c, s
        _put(rows, i, _P, p)
        _sput(rows, i, _X1, F)
        _sput(rows, i, _X2, Fd)
    F_child, Fd_child = (zero, zero), (zero, zero)  # the child's force, already in this joint's frame
    for i in range(n - 1, -1, -1):
        kd, k = kind[i], axis[i]
        F = _sadd(_sget(rows, i, _X1), F_child)
        Fd = _sadd(_sget(rows, i, _X2), Fd_child)
        tau[i] = _along(kd, k, F) + armature[i] * qdd[i]
        rate[i] = _along(kd, k, Fd) + armature[i] * qddd[i]
        c, s, p = rows[i, _C], rows[i, _S], _get(rows, i, _P)
        F_child = _to_parent(kd, k, c, s, p, F)
        Fd_child = _to_parent(kd, k, c, s, p, _sadd(Fd, _joint_cross_force(kd, k, qd[i], F)))


@njit(cache=True)
def InverseDynamics(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q, qd, qdd):  # noqa: ANN001, ANN201, N802
    """τ = M(q) q̈ + c(q, q̇) + g(q), armature included (Pinocchio's ``rnea``).

    >>> import numpy as np
    >>> from cocarry.server.config import RobotConfig
    >>> from cocarry.server.robot import build_model
    >>> chain = ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee")
    >>> InverseDynamics(*chain.args(), np.zeros(6), np.zeros(6), np.eye(6)[0]).round(4).tolist()[:3]  # 21 kg on x
    [21.0, 0.0, 0.0]
    """
    n = q.shape[0]
    tau, rate = np.empty(n), np.empty(n)
    _rnea_rate(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, np.zeros(n), Workspace(n, np.float64), tau, rate)
    return tau


@njit(cache=True, inline="always")
def rnea_rate_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, cws, tau, rate):  # noqa: ANN001, ANN201
    """:func:`InverseDynamicsRate` into ``tau`` and ``rate``, with a :func:`Workspace` ``cws``."""
    _rnea_rate(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, cws, tau, rate)


@njit(cache=True)
def InverseDynamicsRate(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q, qd, qdd, qddd):  # noqa: ANN001, ANN201, N802
    """(τ, τ̇) along the trajectory through (q, q̇, q̈) with jerk q⃛: τ̇ = ∂τ/∂q q̇ + ∂τ/∂v q̈ + M q⃛.

    >>> import numpy as np
    >>> from cocarry.server.config import RobotConfig
    >>> from cocarry.server.robot import build_model
    >>> chain = ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee")
    >>> tau, rate = InverseDynamicsRate(*chain.args(), np.zeros(6), np.zeros(6), np.zeros(6), np.eye(6)[1])
    >>> rate.round(4).tolist()[:3]  # at rest τ̇ = M q⃛: the y stage carries 13 kg
    [0.0, 13.0, 0.0]
    """
    n = q.shape[0]
    tau, rate = np.empty(n), np.empty(n)
    rnea_rate_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, Workspace(n, np.float64), tau, rate)
    return tau, rate


# ---- CRBA (the mass matrix, a reference; forward dynamics takes the ABA) ----------------------


@njit(cache=True)
def _kinematics(kind, axis, placement, q, R, p):  # noqa: ANN001, ANN202
    """R[i], p[i]: joint i's frame (rotation, origin) in its parent's, written in place."""
    for i in range(q.shape[0]):
        for r in range(3):
            p[i, r] = placement[i, r]
            for c in range(3):
                R[i, r, c] = 0.0
        k = axis[i]
        if kind[i] == PRISMATIC:
            R[i, 0, 0] = R[i, 1, 1] = R[i, 2, 2] = 1.0
            p[i, k] += q[i]
            continue
        c, s = math.cos(q[i]), math.sin(q[i])
        a, b = (k + 1) % 3, (k + 2) % 3  # the plane the joint turns
        R[i, k, k] = 1.0
        R[i, a, a] = c
        R[i, b, b] = c
        R[i, a, b] = -s
        R[i, b, a] = s


@njit(cache=True)
def _crba(kind, axis, mass, com, inertia, armature, R, p, ws, Ic, M):  # noqa: ANN001, ANN202
    """M(q) + armature into ``M`` by composite rigid bodies, from the kinematics R, p of ``q``.

    A composite inertia is (m, h = m c, I_o about the frame origin), acting as
    I [x, y] = [m x + y × h, I_o y + h × x]; moving it to the parent frame:
    h' = R h + m p, I_o' = R I_o Rᵀ + 2 (p·Rh) E − Rh pᵀ − p Rhᵀ + m ((p·p) E − p pᵀ).
    """
    n = mass.shape[0]
    ch = ws[12 : 12 + n]
    ms = ws[12 + n : 12 + 2 * n, 0]  # composite masses
    rh, t1, fl, fa, t2 = ws[1], ws[2], ws[3], ws[4], ws[5]
    for i in range(n):
        m = mass[i]
        ms[i] = m
        cc = com[i, 0] * com[i, 0] + com[i, 1] * com[i, 1] + com[i, 2] * com[i, 2]
        for r in range(3):
            ch[i, r] = m * com[i, r]
            for c in range(3):
                Ic[i, r, c] = inertia[i, r, c] - m * com[i, r] * com[i, c]
            Ic[i, r, r] += m * cc
    for i in range(n - 1, 0, -1):
        m = ms[i]
        prismatic = kind[i] == PRISMATIC  # R = I
        for r in range(3):
            rh[r] = ch[i, r] if prismatic else R[i, r, 0] * ch[i, 0] + R[i, r, 1] * ch[i, 1] + R[i, r, 2] * ch[i, 2]
        pr = p[i, 0] * rh[0] + p[i, 1] * rh[1] + p[i, 2] * rh[2]
        pp = p[i, 0] * p[i, 0] + p[i, 1] * p[i, 1] + p[i, 2] * p[i, 2]
        ms[i - 1] += m
        for r in range(3):
            ch[i - 1, r] += rh[r] + m * p[i, r]
            for c in range(3):
                if prismatic:
                    rir = Ic[i, r, c]
                else:
                    rir = 0.0
                    for s in range(3):
                        rir += R[i, r, s] * (Ic[i, s, 0] * R[i, c, 0] + Ic[i, s, 1] * R[i, c, 1] + Ic[i, s, 2] * R[i, c, 2])
                Ic[i - 1, r, c] += rir - rh[r] * p[i, c] - p[i, r] * rh[c] - m * p[i, r] * p[i, c]
            Ic[i - 1, r, r] += 2.0 * pr + m * pp
    for i in range(n):
        k = axis[i]
        for r in range(3):
            t1[r] = 0.0
        t1[k] = 1.0
        if kind[i] == PRISMATIC:  # F = I_c S = [m e, h × e]
            for r in range(3):
                fl[r] = ms[i] * t1[r]
            fa[0], fa[1], fa[2] = _cross(ch[i], t1)
        else:  # F = [e × h, I_o e]
            fl[0], fl[1], fl[2] = _cross(t1, ch[i])
            for r in range(3):
                fa[r] = Ic[i, r, k]
        M[i, i] = (fl[k] if kind[i] == PRISMATIC else fa[k]) + armature[i]
        for j in range(i, 0, -1):  # F to the parent: f = R f, τ = R τ + p × (R f)
            for r in range(3):
                t1[r] = R[j, r, 0] * fl[0] + R[j, r, 1] * fl[1] + R[j, r, 2] * fl[2]
                t2[r] = R[j, r, 0] * fa[0] + R[j, r, 1] * fa[1] + R[j, r, 2] * fa[2]
            fa[0], fa[1], fa[2] = _cross(p[j], t1)
            for r in range(3):
                fl[r] = t1[r]
                fa[r] += t2[r]
            kj = axis[j - 1]
            M[i, j - 1] = M[j - 1, i] = fl[kj] if kind[j - 1] == PRISMATIC else fa[kj]



@njit(cache=True)
def MassMatrix(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q):  # noqa: ANN001, ANN201, N802
    """M(q) + armature (Pinocchio's ``crba``, both triangles).

    >>> import numpy as np
    >>> from cocarry.server.config import RobotConfig
    >>> from cocarry.server.robot import build_model
    >>> chain = ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee")
    >>> np.diag(MassMatrix(*chain.args(), np.zeros(6)))[:3].round(4).tolist()  # kg moved by each stage
    [21.0, 13.0, 7.0]
    """
    n = q.shape[0]
    R, p, ws, Ic = np.zeros((n, 3, 3)), np.zeros((n, 3)), np.zeros((12 + 2 * n, 3)), np.zeros((n, 3, 3))
    _kinematics(kind, axis, placement, q, R, p)
    M = np.empty((n, n))
    _crba(kind, axis, mass, com, inertia, armature, R, p, ws, Ic, M)
    return M


@njit(cache=True)
def cholesky_solve_into(A, b, L, x):  # noqa: ANN001, ANN201
    """x with A x = b for a symmetric positive-definite A (A = L Lᵀ; L is scratch)."""
    n = b.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    for i in range(n):  # L y = b (y kept in x)
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ x = y
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@njit(cache=True)
def CholeskySolve(A, b):  # noqa: ANN001, ANN201, N802
    """x with A x = b for a symmetric positive-definite A.

    >>> import numpy as np
    >>> CholeskySolve(np.array([[4.0, 2.0], [2.0, 3.0]]), np.array([2.0, 5.0])).round(12).tolist()
    [-0.5, 2.0]
    """
    x = np.empty(b.shape[0])
    cholesky_solve_into(A, b, np.zeros((b.shape[0], b.shape[0])), x)
    return x


# ---- forward dynamics ---------------------------------------------------------------------


# 3×3 matrices as tuples of rows; a 6×6 inertia as its blocks [[A, B], [Bᵀ, C]] ([linear, angular])


@njit(cache=True)
def _mt(M):  # noqa: ANN001, ANN202
    return (M[0][0], M[1][0], M[2][0]), (M[0][1], M[1][1], M[2][1]), (M[0][2], M[1][2], M[2][2])


@njit(cache=True)
def _madd(M, N):  # noqa: ANN001, ANN202
    return _add(M[0], N[0]), _add(M[1], N[1]), _add(M[2], N[2])


@njit(cache=True)
def _column(M, k):  # noqa: ANN001, ANN202
    return _component(M[0], k), _component(M[1], k), _component(M[2], k)


@njit(cache=True)
def _mv(M, x):  # noqa: ANN001, ANN202
    return _dot(M[0], x), _dot(M[1], x), _dot(M[2], x)


@njit(cache=True)
def _less_outer(M, x, y, a):  # noqa: ANN001, ANN202
    """M − a x yᵀ."""
    return _sub(M[0], _scale(a * x[0], y)), _sub(M[1], _scale(a * x[1], y)), _sub(M[2], _scale(a * x[2], y))


@njit(cache=True)
def _cross_rows(p, M):  # noqa: ANN001, ANN202
    """The rows of M each crossed by p: (p × m_r)_r, i.e. −M p×."""
    return _cross(p, M[0]), _cross(p, M[1]), _cross(p, M[2])


@njit(cache=True)
def _turn(k, c, s, M):  # noqa: ANN001, ANN202
    """R M Rᵀ: R on every row gives M Rᵀ; transposed, R Mᵀ; again, R Mᵀ Rᵀ = (R M Rᵀ)ᵀ."""
    RMt = _mt((_rot(k, c, s, M[0]), _rot(k, c, s, M[1]), _rot(k, c, s, M[2])))
    return _mt((_rot(k, c, s, RMt[0]), _rot(k, c, s, RMt[1]), _rot(k, c, s, RMt[2])))


@njit(cache=True, inline="always")
def _body_inertia(m, c, inertia, i):  # noqa: ANN001, ANN202
    """Body i's blocks about its frame origin: A = m 1, B = −m c×, C = I_c + m ((c·c) 1 − c cᵀ)."""
    x, y, z = c
    A = (m, 0.0, 0.0), (0.0, m, 0.0), (0.0, 0.0, m)
    B = (0.0, m * z, -m * y), (-m * z, 0.0, m * x), (m * y, -m * x, 0.0)
    Ic = (inertia[i, 0, 0], inertia[i, 0, 1], inertia[i, 0, 2]), (inertia[i, 1, 0], inertia[i, 1, 1], inertia[i, 1, 2]), (
        inertia[i, 2, 0], inertia[i, 2, 1], inertia[i, 2, 2])
    C = _less_outer(Ic, c, c, m)
    mcc = m * _dot(c, c)
    C = (C[0][0] + mcc, C[0][1], C[0][2]), (C[1][0], C[1][1] + mcc, C[1][2]), (C[2][0], C[2][1], C[2][2] + mcc)
    return A, B, C


@njit(cache=True, inline="always")
def _aba(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, rows, qdd):  # noqa: ANN001, ANN202
    """q̈ by the Articulated-Body Algorithm (Featherstone ch. 7, Pinocchio's ``aba``) into ``qdd``.

    Forward: V = X V_p + S q̇, bias acceleration c = V × S q̇, bias force p = V ×f I V.
    Backward: I^A = I + the child's share, U = I^A S, D = Sᵀ U + armature, u = τ − Sᵀ p^A;
    the parent's share is Xᵀ I^a X and Xᵀ (p^A + I^a c + U u/D) with I^a = I^A − U Uᵀ/D.
    Forward: A = X A_p + c, q̈ = (u − Uᵀ A)/D, A += S q̈. The shares pass between joints as
    tuples (registers): Xᵀ I X = T (R₆ I R₆ᵀ) Tᵀ with R₆ = diag(R, R), T = [[1, 0], [p×, 1]].
    """
    n = q.shape[0]
    zero = (0.0, 0.0, 0.0)
    V = (zero, zero)
    for i in range(n):
        kd, k = kind[i], axis[i]
        c, s, p = _joint(kd, k, placement, i, q[i])
        V = _sadd(_to_child(kd, k, c, s, p, V), _motion(kd, k, qd[i]))
        rows[i, _C], rows[i, _S] = c, s
        _put(rows, i, _P, p)
        _sput(rows, i, _X1, _cross_motion_joint(kd, k, V, qd[i]))
        _sput(rows, i, _X2, _cross_force(V, _inertia_times(mass[i], _get(com, i, 0), inertia, i, V)))
    Z = (zero, zero, zero)
    Ac, Bc, Cc, pc = Z, Z, Z, (zero, zero)  # the child's share, in this joint's frame
    for i in range(n - 1, -1, -1):
        kd, k = kind[i], axis[i]
        A, B, C = _body_inertia(mass[i], _get(com, i, 0), inertia, i)
        A, B, C = _madd(A, Ac), _madd(B, Bc), _madd(C, Cc)
        pA = _sadd(_sget(rows, i, _X2), pc)
        if kd == PRISMATIC:  # U = I^A S: column k of [[A], [Bᵀ]]
            U = (_column(A, k), _component(B, k))
            D = _component(U[0], k) + armature[i]
        else:  # column k of [[B], [C]]
            U = (_column(B, k), _column(C, k))
            D = _component(U[1], k) + armature[i]
        u = tau[i] - _along(kd, k, pA)
        _sput(rows, i, _U, U)
        rows[i, _D], rows[i, _UU] = D, u
        if i == 0:
            break
        inv_D = 1.0 / D
        A, B, C = _less_outer(A, U[0], U[0], inv_D), _less_outer(B, U[0], U[1], inv_D), _less_outer(C, U[1], U[1], inv_D)
        cb = _sget(rows, i, _X1)
        pa = (
            _add(_add(_mv(A, cb[0]), _mv(B, cb[1])), _scale(u * inv_D, U[0])),
            _add(_add(_mv(_mt(B), cb[0]), _mv(C, cb[1])), _scale(u * inv_D, U[1])),
        )
        c, s, p = rows[i, _C], rows[i, _S], _get(rows, i, _P)
        pc = _to_parent(kd, k, c, s, p, _sadd(pA, pa))
        if kd != PRISMATIC:
            A, B, C = _turn(k, c, s, A), _turn(k, c, s, B), _turn(k, c, s, C)
        H = _cross_rows(p, A)  # −A p×
        G = _cross_rows(p, _mt(B))  # −Bᵀ p×
        Ac, Bc, Cc = A, _madd(B, H), _madd(_madd(C, _madd(G, _mt(G))), _mt(_cross_rows(p, _mt(H))))
    A = ((-gravity[0], -gravity[1], -gravity[2]), zero)  # gravity as an upward acceleration of the base
    for i in range(n):
        kd, k = kind[i], axis[i]
        A = _sadd(_to_child(kd, k, rows[i, _C], rows[i, _S], _get(rows, i, _P), A), _sget(rows, i, _X1))
        U = _sget(rows, i, _U)
        qdd[i] = (rows[i, _UU] - _dot(U[0], A[0]) - _dot(U[1], A[1])) / rows[i, _D]
        A = _sadd(A, _motion(kd, k, qdd[i]))


@njit(cache=True, inline="always")
def forward_dynamics_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, fws, M, L, qdd):  # noqa: ANN001, ANN201
    """:func:`ForwardDynamics` into ``qdd``, with a :func:`Workspace` ``fws`` (M, L: unused, kept for callers)."""
    _aba(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, fws, qdd)


@njit(cache=True)
def ForwardDynamics(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q, qd, tau):  # noqa: ANN001, ANN201, N802
    """q̈ = M(q)⁻¹ (τ − c(q, q̇) − g(q)), armature included (Pinocchio's ``aba``).

    >>> import numpy as np
    >>> from cocarry.server.config import RobotConfig
    >>> from cocarry.server.robot import build_model
    >>> chain = ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee")
    >>> tau = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    >>> qdd = ForwardDynamics(*chain.args(), np.zeros(6), np.zeros(6), tau)  # at rest: M q̈ = τ
    >>> np.allclose(MassMatrix(*chain.args(), np.zeros(6)) @ qdd, tau)
    True
    """
    n = q.shape[0]
    qdd = np.empty(n)
    _aba(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, Workspace(n, np.float64), qdd)
    return qdd


# ---- the end frame's Jacobian and its rate --------------------------------------------------


@njit(cache=True)
def _in_frame(ex, ey, ez, x):  # noqa: ANN001, ANN202
    """Rᵀ x for the frame R = [ex ey ez]: a base-frame vector in the frame's coordinates."""
    return _dot(ex, x), _dot(ey, x), _dot(ez, x)


@njit(cache=True, inline="always")
def _jacobian_rate(kind, axis, placement, ee_offset, q, qd, rows, J, Jdot):  # noqa: ANN001, ANN202
    """J_b and dJ_b/dt of the end frame into J, Jdot (6, n), through the base frame.

    Column j at the end point p_e: [u × (p_e − o_j); u] (revolute) or [u; 0] (prismatic), u the
    joint axis; its rate from u̇ = ω_j × u and the points' velocities. J_b = Rᵀ J^w with R the end
    frame's rotation, so dJ_b/dt = Rᵀ dJ^w/dt − ω_b × J_b (Ṙᵀ = −ω_b× Rᵀ, both halves).
    """
    n = q.shape[0]
    zero = (0.0, 0.0, 0.0)
    ex, ey, ez = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)  # the frame's axes in the base
    o, od, w = zero, zero, zero  # its origin, the origin's velocity, its angular velocity
    for i in range(n):
        kd, k = kind[i], axis[i]
        c, s, p = _joint(kd, k, placement, i, q[i])
        r = _add(_add(_scale(p[0], ex), _scale(p[1], ey)), _scale(p[2], ez))
        o, od = _add(o, r), _add(od, _cross(w, r))
        if k == 0:  # R · turn about k: axes a, b → c a + s b, −s a + c b
            ey, ez = _add(_scale(c, ey), _scale(s, ez)), _sub(_scale(c, ez), _scale(s, ey))
            u = ex
        elif k == 1:
            ez, ex = _add(_scale(c, ez), _scale(s, ex)), _sub(_scale(c, ex), _scale(s, ez))
            u = ey
        else:
            ex, ey = _add(_scale(c, ex), _scale(s, ey)), _sub(_scale(c, ey), _scale(s, ex))
            u = ez
        if kd == PRISMATIC:
            od = _add(od, _scale(qd[i], u))
        else:
            w = _add(w, _scale(qd[i], u))
        _sput(rows, i, _X1, (u, _cross(w, u)))
        _sput(rows, i, _X2, (o, od))
    r = _add(_add(_scale(ee_offset[0], ex), _scale(ee_offset[1], ey)), _scale(ee_offset[2], ez))
    pe, ped = _add(o, r), _add(od, _cross(w, r))
    wb = _in_frame(ex, ey, ez, w)
    for j in range(n):
        u, ud = _sget(rows, j, _X1)
        if kind[j] == PRISMATIC:
            lin, ang, lin_d, ang_d = u, zero, ud, zero
        else:
            d = _sub(pe, _get(rows, j, _X2))
            lin, ang = _cross(u, d), u
            lin_d, ang_d = _add(_cross(ud, d), _cross(u, _sub(ped, _get(rows, j, _X2 + 3)))), ud
        Jl, Ja = _in_frame(ex, ey, ez, lin), _in_frame(ex, ey, ez, ang)
        Jdl = _sub(_in_frame(ex, ey, ez, lin_d), _cross(wb, Jl))
        Jda = _sub(_in_frame(ex, ey, ez, ang_d), _cross(wb, Ja))
        J[0, j], J[1, j], J[2, j], J[3, j], J[4, j], J[5, j] = Jl + Ja
        Jdot[0, j], Jdot[1, j], Jdot[2, j], Jdot[3, j], Jdot[4, j], Jdot[5, j] = Jdl + Jda


@njit(cache=True)
def FrameJacobian(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q):  # noqa: ANN001, ANN201, N802
    """Body Jacobian J_b(q) of the end frame, rows [v; ω] in that frame (Pinocchio LOCAL).

    >>> import numpy as np
    >>> from cocarry.server.config import RobotConfig
    >>> from cocarry.server.robot import build_model
    >>> chain = ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee")
    >>> FrameJacobian(*chain.args(), np.zeros(6))[3:].astype(int).tolist()  # ω rows: θ1 about z, θ2 about y, θ3 about x
    [[0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 1, 0], [0, 0, 0, 1, 0, 0]]
    """
    J, Jdot = FrameJacobianRate(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q, np.zeros(q.shape[0]))
    return J


@njit(cache=True, inline="always")
def jacobian_rate_into(kind, axis, placement, ee_offset, q, qd, cws, Jc, J, Jdot):  # noqa: ANN001, ANN201
    """:func:`FrameJacobianRate` into J, Jdot, with a :func:`Workspace` ``cws`` (Jc: unused, kept for callers)."""
    _jacobian_rate(kind, axis, placement, ee_offset, q, qd, cws, J, Jdot)


@njit(cache=True)
def FrameJacobianRate(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q, qd):  # noqa: ANN001, ANN201, N802
    """(J_b(q), dJ_b/dt) for joint velocity q̇ (Pinocchio's LOCAL time variation).

    >>> import numpy as np
    >>> from cocarry.server.config import RobotConfig
    >>> from cocarry.server.robot import build_model
    >>> chain = ChainArrays.from_pinocchio(build_model(RobotConfig()), "ee")
    >>> J, Jdot = FrameJacobianRate(*chain.args(), np.zeros(6), np.eye(6)[3])  # turning θ1 at rest
    >>> float(abs(Jdot).max()) > 0.0
    True
    """
    n = q.shape[0]
    J, Jdot = np.empty((6, n)), np.empty((6, n))
    _jacobian_rate(kind, axis, placement, ee_offset, q, qd, Workspace(n, np.float64), J, Jdot)
    return J, Jdot
