"""``cocarry bench physics``: solution time per simulated second, beside the paper's 0.1852 s.

Cases: the 1-DOF step of Table 2 (one trainee, full 6-D model, x only) and the
two-trainee 6-DOF antagonism session, one ``SessionModel.step`` call per tick as the
paper's solver steps; then the server's own path (``SessionModel.advance_flat``,
many ticks a call) for 2, 8 and 32 trainees.
Figures are wall-clock seconds per simulated second on this machine; the
paper's figure (MATLAB, its machine) is printed beside them, and the ratio of
our two cases is measured in the same run.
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


def _compiled_us_per_tick(n_trainees: int, ticks: int, repeats: int) -> float:
    """µs per tick of the session core's compiled path (SessionModel.advance_flat, ``ticks`` a
    call) for ``n_trainees`` holding handles offset 1 cm from their proxies: the best of repeats."""
    from ..server.config import default_config
    from ..server.physics import HandleCommands, SessionModel

    model = SessionModel(default_config(n_trainees=n_trainees))
    state = model.initial_state()
    raw = state.proxy_T.copy()
    raw[:, 0, 3] += 0.01
    commands = HandleCommands(
        active=np.ones(n_trainees, dtype=bool), grip=np.tile(np.eye(4), (n_trainees, 1, 1)), raw_T=raw,
        velocity=np.zeros((n_trainees, 3)), omega=np.zeros((n_trainees, 3)), since_tick=np.zeros(n_trainees, dtype=np.int64),
        max_extrapolation_s=0.0, kick=np.zeros(6), kick_until=0,
    )  # fmt: skip
    flat, _, _ = model.advance_flat(model.flatten(state), 0, commands, 50)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.advance_flat(flat, 50, commands, ticks)
        best = min(best, (time.perf_counter() - t0) / ticks)
    return best * 1e6


def configure_physics_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per case (default 2)")
    p.add_argument("--repeats", type=int, default=3, help="repeats; the best is reported (default 3)")


def run_physics_bench(args: argparse.Namespace) -> dict:
    one = sc.single_config()
    one_dof = _time_case(one, sc.noisy_step_x(0.4, 0.001, 7, one.dt), args.seconds, args.repeats)
    ant = sc.antagonism_config()
    two = _time_case(ant, sc.payload_goal(sc.ANTAGONISM_GOAL), args.seconds, args.repeats)
    return {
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
        # the server's path: the session core runs quiet stretches of ticks in one compiled call
        "compiled_us_per_tick": {str(n): _compiled_us_per_tick(n, 500, args.repeats) for n in (2, 8, 32)},
    }


def format_physics(result: dict) -> str:
    return "\n".join(
        [
            f"physics solution time per simulated second ({result['seconds_simulated_per_case']} s simulated, best of repeats)",
            f"  1-DOF step (Table 2 case):   {result['one_dof_s_per_sim_s']:.4f} s   paper: {PAPER_SOLUTION_TIME} s",
            f"  2 trainees, 6-DOF:           {result['two_trainee_6dof_s_per_sim_s']:.4f} s   "
            f"({result['per_step_us_two_trainee']:.0f} µs per 1 ms step; target {TARGET_TWO_TRAINEE} s: "
            f"{'met' if result['meets_target'] else 'NOT met'})",
            f"  ratio 2-trainee / paper:     {result['ratio_two_trainee_to_paper']:.2f}",
            "  server path (session core, 500 ticks a call), µs per 1 ms tick: "
            + ", ".join(f"{n} trainees {us:.1f}" for n, us in result["compiled_us_per_tick"].items()),
            f"  (load average {result['machine']['load_average_1min']:.1f} on {result['machine']['cpus']} CPUs)",
        ]
    )
