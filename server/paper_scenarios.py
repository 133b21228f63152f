"""The paper's scenarios (§3–4) as pure simulations: config + handle motion → traces.

Used by ``cocarry experiment`` (figures and metrics) and by the tests (which
assert on the same traces), so the two cannot drift apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .config import PoseConfig, SessionConfig, default_config
from .physics import HandleCommands, PhysicsState, SessionModel
from .spatial import RotZYX, RpToTrans, TransInv

HandleFn = Callable[[float, SessionModel, PhysicsState], np.ndarray]  # → (N, 4, 4) handle poses


@dataclass(frozen=True)
class Trace:
    """Sampled time series of one simulation (every ``stride`` ticks), plus every tick's wrench."""

    t: np.ndarray  # (S,)
    payload_position: np.ndarray  # (S, 3) station frame
    payload_zyx: np.ndarray  # (S, 3) ZYX angles of the payload
    payload_V: np.ndarray  # (S, 6)
    wrench: np.ndarray  # (S, N, 6) at/in each proxy frame
    wrench_lc: np.ndarray  # (S, N, 6) the same wrenches at the payload CoM, in its frame (common frame)
    saturated: np.ndarray  # (S, N, 6) bool
    handle_position: np.ndarray  # (S, N, 3)
    handle_zyx: np.ndarray  # (S, N, 3)
    ee_position: np.ndarray  # (S, N, 3)
    proxy_position: np.ndarray  # (S, N, 3)
    wall_time: float  # s spent in the physics (compiled calls, or model.step)
    final_state: PhysicsState
    handle_T: np.ndarray | None = None  # (S, N, 4, 4) the handle poses T_bh
    payload_T: np.ndarray | None = None  # (S, 4, 4) T_blc
    tick_t: np.ndarray | None = None  # (K,) time after each physics tick
    tick_wrench: np.ndarray | None = None  # (K, N, 6) every tick's sensor wrench (for peaks and noise values)

    def window(self, t_from: float) -> np.ndarray:
        """Boolean mask of samples with t ≥ t_from."""
        return self.t >= t_from

    def tick_window(self, t_from: float) -> np.ndarray:
        """Boolean mask of ticks (``tick_t``, ``tick_wrench``) with t ≥ t_from."""
        return self.tick_t >= t_from


def update_hz(handles: "HandleFn") -> float | None:
    """How often ``handles`` changes: ``None`` every tick (evaluated each tick), ``0.0`` never
    (a constant pose; evaluated once per sample), ``f > 0`` a zero-order hold at ``f`` Hz
    (new poses at ``t = j / f``, held in between). Read from the function's ``update_hz``
    attribute; a function without one is evaluated every tick."""
    rate = getattr(handles, "update_hz", None)
    return None if rate is None else float(rate)


def hold_index(t: float, rate_hz: float) -> int:
    """Index ``j`` of the zero-order-hold sample current at time ``t`` (sample j is taken at ``j / rate_hz``).

    >>> [hold_index(k * 1e-3, 90.0) for k in (0, 11, 12, 22, 23)]
    [0, 0, 1, 1, 2]
    """
    return int(math.floor(t * rate_hz + 1e-9))


def _change_ticks(steps: int, dt: float, rate: float | None) -> np.ndarray:
    """Ticks (0 ≤ k < steps) at which a handle function of update rate ``rate`` gives a new pose."""
    if rate is None:
        return np.arange(steps)
    if rate == 0.0:
        return np.zeros(1, dtype=np.int64)
    j = np.floor(np.arange(steps) * dt * rate + 1e-9)
    return np.concatenate([[0], 1 + np.flatnonzero(np.diff(j) != 0)]).astype(np.int64)


def _commands(model: SessionModel, handle_T: np.ndarray, tick: int, kick: np.ndarray, kick_until: int) -> HandleCommands:
    """Handles held at ``handle_T`` (no extrapolation, identity grip), the kick as given.

    Built by position: (active, grip, raw_T, velocity, omega, since_tick,
    max_extrapolation_s, kick, kick_until), whatever the grip field is called."""
    n = model.n
    return HandleCommands(
        np.ones(n, dtype=bool), np.tile(np.eye(4), (n, 1, 1)), np.ascontiguousarray(handle_T, dtype=float),
        np.zeros((n, 3)), np.zeros((n, 3)), np.full(n, tick, dtype=np.int64), 0.0, kick, int(kick_until),
    )  # fmt: skip


