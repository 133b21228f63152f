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
  ``τ̇ = ∂τ/∂q q̇ + ∂τ/∂v q̈ + M q⃛``, by one complex-step pass of the same RNEA:
  ``τ(q + iε q̇, q̇ + iε q̈, q̈ + iε q⃛) = τ + iε τ̇ + O(ε²)`` exactly to rounding
  (no subtraction, so no cancellation; Martins et al. 2003). This is the one
  directional derivative the inverse system needs, in place of the two 6×6
  partials Pinocchio's ``computeRNEADerivatives`` returns.
* :func:`ForwardDynamics` — ``q̈ = M⁻¹(τ − c − g)``, M column by column from RNEA with
  zero velocity and gravity, solved by Cholesky (Pinocchio uses ABA: same result
  to rounding).
* :func:`FrameJacobian` / :func:`FrameJacobianRate` — the body Jacobian of the end
  frame (Pinocchio's ``computeFrameJacobian(..., LOCAL)``) and its time derivative
  ``dJ/dt`` (``getFrameJacobianTimeVariation(..., LOCAL)``), the latter again by
  complex step.

Every kernel is dtype-generic: numba compiles a float and a complex version of the
same source, which is what makes the complex step one line.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
import pinocchio as pin
from numba import njit, types
from numba.extending import overload

PRISMATIC, REVOLUTE = 0, 1
COMPLEX_STEP = 1e-40
"""ε of the complex step: small enough that ε² terms vanish below any rounding, large
enough that ε times the smallest rates we meet stays far above the subnormals."""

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


def _cos_sin(x):  # noqa: ANN001, ANN202
    """(cos x, sin x); compiled through the overload below."""
    raise NotImplementedError


@overload(_cos_sin, jit_options={"cache": True})
def _cos_sin_impl(x):  # noqa: ANN001, ANN202
    if isinstance(x, types.Complex):
        # x = a + iε b with ε b far below rounding: cos x = cos a − i ε b sin a, sin x = sin a + i ε b cos a
        # (cosh and sinh of ε b are exactly 1 and ε b in floating point), without complex libm calls.
        def complex_step(x):  # noqa: ANN001, ANN202
            c, s = math.cos(x.real), math.sin(x.real)
            return complex(c, -s * x.imag), complex(s, c * x.imag)

        return complex_step

    def real(x):  # noqa: ANN001, ANN202
        return math.cos(x), math.sin(x)

    return real


# ---- small 3-vector algebra, any dtype ------------------------------------------------------


@njit(cache=True, inline="always")
def _cross(a, b, out):  # noqa: ANN001, ANN202
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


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
        c, s = _cos_sin(q[i])
        a, b = (k + 1) % 3, (k + 2) % 3  # the plane the joint turns
        R[i, k, k] = 1.0
        R[i, a, a] = c
        R[i, b, b] = c
        R[i, a, b] = -s
        R[i, b, a] = s


@njit(cache=True)
def Workspace(n, dtype):  # noqa: ANN001, ANN201, N802
    """Scratch for the kernels, allocated once and reused across calls and ticks:
    (R (n,3,3), p (n,3), 3-vector rows (12 + 2n, 3), 3×3 blocks (n,3,3), n-vector rows (4, n)).
    A float workspace serves the real passes, a complex one the complex-step passes."""
    return (
        np.zeros((n, 3, 3), dtype=dtype), np.zeros((n, 3), dtype=dtype), np.zeros((12 + 2 * n, 3), dtype=dtype),
        np.zeros((n, 3, 3), dtype=dtype), np.zeros((4, n), dtype=dtype),
    )


# ---- RNEA -----------------------------------------------------------------------------------


@njit(cache=True)
def _rnea(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, R, p, ws, tau):  # noqa: ANN001, ANN202
    """RNEA into ``tau``; R, p and ws from :func:`Workspace` (R, p left holding the kinematics)."""
    n = q.shape[0]
    _kinematics(kind, axis, placement, q, R, p)
    v, w, a, al = ws[0], ws[1], ws[2], ws[3]  # parent's [v, ω] and spatial acceleration [a, α]
    vc, wc, ac, alc = ws[4], ws[5], ws[6], ws[7]  # the same for the child
    t1, t2, h_lin, h_ang = ws[8], ws[9], ws[10], ws[11]
    f_lin, f_ang = ws[12 : 12 + n], ws[12 + n : 12 + 2 * n]
    for j in range(3):
        v[j] = w[j] = al[j] = 0.0
        a[j] = -gravity[j]  # gravity as an upward acceleration of the base
    for i in range(n):
        # child = X · parent: ω_c = Rᵀω, v_c = Rᵀ(v + ω × p); the same for accelerations
        _cross(w, p[i], t1)
        _cross(al, p[i], t2)
        if kind[i] == PRISMATIC:  # R = I
            for r in range(3):
                vc[r] = v[r] + t1[r]
                wc[r] = w[r]
                ac[r] = a[r] + t2[r]
                alc[r] = al[r]
        else:
            for r in range(3):
                vc[r] = R[i, 0, r] * (v[0] + t1[0]) + R[i, 1, r] * (v[1] + t1[1]) + R[i, 2, r] * (v[2] + t1[2])
                wc[r] = R[i, 0, r] * w[0] + R[i, 1, r] * w[1] + R[i, 2, r] * w[2]
                ac[r] = R[i, 0, r] * (a[0] + t2[0]) + R[i, 1, r] * (a[1] + t2[1]) + R[i, 2, r] * (a[2] + t2[2])
                alc[r] = R[i, 0, r] * al[0] + R[i, 1, r] * al[1] + R[i, 2, r] * al[2]
        k = axis[i]
        # + S q̇, and a += S q̈ + v × S q̇ (the motion cross product with the joint velocity)
        if kind[i] == PRISMATIC:
            vc[k] += qd[i]
            ac[k] += qdd[i]
            # [v, ω] ×m [e q̇, 0] = [ω × e q̇, 0]
            ac[(k + 1) % 3] += wc[(k + 2) % 3] * qd[i]
            ac[(k + 2) % 3] -= wc[(k + 1) % 3] * qd[i]
        else:
            wc[k] += qd[i]
            alc[k] += qdd[i]
            # [v, ω] ×m [0, e q̇] = [v × e q̇, ω × e q̇]
            ac[(k + 1) % 3] += vc[(k + 2) % 3] * qd[i]
            ac[(k + 2) % 3] -= vc[(k + 1) % 3] * qd[i]
            alc[(k + 1) % 3] += wc[(k + 2) % 3] * qd[i]
            alc[(k + 2) % 3] -= wc[(k + 1) % 3] * qd[i]
        # f = I a + v ×f (I v), with I [x, y] = [m (x + y × c), I_c y + c × m (x + y × c)]
        c = com[i]
        m = mass[i]
        _cross(alc, c, t1)
        for r in range(3):
            t1[r] = m * (ac[r] + t1[r])  # linear part of I a
        _cross(c, t1, t2)
        for r in range(3):
            f_lin[i, r] = t1[r]
            f_ang[i, r] = t2[r] + inertia[i, r, 0] * alc[0] + inertia[i, r, 1] * alc[1] + inertia[i, r, 2] * alc[2]
        _cross(wc, c, t1)
        for r in range(3):
            h_lin[r] = m * (vc[r] + t1[r])
        _cross(c, h_lin, t2)
        for r in range(3):
            h_ang[r] = t2[r] + inertia[i, r, 0] * wc[0] + inertia[i, r, 1] * wc[1] + inertia[i, r, 2] * wc[2]
        # [v, ω] ×f [h, L] = [ω × h, ω × L + v × h]
        _cross(wc, h_lin, t1)
        for r in range(3):
            f_lin[i, r] += t1[r]
        _cross(wc, h_ang, t1)
        _cross(vc, h_lin, t2)
        for r in range(3):
            f_ang[i, r] += t1[r] + t2[r]
        for r in range(3):
            v[r], w[r], a[r], al[r] = vc[r], wc[r], ac[r], alc[r]
    for i in range(n - 1, -1, -1):
        k = axis[i]
        tau[i] = (f_lin[i, k] if kind[i] == PRISMATIC else f_ang[i, k]) + armature[i] * qdd[i]
        if i > 0:  # parent += Xᵀ f: f_p = R f, τ_p = R τ + p × (R f)
            if kind[i] == PRISMATIC:
                _cross(p[i], f_lin[i], t2)
                for r in range(3):
                    f_lin[i - 1, r] += f_lin[i, r]
                    f_ang[i - 1, r] += t2[r] + f_ang[i, r]
                continue
            for r in range(3):
                t1[r] = R[i, r, 0] * f_lin[i, 0] + R[i, r, 1] * f_lin[i, 1] + R[i, r, 2] * f_lin[i, 2]
            _cross(p[i], t1, t2)
            for r in range(3):
                f_lin[i - 1, r] += t1[r]
                f_ang[i - 1, r] += t2[r] + R[i, r, 0] * f_ang[i, 0] + R[i, r, 1] * f_ang[i, 1] + R[i, r, 2] * f_ang[i, 2]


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
            _cross(ch[i], t1, fa)
        else:  # F = [e × h, I_o e]
            _cross(t1, ch[i], fl)
            for r in range(3):
                fa[r] = Ic[i, r, k]
        M[i, i] = (fl[k] if kind[i] == PRISMATIC else fa[k]) + armature[i]
        for j in range(i, 0, -1):  # F to the parent: f = R f, τ = R τ + p × (R f)
            for r in range(3):
                t1[r] = R[j, r, 0] * fl[0] + R[j, r, 1] * fl[1] + R[j, r, 2] * fl[2]
                t2[r] = R[j, r, 0] * fa[0] + R[j, r, 1] * fa[1] + R[j, r, 2] * fa[2]
            _cross(p[j], t1, fa)
            for r in range(3):
                fl[r] = t1[r]
                fa[r] += t2[r]
            kj = axis[j - 1]
            M[i, j - 1] = M[j - 1, i] = fl[kj] if kind[j - 1] == PRISMATIC else fa[kj]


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
    R, p, ws, _, _ = Workspace(q.shape[0], np.float64)
    tau = np.empty(q.shape[0])
    _rnea(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, R, p, ws, tau)
    return tau


@njit(cache=True)
def rnea_rate_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, cws, tau, rate):  # noqa: ANN001, ANN201
    """:func:`InverseDynamicsRate` into ``tau`` and ``rate``, with a complex :func:`Workspace` ``cws``."""
    R, p, ws, _, vec = cws
    n = q.shape[0]
    eps = COMPLEX_STEP
    qc, vc, ac, tc = vec[0], vec[1], vec[2], vec[3]
    for i in range(n):
        qc[i] = complex(q[i], eps * qd[i])
        vc[i] = complex(qd[i], eps * qdd[i])
        ac[i] = complex(qdd[i], eps * qddd[i])
    _rnea(kind, axis, placement, mass, com, inertia, armature, gravity, qc, vc, ac, R, p, ws, tc)
    for i in range(n):
        tau[i] = tc[i].real
        rate[i] = tc[i].imag / eps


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
    rnea_rate_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, qdd, qddd, Workspace(n, np.complex128), tau, rate)
    return tau, rate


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
    R, p, ws, Ic, _ = Workspace(n, np.float64)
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


