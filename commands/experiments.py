"""``cocarry experiment NAME --out DIR``: the paper's experiments, as figures and a metrics JSON.

NAME is one of single, dual, antagonism, dt1-sweep, dt2-sweep, table2, heavy, stability, all.
Each writes ``DIR/NAME.json`` and PNG figures in the style of the paper's (pose components:
the payload against the payload goal each handle implies; wrench components per sensor).
The simulations are the pure scenarios of :mod:`cocarry.server.paper_scenarios` (the server's
compiled physics), the stability classes those of :mod:`cocarry.server.stability`.

single, dual      sine on all six components (paper Figs. 7-11): following error, amplitude
                  ratio and phase lag per component
antagonism        trainee 1 pulls to (0.4 m, 0.4 rad) on every component, trainee 2 holds (Figs. 12-13)
dt1-sweep,        the settled offset against eq. 20, dx = 2 F_min dt1 dt2 / M, with the proxies at
dt2-sweep         the CoM and 1 m off it on opposite sides (Figs. 14-15)
table2            the noisy 0.4 m step in x: rise time, overshoot, 2 % settling time and noise
                  value of ours, ref. [10] (a 1-DOF spring-damper sensor) and the traditional m*x''
                  beside the paper's Table 2. Handle noise: white Gaussian, sigma = 1 mm on x,
                  sampled at the VR rate (90 Hz) and held (zero-order hold), seeded
heavy             a 2500 kg payload turned 90 deg about z in 4 s by two trainees 1 m off its CoM
stability         the stability map: payload mass x proxy lever x dt1 (hold after a kick, antagonism)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..server import paper_scenarios as sc
from ..server import stability as st
from ..server.config import SessionConfig

NAMES = ("single", "dual", "antagonism", "dt1-sweep", "dt2-sweep", "table2", "heavy", "stability")
PAPER_TABLE2 = {  # the paper gives no overshoot or settling time: None (null in JSON)
    "proposed": {"rise_time_s": 1.3795, "overshoot": None, "settling_time_s": None, "noise_value_N": 5.5,
                 "solution_time_s_per_sim_s": 0.1852},
    "ref10": {"rise_time_s": 1.4412, "overshoot": None, "settling_time_s": None, "noise_value_N": 200.0,
              "solution_time_s_per_sim_s": 0.1190},
}  # fmt: skip
METHOD_COLORS = {"proposed": "tab:blue", "ref10": "tab:orange", "traditional": "tab:green"}
"""One colour per Table 2 method, the same in every panel."""
SETTLING_BAND = 0.02  # settling times: within 2 % of the step


def traditional_wrench(trace: sc.Trace, cfg: SessionConfig, trainee: int) -> np.ndarray:
    """The "traditional" estimate: payload inertia × second derivative of the handle pose (per sample).

    Finite differences of the sampled handle position and ZYX angles; a still
    handle gives exactly zero, whatever the payload does.
    """
    dt = float(np.diff(trace.t).mean())
    x = np.concatenate([trace.handle_position[:, trainee], trace.handle_zyx[:, trainee]], axis=1)
    acc = np.zeros_like(x)
    acc[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) / dt**2
    m = cfg.payload.mass
    inertia = np.array(cfg.payload.inertia)
    return acc * np.concatenate([[m] * 3, inertia])


# ---- figures ---------------------------------------------------------------------

POSE_LABELS = ["x (m)", "y (m)", "z (m)", "θz (rad)", "θy (rad)", "θx (rad)"]
WRENCH_LABELS = ["Fx (N)", "Fy (N)", "Fz (N)", "Mx (N m)", "My (N m)", "Mz (N m)"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _six_panels(trace: sc.Trace, path: Path, title: str, labels: list[str], draw) -> None:
    """A 2×3 figure, one panel per component; ``draw(ax, k)`` plots component k."""
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    for k, ax in enumerate(axes.flat):
        draw(ax, k)
        ax.set_ylabel(labels[k])
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def payload_goals(trace: sc.Trace, cfg: SessionConfig) -> np.ndarray:
    """(S, N, 6) the payload pose each trainee's handle asks for (:func:`paper_scenarios.implied_payload_goal`:
    ``T_bh · T_lcp⁻¹`` on SE(3), as position and ZYX angles), per sample and trainee."""
    T_lcp = np.array([t.proxy.matrix() for t in cfg.trainees])
    return np.stack([sc.implied_payload_goal(trace.handle_T[:, i], T_lcp[i]) for i in range(len(cfg.trainees))], axis=1)


def plot_pose(trace: sc.Trace, cfg: SessionConfig, path: Path, title: str, trainees: tuple[int, ...] | None = None) -> None:
    """The payload pose against the payload goal of each trainee's handle (all trainees, or ``trainees``)."""
    payload = sc.payload_pose6(trace)
    goals = payload_goals(trace, cfg)
    who = range(len(cfg.trainees)) if trainees is None else trainees
    styles = ["--", ":", "-.", (0, (5, 1))]
    grays = ["tab:gray", "black", "tab:brown", "tab:olive"]

    def draw(ax, k):
        for n, i in enumerate(who):
            ax.plot(trace.t, goals[:, i, k], linestyle=styles[n % 4], color=grays[n % 4],
                    label=f"goal of handle {i + 1} (T_h·T_lcp⁻¹)")  # fmt: skip
        ax.plot(trace.t, payload[:, k], color="tab:blue", label="virtual object")

    _six_panels(trace, path, title, POSE_LABELS, draw)


