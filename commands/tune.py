"""``cocarry tune``: choose the virtual force sensor's gains for a payload (the paper's future work).

The paper ends on "the appropriate selection of controller parameters so that the whole
system has improved stability, speed, and stronger robustness". This searches the
sensor gains dt1, dt2, t3, t4 for a payload (``--mass``, ``--lever`` or a session TOML,
``--config``) against targets for the Table-2-style step (``--rise``, ``--overshoot``,
``--noise`` at handle noise ``--handle-noise``), and requires stability.

Each candidate is measured on

* the noisy step: trainee 1 of the payload alone, its handle stepping 0.4 m in x with
  white Gaussian noise of σ = ``--handle-noise`` m on x, sampled at the VR rate (90 Hz)
  and held, seeded (``--noise-seed``); 10 s simulated; rise time 10-90 %, overshoot
  (fraction of the step), 2 % settling time, and the noise value (peak-to-peak of the
  sensor's Fx over the last 3 s, every tick), as in Table 2;
* stability (:mod:`cocarry.server.stability`): hold-still after a kick and antagonism on
  the payload's two-trainee config, both classified; a candidate is *stable* if both
  settle.

The score of a candidate is ``max(rise / rise target, overshoot / overshoot target,
noise / noise target)``: at most 1 when every target is met, and the smaller the more
margin on the worst figure. The chosen gains are the stable candidate of lowest score.

Search, bounded by ``--budget`` simulations (a step costs 1; its stability check 2
more, run only for a candidate whose step score could beat the best stable one so
far): the payload's own gains first (the default ranges widen to include them; given
ranges clip them), then random candidates
(log-uniform in dt1, dt2, t3, uniform in t4, from a seeded numpy Generator, ``--seed``)
for half the budget, then a local refinement around the best stable candidate (a
(1+1) evolution strategy in the normalised range coordinates, its step widened on a
success and narrowed on a failure). Same arguments, same result: the simulations are
deterministic.

Output: the chosen gains with their measured figures (``--json``: exactly one JSON
object on stdout); ``--out FILE.toml`` the session TOML of the payload with [sensor]
dt1, dt2, t3, t4 set (``cocarry serve --session NAME=FILE.toml``); ``--plot FILE.png``
the candidates' rise time against noise value, coloured by overshoot, unstable ones
crossed, the chosen one starred.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..server import paper_scenarios as sc
from ..server import stability as st
from ..server.config import SessionConfig, default_config

GAINS = ("dt1", "dt2", "t3", "t4")
RANGES = {"dt1": (0.005, 0.2), "dt2": (0.05, 2.0), "t3": (0.002, 0.2), "t4": (0.0, 0.5)}
LOG_SCALE = {"dt1": True, "dt2": True, "t3": True, "t4": False}
STEP_M = 0.4  # the Table 2 command
STEP_S = 10.0  # simulated seconds of the step
NOISE_FROM_S = 7.0  # the noise value is taken over t >= this (the last 3 s)


@dataclass(frozen=True)
class Targets:
    """What the step should do: 10-90 % rise time (s), overshoot (fraction), noise value (N)
    at a handle noise σ (m); defaults the paper's Table 2 "proposed" row and overshoot ≤ 10 %."""

    rise_s: float = 1.3795
    overshoot: float = 0.10
    noise_N: float = 5.5
    handle_noise_m: float = 0.001

    def score(self, figures: dict[str, Any]) -> float:
        """max(rise/target, overshoot/target, noise/target); inf if a figure is missing.

        >>> Targets().score({"rise_time_s": 1.3795, "overshoot": 0.05, "noise_value_N": 2.75})
        1.0
        """
        values = (figures.get("rise_time_s"), figures.get("overshoot"), figures.get("noise_value_N"))
        if any(v is None or not math.isfinite(v) for v in values):
            return math.inf
        rise, over, noise = values
        return float(max(rise / self.rise_s, over / self.overshoot, noise / self.noise_N))


# ---- configs -------------------------------------------------------------------------


def payload_config(mass: float | None = None, lever: float | None = None, base: SessionConfig | None = None) -> SessionConfig:
    """The payload to tune for: ``base`` (or the default two-trainee config) with its mass
    (solid-box inertia recomputed) and its proxies' lever (trainee 1 at −x, 2 at +x) replaced
    when given."""
    cfg = base or default_config(2)
    if mass is not None:
        cfg = cfg.with_overrides({"payload.mass": float(mass), "payload.inertia": [0.0, 0.0, 0.0]})
    if lever is not None:
        cfg = sc.with_levers(cfg, float(lever))
    return cfg


