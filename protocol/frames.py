"""Frames, poses, wrenches: protobuf <-> numpy, and Unity <-> server conversion.

Server ("station frame" b): right-handed, x forward, y left, z up; metres,
radians; quaternions (w, x, y, z); 6-vectors linear-then-angular
(twist [v, ω], wrench [f, τ]); poses as 4x4 homogeneous float64 arrays.

Unity: left-handed, x right, y up, z forward; quaternions stored (x, y, z, w).

Axis map (proper derivation in protocol/SPEC.md §Frames)::

    server = A @ unity,   A = [[0, 0, 1],     s.x =  u.z  (forward)
                               [-1, 0, 0],    s.y = -u.x  (left = -right)
                               [0, 1, 0]]     s.z =  u.y  (up)

det(A) = -1 (the handedness flip), A^-1 = A^T. Consequences:

* points, positions, linear velocities, forces map with A;
* rotation matrices map by conjugation: R_s = A R_u A^T (a proper rotation);
* for a quaternion (w, v) this is (w, -A v): write A = -P with P = -A a proper
  rotation (det(-A) = +1 in 3-D); P R(n, θ) P^T = R(P n, θ), so the axis maps
  with -A and the angle is unchanged. Component-wise:
  ``q_s = (w, -u.z, u.x, -u.y)`` for ``q_u = (x=u.x, y=u.y, z=u.z, w)``;
* pseudo-vectors (angular velocity, torque, and the quaternion vector part)
  map with -A: cross products satisfy (A a) x (A b) = det(A) A (a x b).
  Power F·v + τ·ω is therefore invariant.

Example:
    >>> p, q = unity_to_server_pose([0.3, 1.2, 0.5], [0.0, 0.70710678, 0.0, 0.70710678])
    >>> p.tolist(), q.round(8).tolist()
    ([0.5, -0.3, 1.2], [0.70710678, 0.0, 0.0, -0.70710678])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import cocarry_pb2 as pb

FloatArray = NDArray[np.float64]

UNITY_TO_SERVER: FloatArray = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""A: server_vector = A @ unity_vector (for true vectors: positions, forces)."""
UNITY_TO_SERVER.setflags(write=False)

SERVER_TO_UNITY: FloatArray = UNITY_TO_SERVER.T.copy()
"""A^T = A^-1: unity_vector = A^T @ server_vector."""
SERVER_TO_UNITY.setflags(write=False)


def _vec3(v: ArrayLike, what: str = "vector") -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{what} must have 3 components, got shape {a.shape}")
    return a


