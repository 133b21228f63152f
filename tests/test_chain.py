"""The compiled chain dynamics (server/chain.py) against Pinocchio, the reference it replaces in the step."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cocarry.server import chain
from cocarry.server import paper_scenarios as sc
from cocarry.server.config import RobotConfig
from cocarry.server.physics import HandleCommands, SessionModel
from cocarry.server.robot import MotorArrays, build_model

# the default robot, plus one with wrist offsets, gravity and an armature: the kernels are general
_OFFSET = RobotConfig(wrist_offsets=((0.1, 0.0, 0.05), (0.0, 0.08, 0.0), (0.0, 0.0, 0.12)), gravity=(0.3, -0.2, -9.81))


def _mixed_chain() -> pin.Model:
    """Turns and slides interleaved (RZ PX RY PY RX PZ), every joint offset, random bodies, armature and
    gravity: slides in turned frames and turns about every axis, which the 3P3R robot never has."""
    rng = np.random.default_rng(7)
    model = pin.Model()
    model.gravity.linear = np.array([0.4, -0.7, -9.81])
    parent = 0
    for i, joint in enumerate([pin.JointModelRZ(), pin.JointModelPX(), pin.JointModelRY(), pin.JointModelPY(), pin.JointModelRX(), pin.JointModelPZ()]):
        parent = model.addJoint(parent, joint, pin.SE3(np.eye(3), rng.normal(size=3) * 0.2), f"j{i}")
        A = rng.normal(size=(3, 3))
        model.appendBodyToJoint(parent, pin.Inertia(rng.uniform(0.5, 3.0), rng.normal(size=3) * 0.1, A @ A.T + 0.1 * np.eye(3)), pin.SE3.Identity())
    model.addFrame(pin.Frame("ee", parent, 0, pin.SE3(np.eye(3), np.array([0.05, -0.1, 0.2])), pin.FrameType.OP_FRAME))
    model.armature = rng.uniform(0.0, 0.5, size=6)
    return model


MODELS = {
    "default": build_model(RobotConfig(), 1.0, MotorArrays.from_config(RobotConfig().motor)),
    "offsets+gravity": build_model(_OFFSET, 1.1, MotorArrays.from_config(_OFFSET.motor)),
    "mixed": _mixed_chain(),
}
finite = st.floats(-3.0, 3.0, allow_nan=False)
vec6 = arrays(np.float64, 6, elements=finite)


def _setup(name: str) -> tuple[pin.Model, pin.Data, int, tuple]:
    model = MODELS[name]
    return model, model.createData(), model.getFrameId("ee"), chain.ChainArrays.from_pinocchio(model, "ee").args()


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=60, deadline=None)
@given(q=vec6, v=vec6, a=vec6, jerk=vec6)
def test_inverse_dynamics_and_its_rate_equal_pinocchio(name, q, v, a, jerk):
    model, data, _, args = _setup(name)
    tau = pin.rnea(model, data, q, v, a)
    np.testing.assert_allclose(chain.InverseDynamics(*args, q, v, a), tau, rtol=1e-12, atol=1e-11)
    dq, dv, M = pin.computeRNEADerivatives(model, data, q, v, a)
    tau2, rate = chain.InverseDynamicsRate(*args, q, v, a, jerk * 100.0)
    np.testing.assert_allclose(tau2, tau, rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(rate, dq @ v + dv @ a + M @ (jerk * 100.0), rtol=1e-11, atol=1e-10)


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=60, deadline=None)
@given(q=vec6, v=vec6, tau=vec6)
def test_mass_matrix_and_forward_dynamics_equal_pinocchio(name, q, v, tau):
    model, data, _, args = _setup(name)
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    np.testing.assert_allclose(chain.MassMatrix(*args, q), M, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(chain.ForwardDynamics(*args, q, v, tau * 10.0), pin.aba(model, data, q, v, tau * 10.0), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=60, deadline=None)
@given(q=vec6, v=vec6)
def test_frame_jacobian_and_its_rate_equal_pinocchio(name, q, v):
    model, data, ee, args = _setup(name)
    J = pin.computeFrameJacobian(model, data, q, ee, pin.LOCAL)
    np.testing.assert_allclose(chain.FrameJacobian(*args, q), J, atol=1e-13)
    pin.computeJointJacobiansTimeVariation(model, data, q, v)
    pin.updateFramePlacements(model, data)
    J2, Jdot = chain.FrameJacobianRate(*args, q, v)
    np.testing.assert_allclose(J2, J, atol=1e-13)
    np.testing.assert_allclose(Jdot, pin.getFrameJacobianTimeVariation(model, data, ee, pin.LOCAL), atol=1e-12)


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=30, deadline=None)
@given(q=vec6, v=vec6, tau=vec6)
def test_forward_dynamics_inverts_inverse_dynamics(name, q, v, tau):
    """ABA and RNEA are separate algorithms: RNEA of ABA's q̈ gives τ back."""
    _, _, _, args = _setup(name)
    qdd = chain.ForwardDynamics(*args, q, v, tau * 10.0)
    np.testing.assert_allclose(chain.InverseDynamics(*args, q, v, qdd), tau * 10.0, rtol=1e-10, atol=1e-10)