def simulate(
    cfg: SessionConfig,
    handles: HandleFn,
    duration: float,
    stride: int = 10,
    progress=None,
    kick: tuple[np.ndarray, float] | None = None,
    method: str = "auto",
) -> Trace:
    """Run ``duration`` seconds of the session with handle poses from ``handles(t, model, state)``.

    ``kick = (wrench, until_s)``: a wrench at the payload CoM (payload frame) while t < until_s.
    ``method``: "auto" runs the compiled :meth:`SessionModel.advance_flat` (the server's own
    path) whenever the session allows, advancing as many ticks per call as the handles stay
    constant (see :func:`update_hz`: a constant or zero-order-held motion runs ``stride`` or
    more ticks a call, a continuous one a tick a call); "step" calls :meth:`SessionModel.step`
    every tick (the general path, for comparison and timing). Both give the same trace.
    ``state`` handed to ``handles`` is the latest materialised state (at most ``stride`` ticks
    old on the compiled path); the scenarios here do not read it.
    """
    import time

    if method not in ("auto", "step"):
        raise ValueError(f"method must be 'auto' or 'step', got {method!r}")
    model = SessionModel(cfg)
    state = model.initial_state()
    dt = cfg.dt
    steps = int(round(duration / dt))
    kick_wrench = np.zeros(6) if kick is None else np.asarray(kick[0], dtype=float).reshape(6)
    kick_until = 0 if kick is None else int(round(kick[1] / dt))
    samples: list[np.ndarray] = []  # the flat state (SessionModel.flatten) at every sample
    sample_ticks: list[int] = []
    tick_wrench = np.empty((steps, model.n, 6))
    spent = 0.0
    if method == "step" or not model.fused:
        for k in range(steps):
            inputs = replace(model.hold_inputs(state), handle_T=handles(k * dt, model, state),
                             kick_wrench=kick_wrench if k < kick_until else np.zeros(6))  # fmt: skip
            t0 = time.perf_counter()
            state = model.step(state, inputs)
            spent += time.perf_counter() - t0
            tick_wrench[k] = state.wrench
            if progress is not None:
                progress.update(1)
            if k % stride == stride - 1:
                samples.append(np.array(model.flatten(state)))
                sample_ticks.append(k + 1)
    else:
        change = _change_ticks(steps, dt, update_hz(handles))
        ends = np.arange(stride, steps + 1, stride)
        cuts = np.union1d(np.union1d(change, ends), [steps]).astype(np.int64)
        is_change = np.zeros(steps + 1, dtype=bool)
        is_change[change] = True
        flat = model.flatten(state)
        commands = None
        for a, b in zip(cuts[:-1], cuts[1:]):
            a, b = int(a), int(b)
            if commands is None or is_change[a]:  # (since_tick is moot: no extrapolation)
                H = np.asarray(handles(a * dt, model, state), dtype=float)
                commands = _commands(model, H, a, kick_wrench, kick_until)
            t0 = time.perf_counter()
            flat, w, _ = model.advance_flat(flat, a, commands, b - a)
            spent += time.perf_counter() - t0
            tick_wrench[a:b] = w
            if progress is not None:
                progress.update(b - a)
            if b % stride == 0:
                samples.append(flat)  # (advance_flat returns a new array each call)
                sample_ticks.append(b)
        state = model.unflatten(flat, steps)
    return _trace(model, samples, sample_ticks, spent, state, tick_wrench)


def _trace(model: SessionModel, samples: list[np.ndarray], ticks: list[int], spent: float, state: PhysicsState,
           tick_wrench: np.ndarray) -> Trace:  # fmt: skip
    """The Trace of flat-state samples, every field sliced out of them at once."""
    n, S = model.n, len(samples)
    X = np.array(samples).reshape(S, -1) if S else np.zeros((0, model.flatten(state).size))

    def field(name: str, shape: tuple[int, ...]) -> np.ndarray:
        o = model.flat_offsets[name]
        return X[:, o : o + int(np.prod(shape))].reshape((S, *shape))

    T = field("payload_T", (4, 4))
    wrench = field("wrench", (n, 6))
    hT = field("handle_T", (n, 4, 4))
    return Trace(
        t=np.array(ticks, dtype=float) * model.dt, payload_position=T[:, :3, 3].copy(), payload_zyx=zyx_series(T[:, :3, :3]),
        payload_V=field("payload_V", (6,)).copy(), wrench=wrench.copy(),
        wrench_lc=np.einsum("nij,snj->sni", model.wrench_to_lc, wrench), saturated=field("saturated", (n, 6)) != 0.0,
        handle_position=hT[:, :, :3, 3].copy(),
        handle_zyx=np.stack([zyx_series(hT[:, i, :3, :3]) for i in range(n)], axis=1) if S else np.zeros((0, n, 3)),
        ee_position=field("ee_T", (n, 4, 4))[:, :, :3, 3].copy(), proxy_position=field("proxy_T", (n, 4, 4))[:, :, :3, 3].copy(),
        wall_time=spent, final_state=state, handle_T=hT.copy(), payload_T=T.copy(),
        tick_t=np.arange(1, len(tick_wrench) + 1) * model.dt, tick_wrench=tick_wrench,
    )  # fmt: skip