def plot_wrench(trace: sc.Trace, path: Path, title: str, extra: dict[str, np.ndarray] | None = None) -> None:
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]

    def draw(ax, k):
        for i in range(trace.wrench.shape[1]):
            ax.plot(trace.t, trace.wrench[:, i, k], color=colors[i % 4], label=f"sensor {i + 1}")
        for name, values in (extra or {}).items():
            ax.plot(trace.t, values[:, k], ":", color="black", label=name)

    _six_panels(trace, path, title, WRENCH_LABELS, draw)


# ---- metrics -------------------------------------------------------------------------


def _with_start(t: np.ndarray, y: np.ndarray, y0: float) -> tuple[np.ndarray, np.ndarray]:
    """The samples with the initial state (t = 0, y0) in front: step metrics run from the step instant."""
    return np.concatenate([[0.0], t]), np.concatenate([[y0], y])


def step_figures(t: np.ndarray, y: np.ndarray, target: float, start: float = 0.0, band: float = SETTLING_BAND) -> dict:
    """Rise time (10-90 %), overshoot (fraction of the step) and settling time (into ±band of the
    step, from t = 0) of a step response sampled at ``t`` (the step at t = 0, from ``start``)."""
    from ..recordings.metrics import overshoot, rise_time, settling_time

    tt, yy = _with_start(np.asarray(t, float), np.asarray(y, float), start)
    return {
        "rise_time_s": rise_time(tt, yy, target, start=start),
        "overshoot": overshoot(yy, target, start=start),
        "settling_time_s": settling_time(tt, yy, target, band=band, start=start),
    }


def sine_figures(t: np.ndarray, goal: np.ndarray, y: np.ndarray, frequency: float) -> dict:
    """Per component of a sine following (goal, y: (S, k)): the amplitude ratio |Y|/|G| and the
    phase lag (deg, > 0 when y lags the goal) of the fundamental (least squares at ``frequency``),
    the peak following error max|y − goal| and the peak excess max|y| / max|goal| − 1."""
    w = 2 * np.pi * frequency
    A = np.stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)], axis=1)
    cg, *_ = np.linalg.lstsq(A, goal, rcond=None)
    cy, *_ = np.linalg.lstsq(A, y, rcond=None)
    zg, zy = cg[0] + 1j * cg[1], cy[0] + 1j * cy[1]
    lag = np.degrees(np.angle(zg / zy))
    return {
        "amplitude_ratio": (np.abs(zy) / np.abs(zg)).tolist(),
        "phase_lag_deg": ((lag + 180.0) % 360.0 - 180.0).tolist(),
        "peak_following_error": np.abs(y - goal).max(axis=0).tolist(),
        "peak_excess": (np.abs(y).max(axis=0) / np.abs(goal).max(axis=0) - 1.0).tolist(),
    }


