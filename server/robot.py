"""The paper's 3P3R virtual robot (§2.1–2.2): Pinocchio model, DC-motor plant, inverse-system controller.

Joints, in order: prismatic x, y, z (``d1 d2 d3``) then revolute z, y, x
(``θ1 θ2 θ3``). Joint vectors are ``q = [d1, d2, d3, θ1, θ2, θ3]``.

Plant (true parameters), per joint with transmission ratio ``i``:

    La·di_a/dt = U − Ra·i_a − Ce·i·q̇                       (armature)
    (M(q) + Jm·i²) q̈ = i·Cm·i_a − (B + Bm·i²) q̇ − c − g − J_bᵀ F_tip

``F_tip`` is the wrench the end effector applies to the environment (Lynch &
Park's convention), expressed in the end-effector frame: here the proxy
wrench the sensor reports, so the robot feels the payload's reaction.

Controller (estimated parameters, paper eq. 3 and Appendix A): the inverse
system turns a commanded joint jerk into motor voltages,

    τ_req = (M̃ + J̃m i²) q̈ + c̃ + g̃ + (B̃ + B̃m i²) q̇ + J_bᵀ F_tip,   i_req = τ_req / (i C̃m)
    U     = L̃a · d(i_req)/dt + R̃a · i_req + C̃e · i · q̇,

where ``d(τ_req)/dt = ∂τ/∂q q̇ + ∂τ/∂v q̈ + M̃ q⃛_cmd + (B̃ + B̃m i²) q̈ + J̇_bᵀF + J_bᵀḞ`` comes from
Pinocchio's ``computeRNEADerivatives`` (not finite differences). With exact
estimates the closed loop is a decoupled triple integrator ``q⃛ = q⃛_cmd``.

Why the PD differs from a literal eq. 6: adding ``(M + Jm)(Kp e + Kd ė)`` to
the voltage of a jerk-level inverse system gives the error equation
``e⃛ + (Ra/La)(Kd ė + Kp e) = 0``, which lacks an ``ë`` term and is unstable by
Routh–Hurwitz (the paper's own eq. 16 has ``a1 ≈ 0`` when estimates are
good). We therefore close the PD on the decoupled triple integrator:
``q⃛_cmd = q⃛_d + Ka(q̈_d − q̈) + Kd(q̇_d − q̇) + Kp(q_d − q)``, the paper's P and D
terms plus the acceleration term that makes the error polynomial Hurwitz.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from . import kernels
from .config import MotorConfig, RobotConfig
from .spatial import EulerZYXFromRot, RotZYX, RpToTrans

N_JOINTS = 6


@dataclass(frozen=True)
class MotorArrays:
    """Motor parameters as (6,) arrays, with the joint-side equivalents precomputed."""

    La: np.ndarray
    Ra: np.ndarray
    Cm: np.ndarray
    Ce: np.ndarray
    Jm: np.ndarray
    Bm: np.ndarray
    gear: np.ndarray

    torque_per_amp: np.ndarray = None  # type: ignore[assignment]  # i·Cm, joint torque (or force) per ampere
    back_emf: np.ndarray = None  # type: ignore[assignment]  # Ce·i, volts per joint unit per second

    def __post_init__(self) -> None:
        object.__setattr__(self, "torque_per_amp", self.gear * self.Cm)
        object.__setattr__(self, "back_emf", self.Ce * self.gear)

    @classmethod
    def from_config(cls, motor: MotorConfig) -> "MotorArrays":
        return cls(*(np.array(getattr(motor, k)) for k in ("La", "Ra", "Cm", "Ce", "Jm", "Bm", "gear")))

    @property
    def reflected_inertia(self) -> np.ndarray:
        """Rotor inertia seen at the joint: Jm·i²."""
        return self.Jm * self.gear**2

    @property
    def reflected_damping(self) -> np.ndarray:
        """Rotor damping seen at the joint: Bm·i²."""
        return self.Bm * self.gear**2


def build_model(cfg: RobotConfig, mass_scale: float = 1.0, motor: MotorArrays | None = None) -> pin.Model:
    """The 3P3R robot as a Pinocchio model, joints PX PY PZ RZ RY RX, frame ``ee`` at the end effector.

    ``model.armature`` holds the reflected rotor inertia Jm·i², so ``M(q)``
    from Pinocchio already is ``M + Jm i²``.

    >>> build_model(RobotConfig()).nq
    6
    """
    model = pin.Model()
    model.gravity.linear = np.array(cfg.gravity)
    parent = 0
    joints = [pin.JointModelPX(), pin.JointModelPY(), pin.JointModelPZ(), pin.JointModelRZ(), pin.JointModelRY(), pin.JointModelRX()]
    names = ["d1_px", "d2_py", "d3_pz", "theta1_rz", "theta2_ry", "theta3_rx"]
    placements = [np.zeros(3)] * 4 + [np.array(cfg.wrist_offsets[0]), np.array(cfg.wrist_offsets[1])]
    com_dirs = [np.zeros(3)] * 3 + [np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0])]
    masses = list(cfg.carriage_masses) + list(cfg.wrist_masses)
    for k in range(N_JOINTS):
        parent = model.addJoint(parent, joints[k], pin.SE3(np.eye(3), placements[k]), names[k])
        m = masses[k] * mass_scale
        if k < 3:
            inertia = pin.Inertia.FromBox(m, 0.3, 0.3, 0.1)
        else:
            com = com_dirs[k] * cfg.link_com_offset[k - 3]
            inertia = pin.Inertia(m, com, np.eye(3) * cfg.wrist_inertia[k - 3] * mass_scale)
        model.appendBodyToJoint(parent, inertia, pin.SE3.Identity())
    model.addFrame(pin.Frame("ee", parent, 0, pin.SE3(np.eye(3), np.array(cfg.wrist_offsets[2])), pin.FrameType.OP_FRAME))
    if motor is not None:
        model.armature = motor.reflected_inertia.copy()
    return model


class Kinematics:
    """Closed-form forward and inverse kinematics of the 3P3R robot (base frame {s} → end effector {E})."""

    def __init__(self, cfg: RobotConfig):
        self.o1, self.o2, self.o3 = (np.array(o) for o in cfg.wrist_offsets)
        self.min_cos = cfg.singular_min_cos
        self.spherical = not (self.o1.any() or self.o2.any() or self.o3.any())

    def wrist_position(self, theta: np.ndarray) -> np.ndarray:
        """Position of the end effector relative to (d1, d2, d3) for wrist angles θ."""
        if self.spherical:  # all three axes meet at the end effector
            return np.zeros(3)
        Rz = RotZYX(theta[0], 0.0, 0.0)
        Ry = RotZYX(0.0, theta[1], 0.0)
        Rx = RotZYX(0.0, 0.0, theta[2])
        return Rz @ (self.o1 + Ry @ (self.o2 + Rx @ self.o3))

    def forward(self, q: np.ndarray) -> np.ndarray:
        """T_sE for joint vector q.

        >>> np.allclose(Kinematics(RobotConfig()).forward(np.zeros(6)), np.eye(4))
        True
        """
        return RpToTrans(RotZYX(*q[3:]), q[:3] + self.wrist_position(q[3:]))

    def forward_many(self, q: np.ndarray) -> np.ndarray:
        """T_sE for each row of q, shape (M, 4, 4) (batched :meth:`forward`, any wrist)."""
        T = kernels.spherical_forward(np.ascontiguousarray(q, dtype=float))
        if not self.spherical:
            T[:, :3, 3] += np.array([self.wrist_position(t) for t in q[:, 3:]])
        return T

    def inverse_many(self, T_sE: np.ndarray, q_reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Batched :meth:`inverse`: (joint vectors (M, 6), singular (M,) bool) — rows flagged
        singular (|cos θ2| below the limit) hold no usable solution and must not be used."""
        R = T_sE[:, :3, :3]
        cos_y = np.hypot(R[:, 0, 0], R[:, 1, 0])
        singular = cos_y < self.min_cos
        theta = np.stack(
            [np.arctan2(R[:, 1, 0], R[:, 0, 0]), np.arctan2(-R[:, 2, 0], cos_y), np.arctan2(R[:, 2, 1], R[:, 2, 2])], axis=1
        )
        for k in (0, 2):  # unwrap towards the reference: no 2π jumps in a running robot
            theta[:, k] += 2 * np.pi * np.round((q_reference[:, 3 + k] - theta[:, k]) / (2 * np.pi))
        d = T_sE[:, :3, 3] if self.spherical else T_sE[:, :3, 3] - np.array([self.wrist_position(t) for t in theta])
        return np.concatenate([d, theta], axis=1), singular

    def inverse(self, T_sE: np.ndarray, q_reference: np.ndarray | None = None) -> np.ndarray:
        """Joint vector reaching T_sE; wrist angles unwrapped towards ``q_reference``.

        Raises :class:`cocarry.server.spatial.SingularPoseError` near θ2 = ±π/2.

        >>> k = Kinematics(RobotConfig()); q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
        >>> np.allclose(k.inverse(k.forward(q)), q)
        True
        """
        theta = EulerZYXFromRot(T_sE[:3, :3], None if q_reference is None else q_reference[3:], self.min_cos)
        d = T_sE[:3, 3] - self.wrist_position(theta)
        return np.concatenate([d, theta])


