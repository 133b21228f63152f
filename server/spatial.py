"""Spatial algebra on SE(3), built on Pinocchio.

Names are the math (after Lynch & Park, *Modern Robotics*, and its ``core.py``).

**One component order everywhere: linear, then angular** (Pinocchio's).
A twist is ``V = [v, ω]`` and a wrench is ``F = [f, τ]``. The paper (and
Modern Robotics) write ``V = [ω, v]`` and ``F = [m, f]``; convert only at the
edges with :func:`FromAngularFirst` / :func:`ToAngularFirst`.

Frames: ``T_ab`` is the pose of frame ``b`` in frame ``a`` (maps coordinates in
``b`` to coordinates in ``a``). ``V_b`` is a body twist expressed in ``b``.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

Vector6 = np.ndarray  # shape (6,), linear first
Matrix4 = np.ndarray  # shape (4, 4), homogeneous transform


def VecToso3(omega: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[ω]`` such that ``[ω] x = ω × x``.

    >>> VecToso3(np.array([1.0, 2.0, 3.0]))[0].tolist()
    [0.0, -3.0, 2.0]
    """
    x, y, z = omega
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3ToVec(so3mat: np.ndarray) -> np.ndarray:
    """Inverse of :func:`VecToso3`.

    >>> so3ToVec(VecToso3(np.array([1.0, 2.0, 3.0]))).tolist()
    [1.0, 2.0, 3.0]
    """
    return np.array([so3mat[2, 1], so3mat[0, 2], so3mat[1, 0]])


def VecTose3(V: Vector6) -> np.ndarray:
    """4×4 matrix ``[V]`` of a twist ``V = [v, ω]``.

    >>> VecTose3(np.array([1.0, 2, 3, 0, 0, 0]))[:3, 3].tolist()
    [1.0, 2.0, 3.0]
    """
    out = np.zeros((4, 4))
    out[:3, :3] = VecToso3(V[3:])
    out[:3, 3] = V[:3]
    return out