def _progress(total: int, name: str, quiet: bool, unit: str = "step"):
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit=unit, unit_scale=unit == "step", disable=quiet, file=sys.stderr, mininterval=0.5)


def _run(cfg: SessionConfig, motion: sc.HandleFn, duration: float, name: str, quiet: bool, stride: int = 10,
         kick=None) -> sc.Trace:  # fmt: skip
    with _progress(int(round(duration / cfg.dt)), name, quiet) as bar:
        return sc.simulate(cfg, motion, duration, stride=stride, progress=bar, kick=kick)


# ---- experiments -------------------------------------------------------------------

SINE_AMPLITUDE, SINE_FREQUENCY = 0.05, 0.1  # m and rad, Hz


def _sine_result(tr: sc.Trace, cfg: SessionConfig, duration: float) -> dict:
    late = tr.window(duration / 2)  # after the first period (the paper: stable after a single cycle)
    goal = payload_goals(tr, cfg)[late, 0]
    pose = sc.payload_pose6(tr)[late]
    fig = sine_figures(tr.t[late], goal, pose, SINE_FREQUENCY)
    return {
        "components": ["x", "y", "z", "theta_z", "theta_y", "theta_x"],
        "payload_amplitude_ratio": fig["amplitude_ratio"],
        "payload_phase_lag_deg": fig["phase_lag_deg"],
        "payload_peak_following_error": fig["peak_following_error"],
        "payload_peak_excess": fig["peak_excess"],
        "robot_following_error_m": float(np.abs(tr.ee_position[late] - tr.proxy_position[late]).max()),
        "peak_wrench": np.abs(tr.tick_wrench[tr.tick_window(duration / 2), 0]).max(axis=0).tolist(),
        "window_s": [duration / 2, duration],
        "note": "metrics over the second period (t >= half the run); goal = the payload pose trainee 1's handle implies",
    }


def experiment_single(out: Path, quiet: bool, duration: float = 20.0) -> dict:
    cfg = sc.single_config()
    tr = _run(cfg, sc.sine_all_axes(SINE_AMPLITUDE, SINE_FREQUENCY), duration, "single", quiet)
    plot_pose(tr, cfg, out / "single_pose.png", "Single trainee: sine on all six components (cf. paper Fig. 7)")
    plot_wrench(tr, out / "single_wrench.png", "Single trainee: virtual force sensor (cf. paper Fig. 8)")
    return {**_sine_result(tr, cfg, duration), "wall_s_per_sim_s": tr.wall_time / duration}


def experiment_dual(out: Path, quiet: bool, duration: float = 20.0) -> dict:
    single_cfg, dual_cfg = sc.dual_same_proxy_config()
    motion = sc.sine_all_axes(SINE_AMPLITUDE, SINE_FREQUENCY)
    single = _run(single_cfg, motion, duration, "dual: single reference", quiet)
    dual = _run(dual_cfg, motion, duration, "dual", quiet)
    plot_pose(dual, dual_cfg, out / "dual_pose.png", "Two trainees, same sine commands (cf. paper Fig. 10)")
    plot_wrench(dual, out / "dual_wrench.png", "Two trainees: each sensor ≈ half the single wrench (cf. Fig. 11)",
                extra={"½ single": 0.5 * single.wrench[:, 0]})
    late = single.window(duration / 2)
    half = 0.5 * single.wrench[late, 0]
    rel = [float(np.sqrt(((dual.wrench[late, i] - half) ** 2).mean()) / np.sqrt((half**2).mean())) for i in range(2)]
    return {"relative_rms_from_half_single": rel, "dual": _sine_result(dual, dual_cfg, duration),
            "single": _sine_result(single, single_cfg, duration)}  # fmt: skip


