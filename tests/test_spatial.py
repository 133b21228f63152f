"""SE(3) helpers against independent textbook formulas (Lynch & Park), property-based."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cocarry.server import spatial as S

finite = st.floats(-3.0, 3.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


def unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])


def rodrigues(omega_hat: np.ndarray, theta: float) -> np.ndarray:
    """Modern Robotics eq. 3.51."""
    W = S.VecToso3(omega_hat)
    return np.eye(3) + np.sin(theta) * W + (1 - np.cos(theta)) * W @ W


def exp6_lynch_park(omega_hat: np.ndarray, v: np.ndarray, theta: float) -> np.ndarray:
    """Modern Robotics eq. 3.88 for a unit screw (ω̂, v) and angle θ."""
    W = S.VecToso3(omega_hat)
    G = np.eye(3) * theta + (1 - np.cos(theta)) * W + (theta - np.sin(theta)) * W @ W
    return S.RpToTrans(rodrigues(omega_hat, theta), G @ v)


near_identity = st.floats(1e-7, 1e-3)
near_pi = st.floats(np.pi - 1e-3, np.pi - 1e-9)
generic = st.floats(1e-3, np.pi - 1e-3)


@settings(max_examples=150, deadline=None)
@given(vec3, vec3, st.one_of(near_identity, near_pi, generic))
def test_exp6_matches_lynch_park(axis, v, theta):
    w = unit(axis)
    T = S.MatrixExp6(np.concatenate([v * theta, w * theta]))
    np.testing.assert_allclose(T, exp6_lynch_park(w, v, theta), atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(vec3, vec3, st.one_of(near_identity, near_pi, generic))
def test_log6_inverts_exp6_including_near_pi(axis, v, theta):
    w = unit(axis)
    T = exp6_lynch_park(w, v, theta)
    V = S.MatrixLog6(T)
    # exp(log T) = T always; and log(exp V) = V away from the π ambiguity (sign of ω at π).
    np.testing.assert_allclose(S.MatrixExp6(V), T, atol=1e-8)
    assert abs(np.linalg.norm(V[3:]) - theta) < 1e-6


def test_log6_at_exactly_pi():
    T = S.RpToTrans(np.diag([1.0, -1.0, -1.0]), np.array([0.1, 0.2, 0.3]))  # trace R = −1
    V = S.MatrixLog6(T)
    assert np.isclose(np.linalg.norm(V[3:]), np.pi)
    np.testing.assert_allclose(S.MatrixExp6(V), T, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec3, vec3, vec3, vec3, vec3)
def test_adjoint_is_a_homomorphism_and_conjugation(a1, p1, a2, p2, V3):
    T1 = S.RpToTrans(rodrigues(unit(a1), np.linalg.norm(a1)), p1)
    T2 = S.RpToTrans(rodrigues(unit(a2), np.linalg.norm(a2)), p2)
    np.testing.assert_allclose(S.Adjoint(T1 @ T2), S.Adjoint(T1) @ S.Adjoint(T2), atol=1e-9)
    V = np.concatenate([V3, p2])
    np.testing.assert_allclose(S.VecTose3(S.Adjoint(T1) @ V), T1 @ S.VecTose3(V) @ S.TransInv(T1), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec3, vec3, vec3, vec3, vec3, vec3)
def test_wrench_transform_preserves_power(axis, p, v, w, f, tau):
    T_ab = S.RpToTrans(rodrigues(unit(axis), np.linalg.norm(axis)), p)
    V_b = np.concatenate([v, w])
    F_b = np.concatenate([f, tau])
    V_a = S.Adjoint(T_ab) @ V_b
    F_a = S.TransformWrench(T_ab, F_b)
    assert np.isclose(F_a @ V_a, F_b @ V_b, atol=1e-8)
    np.testing.assert_allclose(F_a, S.Adjoint(S.TransInv(T_ab)).T @ F_b, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec3, vec3, vec3)
def test_inertia_at_frame_preserves_kinetic_energy(axis, p, v):
    G = S.SpatialInertia(500.0, np.diag([100.0, 170.0, 250.0]))
    T_ab = S.RpToTrans(rodrigues(unit(axis), np.linalg.norm(axis)), p)
    G_b = S.InertiaAtFrame(G, T_ab)
    V_b = np.concatenate([v, axis])
    V_a = S.Adjoint(T_ab) @ V_b
    assert np.isclose(V_b @ G_b @ V_b, V_a @ G @ V_a, rtol=1e-10, atol=1e-8)


def test_ad_is_the_lie_bracket():
    rng = np.random.default_rng(1)
    V, W = rng.normal(size=6), rng.normal(size=6)
    bracket = S.VecTose3(V) @ S.VecTose3(W) - S.VecTose3(W) @ S.VecTose3(V)
    np.testing.assert_allclose(S.VecTose3(S.ad(V) @ W), bracket, atol=1e-12)


def test_order_converters_round_trip_and_name_the_parts():
    paper = np.array([1.0, 2, 3, 10, 20, 30])  # (ω, v) as in the paper
    ours = S.FromAngularFirst(paper)
    assert ours[:3].tolist() == [10, 20, 30] and ours[3:].tolist() == [1, 2, 3]
    np.testing.assert_array_equal(S.ToAngularFirst(ours), paper)


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_zyx_round_trip_and_quaternions(z, y, x):
    R = S.RotZYX(z, y, x)
    np.testing.assert_allclose(S.RotZYX(*S.EulerZYXFromRot(R, None, 1e-9)), R, atol=1e-9)
    np.testing.assert_allclose(S.QuatToRot(S.RotToQuat(R)), R, atol=1e-9)


def test_euler_refuses_the_wrist_singularity():
    import pytest

    with pytest.raises(S.SingularPoseError, match="θ2"):
        S.EulerZYXFromRot(S.RotZYX(0.3, np.pi / 2 - 1e-4, 0.2), None, 1e-3)


@settings(max_examples=200, deadline=None)
@given(vec3, vec3, vec3, st.one_of(near_identity, near_pi, generic), st.booleans())
def test_rotation_vector_between_is_the_log_of_the_relative_rotation(axis_a, angle_a, axis, theta, flip):
    """RotationVectorBetween(qa, qb) = log(R(qa)ᵀ R(qb)), near identity, near π, and for -q (same rotation)."""
    import pinocchio as pin

    Ra = rodrigues(unit(axis_a), float(np.linalg.norm(angle_a)))
    omega = unit(axis) * theta
    Rb = Ra @ rodrigues(unit(axis), theta)
    qa, qb = S.RotToQuat(Ra), S.RotToQuat(Rb)
    if flip:
        qb = -qb
    w = np.array(S.RotationVectorBetween(tuple(qa.tolist()), tuple(qb.tolist())))
    if theta < np.pi - 1e-6:
        np.testing.assert_allclose(w, omega, atol=1e-9)
    else:  # at π, ω and −ω are the same rotation
        assert min(np.abs(w - omega).max(), np.abs(w + omega).max()) < 1e-6
    np.testing.assert_allclose(pin.exp3(w), Ra.T @ Rb, atol=1e-12)


def test_rotation_vector_between_equal_rotations_is_zero():
    q = (0.5, 0.5, -0.5, 0.5)
    assert S.RotationVectorBetween(q, q) == (0.0, 0.0, 0.0)
    assert S.RotationVectorBetween(q, tuple(-c for c in q)) == (0.0, 0.0, 0.0)
