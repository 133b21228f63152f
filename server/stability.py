"""Is a session stable? A classifier over simulated traces, and the stability map.

:func:`classify` looks at the end of a simulated trace and names what the payload
and the sensors are doing there:

``"settled"``
    at rest, or clearly on the way to rest: the ripple (see below) of the last
    window is within tolerance, or it shrank to at most ``decay_ratio`` of the
    window before;
``"limit_cycle"``
    a sustained oscillation: the ripple is above tolerance and neither shrinks
    below ``decay_ratio`` nor grows beyond ``growth_ratio`` of the window before
    (a slowly decaying oscillation that would outlast a training run counts here);
``"growing"``
    the ripple (above tolerance) grew by more than ``growth_ratio`` window over
    window, or the trace is not finite or beyond ``blowup`` (diverged).

Any signal that grew by more than ``growth_ratio`` window over window while above
its floor (far above round-off, far below the tolerances) makes the trace
"growing" too, even within tolerance: a linear instability is caught while tiny.

The *ripple* of a window is the peak-to-peak of each signal after removing its
least-squares straight line over the window (so a payload still creeping or
turning towards its goal at a steady rate is not mistaken for an oscillation;
``mean_speed`` reports that creep), taken over the six components of the payload
twist (m/s, rad/s) and over every trainee's six wrench components (N, N m), each
in units of its tolerance (``twist_tol``, ``wrench_tol``); the largest is the
window's amplitude. The two windows are the last ``window`` seconds and the
``window`` seconds before.

:func:`check_point` runs the two scenarios of a point of the map on a config:

* *hold*: every trainee holds still; the payload gets a kick (a velocity of
  ``KICK_SPEED`` m/s and rad/s on each axis delivered in ``KICK_S`` s, so the kick
  scales with the payload) and must come back to rest;
* *antagonism*: trainee 1 pulls towards a goal ``ANTAGONISM_OFFSET`` (0.1 m and
  0.1 rad on every component) away, trainee 2 holds still with half trainee 1's
  limits (the paper's 400 N / 200 N testers); the payload must settle in between.

:func:`stability_map` sweeps payload mass × proxy lever × sensor stiffness (dt1 at a
fixed dt2: K = M / (2·dt1·dt2)); :func:`plot_map` draws it.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Iterable

import numpy as np

from . import paper_scenarios as sc
from .config import SessionConfig, default_config
from .spatial import SpatialInertia

CLASSES = ("settled", "limit_cycle", "growing")
"""The classes, from best to worst."""

KICK_SPEED = 0.02  # m/s and rad/s on every axis
KICK_S = 0.05  # s over which the kick acts
ANTAGONISM_OFFSET = np.full(6, 0.1)  # m, m, m, rad, rad, rad
HOLD_S = 6.0  # s simulated, hold scenario (plus the payload's time_scale)
ANTAGONISM_S = 8.0  # s simulated, antagonism scenario (plus three times the payload's time_scale)
STRIDE = 10  # ticks between samples (100 Hz at dt = 1 ms)

DEFAULT_MASSES = (50.0, 200.0, 500.0, 1000.0, 2000.0, 3000.0, 5000.0)
DEFAULT_LEVERS = (0.0, 0.5, 1.0, 1.5)
DEFAULT_DT1S = (0.01, 0.02, 0.04, 0.08)
COARSE_MASSES = (200.0, 2000.0)
COARSE_LEVERS = (0.0, 1.0)
COARSE_DT1S = (0.02, 0.08)


def _ripple(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Peak-to-peak per column of ``x`` (S, k) after removing each column's least-squares line in t."""
    if len(t) < 2:
        return np.zeros(x.shape[1])
    A = np.stack([np.ones_like(t), t - t.mean()], axis=1)
    coef, *_ = np.linalg.lstsq(A, x, rcond=None)
    r = x - A @ coef
    return r.max(axis=0) - r.min(axis=0)