def experiment_antagonism(out: Path, quiet: bool, duration: float = 30.0) -> dict:
    cfg = sc.antagonism_config()
    tr = _run(cfg, sc.payload_goal(sc.ANTAGONISM_GOAL, movers=(0,)), duration, "antagonism", quiet)
    plot_pose(tr, cfg, out / "antagonism_pose.png", "Antagonism: trainee 1 moves, trainee 2 holds still (cf. Fig. 12)")
    trad = traditional_wrench(tr, cfg, trainee=1)
    plot_wrench(tr, out / "antagonism_wrench.png", "Antagonism: sensor 2 saturates, sensor 1 ≈ −sensor 2 (cf. Fig. 13)",
                extra={"traditional (still handle 2)": trad})
    late = tr.window(duration - 3.0)
    pose = sc.payload_pose6(tr)[late].mean(axis=0)
    goal = payload_goals(tr, cfg)[-1, 0]
    label, figures = st.classify(tr.t, tr.payload_V, tr.wrench)
    return {
        "goal_trainee1": goal.tolist(),
        "settled_pose": pose.tolist(),
        "fraction_of_way_to_trainee1": (pose / goal).tolist(),
        "sensor2_saturated_fraction": float(tr.saturated[late, 1].any(axis=1).mean()),
        "sensor1_lc_mean": tr.wrench_lc[late, 0].mean(axis=0).tolist(),
        "sensor2_lc_mean": tr.wrench_lc[late, 1].mean(axis=0).tolist(),
        "traditional_sensor2_peak": float(np.abs(trad).max()),
        "ours_sensor2_peak_late": float(np.abs(tr.wrench[late, 1]).max()),
        "noise_value_sensor1_N": float(np.ptp(tr.tick_wrench[tr.tick_window(duration - 3.0), 0, :3], axis=0).max()),
        "residual_speed": float(np.linalg.norm(tr.payload_V[late], axis=1).max()),
        "stability": {"class": label, **figures},
    }


SWEEP_LEVER = 1.0  # m: the off-CoM variant of the sweeps


def experiment_sweep(out: Path, quiet: bool, which: str, duration: float = 15.0) -> dict:
    """Antagonism on x with one gain swept; both variants: proxies at the CoM and ±SWEEP_LEVER off it."""
    values = (0.02, 0.04, 0.08) if which == "dt1" else (0.25, 0.5, 1.0)
    step = 0.2
    variants = {"at_com": 0.0, "off_com": SWEEP_LEVER}
    rows = []
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    for ax, (variant, lever) in zip(axes, variants.items()):
        for c, v in enumerate(values):
            dt1, dt2 = (v, 0.5) if which == "dt1" else (0.02, v)
            try:
                cfg = sc.sweep_config(dt1, dt2, lever=lever)
            except ValueError as exc:  # beyond what the virtual robot carries: the config says so, nothing is run
                rows.append({"variant": variant, "lever_m": lever, "dt1": dt1, "dt2": dt2, "refused_by_config": str(exc)})
                continue
            tr = _run(cfg, sc.payload_goal(np.array([step, 0, 0, 0, 0, 0])), duration, f"{which}={v} {variant}", quiet)
            late = tr.window(duration - 2.0)
            offset = float(step - tr.payload_position[late, 0].mean())
            f_min = min(cfg.trainees[0].force_limit, cfg.trainees[1].force_limit)
            predicted = 2 * f_min * dt1 * dt2 / cfg.payload.mass  # eq. 20 (= F_min / K)
            label, _ = st.classify(tr.t, tr.payload_V, tr.wrench)
            rows.append({"variant": variant, "lever_m": lever, "dt1": dt1, "dt2": dt2, "K": cfg.stiffness, "offset_m": offset,
                         "eq20_offset_m": predicted, "relative_error": offset / predicted - 1.0,
                         "other_components_drift": np.abs(sc.payload_pose6(tr)[late][:, 1:]).max(axis=0).tolist(),
                         "stability": label})  # fmt: skip
            ax.plot(tr.t, tr.payload_position[:, 0], color=colors[c % 4], label=f"{which} = {v}: offset {offset * 1000:.1f} mm")
            ax.axhline(step - predicted, color=colors[c % 4], ls=":", lw=0.8)
        ax.axhline(step, color="gray", ls="--", label="trainee 1's payload goal")
        ax.set_xlabel("t (s)")
        ax.set_title(f"proxies {'at the CoM' if lever == 0 else f'±{lever:g} m off the CoM'} (dotted: eq. 20)", fontsize=9)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("x (m)")
    fig.suptitle(f"{which} sweep: settled offset Δx = 2·F_min·dt1·dt2/M = F_min/K (eq. 20)")
    fig.tight_layout()
    fig.savefig(out / f"{which}_sweep.png", dpi=110)
    plt.close(fig)
    return {
        "rows": rows,
        "max_relative_error": {v: max((abs(r["relative_error"]) for r in rows if r["variant"] == v and "relative_error" in r),
                                      default=None) for v in variants},  # fmt: skip
        "goal_x_m": step,
    }