def TransInv(T: Matrix4) -> Matrix4:
    """Inverse of a homogeneous transform, using ``R^T``.

    >>> T = RpToTrans(RotZYX(0.3, 0.0, 0.0), np.array([1.0, 0, 0]))
    >>> np.allclose(TransInv(T) @ T, np.eye(4))
    True
    """
    R = T[:3, :3]
    out = np.empty((4, 4))
    out[:3, :3] = R.T
    out[:3, 3] = -(R.T @ T[:3, 3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def RpToTrans(R: np.ndarray, p: np.ndarray) -> Matrix4:
    """Homogeneous transform from rotation ``R`` and translation ``p``.

    >>> RpToTrans(np.eye(3), np.array([1.0, 2.0, 3.0]))[:3, 3].tolist()
    [1.0, 2.0, 3.0]
    """
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = p
    return out


def MatrixExp6(V: Vector6) -> Matrix4:
    """Exponential map se(3) → SE(3): ``exp([V])`` for a twist ``V = [v, ω]`` (unit time).

    >>> np.allclose(MatrixExp6(np.array([1.0, 0, 0, 0, 0, 0]))[:3, 3], [1, 0, 0])
    True
    """
    return pin.exp6(pin.Motion(np.asarray(V, dtype=float))).homogeneous


def MatrixLog6(T: Matrix4) -> Vector6:
    """Logarithm SE(3) → se(3) as a twist ``[v, ω]``: ``exp([MatrixLog6(T)]) = T``.

    Pinocchio handles the θ = π case (trace R = −1) and θ → 0.

    >>> MatrixLog6(RpToTrans(np.eye(3), np.array([0.0, 2.0, 0.0]))).tolist()
    [0.0, 2.0, 0.0, 0.0, 0.0, 0.0]
    """
    return np.array(pin.log6(pin.SE3(np.asarray(T, dtype=float))).vector)


def Adjoint(T: Matrix4) -> np.ndarray:
    """6×6 adjoint ``Ad(T_ab)`` mapping a twist in ``b`` to ``a``: ``V_a = Ad(T_ab) V_b``.

    In linear-first order: ``[[R, [p] R], [0, R]]``.

    >>> np.allclose(Adjoint(np.eye(4)), np.eye(6))
    True
    """
    R = T[:3, :3]
    p = T[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[:3, 3:] = VecToso3(p) @ R
    out[3:, 3:] = R
    return out


def ad(V: Vector6) -> np.ndarray:
    """6×6 Lie bracket matrix ``[ad_V]`` with ``[ad_V] W = [V, W]`` (linear first: ``[[ω], [v]], [0, [ω]]``).

    >>> bool(ad(np.zeros(6)).any())
    False
    """
    out = np.zeros((6, 6))
    w = VecToso3(V[3:])
    out[:3, :3] = w
    out[:3, 3:] = VecToso3(V[:3])
    out[3:, 3:] = w
    return out


def adV(V: Vector6, W: Vector6) -> Vector6:
    """``[ad_V] W`` without forming the matrix (the hot-loop form of :func:`ad`).

    >>> V, W = np.arange(6.0), np.ones(6)
    >>> np.allclose(adV(V, W), ad(V) @ W)
    True
    """
    # plain floats: indexing numpy scalars costs more than the arithmetic
    v0, v1, v2, w0, w1, w2 = V.tolist()
    a0, a1, a2, b0, b1, b2 = W.tolist()
    return np.array(
        [
            w1 * a2 - w2 * a1 + v1 * b2 - v2 * b1,
            w2 * a0 - w0 * a2 + v2 * b0 - v0 * b2,
            w0 * a1 - w1 * a0 + v0 * b1 - v1 * b0,
            w1 * b2 - w2 * b1,
            w2 * b0 - w0 * b2,
            w0 * b1 - w1 * b0,
        ]
    )


def adTV(V: Vector6, P: Vector6) -> Vector6:
    """``[ad_V]ᵀ P`` without forming the matrix: the gyroscopic term of ``G V̇ = F + ad(V)ᵀ G V``.

    >>> V, P = np.arange(6.0), np.ones(6)
    >>> np.allclose(adTV(V, P), ad(V).T @ P)
    True
    """
    v0, v1, v2, w0, w1, w2 = V.tolist()
    f0, f1, f2, t0, t1, t2 = P.tolist()
    return np.array(
        [
            -(w1 * f2 - w2 * f1),
            -(w2 * f0 - w0 * f2),
            -(w0 * f1 - w1 * f0),
            -(v1 * f2 - v2 * f1) - (w1 * t2 - w2 * t1),
            -(v2 * f0 - v0 * f2) - (w2 * t0 - w0 * t2),
            -(v0 * f1 - v1 * f0) - (w0 * t1 - w1 * t0),
        ]
    )


def TransformWrench(T_ab: Matrix4, F_b: Vector6) -> Vector6:
    """Wrench ``F_b = [f, τ]`` (at and in frame ``b``) expressed at and in frame ``a``.

    ``F_a = Ad(T_ba)^T F_b`` (Modern Robotics eq. 3.95), the dual of the twist map.

    >>> T = RpToTrans(np.eye(3), np.array([0.0, 1.0, 0.0]))
    >>> TransformWrench(T, np.array([1.0, 0, 0, 0, 0, 0])).tolist()  # force along x, 1 m off in y
    [1.0, 0.0, 0.0, 0.0, 0.0, -1.0]
    """
    return np.array(pin.SE3(np.asarray(T_ab, dtype=float)).act(pin.Force(np.asarray(F_b, dtype=float))).vector)


def SpatialInertia(mass: float, inertia: np.ndarray) -> np.ndarray:
    """Spatial inertia ``G = diag(m·I₃, I_b)`` at the centre of mass (linear first).

    >>> float(SpatialInertia(2.0, np.eye(3))[0, 0])
    2.0
    """
    G = np.zeros((6, 6))
    G[:3, :3] = mass * np.eye(3)
    G[3:, 3:] = np.asarray(inertia, dtype=float).reshape(3, 3)
    return G


def InertiaAtFrame(G_a: np.ndarray, T_ab: Matrix4) -> np.ndarray:
    """Spatial inertia moved from frame ``a`` to ``b``: ``G_b = Ad(T_ab)^T G_a Ad(T_ab)``.

    Kinetic energy is frame independent: ``½ V_bᵀ G_b V_b = ½ V_aᵀ G_a V_a``.

    >>> G = SpatialInertia(1.0, np.eye(3)); T = RpToTrans(np.eye(3), np.array([1.0, 0, 0]))
    >>> float(InertiaAtFrame(G, T)[4, 4])  # parallel-axis theorem: 1 + m·1²
    2.0
    """
    A = Adjoint(T_ab)
    return A.T @ G_a @ A


def RotZYX(theta_z: float, theta_y: float, theta_x: float) -> np.ndarray:
    """Rotation ``Rz(θz) Ry(θy) Rx(θx)`` (the robot's wrist order: revolute z, y, x).

    >>> np.allclose(RotZYX(0.0, 0.0, 0.0), np.eye(3))
    True
    """
    # math on scalars: several times faster than numpy's ufuncs in the 1 kHz loop
    cz, sz = math.cos(theta_z), math.sin(theta_z)
    cy, sy = math.cos(theta_y), math.sin(theta_y)
    cx, sx = math.cos(theta_x), math.sin(theta_x)
    return np.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx],
        ]
    )


