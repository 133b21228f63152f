"""The session step: virtual force sensors, virtual robots and one shared payload (paper §2).

Pure: ``SessionModel.step(state, inputs) -> state`` over plain numpy state,
no I/O, no wall clock, no random state. Everything a step needs is in the
config (constants, precomputed once) or in :class:`PhysicsState` (struct of
arrays over trainees, so sessions and trainees can later be batched).

One step of ``dt`` (DESIGN.md §1), for every trainee i:

1. proxy target ``T_bp = T_blc T_lcp`` → robot target ``T_sE = T_bs⁻¹ T_bp`` (T_Ep = I,
   paper §2.4) → closed-form IK → inverse-system controller → motor voltages;
2. the true robot plant advances (armature current, joint dynamics);
3. the virtual force sensor compares the handle with the robot's end effector
   (with the differential link ``t4``) and gives the wrench ``F_p``;
4. the payload integrates ``G V̇ = F + ad(V)ᵀ G V`` with
   ``F = F_ni + Σ Ad(T_{p,lc})ᵀ F_p + kick`` on SE(3) (RKMK4).

A *real* trainee (role "real") has no virtual robot: its wrench is the
measured one from the inputs and its end effector is the proxy itself.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numba import njit

from . import kernels

PHYSICS_VERSION = 2
"""Bumped whenever the same inputs give other outputs. 2: wrenches limited by the projection onto
the box, the gyroscopic term shared, the grasp fixed in the hand's frame, the wrist IK without branch
flips. A recording of another version cannot be replayed exactly (recordings/replay.py says so)."""
from .chain import ChainArrays
from .config import SessionConfig
from .layout import COMMANDS, CONSTANTS, STATE
from .robot import Kinematics, RobotDynamics, controller_gains, inverse_system_voltages, plant_steps
from .spatial import (
    Adjoint,
    InertiaAtFrame,
    MatrixExp6,
    MatrixLog6,
    SingularPoseError,
    SpatialInertia,
    TransInv,
    adTV,
    adV,
)


@dataclass(frozen=True)
class StepInputs:
    """What the outside world gives one step. Poses in the station frame b; wrenches [f, τ]."""

    handle_T: np.ndarray  # (N, 4, 4) handle pose T_bh per trainee
    handle_active: np.ndarray  # (N,) bool: False → trainee released, zero wrench
    measured_wrench: np.ndarray  # (N, 6) for real-robot trainees, at and in the proxy frame
    kick_wrench: np.ndarray  # (6,) disturbance at the payload CoM, in the payload frame


@dataclass(frozen=True)
class HandleCommands:
    """How every handle moves over a run of ticks (for :meth:`SessionModel.advance`).

    An active trainee's handle at tick t is ``raw · grip`` (the grasp, fixed in the hand's frame)
    with the raw pose extrapolated ``h = min((t − since_tick)·dt, max_extrapolation_s)`` along
    ``velocity`` (station frame) and ``omega`` (body frame of the raw pose); an inactive one holds nothing (its handle is
    its own proxy, zero wrench). ``kick`` acts on the payload while t < ``kick_until``.
    """

    active: np.ndarray  # (N,) bool
    grip: np.ndarray  # (N, 4, 4)
    raw_T: np.ndarray  # (N, 4, 4)
    velocity: np.ndarray  # (N, 3) m/s
    omega: np.ndarray  # (N, 3) rad/s
    since_tick: np.ndarray  # (N,) int64: tick of the raw pose
    max_extrapolation_s: float
    kick: np.ndarray  # (6,) at the payload CoM, in the payload frame
    kick_until: int


def pack_commands(c: HandleCommands) -> np.ndarray:
    """``c`` as one float64 row for :meth:`SessionModel.advance_flat_batch` (:data:`layout.COMMANDS`).

    >>> c = HandleCommands(np.ones(1, bool), np.eye(4)[None], np.eye(4)[None], np.zeros((1, 3)), np.zeros((1, 3)),
    ...                    np.array([7]), 0.05, np.zeros(6), 0)
    >>> row = pack_commands(c)
    >>> row.shape, float(COMMANDS.views(row, n=1).since_tick[0]), float(COMMANDS.views(row, n=1).max_extrapolation_s[0])
    ((48,), 7.0, 0.05)
    """
    row = np.empty(COMMANDS.size(n=c.active.shape[0]))
    kernels.pack_commands_into(row, c.active, c.grip, c.raw_T, c.velocity, c.omega, c.since_tick, float(c.max_extrapolation_s), c.kick, int(c.kick_until))
    return row


@dataclass(frozen=True)
class PhysicsState:
    """Plain state of one session; every field is a number or a numpy array (see :meth:`to_arrays`)."""

    tick: int
    time: float
    payload_T: np.ndarray  # (4, 4) T_blc
    payload_V: np.ndarray  # (6,) body twist of {lc}, [v, ω]
    wrench: np.ndarray  # (N, 6) filtered, saturated sensor output F_p (at/in proxy frame)
    wrench_prev: np.ndarray  # (N, 6) previous step's wrench (for Ḟ_tip)
    saturated: np.ndarray  # (N, 6) bool: raw wrench outside the box this step
    proxy_T: np.ndarray  # (N, 4, 4) T_bp
    ee_T: np.ndarray  # (N, 4, 4) T_bE of the virtual robot
    handle_T: np.ndarray  # (N, 4, 4) handle command used this step
    q: np.ndarray  # (N, 6) robot joints
    qd: np.ndarray  # (N, 6)
    qdd: np.ndarray  # (N, 6)
    current: np.ndarray  # (N, 6) armature currents
    q_ref_hist: np.ndarray  # (N, 3, 6) IK references at the last three steps (newest first)
    ik_singular: np.ndarray  # (N,) int: steps with the target near the wrist singularity (θ1 rate-limited there)
    energy: np.ndarray  # (N, 5) the passivity observer per coupling (kernels.ENERGY_TO_PAYLOAD … ENERGY_BALANCE_RATE)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """All fields as numpy arrays (for bit-exact comparison and serialisation)."""
        return {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "PhysicsState":
        values = {k: np.array(v) for k, v in arrays.items()}
        values["tick"] = int(values["tick"])
        values["time"] = float(values["time"])
        return cls(**values)

    def equals(self, other: "PhysicsState") -> bool:
        """Bit-for-bit equality of every field."""
        a, b = self.to_arrays(), other.to_arrays()
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


class PayloadDynamics:
    """The shared rigid body: ``G V̇ = F + ad(V)ᵀ G V`` on SE(3), RKMK4 with the wrench held over a step."""

    def __init__(self, cfg: SessionConfig):
        p = cfg.payload
        self.mass = p.mass
        self.inertia = np.diag(p.inertia)
        self.G = SpatialInertia(p.mass, self.inertia)
        self.G_inv = np.linalg.inv(self.G)
        self.principal_inertia = tuple(float(v) for v in p.inertia)
        self.orbital = cfg.non_inertial.model == "orbital"
        self.n = cfg.non_inertial.orbit_rate

    def acceleration(self, V: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Body acceleration V̇ = G⁻¹ (F + ad(V)ᵀ G V).

        >>> import numpy as np; from cocarry.server.config import default_config
        >>> float(PayloadDynamics(default_config(1)).acceleration(np.zeros(6), np.array([2000.0, 0, 0, 0, 0, 0]))[0])
        4.0
        """
        return self.G_inv @ (F + adTV(V, self.G @ V))

    def non_inertial_wrench(self, T: np.ndarray, V: np.ndarray) -> np.ndarray:
        """F_ni in the payload frame: Hill / Clohessy–Wiltshire force and torques (zero for model "none").

        Station frame = Hill frame (x radial out, y along-track, z orbit normal), rate n.
        Force: m Rᵀ (3n²x + 2nẏ, −2nẋ, −n²z). Torque: gravity gradient 3n² r̂ × I r̂ plus the
        frame-rotation terms that turn the relative Euler equations into the inertial ones.
        """
        if not self.orbital:
            return np.zeros(6)
        n = self.n
        R = T[:3, :3]
        x, _, z = T[:3, 3]
        v_b = V[:3]
        w_rel = V[3:]
        rdot = R @ v_b
        f_station = self.mass * np.array([3 * n * n * x + 2 * n * rdot[1], -2 * n * rdot[0], -n * n * z])
        r_hat = R[0, :]  # station x axis in the body frame (Rᵀ e_x)
        z_hat = R[2, :]  # orbit normal in the body frame
        I = self.inertia
        w_abs = w_rel + n * z_hat
        tau = (
            3 * n * n * np.cross(r_hat, I @ r_hat)
            - np.cross(w_abs, I @ w_abs)
            + np.cross(w_rel, I @ w_rel)
            + n * I @ np.cross(w_rel, z_hat)
        )
        return np.concatenate([R.T @ f_station, tau])

    def step(self, T: np.ndarray, V: np.ndarray, F_ext: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance (T, V) by dt with the external wrench F_ext (payload frame) held constant.

        Runge–Kutta–Munthe-Kaas of order 4: the pose is carried by ξ ∈ se(3) with
        ``T(t) = T₀ exp([ξ])`` and the body twist ``V = dexp_{−ξ}(ξ̇)``, so
        ``ξ̇ = dexp⁻¹_{−ξ}(V) ≈ V + ½[ξ, V] + 1/12 [ξ, [ξ, V]]`` (truncated after the order-4 terms).
        """

        def f(xi: np.ndarray, Vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            Ti = T @ MatrixExp6(xi) if self.orbital else T
            F = F_ext + self.non_inertial_wrench(Ti, Vs)
            bracket = adV(xi, Vs)
            dxi = Vs + 0.5 * bracket + adV(xi, bracket) / 12.0
            return dxi, self.acceleration(Vs, F)

        if not self.orbital:
            return self._step_inertial(T, V, F_ext, dt)
        zero = np.zeros(6)
        k1x, k1v = f(zero, V)
        k2x, k2v = f(0.5 * dt * k1x, V + 0.5 * dt * k1v)
        k3x, k3v = f(0.5 * dt * k2x, V + 0.5 * dt * k2v)
        k4x, k4v = f(dt * k3x, V + dt * k3v)
        xi = dt / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        V_new = V + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return T @ MatrixExp6(xi), V_new


    def _step_inertial(self, T: np.ndarray, V: np.ndarray, F: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` for an inertial station frame, compiled (the 1 kHz hot path).

        Same RKMK4 as the general path; with G = diag(m, m, m, Ixx, Iyy, Izz) at the CoM
        the dynamics read ``v̇ = f/m − ω×v`` and ``I ω̇ = τ − ω×Iω``.
        """
        I = self.inertia
        return kernels.payload_rkmk4(T, V, np.asarray(F, dtype=float), self.mass, I[0, 0], I[1, 1], I[2, 2], dt)


class VirtualForceSensors:
    """Paper §2.4 for M trainees at once: pose gap → twist → acceleration → wrench, saturated and filtered.

    Arrays carry a leading trainee axis (struct of arrays), so one call serves
    every virtual trainee of a session.

    Reading of the garbled acceleration line, held to eq. 17–20 by the tests:
    ``V̇ = (V_t − V_p) / (2·dt2)`` with ``V_t = log6(T_ph)/dt1``, so a still
    offset ``x`` gives ``F = M x / (2·dt1·dt2) = K x``. ``V_p`` is the end
    effector's measured body twist (the feedback), and the differential link
    is a ``t4``-ahead extrapolation of the feedback pose along that twist,
    ``T_fb = T_sE exp(t4 [V_p])`` (pose + t4·d/dt pose, on SE(3)).
    Order of the output stages: limit the raw wrench to the trainee's box
    (flags where it had to), then the first-order filter ``t3`` (a convex
    combination, so the output stays in the box).
    """

    def __init__(self, cfg: SessionConfig, G_p: np.ndarray, limits: np.ndarray):
        s = cfg.sensor
        self.dt1, self.dt2, self.t4 = s.dt1, s.dt2, s.t4
        self.alpha = 1.0 - np.exp(-cfg.dt / s.t3)  # exact discretisation of the first-order filter
        self.G_p = G_p  # (M, 6, 6) payload inertia at each proxy
        self.W_p = np.linalg.inv(G_p) if len(G_p) else G_p  # the metric of the saturation: the mobility G_p⁻¹
        self.limits = limits  # (M, 6)
        self.mode = kernels.SATURATION_MODES.index(s.saturation)

    def wrenches(
        self, ee_T: np.ndarray, V_E: np.ndarray, handle_T: np.ndarray, previous: np.ndarray, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(filtered wrenches, saturation flags, gaps log6(T_fb⁻¹ T_h)), (M, 6) each; an inactive trainee gets zeros.

        ``ee_T`` end-effector poses T_bE, ``V_E`` their body twists, ``handle_T`` the handles
        T_bh, ``previous`` last step's outputs. Per trainee (compiled in :mod:`kernels`):
        ``T_fb = T_bE exp(t4 V_E)``, ``V_t = log6(T_fb⁻¹ T_bh) / dt1``,
        ``V̇ = (V_t − V_E) / (2 dt2)``, ``F = G_p V̇ − ad(V_E)ᵀ G_p V_E``, then limit and filter.
        """
        return kernels.sensor_wrenches(
            ee_T, V_E, handle_T, self.G_p, self.W_p, self.limits, previous, active,
            self.dt1, self.dt2, self.t4, self.alpha, self.mode,
        )


class SessionModel:
    """Constants of one session (built once from its config) and the pure step over :class:`PhysicsState`."""

    def __init__(self, cfg: SessionConfig):
        self.cfg = cfg
        self.n = len(cfg.trainees)
        self.dt = cfg.dt
        self.payload = PayloadDynamics(cfg)
        self.T_lcp = np.array([t.proxy.matrix() for t in cfg.trainees])
        self.T_plc = np.array([TransInv(T) for T in self.T_lcp])
        self.is_real = np.array([t.role == "real" for t in cfg.trainees])
        self.limits = np.array([t.limits for t in cfg.trainees])
        self.virtual_index = np.flatnonzero(~self.is_real)  # trainees with a virtual robot + sensor
        # A slice when every trainee is virtual (the usual case): views instead of fancy-index copies.
        self.virtual = slice(None) if self.virtual_index.size == self.n else self.virtual_index
        self.real = np.flatnonzero(self.is_real)
        self.sensors = VirtualForceSensors(
            cfg,
            np.array([InertiaAtFrame(self.payload.G, self.T_lcp[i]) for i in self.virtual_index]),
            self.limits[self.virtual_index],
        )
        # Every trainee's (G_p, G_p⁻¹) for the energy observer (a real trainee's are never read: it is not "active" there).
        self._observed_inertia = (np.zeros((self.n, 6, 6)), np.tile(np.eye(6), (self.n, 1, 1)))
        self._observed_inertia[0][self.virtual_index], self._observed_inertia[1][self.virtual_index] = self.sensors.G_p, self.sensors.W_p
        # The common session runs the fused compiled path (same math, fewer Python steps).
        self.fused = self.real.size == 0 and Kinematics(cfg.robot).spherical and not self.payload.orbital
        # F_lc = Σ Ad(T_{p,lc})ᵀ F_p: constant maps, since the proxies are fixed on the payload.
        self.wrench_to_lc = np.array([Adjoint(T).T for T in self.T_plc])
        self.kin = Kinematics(cfg.robot)
        self.true_robot = RobotDynamics(cfg.robot, estimated=False)
        self.est_robot = RobotDynamics(cfg.robot, estimated=True)
        self.gains = controller_gains(cfg.robot)
        m = self.true_robot.motor
        self.current_decay = np.exp(-m.Ra * cfg.dt / m.La)  # exact armature-current decay over one step
        self._identities = np.tile(np.eye(4), (self.n, 1, 1))  # grips of handles given directly
        # Robot bases: placed so the home configuration q = 0 holds the initial proxy (T_Ep = I).
        T_blc0 = cfg.payload.initial_pose.matrix()
        T_E_home = self.kin.forward(np.zeros(6))
        self.T_bs = np.array([T_blc0 @ T @ TransInv(T_E_home) for T in self.T_lcp])
        self.T_sb = np.array([TransInv(T) for T in self.T_bs])
        self.state_slices = STATE.slices(n=self.n)
        """Each field's (start, stop, shape) in a flat state (:meth:`flatten`, :data:`layout.STATE`)."""
        self.flat_offsets = {name: start for name, (start, _, _) in self.state_slices.items()}
        """Where each field starts in a flat state."""
        if self.fused:
            self.fused_constants, self.fused_ints = self._pack_fused_constants()

    # ---- state -----------------------------------------------------------------
    def initial_state(self) -> PhysicsState:
        """Payload at its initial pose, at rest; robots at home holding their proxies; zero wrench."""
        n = self.n
        T_blc = self.cfg.payload.initial_pose.matrix()
        proxy = np.array([T_blc @ T for T in self.T_lcp])
        return PhysicsState(
            tick=0,
            time=0.0,
            payload_T=T_blc,
            payload_V=np.zeros(6),
            wrench=np.zeros((n, 6)),
            wrench_prev=np.zeros((n, 6)),
            saturated=np.zeros((n, 6), dtype=bool),
            proxy_T=proxy,
            ee_T=proxy.copy(),
            handle_T=proxy.copy(),
            q=np.zeros((n, 6)),
            qd=np.zeros((n, 6)),
            qdd=np.zeros((n, 6)),
            current=np.zeros((n, 6)),
            q_ref_hist=np.zeros((n, 3, 6)),
            ik_singular=np.zeros(n, dtype=np.int64),
            energy=np.zeros((n, 5)),
        )

    def hold_inputs(self, state: PhysicsState) -> StepInputs:
        """Inputs with every handle at its current proxy, all active, nothing measured, no kick."""
        return StepInputs(
            handle_T=state.proxy_T.copy(),
            handle_active=np.ones(self.n, dtype=bool),
            measured_wrench=np.zeros((self.n, 6)),
            kick_wrench=np.zeros(6),
        )

    # ---- the step --------------------------------------------------------------
    def step(self, state: PhysicsState, inputs: StepInputs) -> PhysicsState:
        """Advance the session by one ``dt``. Pure: ``state`` and ``inputs`` are not modified.

        (The new state may share arrays the step did not change with the old one; nothing
        ever writes into a state's arrays.)
        """
        if self.fused:
            return self._step_fused(state, inputs)
        dt = self.dt
        n = self.n
        T_blc, V = state.payload_T, state.payload_V
        all_virtual = self.real.size == 0
        q, qd, qdd, current = state.q, state.qd, state.qdd, state.current
        q_ref_hist, ik_singular = state.q_ref_hist, state.ik_singular
        proxy_T = T_blc @ self.T_lcp
        if all_virtual:
            wrench = saturated = ee_T = None
        else:  # real trainees: their "end effector" is the proxy; virtual rows are filled below
            q, qd, qdd, current, q_ref_hist = q.copy(), qd.copy(), qdd.copy(), current.copy(), q_ref_hist.copy()
            wrench = np.zeros((n, 6))
            saturated = np.zeros((n, 6), dtype=bool)
            ee_T = proxy_T.copy()
        vr = self.virtual
        if self.virtual_index.size:
            # 1. robot references from the proxies: a spherical wrist's IK keeps its branch and rate-limits θ1
            # through the singularity (kernels.ik_references_into); a wrist with offsets holds its last target there.
            hist = state.q_ref_hist[vr]
            if self.kin.spherical:
                q_ref, qd_ref, qdd_ref, qddd_ref, singular = kernels.ik_references(
                    self.T_sb[vr], proxy_T[vr], hist, self.kin.min_cos, self.cfg.robot.max_wrist_rate * dt, dt
                )
            else:
                q_ref, singular = self.kin.inverse_many(self.T_sb[vr] @ proxy_T[vr], hist[:, 0])
                q_ref[singular] = hist[singular, 0]
                qd_ref = (q_ref - hist[:, 0]) / dt
                qdd_ref = (q_ref - 2 * hist[:, 0] + hist[:, 1]) / dt**2
                qddd_ref = (q_ref - 3 * hist[:, 0] + 3 * hist[:, 1] - hist[:, 2]) / dt**3
            if singular.any():
                ik_singular = ik_singular.copy()
                ik_singular[self.virtual_index[singular]] += 1
            F_tip = state.wrench[vr]
            F_tip_dot = (F_tip - state.wrench_prev[vr]) / dt
            # 2. controller (estimated parameters) and true plant, through Pinocchio.
            U, J = inverse_system_voltages(
                self.est_robot, self.gains, state.q[vr], state.qd[vr], state.qdd[vr], q_ref, qd_ref, qdd_ref, qddd_ref,
                F_tip, F_tip_dot,
            )
            qv, qdv, qddv, currentv, J_new = plant_steps(
                self.true_robot, state.q[vr], state.qd[vr], state.current[vr], U, F_tip, dt, J
            )
            histv = np.concatenate([q_ref[:, None], hist[:, :2]], axis=1)
            if self.kin.spherical:
                eev, V_E = kernels.end_effectors(qv, qdv, J_new, self.T_bs[vr])
            else:
                eev = self.T_bs[vr] @ self.kin.forward_many(qv)
                V_E = (J_new @ qdv[:, :, None])[:, :, 0]
            # 3. virtual force sensors; a released hand lets go (zero wrench, the filter restarts from zero).
            active = np.ascontiguousarray(np.asarray(inputs.handle_active, dtype=bool)[vr])
            wv, sv, gv = self.sensors.wrenches(eev, V_E, np.ascontiguousarray(inputs.handle_T[vr], dtype=float), F_tip, active)
            if all_virtual:
                q, qd, qdd, current, q_ref_hist, ee_T, wrench, saturated = qv, qdv, qddv, currentv, histv, eev, wv, sv
                gaps, ee_V = gv, V_E
            else:
                gaps, ee_V = np.zeros((n, 6)), np.zeros((n, 6))
                q[vr], qd[vr], qdd[vr], current[vr], q_ref_hist[vr], ee_T[vr], wrench[vr], saturated[vr] = (
                    qv, qdv, qddv, currentv, histv, eev, wv, sv
                )
                gaps[vr], ee_V[vr] = gv, V_E
        else:
            gaps, ee_V = np.zeros((n, 6)), np.zeros((n, 6))
        for i in self.real:
            if inputs.handle_active[i]:
                wrench[i] = np.clip(inputs.measured_wrench[i], -self.limits[i], self.limits[i])
                saturated[i] = np.abs(inputs.measured_wrench[i]) > self.limits[i]
        # 4. payload.
        F = np.asarray(inputs.kick_wrench, dtype=float) + (self.wrench_to_lc @ wrench[:, :, None]).sum(axis=0)[:, 0]
        T_new, V_new = self.payload.step(T_blc, V, F, dt)
        handle_T = np.array(inputs.handle_T, dtype=float)
        active = np.asarray(inputs.handle_active, dtype=bool)
        if self.real.size:  # a real trainee's coupling is its own robot: only its work on the payload is observed
            active = active & ~self.is_real
        G_p, W_p = self._observed_inertia
        energy = kernels.energy_flows(wrench, self.wrench_to_lc, V, V_new, gaps, ee_V, state.handle_T, handle_T, active, G_p,
                                      W_p, self.limits, self.cfg.sensor.dt1, self.cfg.sensor.dt2, self.cfg.sensor.t4, dt,
                                      state.energy)  # fmt: skip
        return PhysicsState(
            tick=state.tick + 1,
            time=(state.tick + 1) * dt,
            payload_T=T_new,
            payload_V=V_new,
            wrench=wrench,
            wrench_prev=state.wrench,
            saturated=saturated,
            proxy_T=T_new @ self.T_lcp,
            ee_T=ee_T,
            handle_T=handle_T,
            q=q,
            qd=qd,
            qdd=qdd,
            current=current,
            q_ref_hist=q_ref_hist,
            ik_singular=ik_singular,
            energy=energy,
        )

    def _pack_fused_constants(self) -> tuple[np.ndarray, np.ndarray]:
        """(the flat constants (:data:`layout.CONSTANTS`), the joints' kinds and axes (2, nj)) of
        :func:`kernels.session_ticks`: both robots' chains (read from their Pinocchio models),
        motors, gains, bases, sensors and payload. One array, so a call unpacks one argument."""
        est, true = self.est_robot, self.true_robot
        chains = {"est": ChainArrays.from_pinocchio(est.model, "ee"), "true": ChainArrays.from_pinocchio(true.model, "ee")}
        values: dict[str, object] = {}
        for who, robot in (("est", est), ("true", true)):
            c = chains[who]
            for f in ("mass", "armature", "placement", "com", "inertia", "ee_offset", "gravity"):
                values[f"{who}_{f}"] = getattr(c, f)
            values.update({f"{who}_damping": robot.damping, f"{who}_La": robot.motor.La, f"{who}_Ra": robot.motor.Ra,
                           f"{who}_kt": robot.motor.torque_per_amp, f"{who}_emf": robot.motor.back_emf})  # fmt: skip
        values["est_decay"], values["true_decay"] = np.zeros(6), self.current_decay
        g, s = self.gains, self.sensors
        values.update(
            kp=g.kp, kd=g.kd, ka=g.ka, T_sb=self.T_sb, T_bs=self.T_bs, T_lcp=self.T_lcp, G_p=s.G_p,
            wrench_to_lc=self.wrench_to_lc, W_p=s.W_p, limits=s.limits,
            payload=np.array([self.payload.mass, *self.payload.principal_inertia]), min_cos=self.kin.min_cos,
            dt1=s.dt1, dt2=s.dt2, t4=s.t4, alpha=s.alpha, saturation_mode=float(s.mode), dt=self.dt,
            wrist_step=self.cfg.robot.max_wrist_rate * self.dt,
        )  # fmt: skip
        nj = chains["est"].kind.shape[0]
        return CONSTANTS.pack(n=self.n, nj=nj, **values), np.stack([chains["est"].kind, chains["est"].axis])

    def jacobian_cache(self) -> np.ndarray:
        """An empty cache of the robots' Jacobians for :meth:`advance_flat` (:func:`kernels.jacobian_cache`):
        the caller keeps it between calls of *this* model, so each call starts from the last one's end."""
        return kernels.jacobian_cache(self.n, self.fused_ints.shape[1])

    # ---- the flat state of the compiled step -------------------------------------------
    def flatten(self, state: PhysicsState) -> np.ndarray:
        """The state as one float64 vector (:data:`layout.STATE`; tick and time apart)."""
        return STATE.pack(n=self.n, **{name: getattr(state, name) for name in self.state_slices})

    def unflatten(self, flat: np.ndarray, tick: int) -> PhysicsState:
        """The PhysicsState of a flat state at ``tick`` (views of ``flat``; flags and counts as bool/int)."""
        values = {name: flat[start:stop].reshape(shape) for name, (start, stop, shape) in self.state_slices.items()}
        for view in values.values():
            view.flags.writeable = False  # the next compiled step reads ``flat``: states are read only
        values["saturated"] = values["saturated"] != 0.0
        values["ik_singular"] = values["ik_singular"].astype(np.int64)
        return PhysicsState(tick=tick, time=tick * self.dt, **values)

    def advance_flat(
        self, flat: np.ndarray, tick: int, commands: HandleCommands, n_ticks: int, jacobians: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`advance` on a flat state (:meth:`flatten`) from ``tick``: (the flat state after
        ``n_ticks``, each tick's wrenches (n_ticks, N, 6), each tick's saturation flags). The
        server's session core runs on this, materialising a PhysicsState only when it needs one.
        ``jacobians`` (:meth:`jacobian_cache`, the caller's): the robots' Jacobians at the end of the
        caller's last call, used if this one starts there (q, q̇ bit for bit); the end's after. The
        results are the same with or without it."""
        if not self.fused:
            raise ValueError("advance() runs the common session only (all virtual, spherical wrists, inertial frame); use step()")
        if n_ticks < 1:
            raise ValueError(f"advance() needs n_ticks >= 1, got {n_ticks}")
        c = commands
        out = np.empty_like(flat)
        wrenches = np.empty((n_ticks, self.n, 6))
        saturated = np.empty((n_ticks, self.n, 6), dtype=bool)
        kernels.session_ticks(
            int(n_ticks), int(tick), self.fused_constants, self.fused_ints,
            c.active, c.grip, c.raw_T, c.velocity, c.omega, c.since_tick, float(c.max_extrapolation_s), c.kick, int(c.kick_until),
            flat, out, wrenches, saturated, self.jacobian_cache() if jacobians is None else jacobians,
        )  # fmt: skip
        return out, wrenches, saturated

    def advance_flat_batch(
        self, flat: np.ndarray, ticks: np.ndarray, packed: np.ndarray, n_ticks: np.ndarray, jacobians: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`advance_flat` for stretches back to back in one call: stretch s starts at ``ticks[s]``
        (each where the one before ended), runs ``n_ticks[s]`` ticks with the commands ``packed[s]``
        (:func:`pack_commands`). Returns each stretch's end state (S, F) and every tick's wrenches
        and saturation flags, all stretches' in a row. ``jacobians`` as in :meth:`advance_flat`."""
        if not self.fused:
            raise ValueError("advance() runs the common session only (all virtual, spherical wrists, inertial frame); use step()")
        ks = np.ascontiguousarray(n_ticks, dtype=np.int64)
        ticks = np.ascontiguousarray(ticks, dtype=np.int64)
        if ks.ndim != 1 or ks.shape != ticks.shape or ks.size == 0 or ks.min() < 1 or np.any(ticks[1:] != ticks[:-1] + ks[:-1]):
            raise ValueError("advance_flat_batch() needs stretches of >= 1 tick, each starting where the one before ended")
        packed = np.ascontiguousarray(packed, dtype=np.float64)
        if packed.shape != (ks.size, COMMANDS.size(n=self.n)):
            raise ValueError(f"packed commands: expected shape {(ks.size, COMMANDS.size(n=self.n))}, got {packed.shape}")
        total = int(ks.sum())
        outs = np.empty((ks.size, flat.shape[0]))
        wrenches = np.empty((total, self.n, 6))
        saturated = np.empty((total, self.n, 6), dtype=bool)
        kernels.session_ticks_batch(
            ks, ticks, packed, self.fused_constants, self.fused_ints, flat, outs, wrenches, saturated,
            self.jacobian_cache() if jacobians is None else jacobians,
        )  # fmt: skip
        return outs, wrenches, saturated

    def advance(self, state: PhysicsState, commands: HandleCommands, n_ticks: int) -> PhysicsState:
        """``n_ticks`` steps with handles moving as ``commands`` say, in one compiled call.

        Only for the common session (``self.fused``: every trainee virtual, spherical wrists,
        inertial frame); equal to ``n_ticks`` calls of :meth:`step` with the same handle poses.
        Pure, like :meth:`step`.
        """
        flat, _, _ = self.advance_flat(self.flatten(state), state.tick, commands, n_ticks)
        return self.unflatten(flat, state.tick + int(n_ticks))

    def _step_fused(self, state: PhysicsState, inputs: StepInputs) -> PhysicsState:
        """:meth:`step` of the common session: one tick of :meth:`advance` holding the given handles."""
        n = self.n
        handle_T = np.array(inputs.handle_T, dtype=float)
        commands = HandleCommands(
            active=np.asarray(inputs.handle_active, dtype=bool), grip=self._identities, raw_T=handle_T,
            velocity=np.zeros((n, 3)), omega=np.zeros((n, 3)), since_tick=np.full(n, state.tick, dtype=np.int64),
            max_extrapolation_s=0.0, kick=np.asarray(inputs.kick_wrench, dtype=float), kick_until=state.tick + 1,
        )
        flat, _, _ = self.advance_flat(self.flatten(state), state.tick, commands, 1)
        STATE.views(flat, n=n).handle_T[:] = handle_T  # an inactive trainee's handle as given, as in the general step
        return self.unflatten(flat, state.tick + 1)

    # ---- derived quantities ------------------------------------------------------
    def team_wrench(self, state: PhysicsState) -> np.ndarray:
        """Σ of the trainees' wrenches at the payload CoM, in the payload frame."""
        return self.team_and_internal_wrench(state.wrench)[0]

    def internal_wrench(self, state: PhysicsState) -> np.ndarray:
        """The squeeze: the part of the trainees' wrenches that cancels out at the CoM
        (see :meth:`team_and_internal_wrench`)."""
        return self.team_and_internal_wrench(state.wrench)[1]

    def team_and_internal_wrench(self, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(team, internal) of the trainees' wrenches ``wrench`` (N, 6), from one mapping to the CoM.

        Team: Σ of the mapped wrenches W_i = Ad(T_{p_i,lc})ᵀ F_i. Internal, the squeeze:
        each W_i splits into an equal share of the net, W/N, and a remainder; the
        internal wrench is half the sum of the remainders' magnitudes per component
        (for two trainees pushing against each other with ±F it is F). Signs follow
        trainee 1's remainder.
        """
        return team_and_internal_wrench(self.wrench_to_lc, wrench)

    def with_config(self, cfg: SessionConfig) -> "SessionModel":
        """A model for a changed config (same trainees), keeping robot bases: live parameter changes."""
        if cfg.trainee_names != self.cfg.trainee_names:
            raise ValueError("a live config change cannot add or remove trainees")
        model = SessionModel(cfg)
        model.T_bs, model.T_sb = self.T_bs, self.T_sb
        if model.fused:
            model.fused_constants, model.fused_ints = model._pack_fused_constants()  # with the kept bases
        return model


def team_and_internal_wrench(wrench_to_lc: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`SessionModel.team_and_internal_wrench` with the map to the CoM given (``wrench_to_lc``, (N, 6, 6)).

    >>> team, internal = team_and_internal_wrench(np.array([np.eye(6)] * 2), np.array([[1.0, 0, 0, 0, 0, 0], [-1.0, 0, 0, 0, 0, 0]]))
    >>> team.tolist(), internal.tolist()
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    return team_and_internal_compiled(np.ascontiguousarray(wrench_to_lc, dtype=np.float64), np.ascontiguousarray(wrench, dtype=np.float64))


def team_and_internal_wrenches(wrench_to_lc: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`team_and_internal_wrench` of many states at once: ``wrench_to_lc`` (m, N, 6, 6), ``wrench``
    (m, N, 6) -> (team, internal), each (m, 6); row i is exactly the one-state function's (replay's bulk check).

    >>> team, internal = team_and_internal_wrenches(np.array([[np.eye(6)] * 2]), np.array([[[1.0, 0, 0, 0, 0, 0], [-1.0, 0, 0, 0, 0, 0]]]))
    >>> internal.tolist()
    [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    """
    return _team_and_internal_rows(np.ascontiguousarray(wrench_to_lc, dtype=np.float64), np.ascontiguousarray(wrench, dtype=np.float64))


@njit(cache=True)
def _team_and_internal_rows(wrench_to_lc: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = wrench.shape[0]
    team, internal = np.empty((m, 6)), np.empty((m, 6))
    for i in range(m):
        team[i], internal[i] = team_and_internal_compiled(wrench_to_lc[i], wrench[i])
    return team, internal


@njit(cache=True)
def team_and_internal_compiled(wrench_to_lc: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`team_and_internal_wrench` (compiled: a SessionState needs it 60 times a
    second, and the numpy version is eight small-array calls)."""
    n = wrench.shape[0]
    mapped = np.empty((n, 6))
    team = np.zeros(6)
    for k in range(n):
        for i in range(6):
            acc = 0.0
            for j in range(6):
                acc += wrench_to_lc[k, i, j] * wrench[k, j]
            mapped[k, i] = acc
            team[i] += acc
    internal = np.empty(6)
    for i in range(6):
        mean = team[i] / n
        total = 0.0
        for k in range(n):
            total += abs(mapped[k, i] - mean)
        internal[i] = 0.5 * total * (-1.0 if mapped[0, i] - mean < 0 else 1.0)
    return team, internal


def warm_up() -> None:
    """Compile (or load from numba's cache) everything a session step runs, with the compiled
    step's exact call signature: build one default session model, which takes one step (set-up
    and the test suite call this, so no server start-up deadline pays for compilation)."""
    from .config import default_config

    kernels.warm_up()

    model = SessionModel(default_config(2))
    model.team_and_internal_wrench(np.zeros((2, 6)))
    state = model.initial_state()  # and replay's batches of stretches (recordings.replay_core.ReplayCore.defer_physics)
    hold = HandleCommands(np.zeros(2, dtype=bool), np.tile(np.eye(4), (2, 1, 1)), state.proxy_T.copy(), np.zeros((2, 3)),
                          np.zeros((2, 3)), np.zeros(2, dtype=np.int64), 0.0, np.zeros(6), 0)  # fmt: skip
    model.advance_flat_batch(model.flatten(state), np.zeros(1, dtype=np.int64), pack_commands(hold)[None], np.ones(1, dtype=np.int64))


__all__ = ["HandleCommands", "PayloadDynamics", "PhysicsState", "SessionModel", "StepInputs", "VirtualForceSensors"]