def with_gains(cfg: SessionConfig, gains: dict[str, float]) -> SessionConfig:
    """``cfg`` with the sensor gains ``gains`` (keys of :data:`GAINS`)."""
    return cfg.with_overrides({f"sensor.{k}": float(v) for k, v in gains.items()})


def gains_of(cfg: SessionConfig) -> dict[str, float]:
    """The sensor gains of a config."""
    return {k: float(getattr(cfg.sensor, k)) for k in GAINS}


def step_config(cfg: SessionConfig) -> SessionConfig:
    """Trainee 1 of ``cfg`` alone (its proxy and limits): the payload of the noisy step."""
    return replace(cfg, trainees=(replace(cfg.trainees[0], role="vr"),))


# ---- measuring -----------------------------------------------------------------------


def measure_step(cfg: SessionConfig, handle_noise: float, seed: int = 7, duration: float = STEP_S) -> dict[str, Any]:
    """The Table-2-style noisy step on :func:`step_config` of ``cfg``: rise time, overshoot,
    2 % settling time (from t = 0) and noise value of Fx over t ≥ duration − 3 s."""
    from ..recordings.metrics import noise_value
    from .experiments import step_figures

    one = step_config(cfg)
    tr = sc.simulate(one, sc.noisy_step_x(STEP_M, handle_noise, seed, one.dt), duration, stride=10)
    x0 = float(one.payload.initial_pose.position[0])
    figures = step_figures(tr.t, tr.payload_position[:, 0] - x0, STEP_M)
    figures["noise_value_N"] = noise_value(tr.tick_wrench[:, 0, 0], tr.tick_t, duration - 3.0)
    figures["peak_force_N"] = float(np.abs(tr.tick_wrench[:, 0, 0]).max())
    return {k: float(v) for k, v in figures.items()}


def measure_stability(cfg: SessionConfig) -> dict[str, Any]:
    """:func:`stability.check_point` on ``cfg``, reduced to the classes and main figures."""
    r = st.check_point(cfg)
    keep = ("class", "amplitude_last", "ratio", "max_component_ratio", "growing_component")
    return {"class": r["class"], "hold": {k: r["hold"][k] for k in keep}, "antagonism": {k: r["antagonism"][k] for k in keep}}


def measure(cfg: SessionConfig, gains: dict[str, float], targets: Targets, seed: int = 7,
            stability: bool = True) -> dict[str, Any]:  # fmt: skip
    """Everything :func:`search` measures of one candidate: the step figures, the score and
    (if ``stability``) the stability classes. Deterministic: the same arguments give the
    same figures, bit for bit."""
    cand = with_gains(cfg, gains)
    out: dict[str, Any] = {"gains": {k: float(gains[k]) for k in GAINS}, "K_N_per_m": cand.stiffness}
    out["step"] = measure_step(cand, targets.handle_noise_m, seed)
    out["score"] = targets.score(out["step"])
    if stability:
        out["stability"] = measure_stability(cand)
        out["stable"] = out["stability"]["class"] == "settled"
    else:
        out["stability"], out["stable"] = None, None
    return out


# ---- search --------------------------------------------------------------------------


