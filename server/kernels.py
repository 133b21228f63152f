"""Compiled inner loops of the session step (numba), over a session's trainees at once.

The math is that of :mod:`cocarry.server.spatial`, :mod:`cocarry.server.robot`
and :mod:`cocarry.server.physics` — which stay the readable reference and are
what the tests compare these kernels against. Pinocchio still computes the
robot's dynamics (RNEA and its derivatives, Jacobians, ABA) in the general step;
the common session's step (:func:`session_ticks`) runs whole in compiled code, with
the robots' dynamics from :mod:`cocarry.server.chain` (held equal to Pinocchio).

Conventions as everywhere: twists ``[v, ω]``, wrenches ``[f, τ]``; stacks
have the trainee as their leading axis.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
from numba import njit

from . import chain
from . import layout_accessors as fl  # the flat records' views and indices (cocarry.server.layout)

# ---- SE(3) ------------------------------------------------------------------------
# The *_into kernels write into their caller's arrays (an allocation costs more than their work) and
# are inlined into the fused stages (numba's calls with array arguments cost about as much again).


@njit(cache=True, inline="always")
def matmul4_into(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    """C = A @ B for two 4×4 homogeneous transforms (C aliases neither)."""
    for i in range(3):
        for j in range(4):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
        C[i, 3] += A[i, 3]
    C[3, 0] = C[3, 1] = C[3, 2] = 0.0
    C[3, 3] = 1.0


@njit(cache=True)
def matmul4(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B for two 4×4 homogeneous transforms."""
    C = np.empty((4, 4))
    matmul4_into(A, B, C)
    return C


@njit(cache=True, inline="always")
def trans_inv_into(T: np.ndarray, out: np.ndarray) -> None:
    """out = T⁻¹ = (Rᵀ, −Rᵀp) (out does not alias T)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
    out[3, 0] = out[3, 1] = out[3, 2] = 0.0
    out[3, 3] = 1.0


@njit(cache=True)
def trans_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a homogeneous transform (Rᵀ, −Rᵀp)."""
    out = np.empty((4, 4))
    trans_inv_into(T, out)
    return out


@njit(cache=True, inline="always")
def exp6_into(V, T: np.ndarray) -> None:  # noqa: ANN001
    """T = exp([V]) for V = [v, ω] (an array or a six-tuple; Modern Robotics eq. 3.88, Taylor series below θ = 1e-2)."""
    v0, v1, v2, w0, w1, w2 = V[0], V[1], V[2], V[3], V[4], V[5]
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    theta = math.sqrt(t2)
    if theta < 1e-2:  # Taylor series: the closed forms cancel catastrophically here
        A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        B = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        C = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    else:
        A = math.sin(theta) / theta
        B = (1.0 - math.cos(theta)) / t2
        C = (theta - math.sin(theta)) / (t2 * theta)
    # T = [[I + A W + B W², (I + B W + C W²) v], [0, 1]] with W = [ω], W² = ωωᵀ − θ² I
    w = (w0, w1, w2)
    v = (v0, v1, v2)
    for i in range(3):
        s = 0.0
        for j in range(3):
            if i == j:
                W = 0.0
            elif j == (i + 1) % 3:
                W = -w[(i + 2) % 3]
            else:
                W = w[(i + 1) % 3]
            W2 = w[i] * w[j] - (t2 if i == j else 0.0)
            eye = 1.0 if i == j else 0.0
            T[i, j] = eye + A * W + B * W2
            s += (eye + B * W + C * W2) * v[j]
        T[i, 3] = s
    T[3, 0] = T[3, 1] = T[3, 2] = 0.0
    T[3, 3] = 1.0


@njit(cache=True)
def exp6(V: np.ndarray) -> np.ndarray:
    """exp([V]) for V = [v, ω] (:func:`exp6_into`)."""
    T = np.empty((4, 4))
    exp6_into(V, T)
    return T


@njit(cache=True, inline="always")
def log6_into(T: np.ndarray, out: np.ndarray) -> None:
    """out = the twist V = [v, ω] with exp([V]) = T, |ω| ≤ π; the θ → 0 and θ → π cases handled."""
    R00, R01, R02 = T[0, 0], T[0, 1], T[0, 2]
    R10, R11, R12 = T[1, 0], T[1, 1], T[1, 2]
    R20, R21, R22 = T[2, 0], T[2, 1], T[2, 2]
    c = 0.5 * (R00 + R11 + R22 - 1.0)
    c = min(1.0, max(-1.0, c))
    sk0, sk1, sk2 = R21 - R12, R02 - R20, R10 - R01  # vee(R − Rᵀ) = 2 sinθ ω̂
    # atan2, not acos: acos loses half the digits near θ = 0 and θ = π
    theta = math.atan2(0.5 * math.sqrt(sk0 * sk0 + sk1 * sk1 + sk2 * sk2), c)
    if theta < 1e-6:
        w0, w1, w2 = 0.5 * sk0, 0.5 * sk1, 0.5 * sk2
    elif math.pi - theta < 1e-3:
        # sinθ ~ 0: the axis from the symmetric part, ω̂ω̂ᵀ = (R + Rᵀ − 2cI) / (2(1 − c)),
        # from its largest diagonal column; the sign from the skew part.
        d0, d1, d2 = R00 - c, R11 - c, R22 - c
        if d0 >= d1 and d0 >= d2:
            a0, a1, a2 = d0, 0.5 * (R01 + R10), 0.5 * (R02 + R20)
        elif d1 >= d2:
            a0, a1, a2 = 0.5 * (R01 + R10), d1, 0.5 * (R12 + R21)
        else:
            a0, a1, a2 = 0.5 * (R02 + R20), 0.5 * (R12 + R21), d2
        n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        a0, a1, a2 = a0 / n, a1 / n, a2 / n
        if a0 * sk0 + a1 * sk1 + a2 * sk2 < 0.0:
            a0, a1, a2 = -a0, -a1, -a2
        w0, w1, w2 = theta * a0, theta * a1, theta * a2
    else:
        k = theta / (2.0 * math.sin(theta))
        w0, w1, w2 = k * sk0, k * sk1, k * sk2
    # v = G⁻¹(ω) p, G⁻¹ = I − ½[ω] + κ [ω]², κ = (1 − (θ/2) cot(θ/2)) / θ²
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    if theta < 1e-2:
        kappa = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:
        half = 0.5 * theta
        kappa = (1.0 - half * math.cos(half) / math.sin(half)) / t2
    p0, p1, p2 = T[0, 3], T[1, 3], T[2, 3]
    c0, c1, c2 = w1 * p2 - w2 * p1, w2 * p0 - w0 * p2, w0 * p1 - w1 * p0  # ω × p
    d0, d1, d2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0  # ω × (ω × p)
    out[0] = p0 - 0.5 * c0 + kappa * d0
    out[1] = p1 - 0.5 * c1 + kappa * d1
    out[2] = p2 - 0.5 * c2 + kappa * d2
    out[3], out[4], out[5] = w0, w1, w2


@njit(cache=True)
def log6(T: np.ndarray) -> np.ndarray:
    """:func:`log6_into` into a new array."""
    out = np.empty(6)
    log6_into(T, out)
    return out


@njit(cache=True, inline="always")
def _adT_into(V: np.ndarray, P: np.ndarray, out: np.ndarray) -> None:
    """out = [ad_V]ᵀ P."""
    v0, v1, v2, w0, w1, w2 = V[0], V[1], V[2], V[3], V[4], V[5]
    f0, f1, f2, t0, t1, t2 = P[0], P[1], P[2], P[3], P[4], P[5]
    out[0] = -(w1 * f2 - w2 * f1)
    out[1] = -(w2 * f0 - w0 * f2)
    out[2] = -(w0 * f1 - w1 * f0)
    out[3] = -(v1 * f2 - v2 * f1) - (w1 * t2 - w2 * t1)
    out[4] = -(v2 * f0 - v0 * f2) - (w2 * t0 - w0 * t2)
    out[5] = -(v0 * f1 - v1 * f0) - (w0 * t1 - w1 * t0)