@njit(cache=True)
def forward_dynamics_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, fws, M, L, qdd):  # noqa: ANN001, ANN201
    """:func:`ForwardDynamics` into ``qdd``, with a float :func:`Workspace` ``fws`` and 6×6 scratch M, L."""
    R, p, ws, Ic, vec = fws
    n = q.shape[0]
    zero, bias = vec[0], vec[1]
    for i in range(n):
        zero[i] = 0.0
    _rnea(kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, zero, R, p, ws, bias)
    _crba(kind, axis, mass, com, inertia, armature, R, p, ws, Ic, M)  # R, p: the kinematics of q
    for i in range(n):
        bias[i] = tau[i] - bias[i]
    cholesky_solve_into(M, bias, L, qdd)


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
    forward_dynamics_into(
        kind, axis, placement, mass, com, inertia, armature, gravity, q, qd, tau, Workspace(n, np.float64),
        np.zeros((n, n)), np.zeros((n, n)), qdd,
    )
    return qdd


@njit(cache=True)
def _jacobian(kind, axis, placement, ee_offset, q, R, p, oR, ws, J):  # noqa: ANN001, ANN202
    """Body Jacobian of the end frame into J (6, n); oR (n,3,3) and ws rows are scratch."""
    n = q.shape[0]
    _kinematics(kind, axis, placement, q, R, p)
    op = ws[12 : 12 + n]  # joint origins in the base frame
    pe, u, d, x = ws[0], ws[1], ws[2], ws[3]
    for i in range(n):
        if i == 0:
            for r in range(3):
                op[0, r] = p[0, r]
                for c in range(3):
                    oR[0, r, c] = R[0, r, c]
            continue
        for r in range(3):
            op[i, r] = op[i - 1, r] + oR[i - 1, r, 0] * p[i, 0] + oR[i - 1, r, 1] * p[i, 1] + oR[i - 1, r, 2] * p[i, 2]
            for c in range(3):
                oR[i, r, c] = oR[i - 1, r, 0] * R[i, 0, c] + oR[i - 1, r, 1] * R[i, 1, c] + oR[i - 1, r, 2] * R[i, 2, c]
    last = n - 1
    for r in range(3):
        pe[r] = op[last, r] + oR[last, r, 0] * ee_offset[0] + oR[last, r, 1] * ee_offset[1] + oR[last, r, 2] * ee_offset[2]
    for j in range(n):
        for r in range(3):
            u[r] = oR[j, r, axis[j]]  # joint axis in the base frame
        if kind[j] == PRISMATIC:
            for r in range(3):  # [R_eᵀ u; 0]
                J[r, j] = oR[last, 0, r] * u[0] + oR[last, 1, r] * u[1] + oR[last, 2, r] * u[2]
                J[3 + r, j] = 0.0
        else:
            for r in range(3):
                d[r] = pe[r] - op[j, r]
            _cross(u, d, x)
            for r in range(3):  # [R_eᵀ (u × (p_e − p_j)); R_eᵀ u]
                J[r, j] = oR[last, 0, r] * x[0] + oR[last, 1, r] * x[1] + oR[last, 2, r] * x[2]
                J[3 + r, j] = oR[last, 0, r] * u[0] + oR[last, 1, r] * u[1] + oR[last, 2, r] * u[2]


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
    n = q.shape[0]
    R, p, ws, oR, _ = Workspace(n, np.float64)
    J = np.empty((6, n))
    _jacobian(kind, axis, placement, ee_offset, q, R, p, oR, ws, J)
    return J


