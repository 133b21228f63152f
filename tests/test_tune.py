"""``cocarry tune``: one JSON object, gains that load as a session config, figures that are
measured again the same (determinism), a bounded search."""

from __future__ import annotations

import doctest
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cocarry.commands import tune

BUDGET = 7


def _tune(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cocarry.commands.cli", "tune", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory) -> tuple[dict, Path, Path]:
    d = tmp_path_factory.mktemp("tune")
    out, plot = d / "tuned.toml", d / "front.png"
    proc = _tune("--budget", str(BUDGET), "--mass", "300", "--json", "--out", str(out), "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), out, plot  # the whole of stdout is one JSON object


def test_docstring_examples():
    assert doctest.testmod(tune).failed == 0


def test_tune_prints_one_json_object_with_the_chosen_gains(tuned):
    result, out, plot = tuned
    chosen = result["chosen"]
    assert set(chosen["gains"]) == {"dt1", "dt2", "t3", "t4"}
    for k, (lo, hi) in result["search"]["ranges"].items():
        assert lo <= chosen["gains"][k] <= hi
        assert lo <= tune.RANGES[k][0] and hi >= tune.RANGES[k][1]
    assert chosen["stable"] is True and chosen["stability"]["class"] == "settled"
    assert {"rise_time_s", "overshoot", "settling_time_s", "noise_value_N"} <= set(chosen["step"])
    assert result["search"]["simulations_used"] <= BUDGET
    assert result["payload"]["mass_kg"] == 300.0
    assert result["meets_targets"] == (chosen["score"] <= 1.0)
    assert plot.stat().st_size > 10_000


def test_the_chosen_gains_load_as_a_session_config(tuned):
    from cocarry.server.runtime import SessionSpec

    result, out, _ = tuned
    cfg, params = SessionSpec("tuned", config_path=out).load()
    for k, v in result["chosen"]["gains"].items():
        assert getattr(cfg.sensor, k) == v
    assert cfg.payload.mass == 300.0 and params is not None


def test_the_measured_figures_are_measured_again_the_same(tuned):
    from cocarry.server.config import parse_session_toml

    result, out, _ = tuned
    cfg, _ = parse_session_toml(out.read_text())
    chosen = result["chosen"]
    again = json.loads(json.dumps(tune.measure(cfg, chosen["gains"], tune.Targets(), seed=result["search"]["noise_seed"])))
    assert again["step"] == chosen["step"]
    assert again["score"] == chosen["score"]
    assert again["stability"] == chosen["stability"]


def test_the_same_command_gives_the_same_result(tuned):
    result, _, _ = tuned
    proc = _tune("--budget", str(BUDGET), "--mass", "300", "--json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    again = json.loads(proc.stdout)
    for key in ("chosen", "candidates", "search", "targets"):
        assert again[key] == result[key], key


def test_help_describes_every_option_with_its_default():
    proc = _tune("--help")
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())  # (argparse wraps lines)
    for option, default in (("--rise", "1.3795"), ("--overshoot", "0.1"), ("--noise", "5.5"), ("--handle-noise", "0.001"),
                            ("--budget", "100"), ("--seed", "0")):  # fmt: skip
        assert option in text and f"default {default}" in text, option
    for option in ("--mass", "--lever", "--config", "--json", "--out", "--plot", "--dt1-range", "--t4-range"):
        assert option in text, option


def test_search_stays_within_budget_and_ranges():
    cfg = tune.payload_config(mass=200.0, lever=0.5)
    ranges = {"dt1": (0.03, 0.08), "t4": (0.1, 0.3)}
    result = tune.search(cfg, budget=5, seed=3, ranges=ranges)
    assert result["simulations_used"] <= 5
    for c in result["candidates"]:
        assert 0.03 <= c["gains"]["dt1"] <= 0.08 and 0.1 <= c["gains"]["t4"] <= 0.3
    with pytest.raises(ValueError, match="at least 3"):
        tune.search(cfg, budget=2)


def test_candidates_the_config_refuses_cost_nothing_and_are_never_chosen(monkeypatch):
    def refuse(cfg, gains):
        raise ValueError("too stiff")

    monkeypatch.setattr(tune, "with_gains", refuse)
    result = tune.search(tune.payload_config(), budget=3, seed=0)
    assert result["chosen"] is None and result["simulations_used"] == 0
    assert result["candidates"] and all(c["refused_by_config"] == "too stiff" for c in result["candidates"])


def test_score_and_unit_coordinates():
    t = tune.Targets(rise_s=1.0, overshoot=0.1, noise_N=5.0)
    assert t.score({"rise_time_s": 0.5, "overshoot": 0.2, "noise_value_N": 1.0}) == pytest.approx(2.0)
    assert math.isinf(t.score({"rise_time_s": float("nan"), "overshoot": 0.0, "noise_value_N": 1.0}))
    g = {"dt1": 0.02, "dt2": 0.5, "t3": 0.01, "t4": 0.15}
    back = tune._from_unit(tune._to_unit(g, tune.RANGES), tune.RANGES)
    assert all(np.isclose(back[k], g[k], rtol=1e-5) for k in g)