def classify(
    t: Any,
    payload_twist: Any,
    wrench: Any,
    window: float = 2.0,
    twist_tol: float = 1e-3,
    wrench_tol: float = 1.0,
    decay_ratio: float = 0.8,
    growth_ratio: float = 1.25,
    twist_floor: float = 1e-9,
    wrench_floor: float = 1e-6,
    blowup: float = 1e3,
) -> tuple[str, dict[str, Any]]:
    """(class, figures) of a simulated trace: see the module docstring for the criteria.

    ``t`` (S,) sample times, ``payload_twist`` (S, 6), ``wrench`` (S, N, 6) or (S, 6).
    Besides the amplitude in tolerances, each signal is checked for growth on its own: a
    component whose ripple is above its floor (``twist_floor``, ``wrench_floor``: far above
    round-off, far below the tolerances) and grew by more than ``growth_ratio`` makes the
    trace "growing" even while it is within tolerance (a linear instability caught early).

    Figures: the amplitude of the last and previous windows (``amplitude_last``,
    ``amplitude_prev``, in tolerances), their ``ratio``, the ripples of twist and wrench in
    the last window (``twist_ripple``, ``wrench_ripple``, in m/s | rad/s and N | N m),
    ``max_component_ratio`` and ``growing_component`` (the signal that grew most among those
    above their floors: "twist[k]" or "wrench[i][k]"), ``mean_speed`` (|mean twist| in the
    last window) and ``at_rest``.

    >>> t = np.arange(0, 6, 0.01)
    >>> w = np.zeros((len(t), 1, 6))
    >>> classify(t, np.outer(np.exp(-t) * np.sin(9 * t), np.ones(6)), w)[0]
    'settled'
    >>> classify(t, np.outer(0.05 * np.sin(9 * t), np.ones(6)), w)[0]
    'limit_cycle'
    >>> classify(t, np.outer(0.01 * np.exp(0.5 * t) * np.sin(9 * t), np.ones(6)), w)[0]
    'growing'
    >>> classify(t, np.outer(1e-7 * np.exp(0.5 * t) * np.sin(9 * t), np.ones(6)), w)[0]  # tiny, but growing
    'growing'
    """
    t = np.asarray(t, dtype=float)
    V = np.asarray(payload_twist, dtype=float).reshape(len(t), -1)
    W = np.asarray(wrench, dtype=float).reshape(len(t), -1)
    if len(t) == 0:
        raise ValueError("classify needs a non-empty trace")
    if t[-1] - t[0] < 2 * window:
        raise ValueError(f"classify needs at least two windows of {window} s, the trace spans {t[-1] - t[0]:.3g} s")
    figures: dict[str, Any] = {}
    finite = bool(np.isfinite(V).all() and np.isfinite(W).all())
    if not finite or np.abs(V).max() > blowup or np.abs(W).max() > blowup * 1e3:
        figures.update(amplitude_last=math.inf, amplitude_prev=math.nan, ratio=math.inf, twist_ripple=math.inf,
                       wrench_ripple=math.inf, max_component_ratio=math.inf, growing_component=None, mean_speed=math.inf,
                       at_rest=False, finite=finite)  # fmt: skip
        return "growing", figures
    end = t[-1]
    last = t > end - window
    prev = (t > end - 2 * window) & ~last
    n_w = W.shape[1]
    X = np.concatenate([V, W], axis=1)
    tol = np.array([twist_tol] * V.shape[1] + [wrench_tol] * n_w)
    floor = np.array([twist_floor] * V.shape[1] + [wrench_floor] * n_w)
    r_last, r_prev = _ripple(t[last], X[last]), _ripple(t[prev], X[prev])
    a_last, a_prev = float((r_last / tol).max()), float((r_prev / tol).max())
    ratio = a_last / a_prev if a_prev > 0 else (1.0 if a_last == 0 else math.inf)
    above = r_last >= floor
    comp_ratio = np.where(above, r_last / np.maximum(r_prev, 1e-300), 0.0)
    k = int(np.argmax(comp_ratio))
    names = [f"twist[{i}]" for i in range(V.shape[1])] + [f"wrench[{i // 6}][{i % 6}]" for i in range(n_w)]
    at_rest = a_last <= 1.0
    figures.update(
        amplitude_last=a_last, amplitude_prev=a_prev, ratio=float(ratio), twist_ripple=float(r_last[: V.shape[1]].max()),
        wrench_ripple=float(r_last[V.shape[1]:].max()) if n_w else 0.0,
        max_component_ratio=float(comp_ratio[k]) if above.any() else None,
        growing_component=names[k] if above.any() else None,
        mean_speed=float(np.linalg.norm(V[last].mean(axis=0))), at_rest=bool(at_rest), finite=True,
    )  # fmt: skip
    if (not at_rest and ratio > growth_ratio) or (above.any() and comp_ratio[k] > growth_ratio):
        return "growing", figures
    if at_rest or ratio <= decay_ratio:
        return "settled", figures
    return "limit_cycle", figures


def worst(classes: Iterable[str]) -> str:
    """The worst of some classes (growing > limit_cycle > settled).

    >>> worst(["settled", "limit_cycle"])
    'limit_cycle'
    """
    return max(classes, key=CLASSES.index)