def _ref10_and_traditional(cfg: SessionConfig, step: float, noise: float, seed: int, duration: float,
                           rate_hz: float | None = sc.VR_RATE_HZ) -> dict:  # fmt: skip
    """1-DOF payload driven by (a) the single-DOF sensor of ref. [10] and (b) the traditional m·ẍ_h.

    The paper describes [10] only as a single-DOF virtual force sensor built
    on the principle of a real one; we model it as that principle, a spring-
    damper between handle and object with our K and damping, saturated, with
    neither the output filter, the differential link nor the virtual robot.
    The handle is the session's exactly (:func:`paper_scenarios.tick_noise`, same draws).
    """
    dt, m = cfg.dt, cfg.payload.mass
    K = cfg.stiffness
    D = m / (2 * cfg.sensor.dt2)
    limit = cfg.trainees[0].force_limit
    n = int(round(duration / dt))
    handle = step + sc.tick_noise(n, dt, noise, seed, rate_hz)
    out = {}
    for method in ("ref10", "traditional"):
        x = v = 0.0
        xs, fs = np.empty(n), np.empty(n)
        h_prev = h_prev2 = 0.0
        t0 = time.perf_counter()
        for k in range(n):
            h = handle[k]
            if method == "ref10":
                f = K * (h - x) - D * v
            else:
                f = m * (h - 2 * h_prev + h_prev2) / dt**2
                h_prev2, h_prev = h_prev, h
            f = min(max(f, -limit), limit)
            v += f / m * dt
            x += v * dt
            xs[k], fs[k] = x, f
        out[method] = (np.arange(1, n + 1) * dt, xs, fs, (time.perf_counter() - t0) / duration)
    return out


def table2_rows(ours: dict, paper: dict = PAPER_TABLE2) -> list[dict]:
    """Ours and the paper's rows side by side, method by method (the paper's missing figures None)."""
    rows = []
    for method in ("proposed", "ref10", "traditional"):
        for source, table in (("ours", ours), ("paper", paper)):
            if method in table:
                rows.append({"method": method, "source": source, **table[method]})
    return rows


def format_table2(rows: list[dict]) -> str:
    """A plain-text table of :func:`table2_rows`."""
    def cell(v, fmt):
        return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)

    lines = [f"{'method':<12}{'source':<7}{'rise (s)':>10}{'overshoot':>11}{'settling (s)':>14}{'noise (N)':>11}{'solve (s/s)':>13}"]
    for r in rows:
        lines.append(f"{r['method']:<12}{r['source']:<7}{cell(r['rise_time_s'], '.4f'):>10}{cell(r['overshoot'], '.3f'):>11}"
                     f"{cell(r['settling_time_s'], '.3f'):>14}{cell(r['noise_value_N'], '.2f'):>11}"
                     f"{cell(r['solution_time_s_per_sim_s'], '.4f'):>13}")  # fmt: skip
    return "\n".join(lines)