def zyx_series(R: np.ndarray) -> np.ndarray:
    """ZYX angles (θz, θy, θx) of a sequence of rotations (S, 3, 3), θz and θx unwrapped sample
    to sample (as :func:`EulerZYXFromRot` with the previous sample as reference), vectorised.

    >>> zyx_series(np.array([RotZYX(3.1, 0, 0), RotZYX(3.2, 0, 0)]))[:, 0].round(6).tolist()
    [3.1, 3.2]
    >>> np.allclose(zyx_series(RotZYX(0.1, 0.2, 0.3)[None]), [[0.1, 0.2, 0.3]])
    True
    """
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    if len(R) == 0:
        return np.zeros((0, 3))
    z = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    y = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 0, 0], R[:, 1, 0]))
    x = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    return np.stack([np.unwrap(z), y, np.unwrap(x)], axis=1)


def implied_payload_goal(handle_T: np.ndarray, T_lcp: np.ndarray) -> np.ndarray:
    """The payload pose a handle asks for: ``T_goal = T_bh · T_lcp⁻¹`` (the payload placed so the
    proxy ``T_lcp`` sits exactly on the handle), as (S, 6) rows (x, y, z, θz, θy, θx).

    ``handle_T`` is (S, 4, 4) (or one 4×4), ``T_lcp`` the trainee's proxy in the payload CoM
    frame. Computed on SE(3), so a proxy off the CoM or rotated gives the goal of the payload,
    not of the handle:

    >>> P = RpToTrans(RotZYX(0.3, 0.0, 0.0), np.array([-1.0, 0.0, 0.0]))
    >>> G = RpToTrans(RotZYX(0.4, 0.1, -0.2), np.array([0.4, 0.3, 0.2]))
    >>> np.allclose(implied_payload_goal(G @ P, P), [[0.4, 0.3, 0.2, 0.4, 0.1, -0.2]])
    True
    """
    H = np.asarray(handle_T, dtype=float).reshape(-1, 4, 4)
    G = H @ TransInv(np.asarray(T_lcp, dtype=float))
    return np.concatenate([G[:, :3, 3], zyx_series(G[:, :3, :3])], axis=1)


def payload_pose6(trace: Trace) -> np.ndarray:
    """(S, 6) payload pose rows (x, y, z, θz, θy, θx) of a trace."""
    return np.concatenate([trace.payload_position, trace.payload_zyx], axis=1)


# ---- handle motions -------------------------------------------------------------
#
# A motion is ``fn(t, model, state) -> (N, 4, 4)`` handle poses with an ``update_hz``
# attribute (see :func:`update_hz`): 0.0 for a constant pose, None for a pose that changes
# every tick, f for a zero-order hold at f Hz (the VR tracker's rate).

VR_RATE_HZ = 90.0
"""The VR tracker's pose rate (HTC VIVE: 90 Hz): handle noise is sampled at this rate and held."""


def _rate(fn, rate: float | None):
    fn.update_hz = rate
    return fn


def hold_still() -> HandleFn:
    """Every handle stays at its initial proxy pose."""

    def fn(t: float, model: SessionModel, state: PhysicsState) -> np.ndarray:
        T0 = model.cfg.payload.initial_pose.matrix()
        return T0 @ model.T_lcp

    return _rate(fn, 0.0)


def goal_handles(model: SessionModel, goal: np.ndarray, movers: tuple[int, ...] | None) -> np.ndarray:
    """Handle poses with the trainees in ``movers`` (None: all) where their proxies would be with
    the payload at ``T0 · goal`` (``goal`` a 4×4 displacement in the initial payload frame), the
    others at their initial proxies."""
    T0 = model.cfg.payload.initial_pose.matrix()
    H = T0 @ model.T_lcp
    for i in range(model.n) if movers is None else movers:
        H[i] = T0 @ goal @ model.T_lcp[i]
    return H