# ---- the two scenarios of a point ------------------------------------------------


def kick_of(cfg: SessionConfig, speed: float = KICK_SPEED, duration: float = KICK_S) -> tuple[np.ndarray, float]:
    """(wrench, until_s) of a kick giving the payload ``speed`` m/s and rad/s on each axis in ``duration`` s."""
    G = SpatialInertia(cfg.payload.mass, np.diag(cfg.payload.inertia))
    return G @ np.full(6, speed) / duration, duration


def antagonism_of(cfg: SessionConfig) -> SessionConfig:
    """``cfg`` for the antagonism scenario: trainee 2 (a mirrored copy of trainee 1 if the config
    has one trainee) gets half trainee 1's limits; further trainees are kept as they are."""
    t0 = cfg.trainees[0]
    if len(cfg.trainees) == 1:
        p = t0.proxy
        mirrored = sc.PoseConfig(tuple(-v for v in p.position), p.zyx)
        other = replace(t0, name="holder" if t0.name != "holder" else "holder2", proxy=mirrored)
        rest: tuple = ()
    else:
        other, rest = cfg.trainees[1], cfg.trainees[2:]
    other = replace(other, role="vr", force_limit=t0.force_limit / 2, torque_limit=t0.torque_limit / 2)
    return replace_unchecked(cfg, trainees=(t0, other, *rest))


def replace_unchecked(cfg: SessionConfig, **changes: Any) -> SessionConfig:
    """``dataclasses.replace(cfg, **changes)``; for a config built with ``force`` (see
    :func:`point_config`) whose sensor the session's checks refuse, the same without them:
    built with a soft sensor, then given ``cfg``'s (a fresh object, for simulation only)."""
    try:
        return replace(cfg, **changes)
    except ValueError:
        if config_refusal(cfg) is None:
            raise
    built = replace(cfg, sensor=replace(cfg.sensor, dt1=10.0, dt2=10.0), **changes)
    object.__setattr__(built, "sensor", cfg.sensor)
    return built


def _scenario(tr: sc.Trace, **kw: Any) -> dict[str, Any]:
    label, figures = classify(tr.t, tr.payload_V, tr.wrench, **kw)
    pose = sc.payload_pose6(tr)[-1] if len(tr.t) and np.isfinite(tr.payload_V).all() else np.full(6, np.nan)
    return {"class": label, **figures, "final_pose": pose.tolist(),
            "peak_wrench": float(np.nanmax(np.abs(tr.tick_wrench))) if np.isfinite(tr.tick_wrench).all() else math.inf}  # fmt: skip


def time_scale(cfg: SessionConfig) -> float:
    """The slowest saturated motion of the antagonism (s): over the six axes, the time
    ``2·sqrt(d·G/F)`` to move the payload the offset d (accelerating then braking) with the
    net wrench F the two trainees leave (half trainee 1's limit), G its mass or principal
    inertia. A heavy payload's transient lasts about this long; the scenarios last longer.

    >>> round(time_scale(point_config(500.0, 1.0, 0.02)), 2)  # 2·sqrt(0.1 rad · 260 kg m² / 30 N m)
    1.86
    """
    inertia = np.array([cfg.payload.mass] * 3 + list(cfg.payload.inertia))
    net = cfg.trainees[0].limits / 2
    return float(np.max(2 * np.sqrt(ANTAGONISM_OFFSET * inertia / net)))


def durations(cfg: SessionConfig) -> tuple[float, float, float]:
    """(hold_s, antagonism_s, antagonism window) of :func:`check_point` for ``cfg``: the hold
    lasts ``HOLD_S + ts``, the antagonism ``ANTAGONISM_S + 3·ts`` and is classified on windows
    of ``max(2 s, ts)`` (``ts`` = :func:`time_scale`: a heavy payload's saturated transient
    lasts longer and its oscillations are slower)."""
    ts = time_scale(cfg)
    return HOLD_S + ts, ANTAGONISM_S + 3 * ts, max(2.0, ts)