def experiment_table2(out: Path, quiet: bool, duration: float = 10.0, noise: float = 0.001, seed: int = 7,
                      rate_hz: float | None = sc.VR_RATE_HZ) -> dict:  # fmt: skip
    from ..recordings.metrics import noise_value

    step = 0.4
    cfg = sc.single_config()
    cfg = replace(cfg, trainees=(replace(cfg.trainees[0], proxy=sc.PoseConfig()),))
    tr = _run(cfg, sc.noisy_step_x(step, noise, seed, cfg.dt, rate_hz=rate_hz), duration, "table2: ours", quiet)
    others = _ref10_and_traditional(cfg, step, noise, seed, duration, rate_hz)
    t_from = duration - 3.0
    rows = {
        "proposed": {
            **step_figures(tr.t, tr.payload_position[:, 0], step),
            "noise_value_N": noise_value(tr.tick_wrench[:, 0, 0], tr.tick_t, t_from),
            "solution_time_s_per_sim_s": tr.wall_time / duration,
        }
    }
    for name, (t, x, f, solve) in others.items():
        rows[name] = {**step_figures(t, x, step), "noise_value_N": noise_value(f, t, t_from), "solution_time_s_per_sim_s": solve}
    side_by_side = table2_rows(rows)
    # The same step with a new noise draw every physics tick (the white noise a 1 kHz sampler would see):
    # the filter averages it down, so its noise value is far lower than the VR-rate model's.
    per_tick = sc.simulate(cfg, sc.noisy_step_x(step, noise, seed, cfg.dt, rate_hz=None), duration, stride=10)
    per_tick_row = {**step_figures(per_tick.t, per_tick.payload_position[:, 0], step),
                    "noise_value_N": noise_value(per_tick.tick_wrench[:, 0, 0], per_tick.tick_t, t_from),
                    "handle_noise_model": sc.handle_noise_model(noise, seed, None)}  # fmt: skip
    plt = _plt()
    fig = plt.figure(figsize=(12, 6.5))
    grid = fig.add_gridspec(2, 2, height_ratios=(3, 1.3))
    a1, a2, a3 = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, :])
    a1.plot(tr.t, tr.payload_position[:, 0], color=METHOD_COLORS["proposed"], label="proposed (6-D, full robot)")
    a2.plot(tr.tick_t[::10], tr.tick_wrench[::10, 0, 0], color=METHOD_COLORS["proposed"], label="proposed")
    for name, (t, x, f, _) in others.items():
        a1.plot(t[::10], x[::10], color=METHOD_COLORS[name], label=name)
        a2.plot(t[::10], f[::10], color=METHOD_COLORS[name], label=name, alpha=0.7)
    a1.axhline(step, color="gray", ls="--", label="command")
    a1.set_xlabel("t (s)"), a1.set_ylabel("x (m)"), a1.legend(fontsize=8)
    a2.set_xlabel("t (s)"), a2.set_ylabel("Fx (N)"), a2.legend(fontsize=8)
    a3.axis("off")
    a3.text(0.0, 1.0, format_table2(side_by_side), family="monospace", fontsize=8, va="top", transform=a3.transAxes)
    fig.suptitle(f"Table 2: 0.4 m step in x, handle noise σ = {noise * 1000:.1f} mm "
                 f"({'sampled at %g Hz and held' % rate_hz if rate_hz else 'per tick'})")  # fmt: skip
    fig.tight_layout()
    fig.savefig(out / "table2.png", dpi=110)
    plt.close(fig)
    return {"ours": rows, "paper": PAPER_TABLE2, "rows": side_by_side, "noise_sigma_m": noise, "seed": seed,
            "proposed_with_noise_per_tick": per_tick_row,
            "handle_noise_model": sc.handle_noise_model(noise, seed, rate_hz), "settling_band": SETTLING_BAND,
            "note": "solution time of 'proposed': the full 6-D model with its virtual robot (compiled, the server's path), "
                    "physics only; ref10 / traditional: a 1-DOF Python loop. Overshoot and settling time of the x step "
                    "(settling: within 2 % of 0.4 m for good, from t = 0); the paper gives neither (null)"}  # fmt: skip


