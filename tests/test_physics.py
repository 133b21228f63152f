"""The physics core: payload, virtual robot, virtual force sensor and the paper's scenarios."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cocarry.server import paper_scenarios as sc
from cocarry.server.config import RobotConfig, SessionConfig, default_config, load_config
from cocarry.server.physics import PayloadDynamics, SessionModel
from cocarry.server.robot import Kinematics, RobotDynamics, controller_gains, inverse_system_voltages, plant_steps
from cocarry.server.spatial import Adjoint, MatrixLog6, RotZYX, RpToTrans, SingularPoseError, TransInv

# ---- config ---------------------------------------------------------------------


def test_config_toml_round_trip_and_overrides(tmp_path):
    cfg = default_config(3)
    path = tmp_path / "s.toml"
    path.write_text(cfg.to_toml())
    assert load_config(path) == cfg
    changed = cfg.with_overrides({"sensor.dt1": 2 * cfg.sensor.dt1, "trainees.2.force_limit": 150})
    assert changed.sensor.dt1 == 2 * cfg.sensor.dt1 and changed.trainees[2].force_limit == 150.0
    assert changed.stiffness == pytest.approx(cfg.stiffness / 2)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"sensor.dtx": 1.0}, "unknown config key"),
        ({"sensor.dt1": -1.0}, "positive"),
        ({"dt": 0.0}, "positive"),
        ({"sensor.dt1": 1e-4}, "at least one physics step"),
        ({"robot.ka": [1.0] * 6}, "Routh"),
        ({"payload.inertia": [1.0, 1.0, 5.0]}, "triangle"),
        ({"non_inertial.model": "magic"}, "orbital"),
    ],
)
def test_config_invariants_are_checked_at_load(overrides, message):
    with pytest.raises(ValueError, match=message):
        default_config(2).with_overrides(overrides)


def test_a_derived_inertia_follows_mass_and_size_overrides_and_a_given_one_stays():
    cfg = default_config(2)
    heavy = cfg.with_overrides({"payload.mass": 3000.0})
    np.testing.assert_allclose(heavy.payload.inertia, np.array(cfg.payload.inertia) * 6)
    cube = cfg.with_overrides({"payload.size": [1.5, 1.5, 1.5]})
    assert cube.payload.inertia == pytest.approx((187.5,) * 3)
    given = cfg.with_overrides({"payload.inertia": [100.0, 170.0, 250.0]}).with_overrides({"payload.mass": 3000.0})
    assert given.payload.inertia == (100.0, 170.0, 250.0)


def test_config_rejects_bad_toml_with_the_file_name(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("dt = [")
    with pytest.raises(ValueError, match="bad.toml"):
        load_config(path)


# ---- payload ----------------------------------------------------------------------


def test_torque_free_asymmetric_payload_conserves_energy_and_momentum():
    cfg = default_config(1).with_overrides({"payload.inertia": [100.0, 170.0, 250.0]})
    body = PayloadDynamics(cfg)
    T = np.eye(4)
    V = np.array([0.3, -0.1, 0.2, 0.4, 1.1, -0.6])  # tumbling about an axis near the unstable middle one

    def energy(V):
        return 0.5 * V @ body.G @ V

    def momentum_station(T, V):  # spatial momentum in the fixed frame: Ad(T⁻¹)ᵀ G V
        return Adjoint(TransInv(T)).T @ (body.G @ V)

    E0, P0 = energy(V), momentum_station(T, V)
    for _ in range(20000):  # 20 s at 1 ms
        T, V = body.step(T, V, np.zeros(6), 1e-3)
    assert abs(energy(V) - E0) / E0 < 1e-9
    np.testing.assert_allclose(momentum_station(T, V), P0, rtol=0, atol=1e-8 * np.abs(P0).max())
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)


def test_orbital_frame_along_track_equilibrium_and_cw_drift():
    n = 1.13e-3
    cfg = default_config(1).with_overrides({"non_inertial.model": "orbital", "non_inertial.orbit_rate": n})
    body = PayloadDynamics(cfg)
    # Along-track offset at rest, principal axes aligned with Hill's frame: an equilibrium.
    T = RpToTrans(np.eye(3), np.array([0.0, 5.0, 0.0]))
    V = np.zeros(6)
    for _ in range(1000):
        T, V = body.step(T, V, np.zeros(6), 0.01)
    assert np.abs(V).max() < 1e-12 and np.allclose(T[:3, 3], [0, 5, 0], atol=1e-12)
    # Radial offset at rest: Clohessy–Wiltshire x(t) = (4 − 3 cos nt) x0, y(t) = 6 (sin nt − nt) x0.
    x0 = 1.0
    T = RpToTrans(np.eye(3), np.array([x0, 0.0, 0.0]))
    V = np.zeros(6)
    steps, dt = 6000, 0.1  # 600 s
    for _ in range(steps):
        T, V = body.step(T, V, np.zeros(6), dt)
    t = steps * dt
    expected = np.array([(4 - 3 * np.cos(n * t)) * x0, 6 * (np.sin(n * t) - n * t) * x0, 0.0])
    np.testing.assert_allclose(T[:3, 3], expected, atol=1e-6)


# ---- robot ----------------------------------------------------------------------


def _track(robot_cfg: RobotConfig, seconds: float = 2.0, dt: float = 1e-3) -> float:
    """Max joint tracking error after the first 0.5 s for a sine reference under a tip load."""
    true, est, gains = RobotDynamics(robot_cfg, False), RobotDynamics(robot_cfg, True), controller_gains(robot_cfg)
    q = qd = qdd = current = np.zeros(6)

    def ref(t):
        return 0.05 * np.sin(2 * np.pi * 0.5 * t) * np.array([1, -1, 1, 1, -1, 1.0])

    hist = [ref(-dt), ref(-2 * dt), ref(-3 * dt)]
    F = np.zeros(6)
    worst = 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        F_new = np.array([50.0, -20, 10, 2, 1, -1]) * min(1.0, t / 0.2)  # a tip load ramping in
        q_ref = ref(t)
        if t > 0.5:
            worst = max(worst, float(np.abs(q - q_ref).max()))
        h1, h2, h3 = hist
        one = [x[None] for x in (q, qd, qdd, q_ref, (q_ref - h1) / dt, (q_ref - 2 * h1 + h2) / dt**2,
                                  (q_ref - 3 * h1 + 3 * h2 - h3) / dt**3, F, (F_new - F) / dt)]
        U, J = inverse_system_voltages(est, gains, *one)
        q, qd, qdd, current, _ = (x[0] for x in plant_steps(true, q[None], qd[None], current[None], U, F[None], dt, J))
        F = F_new
        hist = [q_ref, h1, h2]
    return worst


def test_exact_estimates_follow_exactly_and_mismatch_follows_with_bounded_error():
    exact = _track(RobotConfig().exact())
    mismatch = _track(RobotConfig())
    assert exact < 2e-5  # paper eq. 15: θ = θ_d when estimates equal truth (up to the 1 ms discretisation)
    assert mismatch < 5e-3  # bounded
    assert mismatch > 10 * exact  # and genuinely worse: the estimates matter


def test_kinematics_round_trip_and_refuses_singularity():
    kin = Kinematics(RobotConfig(wrist_offsets=((0.0, 0.05, 0.0), (0.0, 0.0, -0.03), (0.1, 0.0, 0.0))))
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = np.concatenate([rng.uniform(-0.5, 0.5, 3), rng.uniform(-1.2, 1.2, 3)])
        np.testing.assert_allclose(kin.inverse(kin.forward(q), q), q, atol=1e-10)
    with pytest.raises(SingularPoseError):
        kin.inverse(RpToTrans(RotZYX(0.0, np.pi / 2, 0.0), np.zeros(3)))


def test_pinocchio_model_matches_closed_form_kinematics():
    import pinocchio as pin

    cfg = RobotConfig(wrist_offsets=((0.0, 0.05, 0.0), (0.0, 0.0, -0.03), (0.1, 0.0, 0.0)))
    dyn, kin = RobotDynamics(cfg, False), Kinematics(cfg)
    q = np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    pin.framesForwardKinematics(dyn.model, dyn.data, q)
    np.testing.assert_allclose(dyn.data.oMf[dyn.ee].homogeneous, kin.forward(q), atol=1e-12)


# ---- session step ---------------------------------------------------------------


def test_step_is_pure_and_deterministic():
    model = SessionModel(default_config(2))
    s0 = model.initial_state()
    inputs = replace(model.hold_inputs(s0), kick_wrench=np.array([10.0, 0, 0, 0, 0, 2.0]))
    before = s0.to_arrays()
    a, b = model.step(s0, inputs), model.step(s0, inputs)
    assert a.equals(b)
    assert all(np.array_equal(before[k], v) for k, v in s0.to_arrays().items())
    assert a.tick == 1 and a.payload_V[0] > 0


def test_released_trainee_gives_zero_wrench_and_real_trainee_uses_measured():
    cfg = default_config(2)
    cfg = replace(cfg, trainees=(cfg.trainees[0], replace(cfg.trainees[1], role="real")))
    model = SessionModel(cfg)
    s = model.initial_state()
    H = s.proxy_T.copy()
    H[0][0, 3] += 0.1
    measured = np.array([[0.0] * 6, [-50.0, 0, 0, 0, 0, 0]])
    for _ in range(200):
        s = model.step(s, replace(model.hold_inputs(s), handle_T=H, measured_wrench=measured))
    assert s.wrench[0, 0] > 100 and s.wrench[1, 0] == -50.0
    s = model.step(s, replace(model.hold_inputs(s), handle_active=np.array([False, True]), measured_wrench=measured))
    assert np.all(s.wrench[0] == 0.0)


def test_moving_the_whole_scene_moves_every_result_with_it():
    G = RpToTrans(RotZYX(0.7, -0.3, 0.2), np.array([3.0, -2.0, 1.0]))
    base = default_config(2)
    from cocarry.server.config import PoseConfig
    from cocarry.server.spatial import EulerZYXFromRot

    moved = replace(base, payload=replace(base.payload, initial_pose=PoseConfig(G[:3, 3], EulerZYXFromRot(G[:3, :3]))))
    goal = np.array([0.1, 0.05, -0.05, 0.1, 0.05, 0.0])
    a = sc.simulate(base, sc.payload_goal(goal), 1.5, stride=50)
    b = sc.simulate(moved, sc.payload_goal(goal), 1.5, stride=50)
    Ta, Tb = a.final_state.payload_T, b.final_state.payload_T
    np.testing.assert_allclose(G @ Ta, Tb, atol=1e-7)
    np.testing.assert_allclose(a.wrench, b.wrench, atol=1e-4 * np.abs(a.wrench).max())


# ---- the paper's scenarios --------------------------------------------------------


def test_dual_trainees_each_get_half_the_single_wrench():
    """Two trainees on one proxy with one motion each feel half of what one alone feels (paper Fig. 11),
    up to the method's own second-order term: the payload follows a spring of twice the stiffness, which
    differs from the single case by (ω/ω_s)² of the wrench, ω_s² = 1/(2·dt1·dt2) the sensor's bandwidth."""
    single_cfg, dual_cfg = sc.dual_same_proxy_config()
    motion = sc.sine_all_axes(amplitude=0.05, frequency=0.1)
    bound = (2 * np.pi * 0.1) ** 2 * 2 * single_cfg.sensor.dt1 * single_cfg.sensor.dt2
    single = sc.simulate(single_cfg, motion, 20.0, stride=20)
    dual = sc.simulate(dual_cfg, motion, 20.0, stride=20)
    after_first_cycle = single.window(10.0)
    half = 0.5 * single.wrench[after_first_cycle, 0]
    for i in range(2):
        err = dual.wrench[after_first_cycle, i] - half
        rel = np.sqrt((err**2).mean()) / np.sqrt((half**2).mean())
        assert rel < bound, f"trainee {i}: {rel:.3%} from half the single-trainee wrench (bound {bound:.3%})"


