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
  (ch. 7), O(n) with no matrix to factorise, armature on ``D_i = Sᵀ I^A S``: Pinocchio's ``aba``.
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


@njit(cache=True, inline="always")
def _vec(a):  # noqa: ANN001, ANN202
    return (a[0], a[1], a[2])


@njit(cache=True, inline="always")
def _add(a, b):  # noqa: ANN001, ANN202
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True, inline="always")
def _sub(a, b):  # noqa: ANN001, ANN202
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True, inline="always")
def _scale(x, a):  # noqa: ANN001, ANN202
    return (x * a[0], x * a[1], x * a[2])


@njit(cache=True, inline="always")
def _dot(a, b):  # noqa: ANN001, ANN202
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _cross(a, b):  # noqa: ANN001, ANN202
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _mat_vec(A, x):  # noqa: ANN001, ANN202
    return (
        A[0, 0] * x[0] + A[0, 1] * x[1] + A[0, 2] * x[2],
        A[1, 0] * x[0] + A[1, 1] * x[1] + A[1, 2] * x[2],
        A[2, 0] * x[0] + A[2, 1] * x[1] + A[2, 2] * x[2],
    )


@njit(cache=True, inline="always")
def _axis(k, x):  # noqa: ANN001, ANN202
    """x e_k."""
    if k == 0:
        return (x, 0.0, 0.0)
    if k == 1:
        return (0.0, x, 0.0)
    return (0.0, 0.0, x)


@njit(cache=True, inline="always")
def _rot(k, c, s, x):  # noqa: ANN001, ANN202
    """R x for R the turn (cos, sin) = (c, s) about axis k; (c, −s) gives Rᵀ x."""
    if k == 0:
        return (x[0], c * x[1] - s * x[2], s * x[1] + c * x[2])
    if k == 1:
        return (c * x[0] + s * x[2], x[1], c * x[2] - s * x[0])
    return (c * x[0] - s * x[1], s * x[0] + c * x[1], x[2])


@njit(cache=True, inline="always")
def _sadd(x, y):  # noqa: ANN001, ANN202
    return _add(x[0], y[0]), _add(x[1], y[1])


@njit(cache=True, inline="always")
def _joint(kind, k, placement, q):  # noqa: ANN001, ANN202
    """(c, s, p): the joint's turn about axis k ((1, 0) if prismatic) and its origin in the parent."""
    p = _vec(placement)
    if kind == PRISMATIC:
        return 1.0, 0.0, _add(p, _axis(k, q))
    return math.cos(q), math.sin(q), p


@njit(cache=True, inline="always")
def _motion(kind, k, x):  # noqa: ANN001, ANN202
    """S x: the joint's motion subspace times x."""
    zero = (0.0, 0.0, 0.0)
    if kind == PRISMATIC:
        return _axis(k, x), zero
    return zero, _axis(k, x)


@njit(cache=True, inline="always")
def _along(kind, k, F):  # noqa: ANN001, ANN202
    """Sᵀ F: the joint's component of a force (or of a motion, the same index)."""
    return F[0][k] if kind == PRISMATIC else F[1][k]


@njit(cache=True, inline="always")
def _to_child(k, c, s, p, V):  # noqa: ANN001, ANN202
    """X V = [Rᵀ (v + ω × p), Rᵀ ω]: a motion in the parent's frame seen in the child's."""
    return _rot(k, c, -s, _add(V[0], _cross(V[1], p))), _rot(k, c, -s, V[1])


@njit(cache=True, inline="always")
def _to_parent(k, c, s, p, F):  # noqa: ANN001, ANN202
    """Xᵀ F = [R f, R τ + p × R f]: a force in the child's frame seen in the parent's."""
    f = _rot(k, c, s, F[0])
    return f, _add(_rot(k, c, s, F[1]), _cross(p, f))


@njit(cache=True, inline="always")
def _cross_motion(V, X):  # noqa: ANN001, ANN202
    """[v, ω] ×m [x, y] = [ω × x + v × y, ω × y]."""
    return _add(_cross(V[1], X[0]), _cross(V[0], X[1])), _cross(V[1], X[1])


@njit(cache=True, inline="always")
def _cross_force(V, F):  # noqa: ANN001, ANN202
    """[v, ω] ×f [f, τ] = [ω × f, ω × τ + v × f]."""
    return _cross(V[1], F[0]), _add(_cross(V[1], F[1]), _cross(V[0], F[0]))