def check_point(
    cfg: SessionConfig, hold_s: float | None = None, antagonism_s: float | None = None, stride: int = STRIDE,
    **classify_kw: Any,
) -> dict[str, Any]:  # fmt: skip
    """Run the hold and antagonism scenarios (module docstring) on ``cfg`` and classify each.

    Durations and the antagonism's window default to :func:`durations` (longer for heavier
    payloads). Returns ``{"class": the worse of the two, "hold": {...}, "antagonism": {...},
    "sim_s", "wall_s"}``, each scenario with its class, the :func:`classify` figures, its
    duration and window, final payload pose and peak |wrench| component over every tick.
    Extra keywords go to :func:`classify` (a ``window`` given there applies to both).
    """
    auto_hold, auto_ant, ant_window = durations(cfg)
    hold_s = auto_hold if hold_s is None else float(hold_s)
    antagonism_s = auto_ant if antagonism_s is None else float(antagonism_s)
    hold_kw = {"window": 2.0, **classify_kw}
    ant_kw = {"window": ant_window, **classify_kw}
    hold = sc.simulate(cfg, sc.hold_still(), hold_s, stride=stride, kick=kick_of(cfg))
    ant = sc.simulate(antagonism_of(cfg), sc.payload_goal(ANTAGONISM_OFFSET), antagonism_s, stride=stride)
    h = {**_scenario(hold, **hold_kw), "duration_s": hold_s, "window_s": hold_kw["window"]}
    a = {**_scenario(ant, **ant_kw), "duration_s": antagonism_s, "window_s": ant_kw["window"]}
    return {"class": worst([h["class"], a["class"]]), "hold": h, "antagonism": a, "sim_s": hold_s + antagonism_s,
            "wall_s": hold.wall_time + ant.wall_time}  # fmt: skip


# ---- the map ------------------------------------------------------------------------


def point_config(
    mass: float, lever: float, dt1: float, dt2: float | None = None, base: SessionConfig | None = None, force: bool = False
) -> SessionConfig:  # fmt: skip
    """A two-trainee config (``base`` or the default) with a ``mass`` kg payload (solid-box inertia
    of the base size), proxies ``lever`` m off the CoM at −x and +x, and the sensor's dt1
    (and dt2, if given).

    A config :class:`SessionConfig` refuses (e.g. a sensor too stiff for the virtual robot)
    raises ``ValueError``; with ``force`` it is built anyway, so the map can show what the
    refused region does (:func:`config_refusal` says why it is refused)."""
    cfg = base or default_config(2)
    over: dict[str, Any] = {"payload.mass": float(mass), "payload.inertia": [0.0, 0.0, 0.0], "sensor.dt1": float(dt1)}
    if dt2 is not None:
        over["sensor.dt2"] = float(dt2)
    try:
        return sc.with_levers(cfg.with_overrides(over), float(lever))
    except ValueError:
        if not force:
            raise
    # Built with a soft sensor (accepted), then given the wanted one without the session's checks.
    soft = {**over, "sensor.dt1": 10.0, "sensor.dt2": 10.0}
    built = sc.with_levers(cfg.with_overrides(soft), float(lever))
    sensor = replace(built.sensor, dt1=float(dt1), dt2=float(cfg.sensor.dt2 if dt2 is None else dt2))
    object.__setattr__(built, "sensor", sensor)
    return built


def config_refusal(cfg: SessionConfig) -> str | None:
    """Why :class:`SessionConfig` refuses ``cfg`` (its message), or None if it accepts it."""
    try:
        SessionConfig.from_dict(cfg.to_dict())
    except (TypeError, ValueError) as exc:
        return str(exc)
    return None


def stability_map(
    masses: Iterable[float] = DEFAULT_MASSES,
    levers: Iterable[float] = DEFAULT_LEVERS,
    dt1s: Iterable[float] = DEFAULT_DT1S,
    dt2: float | None = None,
    base: SessionConfig | None = None,
    progress=None,
    **check_kw: Any,
) -> dict[str, Any]:
    """:func:`check_point` over the grid masses × levers × dt1s (dt2 fixed: the base's, or ``dt2``).

    Returns the grid, per point its class, both scenarios' classes and figures, and the
    count of each class. ``progress`` (a tqdm bar or None) is advanced one per point.
    """
    masses, levers, dt1s = [float(m) for m in masses], [float(v) for v in levers], [float(d) for d in dt1s]
    base = base or default_config(2)
    dt2_used = float(base.sensor.dt2 if dt2 is None else dt2)
    points = []
    for dt1 in dt1s:
        for lever in levers:
            for mass in masses:
                cfg = point_config(mass, lever, dt1, dt2_used, base, force=True)
                refusal = config_refusal(cfg)
                result = check_point(cfg, **check_kw)
                stiff = getattr(cfg, "rotational_stiffness", None)
                points.append({"mass_kg": mass, "lever_m": lever, "dt1_s": dt1, "dt2_s": dt2_used, "K_N_per_m": cfg.stiffness,
                               "rotational_stiffness_N_m_per_rad": max(stiff(t) for t in cfg.trainees) if stiff else None,
                               "refused_by_config": refusal, **result})  # fmt: skip
                if progress is not None:
                    progress.update(1)
    counts = {c: sum(p["class"] == c for p in points) for c in CLASSES}
    counts["refused_by_config"] = sum(p["refused_by_config"] is not None for p in points)
    return {"masses_kg": masses, "levers_m": levers, "dt1s_s": dt1s, "dt2_s": dt2_used, "counts": counts, "points": points,
            "criteria": {"hold_s": check_kw.get("hold_s") or f"{HOLD_S} + time_scale",
                         "antagonism_s": check_kw.get("antagonism_s") or f"{ANTAGONISM_S} + 3 time_scale",
                         "windows_s": "hold 2, antagonism max(2, time_scale)",
                         "kick_speed": KICK_SPEED, "kick_s": KICK_S, "antagonism_offset": ANTAGONISM_OFFSET.tolist(),
                         "classifier": "see cocarry.server.stability.classify"}}  # fmt: skip