def _to_unit(gains: dict[str, float], ranges: dict[str, tuple[float, float]]) -> np.ndarray:
    u = []
    for k in GAINS:
        lo, hi = ranges[k]
        v = min(max(gains[k], lo), hi)
        u.append((math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if LOG_SCALE[k] and lo > 0 else (v - lo) / (hi - lo) if hi > lo else 0.0)
    return np.array(u)


def _from_unit(u: np.ndarray, ranges: dict[str, tuple[float, float]]) -> dict[str, float]:
    g = {}
    for k, x in zip(GAINS, np.clip(u, 0.0, 1.0)):
        lo, hi = ranges[k]
        g[k] = float(math.exp(math.log(lo) + x * (math.log(hi) - math.log(lo)))) if LOG_SCALE[k] and lo > 0 else float(lo + x * (hi - lo))
        g[k] = float(f"{g[k]:.6g}")  # gains as a person would write them (and as the TOML keeps them)
    return g


def search(cfg: SessionConfig, targets: Targets = Targets(), budget: int = 100, seed: int = 0, noise_seed: int = 7,
           ranges: dict[str, tuple[float, float]] | None = None, progress=None) -> dict[str, Any]:  # fmt: skip
    """The bounded search of the module docstring. Returns the chosen candidate (None if no
    stable one was found), every candidate measured (in order) and the simulations used."""
    own = gains_of(cfg)
    default = {k: (min(lo, own[k]), max(hi, own[k])) for k, (lo, hi) in RANGES.items()}  # the payload's own gains included
    ranges = {**default, **(ranges or {})}
    for k, (lo, hi) in ranges.items():
        if not (0 <= lo <= hi) or (LOG_SCALE[k] and lo <= 0) or (k != "t4" and lo < cfg.dt):
            raise ValueError(f"range of {k} {lo}..{hi} is not valid (dt1, dt2, t3 need lo ≥ dt = {cfg.dt} s; t4 lo ≥ 0)")
    if budget < 3:
        raise ValueError("the budget must allow one step and its stability check: at least 3 simulations")
    rng = np.random.default_rng(seed)
    candidates: list[dict[str, Any]] = []
    used = 0
    best: dict[str, Any] | None = None
    seen: set[tuple[float, ...]] = set()

    def evaluate(gains: dict[str, float]) -> dict[str, Any] | None:
        nonlocal used, best
        key = tuple(gains[k] for k in GAINS)
        if key in seen or budget - used < 1:
            return None
        seen.add(key)
        try:
            with_gains(cfg, gains)
        except ValueError as exc:  # a config the session refuses (e.g. too stiff for the robot): not a candidate
            c = {"gains": dict(gains), "K_N_per_m": None, "step": None, "score": math.inf, "stability": None, "stable": False,
                 "refused_by_config": str(exc), "index": len(candidates)}  # fmt: skip
            candidates.append(c)
            return c
        c = measure(cfg, gains, targets, noise_seed, stability=False)
        c["refused_by_config"] = None
        used += 1
        if progress is not None:
            progress.update(1)
        contender = math.isfinite(c["score"]) and (best is None or c["score"] < best["score"])
        if contender and budget - used >= 2:
            c["stability"] = measure_stability(with_gains(cfg, gains))
            c["stable"] = c["stability"]["class"] == "settled"
            used += 2
            if progress is not None:
                progress.update(2)
            if c["stable"]:
                best = c
        c["index"] = len(candidates)
        candidates.append(c)
        return c

    evaluate(_from_unit(_to_unit(gains_of(cfg), ranges), ranges))
    tries = 0
    while used < budget // 2 and tries < 20 * budget:  # (refused candidates cost no simulation: bounded by tries)
        tries += 1
        evaluate(_from_unit(rng.random(len(GAINS)), ranges))
    sigma, tries = 0.15, 0
    while budget - used >= 1 and tries < 20 * budget:
        tries += 1
        centre = _to_unit(best["gains"], ranges) if best is not None else rng.random(len(GAINS))
        c = evaluate(_from_unit(centre + sigma * rng.standard_normal(len(GAINS)), ranges))
        if c is None:
            sigma = max(0.01, sigma * 0.7)
            continue
        sigma = min(0.5, sigma * 1.5) if best is c else max(0.01, sigma * 0.8)
    return {"chosen": best, "candidates": candidates, "simulations_used": used, "budget": budget, "seed": seed,
            "noise_seed": noise_seed, "ranges": {k: list(v) for k, v in ranges.items()}}  # fmt: skip


# ---- output --------------------------------------------------------------------------


def config_toml(cfg: SessionConfig, gains: dict[str, float], params=None) -> str:
    """The session TOML (physics config + [runtime] table) of ``cfg`` with the sensor gains set."""
    from ..server.config import CoreParams, session_toml

    return session_toml(with_gains(cfg, gains), params if params is not None else CoreParams())


def plot_front(result: dict[str, Any], targets: Targets, path: Path) -> None:
    """Rise time against noise value of every candidate, coloured by overshoot; unstable ones
    crossed, unchecked ones hollow, the stable Pareto front joined, the chosen one starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    cs = [c for c in result["candidates"]
          if c["step"] is not None and math.isfinite(c["step"]["rise_time_s"]) and math.isfinite(c["step"]["noise_value_N"])]  # fmt: skip
    if cs:
        rise = np.array([c["step"]["rise_time_s"] for c in cs])
        noise = np.array([c["step"]["noise_value_N"] for c in cs])
        over = np.array([c["step"]["overshoot"] for c in cs])
        vmax = max(2 * targets.overshoot, float(over.max()))
        norm = matplotlib.colors.Normalize(0.0, vmax)
        for kind, marker in (("stable", "o"), ("unstable", "x"), ("unchecked", "o")):
            sel = np.array([(c["stable"] is True) if kind == "stable" else (c["stable"] is False) if kind == "unstable"
                            else (c["stable"] is None) for c in cs])  # fmt: skip
            if not sel.any():
                continue
            if kind == "unchecked":
                ax.scatter(rise[sel], noise[sel], facecolors="none", edgecolors=plt.cm.viridis(norm(over[sel])), s=22,
                           label="stability not checked (could not win)")  # fmt: skip
            else:
                sc_ = ax.scatter(rise[sel], noise[sel], c=over[sel], cmap="viridis", norm=norm, marker=marker, s=30,
                                 label=kind)  # fmt: skip
        stable = [c for c in cs if c["stable"]]
        front = sorted(stable, key=lambda c: c["step"]["rise_time_s"])
        pareto, best_noise = [], math.inf
        for c in front:
            if c["step"]["noise_value_N"] < best_noise:
                pareto.append(c)
                best_noise = c["step"]["noise_value_N"]
        if len(pareto) > 1:
            ax.plot([c["step"]["rise_time_s"] for c in pareto], [c["step"]["noise_value_N"] for c in pareto], "-", color="gray",
                    lw=0.8, label="stable front")  # fmt: skip
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis"), ax=ax, label="overshoot (fraction of the step)")
    chosen = result["chosen"]
    if chosen is not None:
        ax.scatter([chosen["step"]["rise_time_s"]], [chosen["step"]["noise_value_N"]], marker="*", s=250, color="red",
                   edgecolors="black", zorder=5, label="chosen")  # fmt: skip
    ax.axvline(targets.rise_s, color="tab:red", ls="--", lw=0.8)
    ax.axhline(targets.noise_N, color="tab:red", ls="--", lw=0.8, label="targets")
    ax.set_xlabel("rise time 10–90 % (s)")
    ax.set_ylabel(f"noise value (N) at σ = {targets.handle_noise_m * 1000:g} mm")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.set_title(f"cocarry tune: {len(result['candidates'])} candidates, {result['simulations_used']} simulations", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v: Any, spec: str) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def format_result(result: dict[str, Any], targets: Targets) -> str:
    c = result["chosen"]
    refused = sum(c["refused_by_config"] is not None for c in result["candidates"])
    lines = [f"{len(result['candidates'])} candidates ({refused} refused by the session config, not simulated), "
             f"{result['simulations_used']} of {result['budget']} simulations"]
    if c is None:
        lines.append("no stable candidate found: widen the ranges or raise --budget")
        return "\n".join(lines)
    g, s = c["gains"], c["step"]
    lines += [
        "chosen gains: " + ", ".join(f"{k} = {g[k]:.6g} s" for k in GAINS) + f"   (K = {c['K_N_per_m']:.4g} N/m)",
        f"  rise time   {_fmt(s['rise_time_s'], '.4f')} s   (target ≤ {targets.rise_s:g})",
        f"  overshoot   {_fmt(s['overshoot'], '.4f')}     (target ≤ {targets.overshoot:g})",
        f"  noise value {_fmt(s['noise_value_N'], '.3f')} N   (target ≤ {targets.noise_N:g}, handle σ {targets.handle_noise_m:g} m)",
        f"  settling    {_fmt(s['settling_time_s'], '.3f')} s (2 %)",
        f"  stability   {c['stability']['class']} (hold: {c['stability']['hold']['class']}, "
        f"antagonism: {c['stability']['antagonism']['class']})",
        f"  score {c['score']:.4f} ({'every target met' if c['score'] <= 1 else 'targets not all met'})",
    ]
    return "\n".join(lines)


# ---- command -------------------------------------------------------------------------


def _range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI, got {text!r}") from None
    if not lo <= hi:
        raise argparse.ArgumentTypeError(f"expected LO ≤ HI, got {text!r}")
    return lo, hi


def configure_parser(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    p = parser.add_argument_group("payload (default: the default two-trainee session, 500 kg, proxies ±1 m off the CoM)")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="a session TOML (as for `cocarry serve --session NAME=FILE`): its payload, trainees, robot and "
                        "[runtime] table; --mass and --lever override it")  # fmt: skip
    p.add_argument("--mass", type=float, metavar="KG", help="payload mass in kg (solid-box inertia of the payload's size; "
                   "default: the config's, 500 kg for the default)")  # fmt: skip
    p.add_argument("--lever", type=float, metavar="M",
                   help="proxy lever in m: trainee 1 grips at (−M, 0, 0), trainee 2 at (+M, 0, 0) (default: the config's, 1 m)")
    t = parser.add_argument_group("targets of the noisy 0.4 m step in x (Table 2)")
    t.add_argument("--rise", type=float, default=Targets.rise_s, metavar="S",
                   help="rise time 10-90 %% in s, at most (default %(default)s, the paper's)")
    t.add_argument("--overshoot", type=float, default=Targets.overshoot, metavar="FRACTION",
                   help="overshoot as a fraction of the step, at most (default %(default)s)")
    t.add_argument("--noise", type=float, default=Targets.noise_N, metavar="N",
                   help="noise value (peak-to-peak of Fx in the last 3 s) in N, at most (default %(default)s, the paper's)")
    t.add_argument("--handle-noise", type=float, default=Targets.handle_noise_m, metavar="M",
                   help="σ of the handle's white Gaussian noise on x in m, sampled at 90 Hz and held (default %(default)s)")
    s = parser.add_argument_group("search")
    s.add_argument("--budget", type=int, default=100, metavar="N",
                   help="simulations at most: a candidate's step is 1, its stability check 2 more (default %(default)s; "
                        "about 0.1-0.4 s each)")  # fmt: skip
    s.add_argument("--seed", type=int, default=0, help="seed of the search's numpy Generator (default %(default)s)")
    s.add_argument("--noise-seed", type=int, default=7, help="seed of the handle noise (default %(default)s, Table 2's)")
    for k in GAINS:
        lo, hi = RANGES[k]
        s.add_argument(f"--{k}-range", type=_range, default=None, metavar="LO,HI",
                       help=f"search range of {k} in s (default {lo:g},{hi:g}, widened to include the payload's own {k}; "
                            f"{'log-uniform' if LOG_SCALE[k] else 'uniform'})")  # fmt: skip
    o = parser.add_argument_group("output")
    o.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout (chosen gains, figures, candidates)")
    o.add_argument("--out", type=Path, metavar="FILE.toml",
                   help="write the session TOML with the chosen [sensor] dt1, dt2, t3, t4 (loads with cocarry serve --session)")
    o.add_argument("--plot", type=Path, metavar="FILE.png", help="plot the candidates: rise time vs noise, coloured by overshoot")
    o.add_argument("--quiet", action="store_true", help="no progress bar on stderr")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..recordings.metrics import json_safe

    params = None
    base = None
    if args.config is not None:
        from ..server.config import parse_session_toml

        try:
            base, params = parse_session_toml(args.config.read_text())
        except (OSError, ValueError) as exc:
            print(f"cocarry tune: {args.config}: {exc}", file=sys.stderr)
            return 2
    try:
        cfg = payload_config(args.mass, args.lever, base)
        targets = Targets(args.rise, args.overshoot, args.noise, args.handle_noise)
        if min(targets.rise_s, targets.overshoot, targets.noise_N) <= 0 or targets.handle_noise_m < 0:
            raise ValueError("targets must be positive (and --handle-noise ≥ 0)")
        ranges = {k: getattr(args, f"{k}_range") for k in GAINS if getattr(args, f"{k}_range") is not None}
        t0 = time.perf_counter()
        with tqdm(total=args.budget, desc="tune", unit="sim", disable=args.quiet, file=sys.stderr, mininterval=0.5) as bar:
            result = search(cfg, targets, args.budget, args.seed, args.noise_seed, ranges, progress=bar)
    except ValueError as exc:
        print(f"cocarry tune: {exc}", file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    chosen = result["chosen"]
    if chosen is not None and args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(config_toml(cfg, chosen["gains"], params))
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_front(result, targets, args.plot)
    payload = {"mass_kg": cfg.payload.mass, "inertia": list(cfg.payload.inertia),
               "proxies": [list(t.proxy.position) for t in cfg.trainees], "config": str(args.config) if args.config else None}  # fmt: skip
    out = {
        "chosen": chosen, "meets_targets": bool(chosen is not None and chosen["score"] <= 1.0), "targets": asdict(targets),
        "payload": payload, "handle_noise_model": sc.handle_noise_model(targets.handle_noise_m, args.noise_seed),
        "search": {k: result[k] for k in ("budget", "simulations_used", "seed", "noise_seed", "ranges")}, "wall_s": wall,
        "config_written": str(args.out) if chosen is not None and args.out is not None else None,
        "candidates": result["candidates"],
    }  # fmt: skip
    if args.json:
        print(json.dumps(json_safe(out)))
    else:
        print(format_result(result, targets))
        if out["config_written"]:
            print(f"  → {args.out}")
        if args.plot is not None:
            print(f"  → {args.plot}")
    if chosen is None:
        if args.out is not None:
            print("cocarry tune: no stable candidate: no config written", file=sys.stderr)
        return 1
    return 0


__all__ = ["Targets", "measure", "measure_step", "payload_config", "search", "with_gains"]
