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
    outputs = {mode: K.sensor_wrenches(ee, V_E, handle, G_p, W_p, limits, previous, active, dt1, dt2, t4, alpha, i)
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
    F, at, L = np.empty(6), np.empty(6, dtype=np.bool_), np.empty((6, 6))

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
    q_ref, qd, qdd, qddd, singular = K.ik_references(np.repeat(np.eye(4)[None], 4, 0), T_sE, hist, 0.05, 1e-3)
    np.testing.assert_allclose(q_ref, q, atol=1e-12)
    assert not singular.any() and np.abs(qd).max() < 1e-8
    J = np.repeat(np.eye(6)[None], 4, 0)
    ee, V = K.end_effectors(q, q, J, np.repeat(np.eye(4)[None], 4, 0))
    np.testing.assert_allclose(ee, T_sE, atol=1e-14)
    np.testing.assert_allclose(V, q)
    bad = np.array([S.RpToTrans(S.RotZYX(0.1, np.pi / 2, 0.0), np.zeros(3))])
    _, _, _, _, singular = K.ik_references(np.eye(4)[None], bad, hist[:1], 0.05, 1e-3)
    assert singular.all()


def test_inverse_system_kernel_matches_a_numpy_transcription():
    cfg = RobotConfig()
    est = RobotDynamics(cfg, True)
    rng = np.random.default_rng(4)
    q, qd, qdd, q_ref, qd_ref, qdd_ref, qddd_ref, F, Fd = (rng.normal(size=(1, 6)) * 0.2 for _ in range(9))
    dq, dv, M = (np.array(a)[None] for a in pin.computeRNEADerivatives(est.model, est.data, q[0], qd[0], qdd[0]))
    tau = est.data.tau.copy()[None]
    pin.computeJointJacobiansTimeVariation(est.model, est.data, q[0], qd[0])
    J = pin.getFrameJacobian(est.model, est.data, est.ee, pin.LOCAL)[None]
    Jd = pin.getFrameJacobianTimeVariation(est.model, est.data, est.ee, pin.LOCAL)[None]
    kp, kd, ka = np.array(cfg.kp), np.array(cfg.kd), np.array(cfg.ka)
    m = est.motor
    U = K.inverse_system(tau, dq, dv, M, J, Jd, q, qd, qdd, q_ref, qd_ref, qdd_ref, qddd_ref, F, Fd,
                         kp, kd, ka, est.damping, m.La, m.Ra, m.torque_per_amp, m.back_emf)
    jerk = qddd_ref[0] + ka * (qdd_ref[0] - qdd[0]) + kd * (qd_ref[0] - qd[0]) + kp * (q_ref[0] - q[0])
    tau_req = tau[0] + est.damping * qd[0] + J[0].T @ F[0]
    tau_dot = dq[0] @ qd[0] + dv[0] @ qdd[0] + M[0] @ jerk + est.damping * qdd[0] + Jd[0].T @ F[0] + J[0].T @ Fd[0]
    expected = m.La * tau_dot / m.torque_per_amp + m.Ra * tau_req / m.torque_per_amp + m.back_emf * qd[0]
    np.testing.assert_allclose(U[0], expected, rtol=1e-12, atol=1e-9)


def test_a_change_to_chain_py_drops_the_compiled_steps_cache(tmp_path):
    """numba revalidates session_ticks' cache against kernels.py only; chain.py is compiled into it."""
    source = tmp_path / "chain.py"
    source.write_text("v1")
    cached = [tmp_path / "kernels.session_ticks-640.py311.nbi", tmp_path / "kernels.session_ticks-640.py311.1.nbc",
              tmp_path / "kernels.session_ticks_batch-800.py311.nbi"]  # fmt: skip
    other = tmp_path / "kernels.exp6-49.py311.nbi"
    for f in [*cached, other]:
        f.write_text("x")
    args = (tmp_path, source, "kernels.session_ticks*-*.nb[ic]", "stamp")  # the pattern kernels.py drops
    assert K.drop_stale_cache(*args)  # no stamp yet: whatever is cached is of unknown age
    assert not any(f.exists() for f in cached) and other.exists()
    for f in cached:
        f.write_text("x")  # recompiled
    assert not K.drop_stale_cache(*args)  # same source: the cache stays
    assert all(f.exists() for f in cached)
    source.write_text("v2")
    assert K.drop_stale_cache(*args)
    assert not any(f.exists() for f in cached) and other.exists()


def test_the_compiled_steps_jacobian_cache_changes_no_result():
    """session_ticks reuses the robots' Jacobians of the last call's end only for exactly that (q, q̇)."""
    from cocarry.server.config import default_config
    from cocarry.server.physics import HandleCommands, SessionModel

    model = SessionModel(default_config(2))
    state = model.initial_state()
    rng = np.random.default_rng(3)
    raw = state.proxy_T.copy()
    raw[:, :3, 3] += rng.normal(size=(2, 3)) * 0.01
    commands = HandleCommands(
        active=np.ones(2, dtype=bool), anchor=np.tile(np.eye(4), (2, 1, 1)), raw_T=raw, velocity=rng.normal(size=(2, 3)) * 0.05,
        omega=rng.normal(size=(2, 3)) * 0.1, since_tick=np.zeros(2, dtype=np.int64), max_extrapolation_s=0.05, kick=np.zeros(6), kick_until=0,
    )  # fmt: skip
    start = model.flatten(state)
    a = model.advance_flat(start, 0, commands, 30)
    warm = model.advance_flat(a[0], 30, commands, 30)  # starts where the cache is
    assert model._jacobians[:, 0].all()
    model._jacobians[:] = 0.0
    cold = model.advance_flat(a[0], 30, commands, 30)
    stale = model.advance_flat(start, 0, commands, 30)  # the cache holds another state's Jacobians
    for x, y in [(warm, cold), (a, stale)]:
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)


