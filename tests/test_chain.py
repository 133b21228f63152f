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
MODELS = {
    "default": build_model(RobotConfig(), 1.0, MotorArrays.from_config(RobotConfig().motor)),
    "offsets+gravity": build_model(_OFFSET, 1.1, MotorArrays.from_config(_OFFSET.motor)),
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


def test_chain_arrays_refuse_a_model_they_cannot_run():
    model = pin.Model()
    model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "free")
    with pytest.raises(ValueError, match="chain of PX..RZ joints"):
        chain.ChainArrays.from_pinocchio(model, "universe")


def test_advance_with_extrapolating_commands_equals_steps_with_the_same_handles():
    """advance(n) moves the handles itself (anchor · extrapolated raw pose); stepping with those
    poses computed here in numpy gives the same state."""
    cfg = sc.antagonism_config()
    model = SessionModel(cfg)
    assert model.fused
    start = model.initial_state()
    n = model.n
    raw = start.proxy_T.copy()
    anchor = np.tile(np.eye(4), (n, 1, 1))
    anchor[1, :3, 3] = [0.01, 0.0, -0.02]
    velocity = np.array([[0.05, 0.0, 0.02], [0.0, -0.03, 0.0]])
    omega = np.array([[0.0, 0.1, 0.0], [0.2, 0.0, -0.1]])
    commands = HandleCommands(
        active=np.array([True, True]), anchor=anchor, raw_T=raw, velocity=velocity, omega=omega,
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
            handles[k] = anchor[k] @ T
        inputs = model.hold_inputs(state)
        inputs = type(inputs)(handle_T=handles, handle_active=inputs.handle_active, measured_wrench=inputs.measured_wrench,
                              kick_wrench=commands.kick if tick < 20 else np.zeros(6))  # fmt: skip
        state = model.step(state, inputs)
    assert batched.tick == state.tick == 80
    for name, x in batched.to_arrays().items():
        np.testing.assert_allclose(x.astype(float), state.to_arrays()[name].astype(float), rtol=1e-9, atol=1e-9, err_msg=name)
    assert np.abs(batched.wrench).max() > 1.0  # the handles really pulled