@pytest.fixture(scope="module")
def antagonism():
    cfg = sc.antagonism_config()
    return cfg, sc.simulate(cfg, sc.payload_goal(sc.ANTAGONISM_GOAL), 30.0, stride=10)


def test_antagonism_settles_nearer_the_stronger_where_its_box_can_hold_the_weaker(antagonism):
    """The paper's Fig. 12 (goal 0.4 on all six, proxies ±1 m on x): the payload settles, nearer trainee 1's
    goal than its start on x, z, θx, θy, measured on SE(3) (the twist log6 from each, at the CoM; ZYX angles of
    three 0.4 rad turns do not add). On y and θz it cannot: a y-force of trainee 2 at +1 m is a moment of
    2 m × f about trainee 1's grip, which trainee 1's ±60 N m box holds only for |f| ≤ 45 N, so at any rest
    trainee 2's grip keeps its y — the lever, not the limits, decides that pair."""
    cfg, tr = antagonism
    late = tr.window(27.0)
    final = RpToTrans(RotZYX(*tr.payload_zyx[late][-1]), tr.payload_position[late][-1])
    goal = RpToTrans(RotZYX(*sc.ANTAGONISM_GOAL[3:]), sc.ANTAGONISM_GOAL[:3])
    from_goal, from_start = MatrixLog6(TransInv(goal) @ final), MatrixLog6(final)
    free = [0, 2, 3, 4]  # x, z, θx, θy (twist order: v, then ω)
    assert np.all(np.abs(from_goal[free]) < np.abs(from_start[free])), (from_goal, from_start)
    grip2, goal_grip2 = final @ cfg.trainees[1].proxy.matrix(), goal @ cfg.trainees[1].proxy.matrix()
    assert abs(grip2[1, 3]) < 0.05 * abs(goal_grip2[1, 3]), grip2  # trainee 2's grip holds its y
    assert np.linalg.norm(tr.payload_V[late], axis=1).max() < 1e-3  # settled


