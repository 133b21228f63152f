"""frames: pb <-> numpy, quaternion <-> matrix, and the Unity <-> server conversion, both ways."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames as fr

SPEC = Path(fr.__file__).with_name("SPEC.md")

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite).map(np.array)
six_vectors = st.tuples(finite, finite, finite, finite, finite, finite).map(np.array)


@st.composite
def axes(draw: st.DrawFn) -> np.ndarray:
    v = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3)))
    n = np.linalg.norm(v)
    return v / n if n > 1e-3 else np.array([0.0, 0.0, 1.0])


def axis_angle_wxyz(axis: np.ndarray, angle: float) -> np.ndarray:
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


@st.composite
def quaternions_wxyz(draw: st.DrawFn) -> np.ndarray:
    """Unit quaternions spread over all rotations, plus the hard cases near identity and near π."""
    axis = draw(axes())
    kind = draw(st.sampled_from(["any", "identity", "pi"]))
    if kind == "any":
        angle = draw(st.floats(0.0, 2 * math.pi))
    elif kind == "identity":
        angle = draw(st.floats(0.0, 1e-6))
    else:
        angle = math.pi - draw(st.floats(-1e-6, 1e-6))
    q = axis_angle_wxyz(axis, angle)
    return q if draw(st.booleans()) else -q  # both signs of the double cover


def unity_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reuse the server strategy for Unity quaternions (same storage, order x, y, z, w)."""
    w, x, y, z = q_wxyz
    return np.array([x, y, z, w])


def unity_rotation_matrix(rotation_xyzw: np.ndarray) -> np.ndarray:
    """What Unity's `Quaternion * Vector3` computes: the standard formula on (x, y, z, w)."""
    x, y, z, w = rotation_xyzw
    return fr.quaternion_to_matrix([w, x, y, z])


def same_rotation(q1: np.ndarray, q2: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < tol)


# --- quaternion <-> matrix, pose <-> matrix -------------------------------------


@given(quaternions_wxyz())
def test_quaternion_matrix_round_trip(q: np.ndarray) -> None:
    R = fr.quaternion_to_matrix(q)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    back = fr.matrix_to_quaternion(R)
    assert back[0] >= 0.0
    assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-12)
    assert same_rotation(back, q, 1e-9)


def test_matrix_to_quaternion_exactly_at_pi() -> None:
    for axis in np.eye(3):
        R = 2.0 * np.outer(axis, axis) - np.eye(3)  # rotation by π about `axis`
        q = fr.matrix_to_quaternion(R)
        assert same_rotation(q, np.concatenate([[0.0], axis]), 1e-15)


def test_zero_quaternion_is_refused() -> None:
    with pytest.raises(ValueError, match="unit quaternion"):
        fr.quaternion_to_matrix([0, 0, 0, 0])


@given(quaternions_wxyz(), vectors)
def test_pose_matrix_round_trip(q: np.ndarray, p: np.ndarray) -> None:
    pose = pb.Pose(position=fr.vec3_to_msg(p), orientation=fr.quaternion_to_msg(q))
    T = fr.pose_to_matrix(pose)
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(T[:3, 3], p)
    back = fr.matrix_to_pose(T)
    assert fr.msg_to_vec3(back.position).tolist() == p.tolist()
    assert same_rotation(fr.msg_to_quaternion(back.orientation), q, 1e-9)
    np.testing.assert_allclose(fr.pose_to_matrix(back), T, atol=1e-12)
    np.testing.assert_allclose(fr.position_quaternion_to_matrix(p, q), T, atol=0)


def test_pose_to_matrix_normalizes_a_nearly_unit_quaternion() -> None:
    pose = pb.Pose(orientation=pb.Quaternion(w=1.0005))
    np.testing.assert_array_equal(fr.pose_to_matrix(pose), np.eye(4))