@njit(cache=True, inline="always")
def _inertia_times(m, c, I, X):  # noqa: ANN001, ANN202
    """I X for the body (m, CoM c, I_c about the CoM): [m (x + y × c), I_c y + c × m (x + y × c)]."""
    h = _scale(m, _add(X[0], _cross(X[1], c)))
    return h, _add(_mat_vec(I, X[1]), _cross(c, h))


@njit(cache=True, inline="always")
def _put(row, o, x):  # noqa: ANN001, ANN202
    row[o], row[o + 1], row[o + 2] = x[0], x[1], x[2]


@njit(cache=True, inline="always")
def _get(row, o):  # noqa: ANN001, ANN202
    return (row[o], row[o + 1], row[o + 2])


# per-joint rows of the workspace: the joint (c, s, p), then two spatial vectors and the ABA's U, D, u
_C, _S, _P, _X1, _X2, _U, _D, _UU = 0, 1, 2, 5, 11, 17, 23, 24
_ROW = 25


@njit(cache=True)
def Workspace(n, dtype):  # noqa: ANN001, ANN201, N802
    """Scratch for the ``*_into`` kernels, allocated once and reused across calls and ticks:
    per-joint rows (n, 25) and 6×6 articulated inertias (n, 6, 6). Real whatever ``dtype``
    asks (the rate passes once took a complex step; callers may still pass complex128)."""
    return np.zeros((n, _ROW)), np.zeros((n, 6, 6))


# ---- RNEA and its time derivative ----------------------------------------------------------


@njit(cache=True)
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
        c, s, p = _joint(kd, k, placement[i], q[i])
        Sqd = _motion(kd, k, qd[i])
        XA = _to_child(k, c, s, p, A)
        V = _sadd(_to_child(k, c, s, p, V), Sqd)
        A = _sadd(_sadd(XA, _motion(kd, k, qdd[i])), _cross_motion(V, Sqd))
        Ad = _sadd(
            _sadd(_to_child(k, c, s, p, Ad), _cross_motion(_sadd(XA, A), Sqd)),
            _sadd(_cross_motion(V, _motion(kd, k, qdd[i])), _motion(kd, k, qddd[i])),
        )
        m, cm, I = mass[i], _vec(com[i]), inertia[i]
        IV, IA = _inertia_times(m, cm, I, V), _inertia_times(m, cm, I, A)
        F = _sadd(IA, _cross_force(V, IV))
        Fd = _sadd(_inertia_times(m, cm, I, Ad), _sadd(_cross_force(A, IV), _cross_force(V, IA)))
        row = rows[i]
        row[_C], row[_S] = c, s
        _put(row, _P, p)
        _put(row, _X1, F[0])
        _put(row, _X1 + 3, F[1])
        _put(row, _X2, Fd[0])
        _put(row, _X2 + 3, Fd[1])
    F_child, Fd_child = (zero, zero), (zero, zero)  # the child's force, already in this joint's frame
    for i in range(n - 1, -1, -1):
        kd, k, row = kind[i], axis[i], rows[i]
        F = _sadd((_get(row, _X1), _get(row, _X1 + 3)), F_child)
        Fd = _sadd((_get(row, _X2), _get(row, _X2 + 3)), Fd_child)
        tau[i] = _along(kd, k, F) + armature[i] * qdd[i]
        rate[i] = _along(kd, k, Fd) + armature[i] * qddd[i]
        c, s, p = row[_C], row[_S], _get(row, _P)
        F_child = _to_parent(k, c, s, p, F)
        Fd_child = _to_parent(k, c, s, p, _sadd(Fd, _cross_force(_motion(kd, k, qd[i]), F)))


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
    _rnea_rate(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, np.zeros(n), Workspace(n, np.float64)[0], tau, rate)
    return tau


@njit(cache=True)
def rnea_rate_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, cws, tau, rate):  # noqa: ANN001, ANN201
    """:func:`InverseDynamicsRate` into ``tau`` and ``rate``, with a :func:`Workspace` ``cws``."""
    _rnea_rate(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, cws[0], tau, rate)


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
            _put(fa, 0, _cross(ch[i], t1))
        else:  # F = [e × h, I_o e]
            _put(fl, 0, _cross(t1, ch[i]))
            for r in range(3):
                fa[r] = Ic[i, r, k]
        M[i, i] = (fl[k] if kind[i] == PRISMATIC else fa[k]) + armature[i]
        for j in range(i, 0, -1):  # F to the parent: f = R f, τ = R τ + p × (R f)
            for r in range(3):
                t1[r] = R[j, r, 0] * fl[0] + R[j, r, 1] * fl[1] + R[j, r, 2] * fl[2]
                t2[r] = R[j, r, 0] * fa[0] + R[j, r, 1] * fa[1] + R[j, r, 2] * fa[2]
            _put(fa, 0, _cross(p[j], t1))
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


