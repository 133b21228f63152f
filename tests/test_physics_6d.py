"""The physics away from the paper's own cases: random payloads and gains, proxies off the centre
of mass, tonnes of payload, twist as well as push, the wrist singularity.

Each case runs the compiled session step (``SessionModel.advance_flat``) with the handles held for
``CHUNK`` ticks at a time, so a 20 s scenario costs well under a second."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cocarry.server import kernels as K
from cocarry.server.config import PoseConfig, SessionConfig, default_config
from cocarry.server.physics import HandleCommands, SessionModel
from cocarry.server.spatial import Adjoint, EulerZYXFromRot, MatrixExp6, MatrixLog6, RotZYX, RpToTrans, TransInv, adTV

CHUNK = 10


def chunks(cfg: SessionConfig, handles, seconds: float):
    """(model, state, wrenches, flags) after every CHUNK ticks; ``handles(t, model)`` gives the (N, 4, 4)
    handle poses, held for CHUNK ticks."""
    model = SessionModel(cfg)
    n = model.n
    flat, tick = model.flatten(model.initial_state()), 0
    while tick < round(seconds / cfg.dt):
        c = HandleCommands(np.ones(n, bool), np.tile(np.eye(4), (n, 1, 1)), handles(tick * cfg.dt, model), np.zeros((n, 3)),
                           np.zeros((n, 3)), np.full(n, tick, np.int64), 0.0, np.zeros(6), 0)  # fmt: skip
        flat, wrenches, flags = model.advance_flat(flat, tick, c, CHUNK)
        tick += CHUNK
        yield model, model.unflatten(flat, tick), wrenches, flags


def run(cfg: SessionConfig, handles, seconds: float):
    """(model, times, payload poses, payload twists, wrenches, flags) every CHUNK ticks (:func:`chunks`)."""
    rows: dict[str, list] = {"t": [], "T": [], "V": [], "W": [], "S": []}
    for model, state, wrenches, flags in chunks(cfg, handles, seconds):
        for key, value in (("t", state.time), ("T", state.payload_T), ("V", state.payload_V), ("W", wrenches[-1]), ("S", flags[-1])):
            rows[key].append(np.array(value, copy=True))
    return model, *(np.array(rows[k]) for k in ("t", "T", "V", "W", "S"))


def two_trainees(mass: float, lever: float, axis: int, dt1: float, dt2: float, **overrides) -> SessionConfig:
    """Trainee 1 (±400 N, ±60 N m) at −lever, trainee 2 (±200 N, ±30 N m) at +lever along ``axis`` of the payload."""
    cfg = default_config(2)
    trainees = []
    for i, t in enumerate(cfg.trainees):
        p = [0.0, 0.0, 0.0]
        p[axis] = -lever if i == 0 else lever
        trainees.append(replace(t, proxy=PoseConfig(position=tuple(p))))
    return replace(cfg, trainees=tuple(trainees)).with_overrides({"payload.mass": mass, "sensor.dt1": dt1, "sensor.dt2": dt2, **overrides})


def payload_goal(goal: np.ndarray, movers=(0,)):
    """Movers hold their handle where their proxy is with the payload at ``goal`` (x, y, z, θz, θy, θx); others hold still."""
    G = RpToTrans(RotZYX(*goal[3:]), np.asarray(goal[:3], float))

    def fn(t, model):
        T0 = model.cfg.payload.initial_pose.matrix()
        H = np.array([T0 @ T for T in model.T_lcp])
        for i in movers:
            H[i] = T0 @ G @ model.T_lcp[i]
        return H

    return fn


def pose6(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], EulerZYXFromRot(T[:3, :3], None, 1e-9)])


def random_sets(count: int, seed: int) -> list[tuple[float, float, float, float]]:
    """Random (mass, lever, dt1, dt2) sets, not the defaults, from the region the config accepts (seeded, so a
    failure names its case): mass 100–3000 kg, lever 0.2–1.5 m, dt1 0.02–0.08 s, dt2 0.5–1.5 s."""
    rng, sets = np.random.default_rng(seed), []
    while len(sets) < count:
        case = (float(rng.uniform(100, 3000)), float(rng.uniform(0.2, 1.5)), float(rng.uniform(0.02, 0.08)), float(rng.uniform(0.5, 1.5)))
        try:
            two_trainees(*case[:2], 0, *case[2:])
        except ValueError:
            continue  # the config refuses it (too much for the virtual wrist): tested on its own below
        sets.append(case)
    return sets


SETS = random_sets(4, 2026)


@pytest.mark.parametrize("mass, lever, dt1, dt2", SETS)
@pytest.mark.parametrize("what", ["push", "twist"])
def test_antagonism_along_the_lever_settles_nearer_the_stronger_and_obeys_eq20(mass, lever, dt1, dt2, what):
    """Proxies off the CoM on x; trainee 1 pushes along x or twists about x, trainee 2 holds still.
    Trainee 2's box, mapped to trainee 1's grip, fits in trainee 1's (on this axis the lever adds no
    moment), so trainee 2 saturates on that component and the payload settles nearer trainee 1; trainee 1's
    gap is then eq. 20 in 6-D, log6(T_p⁻¹ T_h) = 2·dt1·dt2·G_p⁻¹ F₁, within 5 % on its axis; nothing runs away."""
    cfg = two_trainees(mass, lever, 0, dt1, dt2)
    k = 0 if what == "push" else 5
    goal = np.zeros(6)
    goal[k] = 0.3
    seconds = 25.0 + mass / 100.0
    model, t, T, V, W, S = run(cfg, payload_goal(goal), seconds)
    late = t > seconds - 2.0
    settled = pose6(T[-1])
    assert np.abs(V[late]).max() < 1e-3, "not settled"
    assert settled[k] / goal[k] > 0.5, settled
    assert S[late, 1, k if what == "push" else 3].all()  # the weaker trainee holds on at its limit
    assert not S[late, 0].any()  # the stronger does not
    F1 = W[-1, 0]
    handle1 = payload_goal(goal)(seconds, model)[0]
    gap = MatrixLog6(TransInv(T[-1] @ model.T_lcp[0]) @ handle1)
    G_p = model.sensors.G_p[0]
    predicted = 2 * dt1 * dt2 * np.linalg.solve(G_p, F1)
    j = 0 if what == "push" else 3
    assert gap[j] == pytest.approx(predicted[j], rel=0.05)


@pytest.mark.parametrize("mass, lever", [(50.0, 0.0), (500.0, 1.5), (3000.0, 1.0), (5000.0, 1.5)])
def test_every_axis_at_once_settles_without_running_away(mass, lever):
    """The paper's six-axis antagonism with tonnes of payload and the proxies up to 1.5 m off the CoM:
    the payload comes to rest (no growth, no limit cycle) and the net wrench on it vanishes."""
    cfg = two_trainees(mass, lever, 0, 0.05, 1.0)
    seconds = 30.0 + mass / 100.0
    model, t, T, V, W, S = run(cfg, payload_goal(np.full(6, 0.2)), seconds)
    late, before = t > seconds - 2.0, (t > seconds - 6.0) & (t <= seconds - 4.0)
    assert np.abs(V[late]).max() < 2e-3
    assert np.abs(V[late]).max() <= np.abs(V[before]).max() + 1e-9  # decaying, not a limit cycle
    net = sum(model.wrench_to_lc[i] @ W[-1, i] for i in range(2))
    assert np.abs(net).max() < 0.02 * np.abs(W[-1]).max() + 1.0
    assert np.all(np.abs(pose6(T[-1])) < 1.0)  # nowhere near running away


@pytest.mark.parametrize("n", [1, 2, 3])
def test_the_gyroscopic_term_is_counted_once_however_many_hold_the_payload(n):
    """Each sensor whose handle asks for no acceleration (V̇ = 0) gives only its share of −ad(V)ᵀ G V;
    mapped to the CoM they add up to the payload's one gyroscopic wrench, for any number of trainees."""
    rng = np.random.default_rng(n)
    G = np.diag([800.0, 800.0, 800.0, 120.0, 260.0, 300.0])
    T_lcp = np.array([MatrixExp6(rng.normal(size=6) * 0.6) for _ in range(n)])
    G_p = np.array([Adjoint(T).T @ G @ Adjoint(T) for T in T_lcp])
    V = rng.normal(size=6) * 0.5  # payload twist at the CoM
    V_E = np.array([Adjoint(TransInv(T)) @ V for T in T_lcp])  # the same motion seen at each proxy
    ee = np.array([MatrixExp6(rng.normal(size=6) * 0.3) for _ in range(n)])
    dt1, t4 = 0.05, 0.66
    handle = np.array([ee[k] @ MatrixExp6(t4 * V_E[k]) @ MatrixExp6(dt1 * V_E[k]) for k in range(n)])
    out, _, _ = K.sensor_wrenches(ee, V_E, handle, G_p, np.linalg.inv(G_p), np.full((n, 6), 1e9), np.zeros((n, 6)),
                               np.ones(n, bool), dt1, 1.0, t4, 1.0, 2)  # fmt: skip
    at_com = sum(Adjoint(TransInv(T_lcp[k])).T @ out[k] for k in range(n))
    np.testing.assert_allclose(at_com, -adTV(V, G @ V), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("mass, lever, dt1", [(50.0, 0.0, 0.02), (1000.0, 1.5, 0.05), (3000.0, 1.0, 0.02), (5000.0, 1.5, 0.04)])
def test_hold_still_after_a_shove_settles_for_heavy_payloads(mass, lever, dt1):
    """The coarse stability grid of `make test` (the full one is `cocarry experiment stability`): both
    trainees hold still, the payload is shoved (a 0.2 s kick), and it comes back to rest."""
    cfg = two_trainees(mass, lever, 1, dt1, 1.0)
    model = SessionModel(cfg)
    n, still = model.n, payload_goal(np.zeros(6), movers=())
    flat = model.flatten(model.initial_state())
    kick = np.array([0.3, -0.2, 0.1, 0.05, 0.08, -0.06]) * mass
    c = HandleCommands(np.ones(n, bool), np.tile(np.eye(4), (n, 1, 1)), still(0.0, model), np.zeros((n, 3)), np.zeros((n, 3)),
                       np.zeros(n, np.int64), 0.0, kick, 200)  # fmt: skip
    flat, _, _ = model.advance_flat(flat, 0, c, 20000)
    V = model.unflatten(flat, 20000).payload_V
    flat2, _, _ = model.advance_flat(flat, 20000, c, 5000)
    V2 = model.unflatten(flat2, 25000).payload_V
    assert np.abs(V2).max() < 1e-3 and np.abs(V2).max() <= np.abs(V).max() + 1e-9


def shove_and_hold(cfg: SessionConfig) -> tuple[np.ndarray, np.ndarray]:
    """(payload twist after 25 s, each wrench component's peak-to-peak over the 5 s after) when both
    trainees hold still and the payload gets a 0.2 s shove."""
    model = SessionModel(cfg)
    n, still = model.n, payload_goal(np.zeros(6), movers=())
    kick = np.array([0.3, -0.2, 0.1, 0.05, 0.08, -0.06]) * cfg.payload.mass
    c = HandleCommands(np.ones(n, bool), np.tile(np.eye(4), (n, 1, 1)), still(0.0, model), np.zeros((n, 3)), np.zeros((n, 3)),
                       np.zeros(n, np.int64), 0.0, kick, 200)  # fmt: skip
    flat, _, _ = model.advance_flat(model.flatten(model.initial_state()), 0, c, 25000)
    flat, wrenches, _ = model.advance_flat(flat, 25000, c, 5000)
    return model.unflatten(flat, 30000).payload_V, np.ptp(wrenches, axis=0)


@pytest.mark.parametrize("dt1, dt2, lever", [(0.03, 0.5, 1.5), (0.01, 2.0, 1.0), (0.02, 1.0, 0.0), (0.06, 0.25, 0.5)])
def test_the_wrist_demand_bound_is_where_hold_still_stops_settling(dt1, dt2, lever):
    """At 5/6 of MAX_WRIST_DEMAND the shoved payload comes to rest whatever makes the demand (gains, lever,
    mass); at 1.5× it, some of these limit-cycle, and the config refuses every one of them by name."""
    from cocarry.server.config import MAX_WRIST_DEMAND

    per_kg = two_trainees(10.0, lever, 1, dt1, dt2).wrist_demand() / 10.0
    ok = two_trainees(MAX_WRIST_DEMAND * 5 / 6 / per_kg, lever, 1, dt1, dt2)
    V, ripple = shove_and_hold(ok)
    assert np.abs(V).max() < 1e-6 and ripple.max() < 0.5
    with pytest.raises(ValueError, match=r"virtual sensor asks 4.5e\+06 N m/\(rad s²\) of the virtual wrist .* above the 3e\+06"):
        two_trainees(MAX_WRIST_DEMAND * 1.5 / per_kg, lever, 1, dt1, dt2)


def test_turning_through_the_wrist_singularity_moves_the_payload_as_about_another_axis():
    """One trainee grips a cube at its centre and turns it 120° in 4 s about y, so its robot's θ2 crosses
    π/2, and in a second run about x (no singularity; the same inertia): the payload's turn angle follows
    the same course within 0.1° (measured: 0.01°)."""
    cfg = default_config(1, {"payload.size": [1.5, 1.5, 1.5]})
    cfg = replace(cfg, trainees=(replace(cfg.trainees[0], proxy=PoseConfig()),))
    assert cfg.payload.inertia == pytest.approx((187.5,) * 3)

    def turning(axis):
        def fn(t, model):
            w = np.zeros(6)
            w[3 + axis] = np.radians(120.0) * min(t / 4.0, 1.0)
            return (cfg.payload.initial_pose.matrix() @ MatrixExp6(w) @ model.T_lcp[0])[None]

        return fn

    angles = []
    for axis in (0, 1):
        _, _, T, _, _, _ = run(cfg, turning(axis), 8.0)
        angles.append(np.array([np.linalg.norm(MatrixLog6(P)[3:]) for P in T]))
    assert angles[1].max() > np.radians(118.0)  # it did turn through θ2 = π/2
    assert np.degrees(np.abs(angles[0] - angles[1]).max()) < 0.1


def final_energy(cfg: SessionConfig, handles, seconds: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(energy state (N, 5) at the end, the lowest balance rate seen per trainee, the payload's kinetic energy)."""
    lowest = np.full(len(cfg.trainees), np.inf)
    for model, state, _, _ in chunks(cfg, handles, seconds):
        lowest = np.minimum(lowest, state.energy[:, K.ENERGY_BALANCE_RATE])
    return state.energy, lowest, 0.5 * state.payload_V @ model.payload.G @ state.payload_V


def test_the_energy_observer_balances_the_payload_and_flags_a_generating_coupling():
    """What the couplings put into the payload minus what they took out is its kinetic energy (to 0.1 %); the
    default coupling's balance (hand − net to the payload − stored) never falls, while the per-component clip
    at a 1 m lever — which runs away — is flagged as generating within seconds."""

    def moving(t, model):
        goal = np.array([0.2, -0.1, 0.05, 0.3, 0.1, -0.2]) * np.sin(0.8 * t)
        return payload_goal(goal)(t, model)

    cfg = two_trainees(800.0, 1.0, 0, 0.06, 1.4)
    energy, lowest, kinetic = final_energy(cfg, moving, 6.0)
    net = (energy[:, K.ENERGY_TO_PAYLOAD] - energy[:, K.ENERGY_FROM_PAYLOAD]).sum()
    assert kinetic > 1.0 and net == pytest.approx(kinetic, rel=1e-3)
    balance = energy[:, K.ENERGY_FROM_HAND] - energy[:, K.ENERGY_TO_PAYLOAD] + energy[:, K.ENERGY_FROM_PAYLOAD] - energy[:, K.ENERGY_STORED]
    assert np.all(balance > 0) and np.all(lowest > -K.GENERATION_FLAG_W)
    clip = two_trainees(500.0, 1.0, 0, 0.06, 1.4, **{"sensor.saturation": "clip"})
    _, lowest_clip, _ = final_energy(clip, payload_goal(np.full(6, 0.2)), 8.0)
    assert lowest_clip.min() < -100 * K.GENERATION_FLAG_W