def QuatToRot(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)``.

    >>> np.allclose(QuatToRot(np.array([1.0, 0, 0, 0])), np.eye(3))
    True
    """
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def RotToQuat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix, with ``w ≥ 0``.

    >>> RotToQuat(np.eye(3)).tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    q = pin.Quaternion(np.asarray(R, dtype=float))
    out = np.array([q.w, q.x, q.y, q.z])
    if out[0] < 0:
        out = -out
    return out / np.linalg.norm(out)


def RotationVectorBetween(
    qa_wxyz: tuple[float, float, float, float], qb_wxyz: tuple[float, float, float, float]
) -> tuple[float, float, float]:
    """ω with exp([ω]) = R(qa)ᵀ R(qb) (the rotation from a to b, in a's frame), from unit quaternions.

    The log of the relative quaternion conj(qa) ⊗ qb, taken on the short way round: equal
    to ``so3ToVec(MatrixLog3(R(qa).T @ R(qb)))`` and well conditioned near θ = π too. Python
    floats in and out: the server runs it on every accepted pose (its velocity estimate).

    >>> import math
    >>> w = RotationVectorBetween((1.0, 0.0, 0.0, 0.0), (math.cos(0.25), 0.0, 0.0, math.sin(0.25)))
    >>> [round(c, 12) for c in w]  # 0.5 rad about z
    [0.0, 0.0, 0.5]
    """
    wa, xa, ya, za = qa_wxyz
    wb, xb, yb, zb = qb_wxyz
    w = wa * wb + xa * xb + ya * yb + za * zb
    x = wa * xb - xa * wb - ya * zb + za * yb
    y = wa * yb + xa * zb - ya * wb - za * xb
    z = wa * zb - xa * yb + ya * xb - za * wb
    if w < 0.0:  # q and -q are one rotation: take the one with angle <= π
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s == 0.0:
        return 0.0, 0.0, 0.0
    k = 2.0 * math.atan2(s, w) / s
    return k * x, k * y, k * z


def PoseToTrans(position: np.ndarray, q_wxyz: np.ndarray) -> Matrix4:
    """Homogeneous transform from a position and a quaternion ``(w, x, y, z)``.

    >>> PoseToTrans(np.array([1.0, 2, 3]), np.array([1.0, 0, 0, 0]))[:3, 3].tolist()
    [1.0, 2.0, 3.0]
    """
    return RpToTrans(QuatToRot(q_wxyz), np.asarray(position, dtype=float))


def FromAngularFirst(X_angular_first: Vector6) -> Vector6:
    """Paper / Modern Robotics order ``[ω, v]`` (or ``[m, f]``) → ours ``[v, ω]`` (or ``[f, τ]``).

    >>> FromAngularFirst(np.array([1.0, 2, 3, 4, 5, 6])).tolist()
    [4.0, 5.0, 6.0, 1.0, 2.0, 3.0]
    """
    X = np.asarray(X_angular_first)
    return np.concatenate([X[3:], X[:3]])


def ToAngularFirst(X_linear_first: Vector6) -> Vector6:
    """Ours ``[v, ω]`` (or ``[f, τ]``) → paper order ``[ω, v]`` (or ``[m, f]``).

    >>> ToAngularFirst(np.array([4.0, 5, 6, 1, 2, 3])).tolist()
    [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    """
    X = np.asarray(X_linear_first)
    return np.concatenate([X[3:], X[:3]])


def EulerZYXFromRot(R: np.ndarray, reference: np.ndarray | None = None, min_cos_y: float = 1e-3) -> np.ndarray:
    """Angles ``(θz, θy, θx)`` with ``RotZYX(θz, θy, θx) = R``; ``θy ∈ (-π/2, π/2)``.

    ``reference`` unwraps θz and θx to the nearest 2π branch (no jumps in a
    running robot). Raises :class:`SingularPoseError` when ``|cos θy| <
    min_cos_y`` (the gimbal singularity θy = ±π/2, where θz and θx are not
    separable) rather than returning an arbitrary split.

    >>> np.allclose(EulerZYXFromRot(RotZYX(0.1, 0.2, 0.3)), [0.1, 0.2, 0.3])
    True
    """
    sy = -R[2, 0]
    cos_y = np.hypot(R[0, 0], R[1, 0])
    if cos_y < min_cos_y:
        raise SingularPoseError(
            f"wrist singularity: |cos θ2| = {cos_y:.2e} < {min_cos_y:.0e} (θ2 = ±π/2); "
            "rotate the handle or proxy away from ±90° about the robot's y axis"
        )
    angles = np.array([np.arctan2(R[1, 0], R[0, 0]), np.arctan2(sy, cos_y), np.arctan2(R[2, 1], R[2, 2])])
    if reference is not None:
        for k in (0, 2):
            angles[k] += 2 * np.pi * np.round((reference[k] - angles[k]) / (2 * np.pi))
    return angles


class SingularPoseError(ValueError):
    """A pose at the 3P3R robot's wrist singularity (θ2 = ±π/2)."""