def test_the_into_kernels_share_one_workspace_across_chains():
    """session_ticks passes one workspace (asked for as complex) to every kernel and both parameter sets:
    nothing may leak from one call into the next."""
    rng = np.random.default_rng(3)
    chains = [_setup(name)[3] for name in MODELS]
    ws = chain.Workspace(6, np.complex128)
    tau, rate, qdd = np.empty(6), np.empty(6), np.empty(6)
    J, Jdot = np.empty((6, 6)), np.empty((6, 6))
    for _ in range(3):
        for kind, axis, placement, mass, com, inertia, armature, ee, gravity in chains:
            args = (kind, axis, placement, mass, com, inertia, armature, ee, gravity)
            q, v, a, jerk = (rng.normal(size=6) for _ in range(4))
            chain.rnea_rate_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, v, a, jerk, ws, tau, rate)
            expected = chain.InverseDynamicsRate(*args, q, v, a, jerk)
            np.testing.assert_array_equal(tau, expected[0])
            np.testing.assert_array_equal(rate, expected[1])
            chain.forward_dynamics_into(kind, axis, placement, mass, com, inertia, armature, gravity, q, v, tau, ws, None, None, qdd)
            np.testing.assert_array_equal(qdd, chain.ForwardDynamics(*args, q, v, tau))
            chain.jacobian_rate_into(kind, axis, placement, ee, q, v, ws, None, J, Jdot)
            expected = chain.FrameJacobianRate(*args, q, v)
            np.testing.assert_array_equal(J, expected[0])
            np.testing.assert_array_equal(Jdot, expected[1])


def test_chain_arrays_refuse_a_model_they_cannot_run():
    model = pin.Model()
    model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "free")
    with pytest.raises(ValueError, match="chain of PX..RZ joints"):
        chain.ChainArrays.from_pinocchio(model, "universe")


def test_advance_with_extrapolating_commands_equals_steps_with_the_same_handles():
    """advance(n) moves the handles itself (extrapolated raw pose · grip); stepping with those
    poses computed here in numpy gives the same state."""
    cfg = sc.antagonism_config()
    model = SessionModel(cfg)
    assert model.fused
    start = model.initial_state()
    n = model.n
    raw = start.proxy_T.copy()
    grip = np.tile(np.eye(4), (n, 1, 1))
    grip[1, :3, 3] = [0.01, 0.0, -0.02]
    grip[1, :3, :3] = pin.exp3(np.array([0.0, 0.0, 0.1]))  # turned too: raw · grip and grip · raw differ
    velocity = np.array([[0.05, 0.0, 0.02], [0.0, -0.03, 0.0]])
    omega = np.array([[0.0, 0.1, 0.0], [0.2, 0.0, -0.1]])
    commands = HandleCommands(  # (active, grip, raw_T: positional, whatever HandleCommands names the grip)
        np.array([True, True]), grip, raw, velocity=velocity, omega=omega,
        since_tick=np.zeros(n, dtype=np.int64), max_extrapolation_s=0.05, kick=np.array([3.0, 0, 0, 0, 0, 0.5]), kick_until=20,
    )
    batched = model.advance(start, commands, 80)
    state = start
    for tick in range(80):
        h = min(tick * cfg.dt, 0.05)
        handles = np.empty((n, 4, 4))
        for k in range(n):
            T = raw[k].copy()
            T[:3, 3] += velocity[k] * h
            T[:3, :3] = T[:3, :3] @ pin.exp3(omega[k] * h)
            handles[k] = T @ grip[k]
        inputs = model.hold_inputs(state)
        inputs = type(inputs)(handle_T=handles, handle_active=inputs.handle_active, measured_wrench=inputs.measured_wrench,
                              kick_wrench=commands.kick if tick < 20 else np.zeros(6))  # fmt: skip
        state = model.step(state, inputs)
    assert batched.tick == state.tick == 80
    for name, x in batched.to_arrays().items():
        np.testing.assert_allclose(x.astype(float), state.to_arrays()[name].astype(float), rtol=1e-9, atol=1e-9, err_msg=name)
    assert np.abs(batched.wrench).max() > 1.0  # the handles really pulled