def test_stretches_in_one_batch_equal_one_call_each():
    """Replay's deferred physics: stretches with their own commands, back to back in one compiled call,
    give bit for bit what one advance_flat call per stretch gives (each from a cold Jacobian cache)."""
    import pytest

    from cocarry.server.config import default_config
    from cocarry.server.physics import HandleCommands, SessionModel, pack_commands

    model = SessionModel(default_config(2))
    state = model.initial_state()
    rng = np.random.default_rng(11)
    stretches = []
    for s in range(25):
        raw = state.proxy_T.copy()
        raw[:, :3, 3] += rng.normal(size=(2, 3)) * 0.01
        stretches.append(HandleCommands(
            active=np.array([s % 4 != 1, s % 5 != 2]), anchor=np.tile(np.eye(4), (2, 1, 1)), raw_T=raw,
            velocity=rng.normal(size=(2, 3)) * 0.05, omega=rng.normal(size=(2, 3)) * 0.1, since_tick=np.array([4 * s, 4 * s - 2]),
            max_extrapolation_s=0.03 if s % 2 else 0.05, kick=rng.normal(size=6), kick_until=40 + s,
        ))  # fmt: skip
    ks = rng.integers(1, 9, size=25)
    ticks = np.concatenate([[0], np.cumsum(ks)[:-1]])
    flat, ends, wrenches, flags = model.flatten(state), [], [], []
    for c, k, t in zip(stretches, ks, ticks):
        model._jacobians[:] = 0.0
        flat, w, f = model.advance_flat(flat, int(t), c, int(k))
        ends.append(flat)
        wrenches.append(w)
        flags.append(f)
    model._jacobians[:] = 0.0
    b_ends, b_wrenches, b_flags = model.advance_flat_batch(model.flatten(state), ticks, np.stack([pack_commands(c) for c in stretches]), ks)
    np.testing.assert_array_equal(np.stack(ends), b_ends)
    np.testing.assert_array_equal(np.concatenate(wrenches), b_wrenches)
    np.testing.assert_array_equal(np.concatenate(flags), b_flags)
    assert np.concatenate(flags).any() and not np.concatenate(flags).all()
    packed = np.stack([pack_commands(c) for c in stretches])
    with pytest.raises(ValueError, match="each starting where the one before ended"):
        model.advance_flat_batch(model.flatten(state), ticks + np.arange(25), packed, ks)
    with pytest.raises(ValueError, match="packed commands"):
        model.advance_flat_batch(model.flatten(state), ticks, packed[:, :-1], ks)