HEAVY_MASS, HEAVY_LEVER, HEAVY_TURN, HEAVY_RAMP_S, HEAVY_S = 2500.0, 1.0, np.pi / 2, 4.0, 14.0


def experiment_heavy(out: Path, quiet: bool, duration: float = HEAVY_S, mass: float = HEAVY_MASS) -> dict:
    """Two trainees (±400 N / ±60 N m each) 1 m off the CoM of a ``mass`` kg payload turn it 90° about
    z together: both handles ask for the same payload pose, yaw 0 → 90° on a smooth ramp of
    HEAVY_RAMP_S s, then held. Settled: :func:`stability.classify` on the last 2 s against the 2 s before."""
    cfg = sc.heavy_config(mass, HEAVY_LEVER)
    tr = _run(cfg, sc.yaw_turn(HEAVY_TURN, HEAVY_RAMP_S), duration, f"heavy {mass:g} kg", quiet)
    plot_pose(tr, cfg, out / "heavy_pose.png", f"Heavy: {mass:g} kg turned 90° about z by two trainees 1 m off its CoM")
    plot_wrench(tr, out / "heavy_wrench.png", f"Heavy: virtual force sensors ({mass:g} kg, 90° turn in {HEAVY_RAMP_S:g} s)")
    yaw = tr.payload_zyx[:, 0]
    goal = payload_goals(tr, cfg)[:, 0]
    label, figures = st.classify(tr.t, tr.payload_V, tr.wrench, window=2.0)
    ramp = tr.t <= HEAVY_RAMP_S
    limits = np.array([t.limits for t in cfg.trainees])
    peak = np.abs(tr.tick_wrench).max(axis=0)
    final = sc.payload_pose6(tr)[-1]
    return {
        "mass_kg": mass, "lever_m": HEAVY_LEVER, "turn_rad": HEAVY_TURN, "ramp_s": HEAVY_RAMP_S, "duration_s": duration,
        "final_yaw_rad": float(yaw[-1]),
        "final_yaw_error_rad": float(yaw[-1] - HEAVY_TURN),
        "final_yaw_error_deg": float(np.degrees(yaw[-1] - HEAVY_TURN)),
        **{f"yaw_{k}": v for k, v in step_figures(tr.t, yaw, HEAVY_TURN).items()},
        "yaw_peak_lag_during_ramp_rad": float(np.abs(goal[ramp, 3] - yaw[ramp]).max()) if ramp.any() else None,
        "final_position_error_m": float(np.linalg.norm(final[:3])),
        "final_tilt_rad": float(np.abs(final[4:]).max()),
        "peak_wrench": peak.tolist(),
        "peak_wrench_fraction_of_limit": (peak / limits).tolist(),
        "saturated_time_s": float(tr.saturated.any(axis=(1, 2)).sum() * (tr.t[1] - tr.t[0])) if len(tr.t) > 1 else 0.0,
        "settled": bool(label == "settled" and figures["at_rest"]),
        "stability": {"class": label, **figures},
        "note": "yaw settling time from t = 0 (the start of the ramp) into ±2 % of 90°; overshoot as a fraction of 90°; "
                "settled = the payload twist and wrench ripple of the last 2 s within tolerance and not growing",
    }  # fmt: skip