@given(six_vectors)
def test_wrench_and_twist_messages_keep_linear_then_angular(w: np.ndarray) -> None:
    msg = fr.wrench_to_msg(w)
    assert (msg.force.x, msg.force.y, msg.force.z, msg.torque.x, msg.torque.y, msg.torque.z) == tuple(w)
    assert fr.msg_to_wrench(msg).tolist() == w.tolist()
    tw = fr.twist_to_msg(w)
    assert (tw.linear.x, tw.angular.z) == (w[0], w[5])
    assert fr.msg_to_twist(tw).tolist() == w.tolist()


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="6 components"):
        fr.wrench_to_msg([1, 2, 3])
    with pytest.raises(ValueError, match="3 components"):
        fr.unity_to_server_vector([1, 2])
    with pytest.raises(ValueError, match="4x4"):
        fr.matrix_to_pose(np.eye(3))
    with pytest.raises(ValueError, match="4 components"):
        fr.unity_to_server_quaternion([0, 0, 1])


# --- the server's unchecked fast paths: bit for bit the checked functions -----------

any_float = st.floats(allow_nan=True, allow_infinity=True)
matrices = st.lists(st.one_of(any_float, st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5])), min_size=16, max_size=16).map(
    lambda values: np.array(values).reshape(4, 4)
)


def rigid(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    return fr.position_quaternion_to_matrix(p, q)


def filled_pose(T: np.ndarray) -> pb.Pose:
    msg = pb.TraineeState()
    with np.errstate(all="ignore"):  # degenerate matrices warn in matrix_to_pose, as before
        fr.fill_pose_unchecked(msg.proxy, T)
    return msg.proxy


@given(quaternions_wxyz(), vectors)
def test_fill_pose_unchecked_is_matrix_to_pose_for_rigid_transforms(q: np.ndarray, p: np.ndarray) -> None:
    T = rigid(q, p)
    assert filled_pose(T).SerializeToString() == fr.matrix_to_pose(T).SerializeToString()


@given(matrices)
def test_fill_pose_unchecked_is_matrix_to_pose_for_any_matrix(T: np.ndarray) -> None:
    """Degenerate, non-finite and non-rotation matrices too (they take the checked function's own path)."""
    with np.errstate(all="ignore"):
        expected = fr.matrix_to_pose(T).SerializeToString()
    assert filled_pose(T).SerializeToString() == expected


def test_fill_pose_unchecked_on_the_hard_cases() -> None:
    cases = [np.eye(4), np.zeros((4, 4)), np.diag([1.0, -1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, -1.0, 1.0]),
             np.diag([-1.0, -1.0, 1.0, 1.0]), np.full((4, 4), np.nan), np.full((4, 4), np.inf)]  # fmt: skip
    for T in cases:
        with np.errstate(all="ignore"):
            expected = fr.matrix_to_pose(T).SerializeToString()
        assert filled_pose(T).SerializeToString() == expected, T


@given(st.tuples(*[any_float] * 6).map(np.array))
def test_fill_wrench_and_twist_unchecked_are_the_checked_messages(v: np.ndarray) -> None:
    out = pb.SessionState()
    fr.fill_wrench_unchecked(out.team_wrench, v)
    fr.fill_twist_unchecked(out.payload_twist, v)
    assert out.team_wrench.SerializeToString() == fr.wrench_to_msg(v).SerializeToString()
    assert out.payload_twist.SerializeToString() == fr.twist_to_msg(v).SerializeToString()
    zero = pb.SessionState()
    fr.fill_wrench_unchecked(zero.team_wrench, np.zeros(6))  # an all-zero wrench is still present
    assert zero.HasField("team_wrench") and zero.team_wrench.HasField("force")


@given(quaternions_wxyz(), vectors, st.floats(1 - 1e-3, 1 + 1e-3))
def test_pose_to_matrix_unchecked_is_pose_to_matrix(q: np.ndarray, p: np.ndarray, scale: float) -> None:
    pose = pb.Pose(position=fr.vec3_to_msg(p), orientation=fr.quaternion_to_msg(q * scale))  # as validated: |q| ~ 1
    assert fr.pose_to_matrix_unchecked(pose).tobytes() == fr.pose_to_matrix(pose).tobytes()


# --- Unity <-> server ---------------------------------------------------------


def test_axis_map_is_the_documented_handedness_flip() -> None:
    A = fr.UNITY_TO_SERVER
    assert np.linalg.det(A) == -1.0
    np.testing.assert_array_equal(A @ A.T, np.eye(3))
    right, up, forward = np.eye(3)  # Unity x, y, z
    assert fr.unity_to_server_vector(forward).tolist() == [1.0, 0.0, 0.0]  # server x forward
    assert fr.unity_to_server_vector(right).tolist() == [0.0, -1.0, 0.0]  # server y is left
    assert fr.unity_to_server_vector(up).tolist() == [0.0, 0.0, 1.0]  # server z up
    for v in np.eye(3):  # the permutation functions agree with the documented matrices
        np.testing.assert_array_equal(fr.unity_to_server_vector(v), A @ v)
        np.testing.assert_array_equal(fr.server_to_unity_vector(v), fr.SERVER_TO_UNITY @ v)
        np.testing.assert_array_equal(fr.unity_to_server_pseudovector(v), -A @ v)


@given(vectors)
def test_vector_round_trips_are_exact(v: np.ndarray) -> None:
    assert fr.server_to_unity_vector(fr.unity_to_server_vector(v)).tolist() == v.tolist()
    assert fr.unity_to_server_vector(fr.server_to_unity_vector(v)).tolist() == v.tolist()
    assert fr.server_to_unity_pseudovector(fr.unity_to_server_pseudovector(v)).tolist() == v.tolist()
    assert fr.unity_to_server_pseudovector(fr.server_to_unity_pseudovector(v)).tolist() == v.tolist()


def test_infinity_stays_in_its_component() -> None:
    assert fr.unity_to_server_vector([math.inf, 0.0, 0.0]).tolist() == [0.0, -math.inf, 0.0]


@given(quaternions_wxyz(), vectors)
def test_rotation_commutes_with_conversion_unity_to_server(q: np.ndarray, v_unity: np.ndarray) -> None:
    """convert(R_u v) == R_s convert(v): the quaternion map is the conjugation A R A^T."""
    rot_u = unity_xyzw(q)
    q_s = fr.unity_to_server_quaternion(rot_u)
    assert np.linalg.norm(q_s) == pytest.approx(1.0, abs=1e-12)
    lhs = fr.unity_to_server_vector(unity_rotation_matrix(rot_u) @ v_unity)
    rhs = fr.quaternion_to_matrix(q_s) @ fr.unity_to_server_vector(v_unity)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    np.testing.assert_allclose(
        fr.quaternion_to_matrix(q_s), fr.UNITY_TO_SERVER @ unity_rotation_matrix(rot_u) @ fr.UNITY_TO_SERVER.T, atol=1e-12
    )


@given(quaternions_wxyz(), vectors)
def test_rotation_commutes_with_conversion_server_to_unity(q_s: np.ndarray, v_server: np.ndarray) -> None:
    rot_u = fr.server_to_unity_quaternion(q_s)
    lhs = fr.server_to_unity_vector(fr.quaternion_to_matrix(q_s) @ v_server)
    rhs = unity_rotation_matrix(rot_u) @ fr.server_to_unity_vector(v_server)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)