def _vec(v: ArrayLike, n: int, what: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{what} must have {n} components, got shape {a.shape}")
    return a


# --- quaternions and rotation matrices (server convention, w first) ----------


def _norm4(w: float, x: float, y: float, z: float) -> float:
    """|(w, x, y, z)| in Python floats: the one norm every quaternion conversion here uses
    (the checked and the unchecked ones give the same bits)."""
    return math.sqrt(w * w + x * x + y * y + z * z)


def quaternion_to_matrix(q_wxyz: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion (w, x, y, z); the quaternion is normalized first.

    >>> quaternion_to_matrix([1, 0, 0, 0]).tolist() == np.eye(3).tolist()
    True
    """
    q = _vec(q_wxyz, 4, "quaternion (w, x, y, z)")
    w, x, y, z = q.tolist()
    norm = _norm4(w, x, y, z)
    if not math.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no direction (norm {norm}); send a unit quaternion")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (:func:`quaternions_of_rotations` of one).

    >>> matrix_to_quaternion(np.diag([1.0, -1.0, -1.0])).tolist()  # π about x
    [0.0, 1.0, 0.0, 0.0]
    """
    m = np.asarray(R, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got shape {m.shape}")
    return quaternions_of_rotations(m)


def quaternions_of_rotations(R: FloatArray) -> FloatArray:
    """Unit quaternions (w, x, y, z), w >= 0, of rotation matrices ``R`` (..., 3, 3): (..., 4).

    Shepperd's method: each divides by the largest of 4w², 4x², 4y², 4z² (the first largest of the
    trace and the diagonal), so it stays accurate for rotations near π (where w -> 0). The one
    conversion of the package: the server's SessionStates (all of a state's poses in one call),
    :func:`matrix_to_pose`, and replay's bulk check of recorded SessionStates all call it, so a
    quaternion is the same bits wherever it is made. Element-wise IEEE operations only, in a fixed
    order: a batch gives each matrix the bits it gets alone. Degenerate input (not a rotation, NaN)
    gives what the arithmetic gives, without a warning.

    >>> quaternions_of_rotations(np.stack([np.eye(3), np.diag([-1.0, 1.0, -1.0])])).tolist()  # 0 and π about y
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
    """
    m = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        trace = m00 + m11 + m22
        k = np.argmax(np.stack([trace, m00, m11, m22], axis=-1), axis=-1)  # the first largest (NaN: the first NaN)
        if not k.any():  # every one by the trace (most rotations): the same operations, without choosing
            s = 2.0 * np.sqrt(np.where(0.0 > 1.0 + trace, 0.0, 1.0 + trace))
            q = np.stack([0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s], axis=-1)
        else:
            radicand = np.choose(k, [1.0 + trace, 1.0 + m00 - m11 - m22, 1.0 + m11 - m00 - m22, 1.0 + m22 - m00 - m11])
            s = 2.0 * np.sqrt(np.where(0.0 > radicand, 0.0, radicand))  # (max(r, 0.0), as Python takes it: NaN stays)
            quarter = 0.25 * s
            a, b, c = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s  # the pairs each branch divides by s
            d, e, f = (m01 + m10) / s, (m02 + m20) / s, (m12 + m21) / s
            q = np.stack([
                np.choose(k, [quarter, a, b, c]),
                np.choose(k, [a, quarter, d, e]),
                np.choose(k, [b, d, quarter, f]),
                np.choose(k, [c, e, f, quarter]),
            ], axis=-1)  # fmt: skip
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        norm = np.sqrt(w * w + x * x + y * y + z * z)  # (the order of _norm4)
        q = q / norm[..., None]
    q = np.where(q[..., :1] < 0.0, -q, q)
    return q + 0.0  # + 0.0 turns -0.0 into 0.0 so printed examples stay clean


# --- protobuf <-> numpy --------------------------------------------------------


def vec3_to_msg(v: ArrayLike) -> pb.Vec3:
    """pb.Vec3 from 3 numbers.

    >>> vec3_to_msg([1, 2, 3]).z
    3.0
    """
    x, y, z = _vec3(v)
    return pb.Vec3(x=float(x), y=float(y), z=float(z))


def msg_to_vec3(m: pb.Vec3) -> FloatArray:
    """(3,) float64 array from a pb.Vec3.

    >>> msg_to_vec3(pb.Vec3(x=1.0)).tolist()
    [1.0, 0.0, 0.0]
    """
    return np.array([m.x, m.y, m.z], dtype=np.float64)


def quaternion_to_msg(q_wxyz: ArrayLike) -> pb.Quaternion:
    """pb.Quaternion from (w, x, y, z) (no normalization).

    >>> quaternion_to_msg([1, 0, 0, 0]).w
    1.0
    """
    w, x, y, z = _vec(q_wxyz, 4, "quaternion (w, x, y, z)")
    return pb.Quaternion(w=float(w), x=float(x), y=float(y), z=float(z))


def msg_to_quaternion(m: pb.Quaternion) -> FloatArray:
    """(4,) array (w, x, y, z) from a pb.Quaternion.

    >>> msg_to_quaternion(pb.Quaternion(w=1.0)).tolist()
    [1.0, 0.0, 0.0, 0.0]
    """
    return np.array([m.w, m.x, m.y, m.z], dtype=np.float64)


def pose_to_matrix(pose: pb.Pose) -> FloatArray:
    """4x4 homogeneous transform of a pb.Pose (orientation normalized first).

    Raises ValueError on a zero quaternion (validate with
    ``codec.validate_handle_pose`` first on untrusted input).

    >>> p = pb.Pose(position=pb.Vec3(x=1.0), orientation=pb.Quaternion(w=1.0))
    >>> pose_to_matrix(p)[:3, 3].tolist()
    [1.0, 0.0, 0.0]
    """
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(msg_to_quaternion(pose.orientation))
    T[:3, 3] = msg_to_vec3(pose.position)
    return T


def position_quaternion_to_matrix(position: ArrayLike, q_wxyz: ArrayLike) -> FloatArray:
    """4x4 transform from a position and a quaternion (w, x, y, z).

    >>> float(position_quaternion_to_matrix([0, 0, 1], [1, 0, 0, 0])[2, 3])
    1.0
    """
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(q_wxyz)
    T[:3, 3] = _vec3(position, "position")
    return T


def matrix_to_pose(T: ArrayLike) -> pb.Pose:
    """pb.Pose of a 4x4 homogeneous transform (quaternion with w >= 0).

    >>> matrix_to_pose(np.eye(4)).orientation.w
    1.0
    """
    m = np.asarray(T, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose matrix must be 4x4, got shape {m.shape}")
    return pb.Pose(position=vec3_to_msg(m[:3, 3]), orientation=quaternion_to_msg(matrix_to_quaternion(m[:3, :3])))


def wrench_to_msg(w6: ArrayLike) -> pb.Wrench:
    """pb.Wrench from a 6-vector [f, τ] (force first, Pinocchio order).

    >>> wrench_to_msg([1, 2, 3, 4, 5, 6]).torque.x
    4.0
    """
    w = _vec(w6, 6, "wrench [fx, fy, fz, tx, ty, tz]")
    return pb.Wrench(force=vec3_to_msg(w[:3]), torque=vec3_to_msg(w[3:]))


def msg_to_wrench(m: pb.Wrench) -> FloatArray:
    """(6,) array [f, τ] from a pb.Wrench.

    >>> msg_to_wrench(wrench_to_msg([1, 2, 3, 4, 5, 6])).tolist()
    [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    """
    f, t = m.force, m.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=np.float64)


def twist_to_msg(v6: ArrayLike) -> pb.Twist:
    """pb.Twist from a 6-vector [v, ω] (linear first).

    >>> twist_to_msg([0, 0, 0, 0, 0, 1]).angular.z
    1.0
    """
    v = _vec(v6, 6, "twist [vx, vy, vz, wx, wy, wz]")
    return pb.Twist(linear=vec3_to_msg(v[:3]), angular=vec3_to_msg(v[3:]))


def msg_to_twist(m: pb.Twist) -> FloatArray:
    """(6,) array [v, ω] from a pb.Twist.

    >>> msg_to_twist(twist_to_msg([1, 0, 0, 0, 0, 2])).tolist()
    [1.0, 0.0, 0.0, 0.0, 0.0, 2.0]
    """
    v, w = m.linear, m.angular
    return np.array([v.x, v.y, v.z, w.x, w.y, w.z], dtype=np.float64)


# --- unchecked conversions for the server's own arrays -------------------------
# The server turns its own float64 arrays into thousands of messages a second,
# where the checks and numpy-scalar arithmetic of the functions above cost more
# than the conversion. These trust their argument (a float64 numpy array of the
# stated shape), write straight into a message field (no copy of a temporary
# message) and give bit for bit what the checked functions give:
# tests/test_frames.py holds them equal on random and degenerate inputs.


def fill_pose_unchecked(target: pb.Pose, T: FloatArray) -> None:
    """Write the 4x4 float64 transform ``T`` into ``target``: the :func:`matrix_to_pose` values.

    >>> msg = pb.TraineeState()
    >>> fill_pose_unchecked(msg.proxy, np.eye(4))
    >>> msg.proxy == matrix_to_pose(np.eye(4))
    True
    """
    fill_pose_parts_unchecked(target, T[:3, 3].tolist(), quaternions_of_rotations(T[:3, :3]).tolist())


def fill_pose_parts_unchecked(target: pb.Pose, position: list[float], quaternion: list[float]) -> None:
    """Write a position (x, y, z) and a quaternion (w, x, y, z), Python floats, into ``target``: the
    server computes all of a SessionState's quaternions in one :func:`quaternions_of_rotations` call.

    >>> msg = pb.Pose()
    >>> fill_pose_parts_unchecked(msg, [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0])
    >>> msg == matrix_to_pose(np.array([[1.0, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]))
    True
    """
    p = target.position
    p.x, p.y, p.z = position
    q = target.orientation
    q.w, q.x, q.y, q.z = quaternion


def _fill_six(first: pb.Vec3, second: pb.Vec3, v6: FloatArray) -> None:
    first.x, first.y, first.z, second.x, second.y, second.z = v6.tolist()


def fill_wrench_unchecked(target: pb.Wrench, w6: FloatArray) -> None:
    """Write the (6,) float64 wrench [f, τ] into ``target``: the :func:`wrench_to_msg` values.

    >>> msg = pb.WrenchOut()
    >>> fill_wrench_unchecked(msg.wrench, np.arange(6.0))
    >>> msg.wrench == wrench_to_msg(np.arange(6.0))
    True
    """
    _fill_six(target.force, target.torque, w6)


def fill_twist_unchecked(target: pb.Twist, v6: FloatArray) -> None:
    """Write the (6,) float64 twist [v, ω] into ``target``: the :func:`twist_to_msg` values."""
    _fill_six(target.linear, target.angular, v6)


def pose_to_matrix_unchecked(pose: pb.Pose) -> FloatArray:
    """:func:`pose_to_matrix` for a pose whose quaternion is finite and not zero (validated input).

    >>> p = pb.Pose(position=pb.Vec3(x=1.0), orientation=pb.Quaternion(w=1.0))
    >>> pose_to_matrix_unchecked(p).tolist() == pose_to_matrix(p).tolist()
    True
    """
    return pose_to_matrix_quaternion_unchecked(pose)[0]


def pose_to_matrix_quaternion_unchecked(pose: pb.Pose) -> tuple[FloatArray, tuple[float, float, float, float]]:
    """:func:`pose_to_matrix_unchecked` and the normalized quaternion (w, x, y, z) it was built from.

    >>> p = pb.Pose(orientation=pb.Quaternion(w=2.0))
    >>> pose_to_matrix_quaternion_unchecked(p)[1]
    (1.0, 0.0, 0.0, 0.0)
    """
    o, p = pose.orientation, pose.position
    w, x, y, z = o.w, o.x, o.y, o.z
    norm = _norm4(w, x, y, z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    flat = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), p.x,
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), p.y,
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), p.z,
        0.0, 0.0, 0.0, 1.0,
    )  # fmt: skip
    return np.array(flat).reshape(4, 4), (w, x, y, z)  # a flat tuple converts faster than nested lists


