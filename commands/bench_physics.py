"""``cocarry bench physics``: solution time per simulated second, beside the paper's 0.1852 s.

Cases: the 1-DOF step of Table 2 (one trainee, full 6-D model, x only) and the
two-trainee 6-DOF antagonism session, one ``SessionModel.step`` call per tick as the
paper's solver steps; then the server's own path (``SessionModel.advance_flat``,
many ticks a call) for 2, 8 and 32 trainees (``--trainees``).
Figures are wall-clock seconds per simulated second on this machine; the
paper's figure (MATLAB, its machine) is printed beside them, and the ratio of
our two cases is measured in the same run.

``--peer mujoco`` also builds the equivalent MuJoCo scene for each trainee count (a free payload
with the session config's mass, inertia and size; per trainee a 3P3R robot welded to it at the
trainee's proxy point, its end pulled by a mocap handle through a soft weld; 1 ms step) and times
``mj_step`` over the same ticks with the same handle command, in the same process, its runs taking
turns with ours, under each of MuJoCo's stock solvers (Newton, CG, PGS), and compares with the fastest
(commands/peer_mujoco.py says what maps to what). It is not the same method: MuJoCo solves
constraints, cocarry runs the paper's virtual sensors and motor-driven virtual robots, so the
ratio is of cost per simulated millisecond of an equivalent scene.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from ..server import paper_scenarios as sc

PAPER_SOLUTION_TIME = 0.1852  # s per simulated second, paper Table 2 ("proposed")
TARGET_TWO_TRAINEE = 0.05  # issue goal for the 2-trainee 6-DOF session


def _time_case(cfg, motion, seconds: float, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        tr = sc.simulate(cfg, motion, seconds, stride=1000, method="step")  # one SessionModel.step a tick
        best = min(best, tr.wall_time / seconds)
    return best


PEERS = ("mujoco",)
PEER_SCENE = (
    "a free payload (the session config's mass, inertia, size); per trainee a 3P3R robot (3 prismatic + "
    "3 revolute joints) welded to the payload at the trainee's proxy point, its end pulled by a mocap "
    "handle through a soft weld (solref/solimp); 1 ms step; every handle held 1 cm off its proxy in x"
)
PEER_METHOD = (
    "not the same method: MuJoCo solves constraints, cocarry runs the paper's virtual sensors and "
    "motor-driven virtual robots; the ratio is of cost per simulated ms of an equivalent scene"
)


def _session_config(n_trainees: int):
    """The default session config (server/config.py's default_session_toml) with ``n_trainees`` trainees."""
    from ..server.config import default_session_toml, parse_session_toml

    try:
        return parse_session_toml(default_session_toml(n_trainees))[0]
    except ValueError as exc:
        raise SystemExit(f"cocarry bench physics: no session with {n_trainees} trainees: {exc}") from None


def _compiled_timer(cfg, ticks: int):
    """A function that runs the session core's compiled path (SessionModel.advance_flat, ``ticks`` a call)
    for ``cfg``'s trainees holding handles offset 1 cm from their proxies, from the same state each call
    (50 ticks in), and returns the seconds per tick."""
    from ..server.physics import HandleCommands, SessionModel

    n_trainees = len(cfg.trainees)
    model = SessionModel(cfg)
    state = model.initial_state()
    raw = state.proxy_T.copy()
    raw[:, 0, 3] += 0.01
    commands = HandleCommands(
        active=np.ones(n_trainees, dtype=bool), grip=np.tile(np.eye(4), (n_trainees, 1, 1)), raw_T=raw,
        velocity=np.zeros((n_trainees, 3)), omega=np.zeros((n_trainees, 3)), since_tick=np.zeros(n_trainees, dtype=np.int64),
        max_extrapolation_s=0.0, kick=np.zeros(6), kick_until=0,
    )  # fmt: skip
    flat, _, _ = model.advance_flat(model.flatten(state), 0, commands, 50)

    def run() -> float:
        t0 = time.perf_counter()
        model.advance_flat(flat, 50, commands, ticks)
        return (time.perf_counter() - t0) / ticks

    return run


def _compiled_us_per_tick(cfg, ticks: int, repeats: int) -> float:
    """µs per tick of :func:`_compiled_timer`'s run: the best of repeats."""
    run = _compiled_timer(cfg, ticks)
    return min(run() for _ in range(repeats)) * 1e6


def configure_physics_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per case (default 2)")
    p.add_argument("--repeats", type=int, default=3, help="repeats; the best is reported (default 3)")
    p.add_argument("--trainees", type=int, nargs="+", default=[2, 8, 32], metavar="N",
                   help="trainee counts of the server-path (and peer) case (default 2 8 32)")  # fmt: skip
    p.add_argument("--ticks", type=int, default=500, help="1 ms ticks per timed run of the server path and the peer (default 500)")
    p.add_argument("--peer", choices=PEERS, default=None,
                   help=f"also time an equivalent scene in another simulator, in the same run: {PEER_SCENE}. "
                   f"It is {PEER_METHOD}. MuJoCo is timed under each stock solver (Newton, CG, PGS) and the fastest "
                   "is compared. Needs the mujoco package (pip install mujoco)")  # fmt: skip
    p.description = __doc__  # (cocarry's plain_help takes the markup out)


def run_physics_bench(args: argparse.Namespace) -> dict:
    counts = list(getattr(args, "trainees", None) or [2, 8, 32])
    ticks = int(getattr(args, "ticks", 500))
    peer = getattr(args, "peer", None)
    if min(counts) < 1 or ticks < 1 or args.repeats < 1:
        raise SystemExit("cocarry bench physics: --trainees, --ticks and --repeats must be at least 1")
    mujoco = None
    if peer == "mujoco":  # before anything runs: a missing peer is said at once
        from .peer_mujoco import import_mujoco

        try:
            mujoco = import_mujoco()
        except ImportError as exc:
            raise SystemExit(f"cocarry bench physics --peer mujoco: {exc}") from None
    configs = {n: _session_config(n) for n in counts}
    one = sc.single_config()
    one_dof = _time_case(one, sc.noisy_step_x(0.4, 0.001, 7, one.dt), args.seconds, args.repeats)
    ant = sc.antagonism_config()
    two = _time_case(ant, sc.payload_goal(sc.ANTAGONISM_GOAL), args.seconds, args.repeats)
    # the server's path: the session core runs quiet stretches of ticks in one compiled call;
    # the peer on the same session config, its runs taking turns with ours (so a change of load on the
    # machine meets both), and the best of the repeats of each
    compiled, peers = {}, {}
    for n in counts:
        if mujoco is None:
            compiled[str(n)] = _compiled_us_per_tick(configs[n], ticks, args.repeats)
            continue
        from .peer_mujoco import SOLVERS, step_timer

        timers = {"ours": _compiled_timer(configs[n], ticks)}
        timers.update((solver, step_timer(configs[n], n, ticks, solver)) for solver in SOLVERS)
        best = dict.fromkeys(timers, float("inf"))
        for _ in range(args.repeats):
            for name, run in timers.items():
                best[name] = min(best[name], run())
        compiled[str(n)] = best.pop("ours") * 1e6
        by_solver = {solver: seconds * 1e6 for solver, seconds in best.items()}
        fastest = min(by_solver, key=by_solver.get)
        peers[str(n)] = {
            "compiled_us_per_tick": compiled[str(n)],
            "mujoco_us_per_step": by_solver[fastest],  # the fastest stock solver: the peer at its best
            "mujoco_solver": fastest,
            "mujoco_us_per_step_by_solver": by_solver,
            "ratio_mujoco_to_ours": by_solver[fastest] / compiled[str(n)],
        }
    result = {
        "machine": {
            "cpus": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0],  # other work on the machine inflates wall-clock figures
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "seconds_simulated_per_case": args.seconds,
        "one_dof_s_per_sim_s": one_dof,
        "two_trainee_6dof_s_per_sim_s": two,
        "per_step_us_two_trainee": two * 1e6 * ant.dt,
        "paper_s_per_sim_s": PAPER_SOLUTION_TIME,
        "ratio_two_trainee_to_paper": two / PAPER_SOLUTION_TIME,
        "ratio_two_trainee_to_one_dof": two / one_dof,
        "target_two_trainee_s_per_sim_s": TARGET_TWO_TRAINEE,
        "meets_target": bool(two <= TARGET_TWO_TRAINEE),
        "real_time": bool(two < 1.0),
        "compiled_ticks_per_call": ticks,
        "compiled_us_per_tick": compiled,
    }
    if mujoco is not None:
        result["peer"] = {
            "name": "mujoco",
            "version": mujoco.__version__,
            "scene": PEER_SCENE,
            "method": PEER_METHOD,
            "ticks": ticks,
            "timing": f"mj_step(nstep={ticks}) after 50 warm-up steps under each stock solver (Newton, CG, PGS), in this "
            f"process, each run taking turns with ours; best of {args.repeats} each; mujoco_us_per_step is the fastest solver's",
            "per_trainees": peers,
        }
    return result


def format_physics(result: dict) -> str:
    return "\n".join(
        [
            f"physics solution time per simulated second ({result['seconds_simulated_per_case']} s simulated, best of repeats)",
            f"  1-DOF step (Table 2 case):   {result['one_dof_s_per_sim_s']:.4f} s   paper: {PAPER_SOLUTION_TIME} s",
            f"  2 trainees, 6-DOF:           {result['two_trainee_6dof_s_per_sim_s']:.4f} s   "
            f"({result['per_step_us_two_trainee']:.0f} µs per 1 ms step; target {TARGET_TWO_TRAINEE} s: "
            f"{'met' if result['meets_target'] else 'NOT met'})",
            f"  ratio 2-trainee / paper:     {result['ratio_two_trainee_to_paper']:.2f}",
            f"  server path (session core, {result.get('compiled_ticks_per_call', 500)} ticks a call), µs per 1 ms tick: "
            + ", ".join(f"{n} trainees {us:.1f}" for n, us in result["compiled_us_per_tick"].items()),
            *_peer_lines(result.get("peer")),
            f"  (load average {result['machine']['load_average_1min']:.1f} on {result['machine']['cpus']} CPUs)",
        ]
    )


def _peer_lines(peer: dict | None) -> list[str]:
    if not peer:
        return []
    lines = [f"  peer: MuJoCo {peer['version']} on an equivalent scene, µs per 1 ms step, measured in this run:"]
    for n, row in peer["per_trainees"].items():
        others = ", ".join(f"{s} {us:.1f}" for s, us in row["mujoco_us_per_step_by_solver"].items() if s != row["mujoco_solver"])
        lines.append(
            f"    {n} trainees: cocarry {row['compiled_us_per_tick']:.1f}, MuJoCo {row['mujoco_us_per_step']:.1f} "
            f"({row['mujoco_solver']}, its fastest solver here; {others}), ratio MuJoCo / cocarry {row['ratio_mujoco_to_ours']:.2f}"
        )
    lines.append(f"    scene: {peer['scene']}")
    lines.append(f"    ({peer['method']})")
    return lines