@njit(cache=True)
def jacobian_rate_into(kind, axis, placement, ee_offset, q, qd, cws, Jc, J, Jdot):  # noqa: ANN001, ANN201
    """:func:`FrameJacobianRate` into J, Jdot, with a complex :func:`Workspace` and (6, n) complex Jc."""
    R, p, ws, oR, vec = cws
    n = q.shape[0]
    qc = vec[0]
    for i in range(n):
        qc[i] = complex(q[i], COMPLEX_STEP * qd[i])
    _jacobian(kind, axis, placement, ee_offset, qc, R, p, oR, ws, Jc)
    for r in range(6):
        for c in range(n):
            J[r, c] = Jc[r, c].real
            Jdot[r, c] = Jc[r, c].imag / COMPLEX_STEP


@njit(cache=True)
def FrameJacobianRate(kind, axis, placement, mass, com, inertia, armature, ee_offset, gravity, q, qd):  # noqa: ANN001, ANN201, N802
    """(J_b(q), dJ_b/dt) for joint velocity q̇, by complex step (Pinocchio's LOCAL time variation).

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
    jacobian_rate_into(kind, axis, placement, ee_offset, q, qd, Workspace(n, np.complex128), np.empty((6, n), np.complex128), J, Jdot)
    return J, Jdot