# --- Unity (left-handed, y up) <-> server (right-handed, z up) ---------------


def unity_to_server_vector(v: ArrayLike) -> FloatArray:
    """A true vector (position, velocity, force) from Unity to server axes.

    >>> unity_to_server_vector([1, 2, 3]).tolist()  # right, up, forward
    [3.0, -1.0, 2.0]
    """
    # Permutation and signs instead of A @ v: exact, and an Inf stays in its own
    # component (0 * inf would be NaN); "+ 0.0" turns -0.0 into 0.0.
    x, y, z = _vec3(v)
    return np.array([z, -x, y]) + 0.0


def server_to_unity_vector(v: ArrayLike) -> FloatArray:
    """A true vector from server to Unity axes (inverse of unity_to_server_vector).

    >>> server_to_unity_vector([3, -1, 2]).tolist()
    [1.0, 2.0, 3.0]
    """
    x, y, z = _vec3(v)
    return np.array([-y, z, x]) + 0.0


def unity_to_server_pseudovector(v: ArrayLike) -> FloatArray:
    """A pseudo-vector (angular velocity, torque) from Unity to server: -A v.

    Unity's positive rotation about an axis follows the left-hand rule, the
    server's the right-hand rule, hence the extra sign.

    >>> unity_to_server_pseudovector([0, 2, 0]).tolist()  # 2 N m about Unity up
    [0.0, 0.0, -2.0]
    """
    x, y, z = _vec3(v)
    return np.array([-z, x, -y]) + 0.0