class RobotDynamics:
    """Pinocchio model + data + motors for one parameter set (true or estimated)."""

    def __init__(self, cfg: RobotConfig, estimated: bool):
        motor_cfg = cfg.motor.scaled(cfg.estimate_motor) if estimated else cfg.motor
        self.motor = MotorArrays.from_config(motor_cfg)
        mass_scale = cfg.estimate_mass if estimated else 1.0
        damping_scale = cfg.estimate_damping if estimated else 1.0
        self.model = build_model(cfg, mass_scale, self.motor)
        self.data = self.model.createData()
        self.ee = self.model.getFrameId("ee")
        self.damping = np.array(cfg.joint_damping) * damping_scale + self.motor.reflected_damping

    def body_jacobian(self, q: np.ndarray) -> np.ndarray:
        """6×6 body Jacobian J_b of the end effector, rows [v; ω] in the EE frame."""
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee, pin.LOCAL)

    def dynamics_terms(
        self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
        tau: np.ndarray, dtau_dq: np.ndarray, dtau_dv: np.ndarray, M: np.ndarray, J: np.ndarray, Jdot: np.ndarray,
    ) -> None:
        """For each robot k of the stacks (M, 6): τ = RNEA(q, q̇, q̈), ∂τ/∂q, ∂τ/∂v, M(q) and the
        body Jacobian and its time variation, written into the given (M, …) arrays — one
        ``computeRNEADerivatives`` pass per robot (it also fills data.J and data.dJ)."""
        model, data = self.model, self.data
        for k in range(len(q)):
            dtau_dq[k], dtau_dv[k], M[k] = pin.computeRNEADerivatives(model, data, q[k], qd[k], qdd[k])
            tau[k] = data.tau  # M q̈ + c + g, set by the derivative pass
            J[k] = pin.getFrameJacobian(model, data, self.ee, pin.LOCAL)
            Jdot[k] = pin.getFrameJacobianTimeVariation(model, data, self.ee, pin.LOCAL)

    def step_joints(
        self, q: np.ndarray, qd: np.ndarray, torque: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Semi-implicit Euler of each robot under joint torques: q̈ by ABA, q̇ ← q̇ + q̈ dt,
        q ← q + q̇ dt. Returns (q, q̇, q̈, J_b at the new q) as fresh (M, …) arrays."""
        m = len(q)
        qdd, qd_new, q_new, J_new = np.empty((m, 6)), np.empty((m, 6)), np.empty((m, 6)), np.empty((m, 6, 6))
        for k in range(m):
            qdd[k] = pin.aba(self.model, self.data, q[k], qd[k], torque[k])
        kernels.integrate_joints(q, qd, qdd, dt, q_new, qd_new)
        for k in range(m):
            J_new[k] = pin.computeFrameJacobian(self.model, self.data, q_new[k], self.ee, pin.LOCAL)
        return q_new, qd_new, qdd, J_new

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ from (M + Jm i²) q̈ = τ − c − g (ABA; armature in the model)."""
        return pin.aba(self.model, self.data, q, qd, tau)


@dataclass
class ControllerGains:
    kp: np.ndarray
    kd: np.ndarray
    ka: np.ndarray


def controller_gains(cfg: RobotConfig) -> ControllerGains:
    """The loop-closure gains from the config (checked Hurwitz at load)."""
    return ControllerGains(kp=np.array(cfg.kp), kd=np.array(cfg.kd), ka=np.array(cfg.ka))


def inverse_system_voltages(
    est: RobotDynamics,
    gains: ControllerGains,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    q_ref: np.ndarray,
    qd_ref: np.ndarray,
    qdd_ref: np.ndarray,
    qddd_ref: np.ndarray,
    F_tip: np.ndarray,
    F_tip_dot: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Motor voltages U = U_d1 + U_d2 (+ the loop closure) of paper eq. 3 and eq. 6, estimated parameters.

    Every argument is a stack over M robots, shape (M, 6). Returns (U (M, 6),
    J_b(q) (M, 6, 6)); the Jacobian is exact in both parameter sets, so the plant reuses it.
    Pinocchio runs per robot; the arithmetic runs once for the stack.
    """
    motor = est.motor
    m = len(q)
    dtau_dq, dtau_dv, M = np.empty((m, 6, 6)), np.empty((m, 6, 6)), np.empty((m, 6, 6))
    tau_dyn, J, Jdot = np.empty((m, 6)), np.empty((m, 6, 6)), np.empty((m, 6, 6))
    est.dynamics_terms(q, qd, qdd, tau_dyn, dtau_dq, dtau_dv, M, J, Jdot)
    return (
        kernels.inverse_system(
            tau_dyn, dtau_dq, dtau_dv, M, J, Jdot, q, qd, qdd, q_ref, qd_ref, qdd_ref, qddd_ref, F_tip, F_tip_dot,
            gains.kp, gains.kd, gains.ka, est.damping, motor.La, motor.Ra, motor.torque_per_amp, motor.back_emf,
        ),
        J,
    )


def plant_steps(
    true: RobotDynamics,
    q: np.ndarray,
    qd: np.ndarray,
    current: np.ndarray,
    U: np.ndarray,
    F_tip: np.ndarray,
    dt: float,
    J: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step of M true robots (stacks (M, 6)): exact exponential armature current, then
    semi-implicit Euler on q. ``J`` (M, 6, 6) are the body Jacobians at ``q`` (kinematics are
    exact in both parameter sets, so the controller's are the plant's). Returns (q, q̇, q̈, current)
    after the step and the body Jacobians there.
    """
    m = true.motor
    decay = np.exp(-m.Ra * dt / m.La)
    current_new, tau = kernels.plant_torques(U, qd, current, J, F_tip, decay, m.back_emf, m.Ra, m.torque_per_amp, true.damping)
    q_new, qd_new, qdd, J_new = true.step_joints(q, qd, tau, dt)
    return q_new, qd_new, qdd, current_new, J_new