def test_antagonism_weaker_sensor_saturates_and_opposes_the_stronger(antagonism):
    cfg, tr = antagonism
    late = tr.window(27.0)
    assert tr.saturated[late, 1].any(axis=1).mean() > 0.95  # sensor 2 saturated
    w1 = tr.wrench_lc[late, 0].mean(axis=0)
    w2 = tr.wrench_lc[late, 1].mean(axis=0)
    assert np.abs(w2).max() > 5.0  # trainee 2 holds still and still feels a force
    np.testing.assert_allclose(w1, -w2, atol=0.1 * np.abs(w2).max())  # action and reaction at the CoM


def test_traditional_method_gives_zero_for_the_still_handle_ours_does_not(antagonism):
    cfg, tr = antagonism
    from cocarry.commands.experiments import traditional_wrench

    trad = traditional_wrench(tr, cfg, trainee=1)
    late = tr.window(27.0)
    assert np.abs(trad).max() == 0.0
    assert np.abs(tr.wrench[late, 1]).max() > 5.0


@pytest.mark.slow
@pytest.mark.parametrize("dt1, dt2", [(0.02, 0.5), (0.04, 0.5), (0.08, 0.5), (0.02, 0.25), (0.02, 1.0)])
def test_settled_offset_is_weaker_limit_over_stiffness(dt1, dt2):
    cfg = sc.sweep_config(dt1, dt2)
    step = 0.2
    tr = sc.simulate(cfg, sc.payload_goal(np.array([step, 0, 0, 0, 0, 0])), 15.0, stride=20)
    late = tr.window(13.0)
    offset = step - tr.payload_position[late, 0].mean()
    predicted = cfg.trainees[1].force_limit / cfg.stiffness  # |x_d1 − x| = F_min / K
    assert offset == pytest.approx(predicted, rel=0.05)