def payload_goal(offset: np.ndarray, movers: tuple[int, ...] = (0,)) -> HandleFn:
    """Trainees in ``movers`` hold their handle where their proxy would be with the payload
    displaced by ``offset = (x, y, z, θz, θy, θx)``; the others hold still."""
    goal = RpToTrans(RotZYX(*offset[3:]), np.asarray(offset[:3], dtype=float))

    def fn(t: float, model: SessionModel, state: PhysicsState) -> np.ndarray:
        return goal_handles(model, goal, movers)

    return _rate(fn, 0.0)


def sine_all_axes(amplitude: float, frequency: float, movers: tuple[int, ...] | None = None,
                  update_hz: float | None = None) -> HandleFn:  # fmt: skip
    """All six pose components of the payload goal follow ``amplitude·sin(2π f t)`` (m and rad).

    ``update_hz`` None: the pose of every tick (exact); f: sampled at f Hz and held."""

    def pose(t: float, model: SessionModel, state: PhysicsState) -> np.ndarray:
        s = amplitude * np.sin(2 * np.pi * frequency * t)
        return goal_handles(model, RpToTrans(RotZYX(s, s, s), np.array([s, s, s])), movers)

    return pose if update_hz is None else zero_order_hold(pose, update_hz)


def zero_order_hold(motion: HandleFn, rate_hz: float) -> HandleFn:
    """``motion`` sampled at ``rate_hz`` (at t = j / rate_hz) and held in between."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")

    def fn(t: float, model: SessionModel, state: PhysicsState) -> np.ndarray:
        return motion(hold_index(t, rate_hz) / rate_hz, model, state)

    return _rate(fn, float(rate_hz))


def smooth_ramp(t: float, duration: float) -> float:
    """0 → 1 over ``duration`` with zero velocity at both ends (½ − ½ cos), then 1.

    >>> [round(smooth_ramp(t, 4.0), 12) for t in (0.0, 2.0, 4.0, 9.0)]
    [0.0, 0.5, 1.0, 1.0]
    """
    if t <= 0.0:
        return 0.0
    if t >= duration:
        return 1.0
    return 0.5 - 0.5 * math.cos(math.pi * t / duration)


def yaw_turn(angle: float, ramp_s: float, movers: tuple[int, ...] | None = None) -> HandleFn:
    """Every mover (None: all) asks for the payload turned about its z axis by
    ``angle · smooth_ramp(t, ramp_s)`` rad, then held: one goal pose shared by all."""

    def fn(t: float, model: SessionModel, state: PhysicsState) -> np.ndarray:
        goal = RpToTrans(RotZYX(angle * smooth_ramp(t, ramp_s), 0.0, 0.0), np.zeros(3))
        return goal_handles(model, goal, movers)

    return _rate(fn, None)


HANDLE_NOISE_MODEL = (
    "white Gaussian, sigma = {sigma} m on x of trainee 1's handle, sampled at {rate} Hz and held (zero-order hold), "
    "draw j = the j-th normal of numpy.random.default_rng({seed}), for the VR sample at t = j / {rate} s"
)


def handle_noise_model(sigma: float, seed: int, rate_hz: float | None = VR_RATE_HZ) -> str:
    """The handle-noise model of :func:`noisy_step_x` in words (for results and docs).

    >>> handle_noise_model(0.001, 7)[:60]
    "white Gaussian, sigma = 0.001 m on x of trainee 1's handle, "
    """
    if rate_hz is None:
        return f"white Gaussian, sigma = {sigma} m on x of trainee 1's handle, a new draw every physics tick, seed {seed}"
    return HANDLE_NOISE_MODEL.format(sigma=sigma, rate=f"{rate_hz:g}", seed=seed)


def tick_noise(n_ticks: int, dt: float, sigma: float, seed: int, rate_hz: float | None = VR_RATE_HZ) -> np.ndarray:
    """The handle noise of :func:`noisy_step_x` at each physics tick k (t = k·dt), as one array:
    the same draws, so a 1-DOF model fed with it sees exactly the session's handle."""
    t = np.arange(n_ticks) * dt
    j = np.rint(t / dt).astype(np.int64) if rate_hz is None else np.floor(t * rate_hz + 1e-9).astype(np.int64)
    draws = np.random.default_rng(seed).normal(0.0, sigma, int(j.max()) + 1 if n_ticks else 0)
    return draws[j]