@given(quaternions_wxyz(), vectors)
def test_pose_round_trips_are_exact_both_ways(q: np.ndarray, p: np.ndarray) -> None:
    p_s, q_s = fr.unity_to_server_pose(p, unity_xyzw(q))
    p_u, q_u = fr.server_to_unity_pose(p_s, q_s)
    assert p_u.tolist() == p.tolist() and q_u.tolist() == (unity_xyzw(q) + 0.0).tolist()
    p_u, q_u = fr.server_to_unity_pose(p, q)
    p_s, q_s = fr.unity_to_server_pose(p_u, q_u)
    assert p_s.tolist() == p.tolist() and q_s.tolist() == (q + 0.0).tolist()


@given(quaternions_wxyz(), vectors)
def test_matrix_conversion_agrees_with_pose_conversion(q: np.ndarray, p: np.ndarray) -> None:
    rot_u = unity_xyzw(q)
    T_u = np.eye(4)
    T_u[:3, :3] = unity_rotation_matrix(rot_u)
    T_u[:3, 3] = p
    p_s, q_s = fr.unity_to_server_pose(p, rot_u)
    T_s = fr.unity_to_server_matrix(T_u)
    np.testing.assert_allclose(T_s, fr.position_quaternion_to_matrix(p_s, q_s), atol=1e-12)
    np.testing.assert_allclose(fr.server_to_unity_matrix(T_s), T_u, atol=1e-12)