def server_to_unity_pseudovector(v: ArrayLike) -> FloatArray:
    """A pseudo-vector from server to Unity: -A^T v.

    >>> server_to_unity_pseudovector([0, 0, -2]).tolist()
    [0.0, 2.0, 0.0]
    """
    x, y, z = _vec3(v)
    return np.array([y, -z, -x]) + 0.0


def unity_to_server_quaternion(rotation_xyzw: ArrayLike) -> FloatArray:
    """Unity Quaternion (x, y, z, w) -> server quaternion (w, x, y, z).

    ``(w, -u.z, u.x, -u.y)``: the vector part is a pseudo-vector. Only signs and
    order change, so the round trip is exact.

    >>> unity_to_server_quaternion([0.0, 0.6, 0.0, 0.8]).tolist()  # yaw about up
    [0.8, 0.0, 0.0, -0.6]
    """
    x, y, z, w = _vec(rotation_xyzw, 4, "Unity rotation (x, y, z, w)")
    return np.array([w, -z, x, -y], dtype=np.float64) + 0.0


def server_to_unity_quaternion(q_wxyz: ArrayLike) -> FloatArray:
    """Server quaternion (w, x, y, z) -> Unity Quaternion (x, y, z, w).

    >>> server_to_unity_quaternion([0.8, 0.0, 0.0, -0.6]).tolist()
    [0.0, 0.6, 0.0, 0.8]
    """
    w, x, y, z = _vec(q_wxyz, 4, "quaternion (w, x, y, z)")
    return np.array([y, -z, -x, w], dtype=np.float64) + 0.0