CLASS_COLORS = {"settled": "tab:green", "limit_cycle": "tab:orange", "growing": "tab:red"}


def plot_map(result: dict[str, Any], path) -> None:
    """One panel per dt1: mass (log) on x, lever on y, a square per point coloured by its class
    (the hold scenario's class in the lower-left half, the antagonism's in the upper-right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Polygon

    dt1s, masses, levers = result["dt1s_s"], result["masses_kg"], result["levers_m"]
    fig, axes = plt.subplots(1, len(dt1s), figsize=(3.6 * len(dt1s) + 1, 3.8), sharey=True, squeeze=False)

    def edges(values: np.ndarray) -> np.ndarray:
        """Cell edges: midpoints between neighbours, half a step beyond the ends."""
        v = np.asarray(values, dtype=float)
        if len(v) == 1:
            return np.array([v[0] - 0.5, v[0] + 0.5])
        mid = 0.5 * (v[1:] + v[:-1])
        return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])

    lm = np.log10(masses)
    ex, ey = edges(lm), edges(levers)
    for ax, dt1 in zip(axes[0], dt1s):
        for p in result["points"]:
            if p["dt1_s"] != dt1:
                continue
            i, j = masses.index(p["mass_kg"]), levers.index(p["lever_m"])
            gx, gy = 0.03 * (ex[i + 1] - ex[i]), 0.03 * (ey[j + 1] - ey[j])
            x0, x1, y0, y1 = ex[i] + gx, ex[i + 1] - gx, ey[j] + gy, ey[j + 1] - gy
            ax.add_patch(Polygon([(x0, y0), (x1, y0), (x0, y1)], color=CLASS_COLORS[p["hold"]["class"]]))
            ax.add_patch(Polygon([(x1, y1), (x1, y0), (x0, y1)], color=CLASS_COLORS[p["antagonism"]["class"]]))
            if p.get("refused_by_config"):
                ax.add_patch(Polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], fill=False, hatch="///", edgecolor="black", lw=0))
        K = [p["K_N_per_m"] for p in result["points"] if p["dt1_s"] == dt1]
        ax.set_xlim(ex[0], ex[-1])
        ax.set_ylim(ey[0], ey[-1])
        ax.set_xticks(lm, [f"{m:g}" for m in masses], rotation=45, fontsize=8)
        ax.set_yticks(levers)
        ax.set_xlabel("payload mass (kg, log)")
        ax.set_title(f"dt1 = {dt1:g} s (K {min(K):.3g}–{max(K):.3g} N/m)", fontsize=9)
    axes[0, 0].set_ylabel("proxy lever (m)")
    handles = [Patch(color=c, label=n.replace("_", " ")) for n, c in CLASS_COLORS.items()]
    if any(p.get("refused_by_config") for p in result["points"]):
        handles.append(Patch(facecolor="white", edgecolor="black", hatch="///", label="refused by SessionConfig\n(simulated anyway)"))
    fig.legend(handles=handles, loc="upper right", fontsize=8)
    fig.suptitle(f"Stability map, dt2 = {result['dt2_s']:g} s (each square: hold-after-kick lower left, antagonism upper right)",
                 fontsize=10)  # fmt: skip
    fig.tight_layout(rect=(0, 0, 0.9, 0.93))
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["CLASSES", "check_point", "classify", "config_refusal", "plot_map", "point_config", "stability_map", "worst"]
