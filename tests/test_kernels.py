"""The compiled kernels against the readable reference math (spatial.py, robot.py, Pinocchio)."""

from __future__ import annotations

import numpy as np
import pytest
import pinocchio as pin
from hypothesis import given, settings
from hypothesis import strategies as st

from cocarry.server import kernels as K
from cocarry.server import spatial as S
from cocarry.server.config import RobotConfig
from cocarry.server.robot import Kinematics, RobotDynamics

finite = st.floats(-2.0, 2.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.one_of(st.floats(1e-12, 1e-2), st.floats(1e-2, np.pi - 1e-2), st.floats(np.pi - 1e-2, np.pi - 1e-12))


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])


@settings(max_examples=300, deadline=None)
@given(vec3, vec3, angle)
def test_exp6_and_log6_match_pinocchio_near_identity_and_pi(axis, v, theta):
    V = np.concatenate([v, unit(axis) * theta])
    T = S.MatrixExp6(V)
    np.testing.assert_allclose(K.exp6(V), T, atol=1e-11)
    L = K.log6(T)
    np.testing.assert_allclose(S.MatrixExp6(L), T, atol=1e-11)
    assert abs(np.linalg.norm(L[3:]) - theta) < 1e-9


def test_log6_at_exactly_pi_and_identity():
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)):
        T = S.RpToTrans(R, np.array([0.3, -0.2, 0.1]))
        np.testing.assert_allclose(S.MatrixExp6(K.log6(T)), T, atol=1e-12)


def test_transform_helpers():
    rng = np.random.default_rng(2)
    A = S.MatrixExp6(rng.normal(size=6))
    B = S.MatrixExp6(rng.normal(size=6))
    np.testing.assert_allclose(K.matmul4(A, B), A @ B, atol=1e-14)
    np.testing.assert_allclose(K.trans_inv(A), S.TransInv(A), atol=1e-14)


def _box_projection_reference(raw, W, limits):
    """argmin (F − raw)ᵀ W (F − raw) over the box, by scipy's bounded least squares (W = CᵀC)."""
    from scipy.optimize import lsq_linear

    C = np.linalg.cholesky(W).T
    return lsq_linear(C, C @ raw, bounds=(-limits, limits), method="bvls", tol=1e-14).x


def test_sensor_kernel_matches_the_reference_formula():
    """Raw wrench (eq. 17–19, the gyroscopic term shared by the trainees holding on), then each
    saturation mode against its own reference, then the t3 filter."""
    rng = np.random.default_rng(5)
    m = 3
    G = S.SpatialInertia(500.0, np.diag([130.0, 208.0, 260.0]))
    G_p = np.array([S.InertiaAtFrame(G, S.MatrixExp6(rng.normal(size=6) * 0.5)) for _ in range(m)])
    W_p = np.linalg.inv(G_p)
    ee = np.array([S.MatrixExp6(rng.normal(size=6) * 0.3) for _ in range(m)])
    handle = np.array([T @ S.MatrixExp6(rng.normal(size=6) * 0.01) for T in ee])
    V_E = rng.normal(size=(m, 6)) * 0.1
    limits = np.array([[400.0] * 3 + [60.0] * 3, [200.0] * 3 + [30.0] * 3, [1e6] * 6])
    previous = rng.normal(size=(m, 6))
    active = np.array([True, True, False])
    dt1, dt2, t4, alpha = 0.02, 0.5, 0.15, 0.1
    outputs = {mode: K.sensor_wrenches(ee, V_E, handle, G_p, W_p, limits, previous, active, dt1, dt2, t4, alpha, i)[:2]
               for i, mode in enumerate(K.SATURATION_MODES)}
    for k in range(m):
        if not active[k]:
            for out, over in outputs.values():
                assert not out[k].any() and not over[k].any()
            continue
        T_fb = ee[k] @ S.MatrixExp6(t4 * V_E[k])
        V_t = S.MatrixLog6(S.TransInv(T_fb) @ handle[k]) / dt1
        raw = G_p[k] @ ((V_t - V_E[k]) / (2 * dt2)) - 0.5 * S.ad(V_E[k]).T @ (G_p[k] @ V_E[k])  # two hold on
        assert np.any(np.abs(raw) > limits[k])  # the case is one that saturates
        factor = min(1.0, float(np.min(limits[k] / np.abs(raw))))
        expected = {
            "scale": raw * factor,
            "clip": np.clip(raw, -limits[k], limits[k]),
            "project": _box_projection_reference(raw, W_p[k], limits[k]),
        }
        for mode, (out, over) in outputs.items():
            np.testing.assert_allclose(out[k], previous[k] + alpha * (expected[mode] - previous[k]), rtol=1e-8, atol=1e-6)
        # the projection's flags name exactly the components that end on their limit
        at_limit = np.isclose(np.abs(expected["project"]), limits[k], rtol=1e-9)
        np.testing.assert_array_equal(outputs["project"][1][k], at_limit)