def experiment_stability(out: Path, quiet: bool, masses=st.DEFAULT_MASSES, levers=st.DEFAULT_LEVERS,
                         dt1s=st.DEFAULT_DT1S, dt2: float | None = None) -> dict:  # fmt: skip
    n = len(masses) * len(levers) * len(dt1s)
    t0 = time.perf_counter()
    with _progress(n, "stability map", quiet, unit="point") as bar:
        result = st.stability_map(masses, levers, dt1s, dt2=dt2, progress=bar)
    st.plot_map(result, out / "stability.png")
    result["wall_s"] = time.perf_counter() - t0
    return result


def run_experiment(name: str, out: Path, quiet: bool = False, **options) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    if name == "single":
        result = experiment_single(out, quiet)
    elif name == "dual":
        result = experiment_dual(out, quiet)
    elif name == "antagonism":
        result = experiment_antagonism(out, quiet)
    elif name in ("dt1-sweep", "dt2-sweep"):
        result = experiment_sweep(out, quiet, name.split("-")[0])
    elif name == "table2":
        result = experiment_table2(out, quiet)
    elif name == "heavy":
        result = experiment_heavy(out, quiet)
    elif name == "stability":
        result = experiment_stability(out, quiet, **{k: v for k, v in options.items() if v is not None})
    else:
        raise ValueError(f"unknown experiment {name!r}; choose one of {', '.join(NAMES)}, all")
    from ..recordings.metrics import json_safe

    result = json_safe(result)
    (out / f"{name}.json").write_text(json.dumps(result, indent=2))
    return result


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("name", choices=NAMES + ("all",), help="which experiment")
    parser.add_argument("--out", type=Path, metavar="DIR", default=Path("out/experiments"), help="directory for JSON + PNG (default out/experiments)")
    parser.add_argument("--json", action="store_true", help="print one JSON object with all metrics on stdout")
    parser.add_argument("--quiet", action="store_true", help="no progress bars on stderr")
    grid = parser.add_argument_group("stability map grid (default: the full grid; --coarse: a handful of points)")
    grid.add_argument("--masses", type=_floats, metavar="KG,...",
                      help=f"payload masses (default {','.join(f'{m:g}' for m in st.DEFAULT_MASSES)})")
    grid.add_argument("--levers", type=_floats, metavar="M,...",
                      help=f"proxy levers off the CoM (default {','.join(f'{m:g}' for m in st.DEFAULT_LEVERS)})")
    grid.add_argument("--dt1s", type=_floats, metavar="S,...",
                      help=f"sensor dt1 values (default {','.join(f'{m:g}' for m in st.DEFAULT_DT1S)})")
    grid.add_argument("--dt2", type=float, metavar="S", help="sensor dt2 of the whole map (default: the default config's)")
    grid.add_argument("--coarse", action="store_true",
                      help=f"the coarse grid masses {st.COARSE_MASSES}, levers {st.COARSE_LEVERS}, dt1 {st.COARSE_DT1S}")  # fmt: skip


def _grid_options(args: argparse.Namespace) -> dict:
    coarse = getattr(args, "coarse", False)
    return {
        "masses": getattr(args, "masses", None) or (st.COARSE_MASSES if coarse else None),
        "levers": getattr(args, "levers", None) or (st.COARSE_LEVERS if coarse else None),
        "dt1s": getattr(args, "dt1s", None) or (st.COARSE_DT1S if coarse else None),
        "dt2": getattr(args, "dt2", None),
    }


def _summary(name: str, result: dict) -> str:
    if name == "table2":
        return format_table2(result["rows"])
    if name == "stability":
        return f"stability: {result['counts']} over {len(result['points'])} points ({result['wall_s']:.1f} s)"
    return f"{name}: {json.dumps(result)[:400]}"


def run(args: argparse.Namespace) -> int:
    names = NAMES if args.name == "all" else (args.name,)
    results = {}
    for name in names:
        options = _grid_options(args) if name == "stability" else {}
        results[name] = run_experiment(name, args.out, quiet=getattr(args, "quiet", False), **options)
        if not args.json:
            print(_summary(name, results[name]))
            print(f"  → {args.out}/{name}.json and figures")
    if args.json:
        print(json.dumps(results))
    return 0