def test_unity_yaw_right_is_server_clockwise_about_up() -> None:
    """Quaternion.Euler(0, 90, 0) turns Unity forward to Unity right; on the server
    forward (+x) must turn to right (-y): a -90 degree rotation about +z."""
    s = math.sqrt(0.5)
    rot_u = np.array([0.0, s, 0.0, s])
    np.testing.assert_allclose(unity_rotation_matrix(rot_u) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    _, q_s = fr.unity_to_server_pose([0, 0, 0], rot_u)
    assert same_rotation(q_s, axis_angle_wxyz(np.array([0.0, 0.0, 1.0]), -math.pi / 2), 1e-15)
    np.testing.assert_allclose(fr.quaternion_to_matrix(q_s) @ [1, 0, 0], [0, -1, 0], atol=1e-15)


# --- pseudo-vectors: angular velocity and torque --------------------------------


@given(axes(), st.floats(-3.0, 3.0), vectors)
def test_angular_velocity_maps_like_the_quaternion_axis(axis: np.ndarray, rate: float, _v: np.ndarray) -> None:
    """Spin at ω_u for dt in Unity; the converted rotation is a spin at pseudo(ω_u) on the server."""
    dt = 0.01
    omega_u = rate * axis
    q_u = axis_angle_wxyz(axis, rate * dt)  # (w, x, y, z) of exp(ω_u dt)
    rot_u = unity_xyzw(q_u)
    q_s = fr.unity_to_server_quaternion(rot_u)
    omega_s = fr.unity_to_server_pseudovector(omega_u)
    n = np.linalg.norm(omega_s)
    expected = axis_angle_wxyz(omega_s / n if n > 0 else np.array([0.0, 0.0, 1.0]), n * dt)
    assert same_rotation(q_s, expected, 1e-12)


@given(vectors, vectors)
def test_torque_of_a_lever_arm_maps_as_a_pseudovector(r_u: np.ndarray, f_u: np.ndarray) -> None:
    """τ = r × f computed in Unity components, then converted, equals r × f computed on the server."""
    tau_u = np.cross(r_u, f_u)
    tau_s_from_server = np.cross(fr.unity_to_server_vector(r_u), fr.unity_to_server_vector(f_u))
    np.testing.assert_allclose(fr.unity_to_server_pseudovector(tau_u), tau_s_from_server, atol=1e-9)
    w_s = fr.unity_to_server_wrench(np.concatenate([f_u, tau_u]))
    np.testing.assert_allclose(w_s[3:], tau_s_from_server, atol=1e-9)


@given(six_vectors, six_vectors)
def test_power_is_invariant_under_the_conversion(w_u: np.ndarray, v_u: np.ndarray) -> None:
    """P = F·v + τ·ω is physical: it must not depend on the frame convention."""
    power_u = w_u @ v_u
    w_s, v_s = fr.unity_to_server_wrench(w_u), fr.unity_to_server_twist(v_u)
    assert w_s @ v_s == pytest.approx(power_u, rel=1e-12, abs=1e-9)
    w_back, v_back = fr.server_to_unity_wrench(w_s), fr.server_to_unity_twist(v_s)
    assert w_back.tolist() == w_u.tolist() and v_back.tolist() == v_u.tolist()


def test_mapping_torque_as_a_plain_vector_would_break_power() -> None:
    """Why torque needs the extra sign: the naive map flips the rotational power."""
    tau_u, omega_u = np.array([0.0, 2.0, 0.0]), np.array([0.0, 3.0, 0.0])
    naive = fr.unity_to_server_vector(tau_u) @ fr.unity_to_server_pseudovector(omega_u)
    right = fr.unity_to_server_pseudovector(tau_u) @ fr.unity_to_server_pseudovector(omega_u)
    assert right == 6.0 == tau_u @ omega_u
    assert naive == -6.0


# --- SPEC.md worked example -------------------------------------------------------


def spec_example() -> dict[str, np.ndarray]:
    text = SPEC.read_text(encoding="utf-8")
    block = re.search(r"<!-- worked-example:begin -->(.*?)<!-- worked-example:end -->", text, re.S)
    assert block, "SPEC.md lost its worked example block"
    values = {}
    for name, numbers in re.findall(r"^\s*([a-z_.]+)\s*=\s*\(([^)]*)\)", block.group(1), re.M):
        values[name] = np.array([float(x) for x in numbers.split(",")])
    return values


def test_spec_worked_example_is_what_the_code_computes() -> None:
    ex = spec_example()
    expected_names = {
        "unity.position", "unity.rotation_xyzw", "unity.force", "unity.torque",
        "server.position", "server.quaternion_wxyz", "server.force", "server.torque",
        "unity.angular_velocity", "server.angular_velocity",
    }
    assert expected_names <= set(ex), f"missing {expected_names - set(ex)}"
    p_s, q_s = fr.unity_to_server_pose(ex["unity.position"], ex["unity.rotation_xyzw"])
    np.testing.assert_allclose(p_s, ex["server.position"], atol=1e-8)
    np.testing.assert_allclose(q_s, ex["server.quaternion_wxyz"], atol=1e-8)
    w_s = fr.unity_to_server_wrench(np.concatenate([ex["unity.force"], ex["unity.torque"]]))
    np.testing.assert_allclose(w_s[:3], ex["server.force"], atol=1e-8)
    np.testing.assert_allclose(w_s[3:], ex["server.torque"], atol=1e-8)
    np.testing.assert_allclose(
        fr.unity_to_server_pseudovector(ex["unity.angular_velocity"]), ex["server.angular_velocity"], atol=1e-8
    )
    # and the way back, which is what a Unity client does with a WrenchOut
    w_u = fr.server_to_unity_wrench(np.concatenate([ex["server.force"], ex["server.torque"]]))
    np.testing.assert_allclose(w_u, np.concatenate([ex["unity.force"], ex["unity.torque"]]), atol=1e-8)
    p_u, r_u = fr.server_to_unity_pose(ex["server.position"], ex["server.quaternion_wxyz"])
    np.testing.assert_allclose(p_u, ex["unity.position"], atol=1e-8)
    np.testing.assert_allclose(r_u, ex["unity.rotation_xyzw"], atol=1e-8)


def test_docstring_examples_run() -> None:
    """Every docstring example of cocarry.protocol.frames is a test."""
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module("cocarry.protocol.frames"))
    assert result.attempted > 0 and result.failed == 0