def unity_to_server_pose(position: ArrayLike, rotation_xyzw: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Unity (position, rotation xyzw) -> server (position, quaternion wxyz).

    Both the world axes and the handle's own body axes are remapped, so the
    Unity identity rotation maps to the server identity (the handle's forward
    is its local +x on the server).

    >>> p, q = unity_to_server_pose([1, 2, 3], [0, 0, 0, 1])
    >>> p.tolist(), q.tolist()
    ([3.0, -1.0, 2.0], [1.0, 0.0, 0.0, 0.0])
    """
    return unity_to_server_vector(position), unity_to_server_quaternion(rotation_xyzw)


def server_to_unity_pose(position: ArrayLike, q_wxyz: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Server (position, quaternion wxyz) -> Unity (position, rotation xyzw).

    >>> p, q = server_to_unity_pose([3, -1, 2], [1, 0, 0, 0])
    >>> p.tolist(), q.tolist()
    ([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0])
    """
    return server_to_unity_vector(position), server_to_unity_quaternion(q_wxyz)


def unity_to_server_matrix(T_unity: ArrayLike) -> FloatArray:
    """4x4 Unity transform -> server transform: diag(A, 1) T diag(A^T, 1).

    >>> unity_to_server_matrix(np.eye(4)).tolist() == np.eye(4).tolist()
    True
    """
    m = np.asarray(T_unity, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose matrix must be 4x4, got shape {m.shape}")
    C = np.eye(4)
    C[:3, :3] = UNITY_TO_SERVER
    return C @ m @ C.T


def server_to_unity_matrix(T_server: ArrayLike) -> FloatArray:
    """4x4 server transform -> Unity transform (inverse of unity_to_server_matrix).

    >>> server_to_unity_matrix(np.eye(4)).tolist() == np.eye(4).tolist()
    True
    """
    m = np.asarray(T_server, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose matrix must be 4x4, got shape {m.shape}")
    C = np.eye(4)
    C[:3, :3] = SERVER_TO_UNITY
    return C @ m @ C.T


def _linear_angular(v6: ArrayLike, what: str, linear_map, angular_map) -> FloatArray:  # noqa: ANN001
    v = _vec(v6, 6, what)
    return np.concatenate([linear_map(v[:3]), angular_map(v[3:])])


def unity_to_server_wrench(w6: ArrayLike) -> FloatArray:
    """Unity wrench [f, τ] -> server wrench [f, τ] (force: A, torque: -A).

    >>> unity_to_server_wrench([1, 0, 0, 0, 1, 0]).tolist()
    [0.0, -1.0, 0.0, 0.0, 0.0, -1.0]
    """
    return _linear_angular(w6, "wrench [f, τ]", unity_to_server_vector, unity_to_server_pseudovector)


def server_to_unity_wrench(w6: ArrayLike) -> FloatArray:
    """Server wrench [f, τ] -> Unity wrench [f, τ] (force: A^T, torque: -A^T).

    >>> server_to_unity_wrench([0, -1, 0, 0, 0, -1]).tolist()
    [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    """
    return _linear_angular(w6, "wrench [f, τ]", server_to_unity_vector, server_to_unity_pseudovector)


def unity_to_server_twist(v6: ArrayLike) -> FloatArray:
    """Unity twist [v, ω] -> server twist [v, ω] (v: A, ω: -A).

    >>> unity_to_server_twist([0, 0, 1, 0, 0, 0]).tolist()
    [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """
    return _linear_angular(v6, "twist [v, ω]", unity_to_server_vector, unity_to_server_pseudovector)


def server_to_unity_twist(v6: ArrayLike) -> FloatArray:
    """Server twist [v, ω] -> Unity twist [v, ω].

    >>> server_to_unity_twist([1, 0, 0, 0, 0, 0]).tolist()
    [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    """
    return _linear_angular(v6, "twist [v, ω]", server_to_unity_vector, server_to_unity_pseudovector)


__all__: Sequence[str] = [
    "UNITY_TO_SERVER",
    "SERVER_TO_UNITY",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "vec3_to_msg",
    "msg_to_vec3",
    "quaternion_to_msg",
    "msg_to_quaternion",
    "pose_to_matrix",
    "position_quaternion_to_matrix",
    "matrix_to_pose",
    "wrench_to_msg",
    "msg_to_wrench",
    "twist_to_msg",
    "msg_to_twist",
    "fill_pose_unchecked",
    "fill_wrench_unchecked",
    "fill_twist_unchecked",
    "pose_to_matrix_unchecked",
    "pose_to_matrix_quaternion_unchecked",
    "fill_pose_parts_unchecked",
    "quaternions_of_rotations",
    "unity_to_server_vector",
    "server_to_unity_vector",
    "unity_to_server_pseudovector",
    "server_to_unity_pseudovector",
    "unity_to_server_quaternion",
    "server_to_unity_quaternion",
    "unity_to_server_pose",
    "server_to_unity_pose",
    "unity_to_server_matrix",
    "server_to_unity_matrix",
    "unity_to_server_wrench",
    "server_to_unity_wrench",
    "unity_to_server_twist",
    "server_to_unity_twist",
]