@njit(cache=True, inline="always")
def _body_inertia_into(m, c, Ic, I):  # noqa: ANN001, ANN202
    """The body's 6×6 inertia about its frame origin, [[m 1, −m c×], [m c×, I_c − m c× c×]], into I."""
    cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
    cx = ((0.0, -c[2], c[1]), (c[2], 0.0, -c[0]), (-c[1], c[0], 0.0))
    for r in range(3):
        for j in range(3):
            I[r, j] = m if r == j else 0.0
            I[r, 3 + j] = -m * cx[r][j]
            I[3 + r, j] = m * cx[r][j]
            I[3 + r, 3 + j] = Ic[r, j] - m * c[r] * c[j] + (m * cc if r == j else 0.0)


@njit(cache=True, inline="always")
def _add_inertia_to_parent(kind, k, c, s, p, I, parent):  # noqa: ANN001, ANN202
    """parent += Xᵀ I X for a 6×6 I in the child's frame; I is overwritten. Xᵀ = T R₆ with
    R₆ = diag(R, R) and T = [[1, 0], [p×, 1]], so Xᵀ I X = T (R₆ I R₆ᵀ) Tᵀ."""
    if kind != PRISMATIC:  # R₆ I R₆ᵀ: the turn mixes rows and columns a, b of each block
        a, b = (k + 1) % 3, (k + 2) % 3
        for o in range(0, 6, 3):
            ia, ib = o + a, o + b
            for j in range(6):
                x, y = I[ia, j], I[ib, j]
                I[ia, j], I[ib, j] = c * x - s * y, s * x + c * y
            for j in range(6):
                x, y = I[j, ia], I[j, ib]
                I[j, ia], I[j, ib] = c * x - s * y, s * x + c * y
    for j in range(6):  # T I: angular rows += p × linear rows
        t = _cross(p, (I[0, j], I[1, j], I[2, j]))
        I[3, j] += t[0]
        I[4, j] += t[1]
        I[5, j] += t[2]
    for j in range(6):  # (T I) Tᵀ: angular columns += p × linear columns
        t = _cross(p, (I[j, 0], I[j, 1], I[j, 2]))
        I[j, 3] += t[0]
        I[j, 4] += t[1]
        I[j, 5] += t[2]
    for r in range(6):
        for j in range(6):
            parent[r, j] += I[r, j]


@njit(cache=True)
def _aba(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, rows, IA, qdd):  # noqa: ANN001, ANN202
    """q̈ by the Articulated-Body Algorithm (Featherstone ch. 7, Pinocchio's ``aba``) into ``qdd``.

    Forward: V = X V_p + S q̇, bias acceleration c = V × S q̇, bias force p = V ×f I V.
    Backward: U = I^A S, D = Sᵀ U + armature, u = τ − Sᵀ p^A; the parent takes
    Xᵀ (I^A − U Uᵀ/D) X and Xᵀ (p^A + I^a c + U u/D). Forward: A = X A_p + c,
    q̈ = (u − Uᵀ A)/D, A += S q̈.
    """
    n = q.shape[0]
    zero = (0.0, 0.0, 0.0)
    V = (zero, zero)
    for i in range(n):
        kd, k, row = kind[i], axis[i], rows[i]
        c, s, p = _joint(kd, k, placement[i], q[i])
        Sqd = _motion(kd, k, qd[i])
        V = _sadd(_to_child(k, c, s, p, V), Sqd)
        bias = _cross_force(V, _inertia_times(mass[i], _vec(com[i]), inertia[i], V))
        row[_C], row[_S] = c, s
        _put(row, _P, p)
        cb = _cross_motion(V, Sqd)
        _put(row, _X1, cb[0])
        _put(row, _X1 + 3, cb[1])
        _put(row, _X2, bias[0])
        _put(row, _X2 + 3, bias[1])
        _body_inertia_into(mass[i], com[i], inertia[i], IA[i])
    for i in range(n - 1, -1, -1):
        kd, k, row, Ia = kind[i], axis[i], rows[i], IA[i]
        j = k if kd == PRISMATIC else 3 + k
        for r in range(6):
            row[_U + r] = Ia[r, j]
        D = Ia[j, j] + armature[i]
        u = tau[i] - row[_X2 + j]
        row[_D], row[_UU] = D, u
        if i == 0:
            break
        for r in range(6):  # I^a = I^A − U Uᵀ/D; p^a = p^A + I^a c + U u/D (kept in the bias row)
            for l in range(6):
                Ia[r, l] -= row[_U + r] * row[_U + l] / D
        for r in range(6):
            pa = row[_X2 + r] + row[_U + r] * u / D
            for l in range(6):
                pa += Ia[r, l] * row[_X1 + l]
            row[_X2 + r] = pa
        c, s, p = row[_C], row[_S], _get(row, _P)
        pa = _to_parent(k, c, s, p, (_get(row, _X2), _get(row, _X2 + 3)))
        up = rows[i - 1]
        _put(up, _X2, _add(_get(up, _X2), pa[0]))
        _put(up, _X2 + 3, _add(_get(up, _X2 + 3), pa[1]))
        _add_inertia_to_parent(kd, k, c, s, p, Ia, IA[i - 1])
    A = ((-gravity[0], -gravity[1], -gravity[2]), zero)  # gravity as an upward acceleration of the base
    for i in range(n):
        kd, k, row = kind[i], axis[i], rows[i]
        A = _sadd(_to_child(k, row[_C], row[_S], _get(row, _P), A), (_get(row, _X1), _get(row, _X1 + 3)))
        qdd[i] = (row[_UU] - _dot(_get(row, _U), A[0]) - _dot(_get(row, _U + 3), A[1])) / row[_D]
        A = _sadd(A, _motion(kd, k, qdd[i]))