@njit(cache=True, inline="always")
def _mv6_into(A: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out = A x (6×6)."""
    for i in range(6):
        s = 0.0
        for j in range(6):
            s += A[i, j] * x[j]
        out[i] = s


@njit(cache=True)
def _mv6(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.empty(6)
    _mv6_into(A, x, out)
    return out


@njit(cache=True)
def _mtv6(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Aᵀ x."""
    out = np.zeros(6)
    for i in range(6):
        s = 0.0
        for j in range(6):
            s += A[j, i] * x[j]
        out[i] = s
    return out


# ---- virtual force sensors ------------------------------------------------------------

SATURATION_MODES = ("scale", "clip", "project")
"""``sensor.saturation`` by its number in the compiled constants (the index in this tuple)."""


@njit(cache=True, inline="always")
def _solve_spd_into(A: np.ndarray, b: np.ndarray, free: np.ndarray, nf: int, L: np.ndarray, x: np.ndarray) -> None:
    """x[free[:nf]] = A[free, free]⁻¹ b[free] by Cholesky (A SPD, so every principal block is);
    L is an (6, 6) scratch, ``free`` the indices (as int64)."""
    for i in range(nf):
        for j in range(i + 1):
            acc = A[free[i], free[j]]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    for i in range(nf):  # forward: y = L⁻¹ b, kept in x's free slots
        acc = b[free[i]]
        for k in range(i):
            acc -= L[i, k] * x[free[k]]
        x[free[i]] = acc / L[i, i]
    for i in range(nf - 1, -1, -1):  # backward: x = L⁻ᵀ y, in place
        acc = x[free[i]]
        for k in range(i + 1, nf):
            acc -= L[k, i] * x[free[k]]
        x[free[i]] = acc / L[i, i]


@njit(cache=True, inline="always")
def project_box_into(raw: np.ndarray, W: np.ndarray, limits: np.ndarray, out: np.ndarray, at_limit: np.ndarray,
                     scratch: np.ndarray) -> None:
    """The wrench F in the box |F_j| ≤ limits_j nearest ``raw`` in the metric W:
    ``argmin (F − raw)ᵀ W (F − raw)``; ``at_limit[j]`` says whether component j ends on its bound.

    Why this saturation (and not the per-component clip or a uniform scaling): the sensor's
    raw wrench is a spring and damper of stiffness K = G_p/(2·dt1·dt2), F = K·e with e the
    pose gap led by the differential link. With W = K⁻¹ (∝ G_p⁻¹, the payload's mobility at the
    proxy) the projected wrench is F = K·Π(e), Π the K-orthogonal projection onto the convex set
    {e : K e in the box}, which is the gradient of the convex potential ψ(e) = ½eᵀKe − ½‖e − Π(e)‖²_K.
    A gradient of a convex potential is a monotone, conservative force: with the handles held
    still, d/dt(kinetic energy + Σψ) ≤ 0 (the lead of the differential link only adds damping,
    by monotonicity of ∇ψ), so saturation can neither pump energy into the payload nor trade one
    trainee's limit for another's. A per-component clip of K·e is not a gradient when K couples
    force and torque (a proxy off the centre of mass): it can circulate energy and run away. A
    uniform scaling is a gradient only of nothing at all, and caps a twisting trainee's force
    by its torque ratio. In words: of the wrenches the trainee can apply, the one that gives
    the payload the acceleration nearest the sensor's, in the kinetic-energy norm.

    Primal-dual active set (exact in a few passes for 6 unknowns); should it ever cycle, projected
    Gauss–Seidel finishes from the last point (it converges for any SPD W). ``scratch``: (9, 6) floats
    (no allocation: this runs per trainee per tick).

    >>> import numpy as np
    >>> F, at = np.empty(6), np.empty(6, dtype=np.bool_)
    >>> project_box_into(np.array([3.0, 0, 0, 0, 0, 0]), np.eye(6), np.ones(6), F, at, np.empty((9, 6)))
    >>> F.tolist(), at.tolist()
    ([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [True, False, False, False, False, False])
    """
    inside = True
    for j in range(6):
        if abs(raw[j]) > limits[j]:
            inside = False
    if inside:
        for j in range(6):
            out[j] = raw[j]
            at_limit[j] = False
        return
    L, rhs = scratch[:6], scratch[6]
    side = scratch[7].view(np.int64)  # +1 at the upper bound, −1 at the lower, 0 free
    free = scratch[8].view(np.int64)
    for j in range(6):
        side[j] = 1 if raw[j] > limits[j] else (-1 if raw[j] < -limits[j] else 0)
    converged = False
    for _ in range(24):
        nf = 0
        for j in range(6):
            if side[j] == 0:
                free[nf] = j
                nf += 1
            else:
                out[j] = side[j] * limits[j]
        # free part: W_II F_I = W_I raw − W_IA F_A, i.e. the gradient W (F − raw) vanishes on I
        for a in range(nf):
            i = free[a]
            acc = 0.0
            for j in range(6):
                acc += W[i, j] * raw[j]
                if side[j] != 0:
                    acc -= W[i, j] * out[j]
            rhs[i] = acc
        _solve_spd_into(W, rhs, free, nf, L, out)
        changed = False
        for j in range(6):
            g = 0.0
            for c in range(6):
                g += W[j, c] * (out[c] - raw[c])
            if side[j] == 0:
                if out[j] > limits[j]:
                    side[j], changed = 1, True
                elif out[j] < -limits[j]:
                    side[j], changed = -1, True
            elif side[j] * g > 0.0:  # the bound pushes the wrong way: release it
                side[j], changed = 0, True
        if not changed:
            converged = True
            break
    if not converged:
        for j in range(6):
            out[j] = min(max(out[j], -limits[j]), limits[j])
        for _ in range(200):
            for j in range(6):
                g = 0.0
                for c in range(6):
                    g += W[j, c] * (out[c] - raw[c])
                out[j] = min(max(out[j] - g / W[j, j], -limits[j]), limits[j])
    for j in range(6):
        at_limit[j] = abs(out[j]) >= limits[j]


@njit(cache=True, inline="always")
def sensor_wrenches_into(
    ee_T: np.ndarray, V_E: np.ndarray, handle_T: np.ndarray, G_p: np.ndarray, W_p: np.ndarray, limits: np.ndarray,
    previous: np.ndarray, active: np.ndarray, dt1: float, dt2: float, t4: float, alpha: float, mode: int,
    out: np.ndarray, over: np.ndarray, gaps: np.ndarray, S4: np.ndarray, S6: np.ndarray,
) -> None:
    """:func:`sensor_wrenches` into ``out``, ``over``, ``gaps`` (M, 6), with scratch S4 (3, 4, 4) and S6 (15, 6)."""
    E, T_fb_inv, T_ph = S4[0], S4[1], S4[2]
    V_t, V_dot, GV, adGV, raw = S6[0], S6[1], S6[2], S6[3], S6[4]
    L = S6[6:15]
    holding = 0
    for k in range(V_E.shape[0]):
        if active[k]:
            holding += 1
    # The payload's gyroscopic wrench ad(V)ᵀ G V is one body's: each of the trainees holding it
    # takes an equal share, so the payload meets it once however many hold it.
    share = 1.0 / holding if holding > 0 else 0.0
    for k in range(V_E.shape[0]):
        if not active[k]:  # released: zero wrench, filter restarts from zero
            for i in range(6):
                out[k, i] = 0.0
                over[k, i] = False
                gaps[k, i] = 0.0
            continue
        if t4 > 0.0:  # T_fb = T_bE exp(t4 V_E); E holds T_fb before its inverse
            v = V_E[k]
            exp6_into((t4 * v[0], t4 * v[1], t4 * v[2], t4 * v[3], t4 * v[4], t4 * v[5]), T_ph)
            matmul4_into(ee_T[k], T_ph, E)
            trans_inv_into(E, T_fb_inv)
        else:
            trans_inv_into(ee_T[k], T_fb_inv)
        matmul4_into(T_fb_inv, handle_T[k], T_ph)
        log6_into(T_ph, V_t)
        for i in range(6):
            gaps[k, i] = V_t[i]
            V_dot[i] = (V_t[i] / dt1 - V_E[k, i]) / (2.0 * dt2)
        _mv6_into(G_p[k], V_E[k], GV)
        _adT_into(V_E[k], GV, adGV)
        _mv6_into(G_p[k], V_dot, raw)
        for i in range(6):
            raw[i] = raw[i] - share * adGV[i]
        lim = S6[5]
        if mode == 2:
            project_box_into(raw, W_p[k], limits[k], lim, over[k], L)
        else:
            factor = 1.0
            for i in range(6):
                a = abs(raw[i])
                over[k, i] = a > limits[k, i]
                if a > 0.0:
                    factor = min(factor, limits[k, i] / a)
            for i in range(6):
                lim[i] = raw[i] * factor if mode == 0 else min(max(raw[i], -limits[k, i]), limits[k, i])
        for i in range(6):
            out[k, i] = previous[k, i] + alpha * (lim[i] - previous[k, i])


@njit(cache=True)
def sensor_wrenches(
    ee_T: np.ndarray,
    V_E: np.ndarray,
    handle_T: np.ndarray,
    G_p: np.ndarray,
    W_p: np.ndarray,
    limits: np.ndarray,
    previous: np.ndarray,
    active: np.ndarray,
    dt1: float,
    dt2: float,
    t4: float,
    alpha: float,
    mode: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:class:`cocarry.server.physics.VirtualForceSensors` raw → limit → filter, all trainees: (wrenches, flags,
    gaps), the gap being log6(T_fb⁻¹ T_h) (for the energy observer, :func:`energy_flows_into`).
    ``W_p``: the metric of the projection onto the box (G_p⁻¹); ``mode``: :data:`SATURATION_MODES`."""
    m = V_E.shape[0]
    out, gaps = np.empty((m, 6)), np.empty((m, 6))
    over = np.empty((m, 6), dtype=np.bool_)
    sensor_wrenches_into(ee_T, V_E, handle_T, G_p, W_p, limits, previous, active, dt1, dt2, t4, alpha, mode,
                         out, over, gaps, np.empty((3, 4, 4)), np.empty((15, 6)))  # fmt: skip
    return out, over, gaps


# ---- payload ---------------------------------------------------------------------------


# Six-tuples, not arrays: numba keeps tuples in registers, and these run 13 times a tick.
@njit(cache=True, inline="always")
def _accel(V, F, m, Ix, Iy, Iz):  # noqa: ANN001, ANN202
    v0, v1, v2, w0, w1, w2 = V
    return (
        F[0] / m - (w1 * v2 - w2 * v1),
        F[1] / m - (w2 * v0 - w0 * v2),
        F[2] / m - (w0 * v1 - w1 * v0),
        (F[3] - (w1 * Iz * w2 - w2 * Iy * w1)) / Ix,
        (F[4] - (w2 * Ix * w0 - w0 * Iz * w2)) / Iy,
        (F[5] - (w0 * Iy * w1 - w1 * Ix * w0)) / Iz,
    )


@njit(cache=True, inline="always")
def _bracket(x, y):  # noqa: ANN001, ANN202
    return (
        x[4] * y[2] - x[5] * y[1] + x[1] * y[5] - x[2] * y[4],
        x[5] * y[0] - x[3] * y[2] + x[2] * y[3] - x[0] * y[5],
        x[3] * y[1] - x[4] * y[0] + x[0] * y[4] - x[1] * y[3],
        x[4] * y[5] - x[5] * y[4],
        x[5] * y[3] - x[3] * y[5],
        x[3] * y[4] - x[4] * y[3],
    )


@njit(cache=True, inline="always")
def _axpy(a, x, y):  # noqa: ANN001, ANN202
    """y + a x for six-tuples."""
    return (y[0] + a * x[0], y[1] + a * x[1], y[2] + a * x[2], y[3] + a * x[3], y[4] + a * x[4], y[5] + a * x[5])


@njit(cache=True, inline="always")
def _scale(a, x):  # noqa: ANN001, ANN202
    return (a * x[0], a * x[1], a * x[2], a * x[3], a * x[4], a * x[5])


@njit(cache=True, inline="always")
def _dxi(xi, V):  # noqa: ANN001, ANN202
    """dexp⁻¹ to third order: V + ½[ξ, V] + [ξ, [ξ, V]]/12."""
    b = _bracket(xi, V)
    c = _bracket(xi, b)
    return (
        V[0] + 0.5 * b[0] + c[0] / 12.0, V[1] + 0.5 * b[1] + c[1] / 12.0, V[2] + 0.5 * b[2] + c[2] / 12.0,
        V[3] + 0.5 * b[3] + c[3] / 12.0, V[4] + 0.5 * b[4] + c[4] / 12.0, V[5] + 0.5 * b[5] + c[5] / 12.0,
    )


@njit(cache=True, inline="always")
def payload_rkmk4_into(
    T: np.ndarray, V: np.ndarray, F: np.ndarray, m: float, Ix: float, Iy: float, Iz: float, dt: float,
    T_out: np.ndarray, V_out: np.ndarray, E: np.ndarray, xi: np.ndarray,
) -> None:
    """:func:`payload_rkmk4` into T_out (aliasing not T), V_out, with scratch E (4, 4) and xi (6,)."""
    h = 0.5 * dt
    Vt = (V[0], V[1], V[2], V[3], V[4], V[5])
    k1x, k1v = Vt, _accel(Vt, F, m, Ix, Iy, Iz)
    V2 = _axpy(h, k1v, Vt)
    k2x, k2v = _dxi(_scale(h, k1x), V2), _accel(V2, F, m, Ix, Iy, Iz)
    V3 = _axpy(h, k2v, Vt)
    k3x, k3v = _dxi(_scale(h, k2x), V3), _accel(V3, F, m, Ix, Iy, Iz)
    V4 = _axpy(dt, k3v, Vt)
    k4x, k4v = _dxi(_scale(dt, k3x), V4), _accel(V4, F, m, Ix, Iy, Iz)
    for i in range(6):
        xi[i] = dt / 6.0 * (k1x[i] + 2.0 * k2x[i] + 2.0 * k3x[i] + k4x[i])
        V_out[i] = Vt[i] + dt / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i])
    exp6_into(xi, E)
    matmul4_into(T, E, T_out)


@njit(cache=True)
def payload_rkmk4(
    T: np.ndarray, V: np.ndarray, F: np.ndarray, m: float, Ix: float, Iy: float, Iz: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`cocarry.server.physics.PayloadDynamics.step` for an inertial station frame."""
    T_new, V_new = np.empty((4, 4)), np.empty(6)
    payload_rkmk4_into(T, V, F, m, Ix, Iy, Iz, dt, T_new, V_new, np.empty((4, 4)), np.empty(6))
    return T_new, V_new


# ---- robots ------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _nearest_turn(angle: float, reference: float) -> float:
    """``angle`` + 2πk nearest ``reference`` (joint angles unwrap onto the last reference)."""
    return angle + 2.0 * math.pi * np.round((reference - angle) / (2.0 * math.pi))


@njit(cache=True, inline="always")
def ik_references_into(
    T_sb: np.ndarray, proxy_T: np.ndarray, hist: np.ndarray, min_cos: float, max_step: float, dt: float,
    q_ref: np.ndarray, qd: np.ndarray, qdd: np.ndarray, qddd: np.ndarray, singular: np.ndarray, T: np.ndarray,
) -> None:
    """:func:`ik_references` into its five outputs, with a 4×4 scratch T.

    The wrist R = Rz(θ1) Ry(θ2) Rx(θ3) has two solutions, (θ1, θ2, θ3) and (θ1 + π, π − θ2, θ3 + π),
    which meet at θ2 = ±π/2 where only θ1 ∓ θ3 is defined. θ1 is taken from the solution nearest
    the last reference (no flip of the branch), moved at most ``max_step`` per tick (so near the
    singularity it cannot race), and θ2, θ3 are then solved exactly for that θ1 from
    Rz(θ1)ᵀ R = Ry(θ2) Rx(θ3): the end effector keeps the target's orientation but for the one
    component a 3-R wrist cannot give there, cos θ2 · sin(θ1,target − θ1), which is small exactly
    where θ1 is held back. ``singular`` flags |cos θ2| < ``min_cos`` (counted, not refused).
    The reference derivatives are backward differences, bounded by the rate limit."""
    for k in range(proxy_T.shape[0]):
        matmul4_into(T_sb[k], proxy_T[k], T)
        cos_y = math.hypot(T[0, 0], T[1, 0])
        singular[k] = cos_y < min_cos
        z0 = hist[k, 0, 3]
        z_a = _nearest_turn(math.atan2(T[1, 0], T[0, 0]), z0)  # branch with cos θ2 ≥ 0
        z_b = _nearest_turn(math.atan2(-T[1, 0], -T[0, 0]), z0)  # branch with cos θ2 ≤ 0
        z = z_a if abs(z_a - z0) <= abs(z_b - z0) else z_b
        z = z0 + min(max(z - z0, -max_step), max_step)
        cz, sz = math.cos(z), math.sin(z)
        # R' = Rz(z)ᵀ R = Ry(y) Rx(x): R'00 = cos y, R'20 = −sin y, R'11 = cos x, R'12 = −sin x
        r00 = cz * T[0, 0] + sz * T[1, 0]
        r11 = -sz * T[0, 1] + cz * T[1, 1]
        r12 = -sz * T[0, 2] + cz * T[1, 2]
        y = _nearest_turn(math.atan2(-T[2, 0], r00), hist[k, 0, 4])
        x = _nearest_turn(math.atan2(-r12, r11), hist[k, 0, 5])
        q_ref[k, 0], q_ref[k, 1], q_ref[k, 2] = T[0, 3], T[1, 3], T[2, 3]
        q_ref[k, 3], q_ref[k, 4], q_ref[k, 5] = z, y, x
        for i in range(6):
            q, h0, h1, h2 = q_ref[k, i], hist[k, 0, i], hist[k, 1, i], hist[k, 2, i]
            qd[k, i] = (q - h0) / dt
            qdd[k, i] = (q - 2.0 * h0 + h1) / (dt * dt)
            qddd[k, i] = (q - 3.0 * h0 + 3.0 * h1 - h2) / (dt * dt * dt)
        for i in range(3, 6):  # a wrist joint's rate is bounded by max_step: so are its changes
            rate = max_step / dt
            qd[k, i] = min(max(qd[k, i], -rate), rate)
            qdd[k, i] = min(max(qdd[k, i], -rate / dt), rate / dt)
            qddd[k, i] = min(max(qddd[k, i], -rate / (dt * dt)), rate / (dt * dt))


@njit(cache=True)
def ik_references(
    T_sb: np.ndarray, proxy_T: np.ndarray, hist: np.ndarray, min_cos: float, max_step: float, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Spherical-wrist IK of each proxy target and the backward-difference reference derivatives.

    Returns (q_ref, q̇_ref, q̈_ref, q⃛_ref, singular); see :func:`ik_references_into` for the singularity.
    """
    m = proxy_T.shape[0]
    q_ref, qd, qdd, qddd = np.empty((m, 6)), np.empty((m, 6)), np.empty((m, 6)), np.empty((m, 6))
    singular = np.empty(m, dtype=np.bool_)
    ik_references_into(T_sb, proxy_T, hist, min_cos, max_step, dt, q_ref, qd, qdd, qddd, singular, np.empty((4, 4)))
    return q_ref, qd, qdd, qddd, singular


@njit(cache=True, inline="always")
def jerk_demand(q_ref, qd_ref, qdd_ref, qddd_ref, q, qd, qdd, kp, kd, ka):  # noqa: ANN001, ANN201
    """Paper eq. 3, the controller's jerk: q⃛_r + k_a (q̈_r − q̈) + k_d (q̇_r − q̇) + k_p (q_r − q)
    (scalars or arrays alike; the general step and :func:`session_ticks_batch` both call this).

    >>> float(jerk_demand(1.0, 0.0, 0.0, 0.5, 0.75, 0.0, 0.0, 100.0, 10.0, 1.0))
    25.5
    """
    return qddd_ref + ka * (qdd_ref - qdd) + kd * (qd_ref - qd) + kp * (q_ref - q)


@njit(cache=True, inline="always")
def motor_voltage(tau_req, tau_req_dot, qd, La, Ra, k_t, back_emf):  # noqa: ANN001, ANN201
    """The inverse system's armature voltage (paper eq. 2 inverted): U = L_a τ̇/k_t + R_a τ/k_t + k_e q̇.

    >>> float(motor_voltage(2.0, 0.0, 1.0, 0.001, 0.5, 0.1, 0.2))
    10.2
    """
    return La * (tau_req_dot / k_t) + Ra * (tau_req / k_t) + back_emf * qd


@njit(cache=True, inline="always")
def armature_current(U, qd, current, decay, back_emf, Ra):  # noqa: ANN001, ANN201
    """The armature current after a step at voltage U, exactly: i_ss + (i − i_ss)·decay,
    i_ss = (U − k_e q̇)/R_a, decay = exp(−R_a dt / L_a).

    >>> float(armature_current(1.0, 0.0, 0.0, 0.0, 0.1, 0.5))
    2.0
    """
    ss = (U - back_emf * qd) / Ra
    return ss + (current - ss) * decay


@njit(cache=True)
def inverse_system(
    tau_dyn: np.ndarray,
    dtau_dq: np.ndarray,
    dtau_dv: np.ndarray,
    M: np.ndarray,
    J: np.ndarray,
    Jdot: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    q_ref: np.ndarray,
    qd_ref: np.ndarray,
    qdd_ref: np.ndarray,
    qddd_ref: np.ndarray,
    F_tip: np.ndarray,
    F_tip_dot: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    ka: np.ndarray,
    damping: np.ndarray,
    La: np.ndarray,
    Ra: np.ndarray,
    k_t: np.ndarray,
    back_emf: np.ndarray,
) -> np.ndarray:
    """:func:`cocarry.server.robot.inverse_system_voltages` after Pinocchio's pass, all robots."""
    m = q.shape[0]
    U = np.empty((m, 6))
    for k in range(m):
        jerk = jerk_demand(q_ref[k], qd_ref[k], qdd_ref[k], qddd_ref[k], q[k], qd[k], qdd[k], kp, kd, ka)
        tau_req = tau_dyn[k] + damping * qd[k] + _mtv6(J[k], F_tip[k])
        tau_req_dot = (
            _mv6(dtau_dq[k], qd[k])
            + _mv6(dtau_dv[k], qdd[k])
            + _mv6(M[k], jerk)
            + damping * qdd[k]
            + _mtv6(Jdot[k], F_tip[k])
            + _mtv6(J[k], F_tip_dot[k])
        )
        U[k] = motor_voltage(tau_req, tau_req_dot, qd[k], La, Ra, k_t, back_emf)
    return U


@njit(cache=True)
def plant_torques(
    U: np.ndarray,
    qd: np.ndarray,
    current: np.ndarray,
    J: np.ndarray,
    F_tip: np.ndarray,
    decay: np.ndarray,
    back_emf: np.ndarray,
    Ra: np.ndarray,
    k_t: np.ndarray,
    damping: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Armature currents after the step (exact exponential) and the joint torques for ABA."""
    m = qd.shape[0]
    current_new = np.empty((m, 6))
    tau = np.empty((m, 6))
    for k in range(m):
        current_new[k] = armature_current(U[k], qd[k], current[k], decay, back_emf, Ra)
        tau[k] = k_t * current_new[k] - damping * qd[k] - _mtv6(J[k], F_tip[k])
    return current_new, tau


@njit(cache=True, inline="always")
def spherical_forward_into(q: np.ndarray, T: np.ndarray) -> None:
    """T = T_sE(q) of one joint vector for a spherical wrist: R = Rz(θ1) Ry(θ2) Rx(θ3), p = (d1, d2, d3)."""
    cz, sz = math.cos(q[3]), math.sin(q[3])
    cy, sy = math.cos(q[4]), math.sin(q[4])
    cx, sx = math.cos(q[5]), math.sin(q[5])
    T[0, 0], T[0, 1], T[0, 2] = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
    T[1, 0], T[1, 1], T[1, 2] = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
    T[2, 0], T[2, 1], T[2, 2] = -sy, cy * sx, cy * cx
    T[0, 3], T[1, 3], T[2, 3] = q[0], q[1], q[2]
    T[3, 0] = T[3, 1] = T[3, 2] = 0.0
    T[3, 3] = 1.0


@njit(cache=True)
def spherical_forward(q: np.ndarray) -> np.ndarray:
    """T_sE of each row of q (:func:`spherical_forward_into`)."""
    out = np.empty((q.shape[0], 4, 4))
    for k in range(q.shape[0]):
        spherical_forward_into(q[k], out[k])
    return out


@njit(cache=True, inline="always")
def end_effectors_into(
    q: np.ndarray, qd: np.ndarray, J: np.ndarray, T_bs: np.ndarray, ee: np.ndarray, V: np.ndarray, T_sE: np.ndarray
) -> None:
    """:func:`end_effectors` into ee (M, 4, 4) and V (M, 6), with a 4×4 scratch T_sE."""
    for k in range(q.shape[0]):
        spherical_forward_into(q[k], T_sE)
        matmul4_into(T_bs[k], T_sE, ee[k])
        _mv6_into(J[k], qd[k], V[k])


@njit(cache=True)
def end_effectors(q: np.ndarray, qd: np.ndarray, J: np.ndarray, T_bs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spherical-wrist FK in the station frame, T_bE = T_bs T_sE(q), and body twists J_b q̇."""
    m = q.shape[0]
    ee, V = np.empty((m, 4, 4)), np.empty((m, 6))
    end_effectors_into(q, qd, J, T_bs, ee, V, np.empty((4, 4)))
    return ee, V


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) every kernel, so that the first real step of a
    running server is not the one that pays for compilation; stale caches dropped first. Explicit:
    a server's start, set-up and the test suite call it (importing this module does nothing)."""
    drop_stale_caches()
    eye = np.eye(4)
    z6 = np.zeros(6)
    exp6(z6)
    log6(eye)
    trans_inv(eye)
    one6 = np.ones((1, 6))
    sensor_wrenches(
        eye[None], np.zeros((1, 6)), eye[None], np.eye(6)[None], np.eye(6)[None], one6, np.zeros((1, 6)),
        np.ones(1, dtype=np.bool_), 0.02, 0.5, 0.15, 0.1, 2,
    )
    payload_rkmk4(eye, z6, z6, 1.0, 1.0, 1.0, 1.0, 1e-3)
    ik_references(eye[None], eye[None], np.zeros((1, 3, 6)), 0.05, 0.02, 1e-3)
    m6 = np.zeros((1, 6, 6))
    inverse_system(*(np.zeros((1, 6)),), m6, m6, m6, m6, m6, *(np.zeros((1, 6)),) * 9, *(np.ones(6),) * 8)
    plant_torques(np.zeros((1, 6)), np.zeros((1, 6)), np.zeros((1, 6)), m6, np.zeros((1, 6)), *(np.ones(6),) * 5)
    end_effectors(np.zeros((1, 6)), np.zeros((1, 6)), m6, eye[None])
    energy_flows(np.zeros((1, 6)), np.eye(6)[None], z6, z6, np.zeros((1, 6)), np.zeros((1, 6)), eye[None], eye[None],
                 np.ones(1, dtype=np.bool_), np.eye(6)[None], np.eye(6)[None], one6, 0.02, 0.5, 0.1, 1e-3, np.zeros((1, 5)))
    index = np.arange(6)
    outputs_within(np.zeros(8), np.zeros((1, 1, 6)), one6, index[:3], index, 1.0, 1.0, 1.0)


# ---- fused stages of the common step (all trainees virtual, spherical wrists, inertial frame) ----


@njit(cache=True, inline="always")
def stage_references(
    T_sb: np.ndarray, proxy_T: np.ndarray, hist: np.ndarray, wrench: np.ndarray, wrench_prev: np.ndarray,
    min_cos: float, max_step: float, dt: float, refs: np.ndarray, new_hist: np.ndarray, singular: np.ndarray, T: np.ndarray,
) -> int:
    """IK references and their derivatives into ``refs`` (the scratch's stack: q, q̇, q̈, q⃛, then Ḟ_tip),
    the new reference history (newest first) into ``new_hist``; returns how many targets were singular.
    T: a 4×4 scratch."""
    ik_references_into(T_sb, proxy_T, hist, min_cos, max_step, dt, refs[fl.SCRATCH_Q_REF], refs[fl.SCRATCH_QD_REF],
                       refs[fl.SCRATCH_QDD_REF], refs[fl.SCRATCH_QDDD_REF], singular, T)  # fmt: skip
    count = 0
    for k in range(proxy_T.shape[0]):
        for i in range(6):
            refs[fl.SCRATCH_F_TIP_RATE, k, i] = (wrench[k, i] - wrench_prev[k, i]) / dt
            new_hist[k, 0, i] = refs[fl.SCRATCH_Q_REF, k, i]
            new_hist[k, 1, i] = hist[k, 0, i]
            new_hist[k, 2, i] = hist[k, 1, i]
        if singular[k]:
            count += 1
    return count


@njit(cache=True)
def integrate_joints(q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, dt: float, q_out: np.ndarray, qd_out: np.ndarray) -> None:
    """Semi-implicit Euler: q̇ ← q̇ + q̈ dt, then q ← q + q̇ dt."""
    for k in range(q.shape[0]):
        for i in range(6):
            v = qd[k, i] + qdd[k, i] * dt
            qd_out[k, i] = v
            q_out[k, i] = q[k, i] + v * dt


@njit(cache=True, inline="always")
def stage_outputs(
    q: np.ndarray, qd: np.ndarray, J: np.ndarray, T_bs: np.ndarray, handle_T: np.ndarray, G_p: np.ndarray,
    W_p: np.ndarray, limits: np.ndarray, previous: np.ndarray, active: np.ndarray, scalars: np.ndarray, wrench_to_lc: np.ndarray,
    kick: np.ndarray, T_blc: np.ndarray, V: np.ndarray, T_lcp: np.ndarray, payload: np.ndarray,
    ee: np.ndarray, V_E: np.ndarray, wrench: np.ndarray, over: np.ndarray, gaps: np.ndarray, T_new: np.ndarray,
    V_new: np.ndarray, proxy: np.ndarray, S4: np.ndarray, S6: np.ndarray,
) -> None:
    """End effectors, sensor wrenches, the net wrench at the CoM, the payload step and the new proxies,
    into ee, V_E, wrench, over, T_new, V_new, proxy (T_new, V_new alias not T_blc, V); scratch S4 (5, 4, 4), S6 (15, 6).
    ``scalars`` and ``payload`` are the constants' (:data:`cocarry.server.layout.CONSTANTS`; fewer than 30 arguments:
    numba inlines no call that Python passes as a tuple)."""
    dt1, dt2, t4, alpha = scalars[fl.CONSTANTS_DT1], scalars[fl.CONSTANTS_DT2], scalars[fl.CONSTANTS_T4], scalars[fl.CONSTANTS_ALPHA]
    mode, dt = int(scalars[fl.CONSTANTS_SATURATION_MODE]), scalars[fl.CONSTANTS_DT]
    end_effectors_into(q, qd, J, T_bs, ee, V_E, S4[3])
    sensor_wrenches_into(ee, V_E, handle_T, G_p, W_p, limits, previous, active, dt1, dt2, t4, alpha, mode, wrench, over, gaps,
                         S4[:3], S6)  # fmt: skip
    F, xi = S6[12], S6[13]
    for i in range(6):
        F[i] = kick[i]
    for k in range(wrench.shape[0]):
        _mv6_into(wrench_to_lc[k], wrench[k], S6[14])
        for i in range(6):
            F[i] += S6[14, i]
    payload_rkmk4_into(T_blc, V, F, payload[0], payload[1], payload[2], payload[3], dt, T_new, V_new, S4[4], xi)
    for k in range(T_lcp.shape[0]):
        matmul4_into(T_new, T_lcp[k], proxy[k])


# ---- the whole step of the common session, robots included (no Pinocchio call) -------------------


@njit(cache=True, inline="always")
def exp3_into(w, R: np.ndarray) -> None:  # noqa: ANN001
    """R = exp([ω]) (Rodrigues) for a rotation vector ω, an array or a 3-tuple (Taylor series below θ = 1e-4)."""
    t2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = math.sqrt(t2)
    if theta < 1e-4:
        A, B = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        A, B = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    for i in range(3):
        for j in range(3):
            R[i, j] = B * w[i] * w[j]
        R[i, i] += 1.0 - B * t2
    R[0, 1] -= A * w[2]
    R[1, 0] += A * w[2]
    R[0, 2] += A * w[1]
    R[2, 0] -= A * w[1]
    R[1, 2] -= A * w[0]
    R[2, 1] += A * w[0]


@njit(cache=True)
def exp3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: exp([ω]) for a rotation vector ω (:func:`exp3_into`)."""
    R = np.empty((3, 3))
    exp3_into(w, R)
    return R


@njit(cache=True, inline="always")
def handle_commands(
    tick: int, dt: float, proxy_T: np.ndarray, active: np.ndarray, grip: np.ndarray, raw_T: np.ndarray,
    velocity: np.ndarray, omega: np.ndarray, since_tick: np.ndarray, max_h: float, out: np.ndarray, S4: np.ndarray,
) -> None:
    """Each trainee's handle command at ``tick`` into ``out``: ``raw · grip`` (the grasp, a fixed
    offset in the hand's frame) with the raw pose
    extrapolated ``h = min(age, max_h)`` along its velocity (position ``p + v h``, orientation
    ``R exp([ω] h)``); an inactive trainee's handle is its own proxy (it holds nothing). S4: (2, 4, 4) scratch."""
    T, E = S4[0], S4[1]
    for k in range(active.shape[0]):
        if not active[k]:
            for i in range(4):
                for j in range(4):
                    out[k, i, j] = proxy_T[k, i, j]
            continue
        h = min((tick - since_tick[k]) * dt, max_h)
        moving = False
        for i in range(3):
            moving = moving or velocity[k, i] != 0.0 or omega[k, i] != 0.0
        if h > 0.0 and moving:
            exp3_into((omega[k, 0] * h, omega[k, 1] * h, omega[k, 2] * h), E)
            for i in range(3):
                T[i, 3] = raw_T[k, i, 3] + velocity[k, i] * h
                for j in range(3):
                    T[i, j] = raw_T[k, i, 0] * E[0, j] + raw_T[k, i, 1] * E[1, j] + raw_T[k, i, 2] * E[2, j]
            matmul4_into(T, grip[k], out[k])  # (matmul4 reads no bottom row)
        else:
            matmul4_into(raw_T[k], grip[k], out[k])


ENERGY_TO_PAYLOAD, ENERGY_FROM_PAYLOAD, ENERGY_FROM_HAND, ENERGY_STORED, ENERGY_BALANCE_RATE = 0, 1, 2, 3, 4
"""The columns of the ``energy`` state field per trainee: work done on the payload (its positive and its
negative part) and by the hand on the coupling, summed since the session's start (J); the energy the
coupling's spring holds now (J); the rate of its energy balance over the last second (W, an exponential
window of :data:`ENERGY_WINDOW_S`): below zero the coupling generates energy (:func:`energy_flows_into`)."""

ENERGY_WINDOW_S = 1.0
GENERATION_FLAG_W = 0.01
"""A coupling whose balance rate (ENERGY_BALANCE_RATE) falls below −this generates energy: flagged. Measured: the
runs-away per-component clip at a 1 m lever, −474 W within 5 s; a VR handle with 1 mm of 90 Hz jitter, ≥ −0.7 mW."""


@njit(cache=True, inline="always")
def _spring_energy_into(e: np.ndarray, G_p: np.ndarray, W_p: np.ndarray, limits: np.ndarray, scale: float, r: np.ndarray,
                        F: np.ndarray, at: np.ndarray, scratch: np.ndarray) -> float:
    """The coupling's spring at the gap e: its saturated force F = P(K e) and its energy
    ψ(e) = ½ rᵀK⁻¹r − ½ (r − F)ᵀK⁻¹(r − F), r = K e, K = G_p·``scale`` (scale = 1/(2·dt1·dt2)): the convex
    potential whose gradient :func:`project_box_into` gives. r (6,), scratch (9, 6)."""
    _mv6_into(G_p, e, r)
    energy = 0.0
    for i in range(6):
        r[i] *= scale
        energy += 0.5 * e[i] * r[i]
    project_box_into(r, W_p, limits, F, at, scratch)
    if at.any():  # K⁻¹ = W_p / scale; inside the box there is nothing to subtract
        excess = 0.0
        for i in range(6):
            wx = 0.0
            for j in range(6):
                wx += W_p[i, j] * (r[j] - F[j])
            excess += (r[i] - F[i]) * wx
        energy -= 0.5 * excess / scale
    return energy


@njit(cache=True, inline="always")
def _displacement_into(T0: np.ndarray, T1: np.ndarray, xi: np.ndarray) -> bool:
    """ξ ≈ log6(T0⁻¹T1) to first order (R0ᵀΔp, and the skew part of R0ᵀR1): a handle's move over one tick,
    without the trigonometry. False (and ξ = 0) when it did not move."""
    moved = False
    for i in range(3):
        for j in range(4):
            moved = moved or T0[i, j] != T1[i, j]
    if not moved:
        for i in range(6):
            xi[i] = 0.0
        return False
    for i in range(3):
        xi[i] = T0[0, i] * (T1[0, 3] - T0[0, 3]) + T0[1, i] * (T1[1, 3] - T0[1, 3]) + T0[2, i] * (T1[2, 3] - T0[2, 3])
    xi[3] = 0.5 * (_RtR(T0, T1, 2, 1) - _RtR(T0, T1, 1, 2))
    xi[4] = 0.5 * (_RtR(T0, T1, 0, 2) - _RtR(T0, T1, 2, 0))
    xi[5] = 0.5 * (_RtR(T0, T1, 1, 0) - _RtR(T0, T1, 0, 1))
    return True


@njit(cache=True, inline="always")
def _RtR(T0: np.ndarray, T1: np.ndarray, a: int, b: int) -> float:
    """(R0ᵀ R1)[a, b]."""
    return T0[0, a] * T1[0, b] + T0[1, a] * T1[1, b] + T0[2, a] * T1[2, b]


@njit(cache=True)  # not inlined: inside the step's loop its code slowed the rest more than a call costs
def energy_flows_into(
    wrench: np.ndarray, wrench_to_lc: np.ndarray, V_start: np.ndarray, V_end: np.ndarray, gaps: np.ndarray, V_E: np.ndarray,
    handle_start: np.ndarray, handle_end: np.ndarray, active: np.ndarray, G_p: np.ndarray, W_p: np.ndarray,
    limits: np.ndarray, dt1: float, dt2: float, t4: float, dt: float, energy: np.ndarray, energy_out: np.ndarray,
    S6: np.ndarray,
) -> None:
    """The passivity observer of each coupling over one tick: ``energy_out = energy +`` this tick's flows.

    The wrench F a sensor held over the tick does work F_lc·V dt on the payload (F_lc at the CoM, V averaged
    over the tick): its positive part adds to :data:`ENERGY_TO_PAYLOAD`, its negative to
    :data:`ENERGY_FROM_PAYLOAD`. The coupling's spring (:func:`_spring_energy_into`, at the gap from the end
    effector to the handle, log6(T_E⁻¹ T_h) ≈ ``gaps`` + t4·V_E from the sensor's led gap log6(T_fb⁻¹ T_h), to first
    order in t4·V_E) holds ψ, :data:`ENERGY_STORED`; the hand's move over
    the tick, ξ (:func:`_displacement_into`), does the spring's work ∇ψ·ξ on it, :data:`ENERGY_FROM_HAND` (to first
    order in the move and the gap). Energy balance of a coupling: from_hand = (to_payload − from_payload) + stored
    + what it dissipated (the sky-hook damping) − what it generated (the t3 filter's lag, the robot's tracking).
    A passive coupling keeps ``from_hand − to_payload + from_payload − stored`` ≥ 0 and rising; where it falls,
    the coupling generates energy. That balance's rate, averaged over an exponential window of
    :data:`ENERGY_WINDOW_S`, is :data:`ENERGY_BALANCE_RATE`; below −:data:`GENERATION_FLAG_W` it is flagged. An
    inactive trainee's coupling does no work and holds nothing. S6 (≥ 15, 6) scratch."""
    F, r, Fs, xi, e = S6[0], S6[1], S6[2], S6[3], S6[4]
    scratch = S6[6:15]
    at = np.empty(6, dtype=np.bool_)
    scale = 1.0 / (2.0 * dt1 * dt2)
    for k in range(wrench.shape[0]):
        _mv6_into(wrench_to_lc[k], wrench[k], F)
        work_payload = 0.0
        for i in range(6):
            work_payload += F[i] * 0.5 * (V_start[i] + V_end[i]) * dt
        energy_out[k, 0] = energy[k, 0] + max(work_payload, 0.0)
        energy_out[k, 1] = energy[k, 1] + max(-work_payload, 0.0)
        energy_out[k, 2], energy_out[k, 3] = energy[k, 2], 0.0
        if active[k]:
            for i in range(6):
                e[i] = gaps[k, i] + t4 * V_E[k, i]
            energy_out[k, 3] = _spring_energy_into(e, G_p[k], W_p[k], limits[k], scale, r, Fs, at, scratch)
            if _displacement_into(handle_start[k], handle_end[k], xi):
                work_hand = 0.0
                for i in range(6):
                    work_hand += Fs[i] * xi[i]
                energy_out[k, 2] = energy[k, 2] + work_hand
        before = energy[k, 2] - energy[k, 0] + energy[k, 1] - energy[k, 3]
        after = energy_out[k, 2] - energy_out[k, 0] + energy_out[k, 1] - energy_out[k, 3]
        energy_out[k, 4] = energy[k, 4] + ((after - before) / dt - energy[k, 4]) * (dt / ENERGY_WINDOW_S)


@njit(cache=True)
def energy_flows(
    wrench: np.ndarray, wrench_to_lc: np.ndarray, V_start: np.ndarray, V_end: np.ndarray, gaps: np.ndarray, V_E: np.ndarray,
    handle_start: np.ndarray, handle_end: np.ndarray, active: np.ndarray, G_p: np.ndarray, W_p: np.ndarray,
    limits: np.ndarray, dt1: float, dt2: float, t4: float, dt: float, energy: np.ndarray,
) -> np.ndarray:
    """:func:`energy_flows_into` into a new (n, 5) array (the general step's)."""
    out = np.empty_like(energy)
    energy_flows_into(wrench, wrench_to_lc, V_start, V_end, gaps, V_E, handle_start, handle_end, active, G_p, W_p, limits,
                      dt1, dt2, t4, dt, energy, out, np.empty((15, 6)))  # fmt: skip
    return out


def jacobian_cache(n: int, nj: int) -> np.ndarray:
    """An empty cache of the last robot Jacobians of :func:`session_ticks`: per trainee a row
    (valid, q (nj), q̇ (nj), J_b (6, nj), dJ_b/dt (6, nj))."""
    return np.zeros((n, fl.jacobians_size(n, nj)))


@njit(cache=True, inline="always")
def _same(a, b):  # noqa: ANN001, ANN202
    """a and b are the same float (±0 apart; NaN is never the same)."""
    return a == b and (a != 0.0 or math.copysign(1.0, a) == math.copysign(1.0, b))


@njit(cache=True, inline="always")
def _cached_jacobian(row: np.ndarray, q: np.ndarray, qd: np.ndarray, J: np.ndarray, Jd: np.ndarray) -> bool:
    """J, Jd from a :func:`jacobian_cache` row if it holds them for exactly (q, q̇)."""
    nj = q.shape[0]
    c = fl.jacobians_views(row, 0, nj)
    if c.valid[0] != 1.0:
        return False
    for i in range(nj):
        if not (_same(c.q[i], q[i]) and _same(c.qd[i], qd[i])):
            return False
    for r in range(6):
        for j in range(nj):
            J[r, j] = c.J[r, j]
            Jd[r, j] = c.Jd[r, j]
    return True


@njit(cache=True, inline="always")
def _store_jacobian(row: np.ndarray, q: np.ndarray, qd: np.ndarray, J: np.ndarray, Jd: np.ndarray) -> None:
    nj = q.shape[0]
    c = fl.jacobians_views(row, 0, nj)
    c.valid[0] = 1.0
    for i in range(nj):
        c.q[i], c.qd[i] = q[i], qd[i]
    for r in range(6):
        for j in range(nj):
            c.J[r, j] = J[r, j]
            c.Jd[r, j] = Jd[r, j]


@njit(cache=True, inline="always")
def pack_commands_into(row, active, grip, raw_T, velocity, omega, since_tick, max_h, kick, kick_until):  # noqa: ANN001, ANN201
    """The handle commands (``physics.HandleCommands``' fields) as the one float64 row
    :func:`session_ticks_batch` reads (:data:`cocarry.server.layout.COMMANDS`)."""
    n = active.shape[0]
    c = fl.commands_views(row, n, 0)
    for i in range(n):
        c.active[i] = 1.0 if active[i] else 0.0
        c.since_tick[i] = since_tick[i]
        for a in range(4):
            for b in range(4):
                c.grip[i, a, b] = grip[i, a, b]
                c.raw_T[i, a, b] = raw_T[i, a, b]
        for a in range(3):
            c.velocity[i, a] = velocity[i, a]
            c.omega[i, a] = omega[i, a]
    c.max_extrapolation_s[0] = max_h
    for a in range(6):
        c.kick[a] = kick[a]
    c.kick_until[0] = kick_until


@njit(cache=True, nogil=True)  # nogil: the server's Zenoh callbacks run while the physics computes
def session_ticks(
    n_ticks, tick0, cf, ints, active, grip, raw_T, velocity, omega, since_tick, max_h, kick, kick_until,
    s_in, s_out, trace_wrench, trace_saturated, jcache,
):  # noqa: ANN001, ANN201
    """``n_ticks`` steps of :meth:`cocarry.server.physics.SessionModel.step` for the common session
    (every trainee virtual, spherical wrists, inertial frame), the robots' dynamics by
    :mod:`cocarry.server.chain` — one compiled call, one scratch allocation (and chain's workspaces).

    ``cf``: the constants (:func:`unpack_constants`); ``ints``: the joints' kinds and axes (2, nj).
    ``s_in`` is the flat state (:func:`unpack_state`), read only; the state after the last tick goes
    to ``s_out``, and each tick's wrenches and saturation flags to ``trace_*[t]``. ``jcache``
    (:func:`jacobian_cache`): the start's Jacobians if it holds them, the end's after.
    The handle commands are those of ``physics.HandleCommands``; one stretch of :func:`session_ticks_batch`.
    """
    packed = np.empty((1, fl.commands_size(active.shape[0], 0)))
    pack_commands_into(packed[0], active, grip, raw_T, velocity, omega, since_tick, max_h, kick, kick_until)
    ks = np.full(1, n_ticks, dtype=np.int64)
    tick0s = np.full(1, tick0, dtype=np.int64)
    session_ticks_batch(ks, tick0s, packed, cf, ints, s_in, s_out.reshape((1, s_out.shape[0])), trace_wrench, trace_saturated, jcache)


@njit(cache=True, nogil=True)
def session_ticks_batch(ks, tick0s, packed, cf, ints, s_in, s_outs, trace_wrench, trace_saturated, jcache):  # noqa: ANN001, ANN201
    """Stretches of :func:`session_ticks` back to back in one call: stretch ``s`` runs ``ks[s]`` ticks
    from ``tick0s[s]`` with the handle commands ``packed[s]`` (``physics.pack_commands``), from where
    the one before it ended (``s_in`` for the first); its end state goes to ``s_outs[s]``, its ticks'
    wrenches and flags to the next ``ks[s]`` rows of the traces. Replay's deferred physics runs on
    this; one stretch is :func:`session_ticks` (the same results, bit for bit: ``tests/test_kernels.py``)."""
    n = trace_wrench.shape[1]
    active = np.empty(n, dtype=np.bool_)
    since_tick = np.empty(n, dtype=np.int64)
    kind, axis = ints[0], ints[1]
    nj = kind.shape[0]
    C = fl.constants_views(cf, n, nj)
    rows, vec3, inertia, ends, limits, payload, scalars = C.rows, C.vec3, C.inertia, C.ends, C.limits, C.payload, C.scalars
    T_sb, T_bs, T_lcp = C.T4[fl.CONSTANTS_T_SB], C.T4[fl.CONSTANTS_T_BS], C.T4[fl.CONSTANTS_T_LCP]
    G_p, wrench_to_lc, W_p = C.T6[fl.CONSTANTS_G_P], C.T6[fl.CONSTANTS_WRENCH_TO_LC], C.T6[fl.CONSTANTS_W_P]
    min_cos, dt, max_step = scalars[fl.CONSTANTS_MIN_COS], scalars[fl.CONSTANTS_DT], scalars[fl.CONSTANTS_WRIST_STEP]
    est_d, est_La, est_Ra = rows[fl.CONSTANTS_EST_DAMPING], rows[fl.CONSTANTS_EST_LA], rows[fl.CONSTANTS_EST_RA]
    est_kt, est_emf = rows[fl.CONSTANTS_EST_KT], rows[fl.CONSTANTS_EST_EMF]
    tr_d, tr_Ra, tr_kt = rows[fl.CONSTANTS_TRUE_DAMPING], rows[fl.CONSTANTS_TRUE_RA], rows[fl.CONSTANTS_TRUE_KT]
    tr_emf, decay = rows[fl.CONSTANTS_TRUE_EMF], rows[fl.CONSTANTS_TRUE_DECAY]
    kp, kd, ka = rows[fl.CONSTANTS_KP], rows[fl.CONSTANTS_KD], rows[fl.CONSTANTS_KA]
    fws = chain.Workspace(nj, np.float64)
    cws = chain.Workspace(nj, np.complex128)
    Jc = np.empty((6, nj), np.complex128)
    singular = np.zeros(n, dtype=np.bool_)
    # Two flat states (this tick's start and its end, swapped after each tick) and one scratch (layout.SCRATCH).
    size = s_in.shape[0]
    states = np.zeros((2, size))
    for i in range(size):
        states[0, i] = s_in[i]
    s_c, s_n = states[0], states[1]
    X = fl.scratch_views(np.zeros(fl.scratch_size(n, nj)), n, nj)
    Js, ML, vj, refs, S4, S6, kick_off = X.Js, X.ML, X.vj, X.refs, X.S4, X.S6, X.kick_off
    J, Jd, J_new, Jd_new = Js[fl.SCRATCH_J], Js[fl.SCRATCH_JD], Js[fl.SCRATCH_J_NEW], Js[fl.SCRATCH_JD_NEW]
    M, L = ML[fl.SCRATCH_M], ML[fl.SCRATCH_L]
    tau, rate, jerk, acc = vj[fl.SCRATCH_TAU], vj[fl.SCRATCH_TAU_RATE], vj[fl.SCRATCH_JERK], vj[fl.SCRATCH_ACC]
    V_E, gaps = refs[fl.SCRATCH_V_E], refs[fl.SCRATCH_GAPS]
    T_c, V_c, W_c, P_c, Q_c, hist, ik, E_c = fl.state_views(s_c, n, nj)
    T_n, V_n, W_n, P_n, Q_n, new_hist, ik_n, E_n = fl.state_views(s_n, n, nj)
    for k in range(n):
        if not _cached_jacobian(jcache[k], Q_c[fl.STATE_Q, k], Q_c[fl.STATE_QD, k], J[k], Jd[k]):
            chain.jacobian_rate_into(kind, axis, vec3[fl.CONSTANTS_TRUE_PLACEMENT], ends[fl.CONSTANTS_TRUE_EE_OFFSET], Q_c[fl.STATE_Q, k],
                                     Q_c[fl.STATE_QD, k], cws, Jc, J[k], Jd[k])
    t = 0  # the trace row of this tick
    for stretch in range(ks.shape[0]):
        c = fl.commands_views(packed[stretch], n, 0)
        for i in range(n):
            active[i] = c.active[i] != 0.0
            since_tick[i] = np.int64(c.since_tick[i])
        grip, raw_T, velocity, omega, kick = c.grip, c.raw_T, c.velocity, c.omega, c.kick
        max_h, kick_until = c.max_extrapolation_s[0], np.int64(c.kick_until[0])
        for tick in range(tick0s[stretch], tick0s[stretch] + ks[stretch]):
            w_c, w_prev, prox = W_c[fl.STATE_WRENCH], W_c[fl.STATE_WRENCH_PREV], P_c[fl.STATE_PROXY_T]
            q_c, qd_c, qdd_c, cur_c = Q_c[fl.STATE_Q], Q_c[fl.STATE_QD], Q_c[fl.STATE_QDD], Q_c[fl.STATE_CURRENT]
            q_n, qd_n, qdd_n, cur_n = Q_n[fl.STATE_Q], Q_n[fl.STATE_QD], Q_n[fl.STATE_QDD], Q_n[fl.STATE_CURRENT]
            handle = P_n[fl.STATE_HANDLE_T]
            handle_commands(tick, dt, prox, active, grip, raw_T, velocity, omega, since_tick, max_h, handle, S4)
            # 1. references from the proxies
            stage_references(T_sb, prox, hist, w_c, w_prev, min_cos, max_step, dt, refs, new_hist, singular, S4[0])
            for k in range(n):
                ik_n[k] = ik[k] + 1 if singular[k] else ik[k]
                # 2. inverse system with the estimated chain (paper eq. 3), then the true motors
                for i in range(nj):
                    jerk[i] = jerk_demand(refs[fl.SCRATCH_Q_REF, k, i], refs[fl.SCRATCH_QD_REF, k, i], refs[fl.SCRATCH_QDD_REF, k, i],
                                          refs[fl.SCRATCH_QDDD_REF, k, i], q_c[k, i], qd_c[k, i], qdd_c[k, i],
                                          kp[i], kd[i], ka[i])  # fmt: skip
                chain.rnea_rate_into(
                    kind, axis, vec3[fl.CONSTANTS_EST_PLACEMENT], rows[fl.CONSTANTS_EST_MASS], vec3[fl.CONSTANTS_EST_COM],
                    inertia[fl.CONSTANTS_EST_INERTIA], rows[fl.CONSTANTS_EST_ARMATURE], ends[fl.CONSTANTS_EST_GRAVITY],
                    q_c[k], qd_c[k], qdd_c[k], jerk, cws, tau, rate,
                )
                F, Fd = w_c[k], refs[fl.SCRATCH_F_TIP_RATE, k]
                for i in range(nj):
                    JF = JdF = JFd = 0.0
                    for r in range(6):
                        JF += J[k, r, i] * F[r]
                        JdF += Jd[k, r, i] * F[r]
                        JFd += J[k, r, i] * Fd[r]
                    tau_req = tau[i] + est_d[i] * qd_c[k, i] + JF
                    tau_req_dot = rate[i] + est_d[i] * qdd_c[k, i] + JdF + JFd
                    U = motor_voltage(tau_req, tau_req_dot, qd_c[k, i], est_La[i], est_Ra[i], est_kt[i], est_emf[i])
                    cur_n[k, i] = armature_current(U, qd_c[k, i], cur_c[k, i], decay[i], tr_emf[i], tr_Ra[i])
                    acc[i] = tr_kt[i] * cur_n[k, i] - tr_d[i] * qd_c[k, i] - JF  # joint torque for the plant
                # 3. the true plant: q̈ = M⁻¹(τ − c), semi-implicit Euler
                chain.forward_dynamics_into(
                    kind, axis, vec3[fl.CONSTANTS_TRUE_PLACEMENT], rows[fl.CONSTANTS_TRUE_MASS], vec3[fl.CONSTANTS_TRUE_COM],
                    inertia[fl.CONSTANTS_TRUE_INERTIA], rows[fl.CONSTANTS_TRUE_ARMATURE], ends[fl.CONSTANTS_TRUE_GRAVITY],
                    q_c[k], qd_c[k], acc, fws, M, L, qdd_n[k],
                )
                for i in range(nj):
                    qd_n[k, i] = qd_c[k, i] + qdd_n[k, i] * dt
                    q_n[k, i] = q_c[k, i] + qd_n[k, i] * dt
                chain.jacobian_rate_into(kind, axis, vec3[fl.CONSTANTS_TRUE_PLACEMENT], ends[fl.CONSTANTS_TRUE_EE_OFFSET], q_n[k], qd_n[k], cws, Jc,
                                         J_new[k], Jd_new[k])
            # 4. sensors, payload, proxies; the wrenches and flags also to this tick's trace rows
            F_kick = kick if tick < kick_until else kick_off
            over = trace_saturated[t]
            stage_outputs(
                q_n, qd_n, J_new, T_bs, handle, G_p, W_p, limits, w_c, active, scalars, wrench_to_lc, F_kick, T_c, V_c, T_lcp,
                payload, P_n[fl.STATE_EE_T], V_E, W_n[fl.STATE_WRENCH], over, gaps, T_n, V_n, P_n[fl.STATE_PROXY_T], S4, S6,
            )  # fmt: skip
            for k in range(n):
                for i in range(6):
                    trace_wrench[t, k, i] = W_n[fl.STATE_WRENCH, k, i]
                    W_n[fl.STATE_WRENCH_PREV, k, i] = w_c[k, i]
                    W_n[fl.STATE_SATURATED, k, i] = over[k, i]
            s_c, s_n = s_n, s_c
            energy_flows_into(W_n[fl.STATE_WRENCH], wrench_to_lc, V_c, V_n, gaps, V_E, P_c[fl.STATE_HANDLE_T], P_n[fl.STATE_HANDLE_T], active, G_p, W_p, limits,
                              scalars[fl.CONSTANTS_DT1], scalars[fl.CONSTANTS_DT2], scalars[fl.CONSTANTS_T4], dt, E_c, E_n, S6)
            T_c, V_c, W_c, P_c, Q_c, hist, ik, E_c, T_n, V_n, W_n, P_n, Q_n, new_hist, ik_n, E_n = (
                T_n, V_n, W_n, P_n, Q_n, new_hist, ik_n, E_n, T_c, V_c, W_c, P_c, Q_c, hist, ik, E_c)  # fmt: skip
            J, J_new = J_new, J
            Jd, Jd_new = Jd_new, Jd
            t += 1
        for i in range(size):  # this stretch's end state
            s_outs[stretch, i] = s_c[i]
    for k in range(n):
        _store_jacobian(jcache[k], Q_c[fl.STATE_Q, k], Q_c[fl.STATE_QD, k], J[k], Jd[k])


def drop_stale_cache(cache_dir: Path, source: Path, pattern: str, stamp_name: str) -> bool:
    """Delete the numba cache files ``cache_dir/pattern`` unless ``cache_dir/stamp_name`` holds the
    SHA-256 of ``source``, then stamp it; True if anything was deleted. numba checks a cached
    function against its own source file only, and :func:`session_ticks` compiles
    :mod:`cocarry.server.chain`'s kernels into itself: a change to chain.py must drop it too."""
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    stamp = cache_dir / stamp_name
    if stamp.is_file() and stamp.read_text() == digest:
        return False
    dropped = False
    for cached in cache_dir.glob(pattern):
        cached.unlink(missing_ok=True)
        dropped = True
    stamp.write_text(digest)
    return dropped


def drop_stale_caches() -> bool:
    """Drop :func:`session_ticks`' cached machine code if :mod:`cocarry.server.chain` changed since
    (numba checks only this file): call before the first step of a process (:func:`warm_up` does)."""
    try:
        return drop_stale_cache(Path(session_ticks._cache._cache_path), Path(chain.__file__),
                                "kernels.session_ticks*-*.nb[ic]", "kernels.session_ticks.chain-sha256")  # fmt: skip (and the batch)
    except (AttributeError, OSError):  # another numba, or no writable cache folder (then numba caches nothing there)
        return False


@njit(cache=True, nogil=True)
def outputs_within(flat, wrenches, bound, payload_p, payload_v, max_reach, max_speed, max_spin):  # noqa: ANN001, ANN201
    """Whether a stretch may be published (the output guard's test, one call for its fixed ~1 µs): every
    value of ``flat`` finite, every wrench (k, n, 6) finite and within ``bound`` (n, 6), and the payload's
    position (``flat[payload_p]``) within ``max_reach`` of the origin and its twist (``flat[payload_v]``,
    (v, ω)) within ``max_speed`` / ``max_spin``. ``session.SessionCore._output_fault`` says which failed."""
    for x in flat:
        if not math.isfinite(x):
            return False
    k, n, _six = wrenches.shape
    for t in range(k):
        for i in range(n):
            for c in range(6):
                if not abs(wrenches[t, i, c]) <= bound[i, c]:  # (NaN fails it too)
                    return False
    reach = 0.0
    for j in payload_p:
        reach += flat[j] * flat[j]
    speed = spin = 0.0
    for a in range(3):
        speed += flat[payload_v[a]] * flat[payload_v[a]]
        spin += flat[payload_v[3 + a]] * flat[payload_v[3 + a]]
    return reach <= max_reach * max_reach and speed <= max_speed * max_speed and spin <= max_spin * max_spin