def noisy_step_x(step: float, noise: float, seed: int, dt: float, rate_hz: float | None = VR_RATE_HZ) -> HandleFn:
    """Trainee 0's handle steps by ``step`` m in x at t = 0 with white noise σ = ``noise`` m on x.

    The noise is one draw per VR sample (``rate_hz``, default :data:`VR_RATE_HZ`), held until
    the next (:func:`handle_noise_model`); ``rate_hz=None`` draws one per physics tick ``dt``.
    Draw j is the j-th of ``numpy.random.default_rng(seed)``, whatever order t is asked in.
    """
    rng = np.random.default_rng(seed)
    draws: list[float] = []

    def noise_at(j: int) -> float:
        while len(draws) <= j:
            draws.append(float(rng.normal(0.0, noise)))
        return draws[j]

    def fn(t: float, model: SessionModel, state: PhysicsState) -> np.ndarray:
        T0 = model.cfg.payload.initial_pose.matrix()
        H = T0 @ model.T_lcp
        j = int(round(t / dt)) if rate_hz is None else hold_index(t, rate_hz)
        H[0, 0, 3] += step + noise_at(j)
        return H

    return _rate(fn, None if rate_hz is None else float(rate_hz))


# ---- configs --------------------------------------------------------------------


def single_config(base: SessionConfig | None = None) -> SessionConfig:
    """One trainee at the payload's −x face, ±400 N / ±60 N m."""
    cfg = base or default_config(2)
    return replace(cfg, trainees=(cfg.trainees[0],))


def dual_same_proxy_config(base: SessionConfig | None = None) -> tuple[SessionConfig, SessionConfig]:
    """(single, dual) configs where both trainees grip the same proxy (trainee 1's, 1 m off the CoM)."""
    cfg = base or default_config(2)
    t0 = replace(cfg.trainees[0], force_limit=400.0, torque_limit=60.0)
    t1 = replace(t0, name="trainee2")
    return replace(cfg, trainees=(t0,)), replace(cfg, trainees=(t0, t1))


def antagonism_config(base: SessionConfig | None = None) -> SessionConfig:
    """The paper's two testers: trainee 1 ±400 N / ±60 N m, trainee 2 ±200 N / ±30 N m, opposite faces."""
    cfg = base or default_config(2)
    return cfg.with_overrides(
        {
            "trainees.0.force_limit": 400.0,
            "trainees.0.torque_limit": 60.0,
            "trainees.1.force_limit": 200.0,
            "trainees.1.torque_limit": 30.0,
        }
    )


def sweep_config(dt1: float, dt2: float, base: SessionConfig | None = None, lever: float = 0.0) -> SessionConfig:
    """Antagonism on x with the sensor gains dt1, dt2; the proxies at the CoM (``lever = 0``) or
    ``lever`` m off it on opposite sides (trainee 1 at −x, trainee 2 at +x). Eq. 20: the settled
    offset of the payload from trainee 1's goal is Δx = 2·F_min·dt1·dt2 / M = F_min / K."""
    return with_levers(antagonism_config(base), lever).with_overrides({"sensor.dt1": dt1, "sensor.dt2": dt2})


def with_levers(cfg: SessionConfig, lever: float) -> SessionConfig:
    """``cfg`` with trainee 1's proxy at (−lever, 0, 0), trainee 2's at (+lever, 0, 0) and any
    further ones at (0, ∓lever, 0) (orientation kept)."""
    spots = [(-lever, 0.0, 0.0), (lever, 0.0, 0.0), (0.0, -lever, 0.0), (0.0, lever, 0.0)]
    trainees = tuple(replace(t, proxy=PoseConfig(spots[i % 4], t.proxy.zyx)) for i, t in enumerate(cfg.trainees))
    return replace(cfg, trainees=trainees)


def heavy_config(mass: float = 2500.0, lever: float = 1.0, base: SessionConfig | None = None) -> SessionConfig:
    """A ``mass`` kg payload (default size, solid-box inertia) with two equal trainees
    (±400 N / ±60 N m each) ``lever`` m off the CoM on opposite sides (−x and +x)."""
    cfg = (base or default_config(2)).with_overrides(
        {"payload.mass": float(mass), "payload.inertia": [0.0, 0.0, 0.0],
         "trainees.0.force_limit": 400.0, "trainees.0.torque_limit": 60.0,
         "trainees.1.force_limit": 400.0, "trainees.1.torque_limit": 60.0}
    )  # fmt: skip
    return with_levers(cfg, lever)


ANTAGONISM_GOAL = np.array([0.4, 0.4, 0.4, 0.4, 0.4, 0.4])  # m, m, m, rad, rad, rad (x, y, z, θz, θy, θx)