@njit(cache=True)
def forward_dynamics_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, fws, M, L, qdd):  # noqa: ANN001, ANN201
    """:func:`ForwardDynamics` into ``qdd``, with a :func:`Workspace` ``fws`` (M, L: unused, kept for callers)."""
    _aba(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, fws[0], fws[1], qdd)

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
    R, IA = Workspace(n, np.float64)
    _aba(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, R, IA, qdd)
    return qdd


# ---- the end frame's Jacobian and its rate --------------------------------------------------


@njit(cache=True, inline="always")
def _in_frame(ex, ey, ez, x):  # noqa: ANN001, ANN202
    """Rᵀ x for the frame R = [ex ey ez]: a base-frame vector in the frame's coordinates."""
    return _dot(ex, x), _dot(ey, x), _dot(ez, x)


@njit(cache=True)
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
        kd, k, row = kind[i], axis[i], rows[i]
        c, s, p = _joint(kd, k, placement[i], q[i])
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
        _put(row, _X1, u)
        _put(row, _X1 + 3, _cross(w, u))
        _put(row, _X2, o)
        _put(row, _X2 + 3, od)
    r = _add(_add(_scale(ee_offset[0], ex), _scale(ee_offset[1], ey)), _scale(ee_offset[2], ez))
    pe, ped = _add(o, r), _add(od, _cross(w, r))
    wb = _in_frame(ex, ey, ez, w)
    for j in range(n):
        row = rows[j]
        u, ud = _get(row, _X1), _get(row, _X1 + 3)
        if kind[j] == PRISMATIC:
            lin, ang, lin_d, ang_d = u, zero, ud, zero
        else:
            d = _sub(pe, _get(row, _X2))
            lin, ang = _cross(u, d), u
            lin_d, ang_d = _add(_cross(ud, d), _cross(u, _sub(ped, _get(row, _X2 + 3)))), ud
        Jl, Ja = _in_frame(ex, ey, ez, lin), _in_frame(ex, ey, ez, ang)
        Jdl = _sub(_in_frame(ex, ey, ez, lin_d), _cross(wb, Jl))
        Jda = _sub(_in_frame(ex, ey, ez, ang_d), _cross(wb, Ja))
        for x in range(3):
            J[x, j], J[3 + x, j] = Jl[x], Ja[x]
            Jdot[x, j], Jdot[3 + x, j] = Jdl[x], Jda[x]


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


@njit(cache=True)
def jacobian_rate_into(kind, axis, placement, ee_offset, q, qd, cws, Jc, J, Jdot):  # noqa: ANN001, ANN201
    """:func:`FrameJacobianRate` into J, Jdot, with a :func:`Workspace` ``cws`` (Jc: unused, kept for callers)."""
    _jacobian_rate(kind, axis, placement, ee_offset, q, qd, cws[0], J, Jdot)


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
    _jacobian_rate(kind, axis, placement, ee_offset, q, qd, Workspace(n, np.float64)[0], J, Jdot)
    return J, Jdot