@pytest.mark.parametrize("seed", range(6))
def test_the_projection_onto_the_box_is_monotone_and_clipping_is_not(seed):
    """Why the default saturation is stable: the projection P in the mobility metric W = G_p⁻¹
    satisfies (P(r₁) − P(r₂))ᵀ W (r₁ − r₂) ≥ ‖P(r₁) − P(r₂)‖²_W (firm non-expansiveness), so
    F = P(K e) is a monotone, conservative force in the pose gap e = W r (up to the constant
    2·dt1·dt2) and cannot pump energy. The per-component clip fails this for a proxy off the CoM."""
    rng = np.random.default_rng(seed)
    mass = float(rng.uniform(50, 5000))
    a, b, c = rng.uniform(0.5, 2.5, 3)
    G = S.SpatialInertia(mass, np.diag([mass * (b * b + c * c), mass * (a * a + c * c), mass * (a * a + b * b)]) / 12)
    lever = rng.normal(size=3)
    lever *= rng.uniform(0.5, 1.5) / np.linalg.norm(lever)
    T_lcp = S.RpToTrans(S.RotZYX(*rng.uniform(-np.pi, np.pi, 3)), lever)
    W = np.linalg.inv(S.InertiaAtFrame(G, T_lcp))
    limits = np.array([400.0] * 3 + [60.0] * 3) * rng.uniform(0.3, 1.0)
    F, at, L = np.empty(6), np.empty(6, dtype=np.bool_), np.empty((9, 6))

    def project(r):
        K.project_box_into(r, W, limits, F, at, L)
        return F.copy()

    worst_clip = np.inf
    for _ in range(300):
        r1, r2 = rng.normal(size=(2, 6)) * limits * rng.uniform(0.1, 20.0)
        p1, p2 = project(r1), project(r2)
        assert np.all(np.abs(p1) <= limits * (1 + 1e-12))
        d = p1 - p2
        assert d @ W @ (r1 - r2) >= d @ W @ d - 1e-9 * (1 + abs(d @ W @ d))
        c1, c2 = np.clip(r1, -limits, limits), np.clip(r2, -limits, limits)
        worst_clip = min(worst_clip, (c1 - c2) @ W @ (r1 - r2))
    assert worst_clip < 0.0  # clipping a coupled stiffness is not monotone: it can generate energy


def test_ik_and_fk_kernels_match_the_kinematics():
    kin = Kinematics(RobotConfig())
    rng = np.random.default_rng(9)
    q = np.concatenate([rng.uniform(-0.5, 0.5, (4, 3)), rng.uniform(-1.2, 1.2, (4, 3))], axis=1)
    T_sE = kin.forward_many(q)
    hist = np.repeat(q[:, None, :], 3, axis=1)
    q_ref, qd, qdd, qddd, singular = K.ik_references(np.repeat(np.eye(4)[None], 4, 0), T_sE, hist, 0.05, 0.02, 1e-3)
    np.testing.assert_allclose(q_ref, q, atol=1e-12)
    assert not singular.any() and np.abs(qd).max() < 1e-8
    J = np.repeat(np.eye(6)[None], 4, 0)
    ee, V = K.end_effectors(q, q, J, np.repeat(np.eye(4)[None], 4, 0))
    np.testing.assert_allclose(ee, T_sE, atol=1e-14)
    np.testing.assert_allclose(V, q)
    bad = np.array([S.RpToTrans(S.RotZYX(0.1, np.pi / 2, 0.0), np.zeros(3))])
    _, _, _, _, singular = K.ik_references(np.eye(4)[None], bad, hist[:1], 0.05, 0.02, 1e-3)
    assert singular.all()


@pytest.mark.parametrize("tilt", [0.0, 0.05])
def test_ik_crosses_the_wrist_singularity_without_a_branch_flip(tilt):
    """A target turning 180° about y (exactly through θ2 = π/2, and tilted to pass near it): the
    references never jump (each wrist step within the rate limit), on y itself θ2 goes on past
    π/2 with θ1, θ3 still (no flip by π), and the FK of the references keeps the target's
    orientation within 0.5° away from the singularity and within 3° near it (the 3-R wrist's
    one lost component while θ1 is rate-limited)."""
    dt, max_step = 1e-3, 20.0 * 1e-3
    axis = np.array([tilt, 1.0, 0.4 * tilt]) / np.linalg.norm([tilt, 1.0, 0.4 * tilt])
    kin = Kinematics(RobotConfig())
    hist = np.zeros((1, 3, 6))
    worst_far = worst_near = 0.0
    for k in range(1, 3001):  # 180° in 3 s
        R = S.MatrixExp6(np.concatenate([[0, 0, 0], axis * np.pi * k / 3000]))[:3, :3]
        target = S.RpToTrans(R, np.zeros(3))[None]
        q_ref, qd, _, _, singular = K.ik_references(np.eye(4)[None], target, hist, 0.05, max_step, dt)
        assert np.all(np.abs(q_ref[0, 3:] - hist[0, 0, 3:]) <= max_step + 1e-12)
        assert np.all(np.abs(qd[0, 3:]) <= max_step / dt + 1e-9)
        R_ref = kin.forward(q_ref[0])[:3, :3]
        err = np.degrees(np.arccos(np.clip((np.trace(R_ref.T @ R) - 1) / 2, -1, 1)))
        if abs(np.cos(q_ref[0, 4])) > 0.2:
            worst_far = max(worst_far, err)
        else:
            worst_near = max(worst_near, err)
        hist = np.concatenate([q_ref[:, None], hist[:, :2]], axis=1)
    if tilt == 0.0:
        assert hist[0, 0, 4] == pytest.approx(np.pi, abs=1e-6)  # past π/2, on the continuous branch
        assert np.abs(hist[0, 0, [3, 5]]).max() < 1e-6
    assert worst_far < 0.5 and worst_near < 3.0, (worst_far, worst_near)