def test_inertial_fast_path_matches_the_general_integrator():
    body = PayloadDynamics(default_config(1).with_overrides({"payload.inertia": [100.0, 170.0, 250.0]}))
    T = RpToTrans(RotZYX(0.3, -0.2, 0.1), np.array([0.5, -0.2, 0.1]))
    V = np.array([0.3, -0.1, 0.2, 0.4, 1.1, -0.6])
    F = np.array([10.0, -5.0, 3.0, 2.0, -1.0, 0.5])
    fast = body._step_inertial(T, V, F, 1e-3)
    body.orbital, body.n = True, 0.0  # the general (orbital) path with a zero orbit rate
    general = body.step(T, V, F, 1e-3)
    np.testing.assert_allclose(fast[0], general[0], atol=1e-15)
    np.testing.assert_allclose(fast[1], general[1], atol=1e-15)


def test_fused_compiled_step_equals_the_general_step():
    cfg = sc.antagonism_config()
    fused, general = SessionModel(cfg), SessionModel(cfg)
    general.fused = False
    assert fused.fused
    a, b = fused.initial_state(), general.initial_state()
    H = sc.payload_goal(sc.ANTAGONISM_GOAL)(0.0, fused, a)
    for k in range(1500):
        inputs = replace(
            fused.hold_inputs(a),
            handle_T=H,
            handle_active=np.array([True, k % 700 < 600]),  # trainee 2 lets go for a while
            kick_wrench=np.array([5.0, 0, 0, 0, 0, 1.0]) if k < 100 else np.zeros(6),
        )
        a, b = fused.step(a, inputs), general.step(b, inputs)
    for name, x in a.to_arrays().items():
        np.testing.assert_allclose(x.astype(float), b.to_arrays()[name].astype(float), atol=1e-9, err_msg=name)
    assert np.abs(a.wrench).max() > 10  # the comparison ran through real forces


def test_rnea_derivative_pass_leaves_the_jacobians_we_read():
    import pinocchio as pin

    dyn = RobotDynamics(RobotConfig(), True)
    q, v, a = np.array([0.1, -0.2, 0.3, 0.4, -0.3, 0.2]), np.full(6, 0.3), np.full(6, -0.1)
    reference = dyn.model.createData()
    pin.computeJointJacobiansTimeVariation(dyn.model, reference, q, v)
    pin.computeRNEADerivatives(dyn.model, dyn.data, q, v, a)
    for get in (pin.getFrameJacobian, pin.getFrameJacobianTimeVariation):
        np.testing.assert_allclose(
            get(dyn.model, dyn.data, dyn.ee, pin.LOCAL), get(dyn.model, reference, dyn.ee, pin.LOCAL), atol=1e-14
        )