@st.composite
def _near_identity_and_pi(draw: st.DrawFn) -> np.ndarray:
    import pinocchio as pin

    axis = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 3)))
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.0, 0.0, 1.0])
    angle = draw(st.one_of(st.floats(-1e-6, 1e-6), st.floats(-math.pi, math.pi), st.floats(math.pi - 1e-6, math.pi), st.just(math.pi)))
    noise = draw(st.floats(-1e-9, 1e-9))
    return pin.exp3(axis / np.linalg.norm(axis) * angle) + noise  # slightly off orthonormal too


@settings(max_examples=200, deadline=None)
@given(st.lists(_near_identity_and_pi(), min_size=1, max_size=7))
def test_a_batch_of_rotations_gives_each_the_bits_it_gets_alone(rotations: list) -> None:
    """The server converts a SessionState's poses in one call and replay converts thousands: each
    quaternion must be the bits of :func:`matrix_to_quaternion` of its matrix alone."""
    batch = fr.quaternions_of_rotations(np.array(rotations))
    alone = np.array([fr.matrix_to_quaternion(R) for R in rotations])
    assert batch.view(np.uint64).tolist() == alone.view(np.uint64).tolist()
    assert np.all(batch[:, 0] >= 0.0) and np.allclose(np.linalg.norm(batch, axis=1), 1.0)


def test_degenerate_rotations_give_what_the_arithmetic_gives_without_warnings() -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = fr.quaternions_of_rotations(np.array([np.full((3, 3), np.nan), np.eye(3) * 1e308, np.zeros((3, 3))]))
    assert np.isnan(out[0]).all() and out[2].tolist() == [1.0, 0.0, 0.0, 0.0]
