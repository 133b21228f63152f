"""The experiments tell the truth: goal lines are the payload goals the handles imply, the fast
simulation equals the per-tick one, the stability classifier names decay, limit cycles and
growth, and each experiment reports what it says it does (issue 13)."""

from __future__ import annotations

import doctest
import importlib
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from cocarry.commands import experiments as ex
from cocarry.server import paper_scenarios as sc
from cocarry.server import stability as st
from cocarry.server.config import PoseConfig, default_config
from cocarry.server.spatial import RotZYX, RpToTrans


@pytest.mark.parametrize("name", ["cocarry.server.paper_scenarios", "cocarry.server.stability", "cocarry.commands.experiments"])
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0


# ---- goal lines ----------------------------------------------------------------------


def test_implied_goal_is_computed_on_se3_for_a_rotated_proxy_off_the_com():
    P = RpToTrans(RotZYX(0.5, -0.3, 0.2), np.array([-1.0, 0.4, 0.3]))  # proxy turned and off the CoM
    goals = np.array([[0.4, 0.4, 0.4, 0.4, 0.4, 0.4], [0.0, -0.2, 0.1, 1.2, 0.3, -0.7], [0.0] * 6])
    H = np.array([RpToTrans(RotZYX(*g[3:]), g[:3]) @ P for g in goals])
    np.testing.assert_allclose(sc.implied_payload_goal(H, P), goals, atol=1e-12)
    # what the old plot did (handle position minus its first value) is not the payload goal
    naive = H[:, :3, 3] - H[-1, :3, 3]
    assert np.abs(naive[0] - goals[0, :3]).max() > 0.1


def test_antagonism_goal_lines_are_trainee_1s_goal_and_trainee_2s_start():
    cfg = sc.antagonism_config()
    turned = replace(cfg.trainees[0], proxy=PoseConfig((-1.0, 0.2, 0.1), (0.3, 0.0, -0.2)))
    cfg = replace(cfg, trainees=(turned, cfg.trainees[1]))
    tr = sc.simulate(cfg, sc.payload_goal(sc.ANTAGONISM_GOAL, movers=(0,)), 0.2, stride=20)
    goals = ex.payload_goals(tr, cfg)
    np.testing.assert_allclose(goals[:, 0], np.tile(sc.ANTAGONISM_GOAL, (len(tr.t), 1)), atol=1e-12)
    np.testing.assert_allclose(goals[:, 1], 0.0, atol=1e-12)


def test_single_sine_goal_line_is_the_sine_on_every_component():
    """Not flat in y nor doubled in z: the goal of every component is A·sin(2π f t) (the handle of
    the tick before each sample)."""
    cfg = sc.single_config()
    A, f = ex.SINE_AMPLITUDE, ex.SINE_FREQUENCY
    tr = sc.simulate(cfg, sc.sine_all_axes(A, f), 1.0, stride=50)
    goal = ex.payload_goals(tr, cfg)[:, 0]
    expected = A * np.sin(2 * np.pi * f * (tr.t - cfg.dt))
    np.testing.assert_allclose(goal, np.repeat(expected[:, None], 6, axis=1), atol=1e-12)


# ---- the fast simulation --------------------------------------------------------------


@pytest.mark.parametrize("motion", ["goal", "noisy", "sine"])
def test_compiled_simulation_equals_stepping_every_tick(motion):
    cfg = sc.antagonism_config() if motion != "noisy" else sc.single_config()
    fn = {"goal": lambda: sc.payload_goal(sc.ANTAGONISM_GOAL), "noisy": lambda: sc.noisy_step_x(0.4, 0.001, 7, cfg.dt),
          "sine": lambda: sc.sine_all_axes(0.05, 0.1)}[motion]  # fmt: skip
    kick = (np.array([50.0, 0, 0, 0, 0, 5.0]), 0.05) if motion == "goal" else None
    fast = sc.simulate(cfg, fn(), 0.4, stride=7, kick=kick)
    slow = sc.simulate(cfg, fn(), 0.4, stride=7, kick=kick, method="step")
    for name in ("t", "payload_position", "payload_zyx", "payload_V", "wrench", "handle_T", "ee_position", "tick_wrench"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    assert fast.final_state.equals(slow.final_state)


def test_handle_noise_is_sampled_at_the_vr_rate_and_held():
    cfg = sc.single_config()
    tr = sc.simulate(cfg, sc.noisy_step_x(0.4, 0.001, 7, cfg.dt), 0.5, stride=1)
    x = tr.handle_position[:, 0, 0]
    changes = np.flatnonzero(np.diff(x) != 0) + 1  # sample index where a new pose took effect
    gaps = np.diff(tr.t[changes])
    assert set(np.round(gaps * 1000).astype(int)) <= {11, 12}  # 1/90 s on a 1 ms grid
    noise = sc.tick_noise(len(tr.t), cfg.dt, 0.001, 7)  # sample k (after tick k) shows the handle of tick k - 1
    np.testing.assert_allclose(x - (cfg.trainees[0].proxy.position[0] + 0.4), noise, rtol=0, atol=1e-15)


# ---- the stability classifier --------------------------------------------------------

T = np.arange(0.0, 8.0, 0.01)
NO_WRENCH = np.zeros((len(T), 2, 6))


def _twist(signal: np.ndarray) -> np.ndarray:
    return np.outer(signal, [1.0, 0.5, 0.2, 0.3, 0.1, 0.05])


def test_classifier_decaying_oscillation_is_settled():
    label, fig = st.classify(T, _twist(0.05 * np.exp(-0.8 * T) * np.sin(7 * T)), NO_WRENCH)
    assert label == "settled" and fig["ratio"] < 0.8


def test_classifier_sustained_oscillation_is_a_limit_cycle():
    label, fig = st.classify(T, _twist(0.02 * np.sin(5 * T)), NO_WRENCH)
    assert label == "limit_cycle" and 0.8 < fig["ratio"] < 1.25 and not fig["at_rest"]
    # in the wrench only (the robots shake, the payload hardly moves): a limit cycle too
    W = NO_WRENCH.copy()
    W[:, 1, 3] = 40.0 * np.sign(np.sin(11 * T))
    assert st.classify(T, np.zeros((len(T), 6)), W)[0] == "limit_cycle"


def test_classifier_growing_oscillation_is_growing_even_while_tiny():
    assert st.classify(T, _twist(1e-3 * np.exp(0.4 * T) * np.sin(6 * T)), NO_WRENCH)[0] == "growing"
    label, fig = st.classify(T, _twist(1e-8 * np.exp(0.4 * T) * np.sin(6 * T)), NO_WRENCH)
    assert label == "growing" and fig["at_rest"] and fig["growing_component"].startswith("twist[")
    bad = _twist(np.sin(6 * T))
    bad[-5:] = np.nan
    assert st.classify(T, bad, NO_WRENCH)[0] == "growing"


def test_classifier_steady_creep_and_round_off_are_not_oscillations():
    creep = _twist(0.01 + 0.002 * T)  # still accelerating slowly towards a goal: no ripple
    label, fig = st.classify(T, creep, NO_WRENCH)
    assert label == "settled" and fig["mean_speed"] > 0.01
    rng = np.random.default_rng(1)
    noise = _twist(1e-15 * rng.standard_normal(len(T)) * np.linspace(1, 3, len(T)))  # round-off "growing"
    assert st.classify(T, noise, NO_WRENCH)[0] == "settled"


def test_classifier_needs_two_windows():
    with pytest.raises(ValueError, match="two windows"):
        st.classify(T[:300], np.zeros((300, 6)), np.zeros((300, 6)))


def test_stability_map_on_a_coarse_grid_of_real_points(tmp_path):
    result = st.stability_map(masses=(200.0, 2000.0), levers=(0.5,), dt1s=(0.05,))
    assert len(result["points"]) == 2
    for p in result["points"]:
        assert p["class"] in st.CLASSES
        assert p["hold"]["class"] in st.CLASSES and p["antagonism"]["class"] in st.CLASSES
        assert p["K_N_per_m"] == pytest.approx(p["mass_kg"] / (2 * 0.05 * result["dt2_s"]))
    light = result["points"][0]
    assert light["refused_by_config"] is None
    assert light["class"] == "settled", light  # a 200 kg payload at the default-like gains must settle
    assert light["antagonism"]["duration_s"] < result["points"][1]["antagonism"]["duration_s"]  # heavier: longer
    st.plot_map(result, tmp_path / "map.png")
    assert (tmp_path / "map.png").stat().st_size > 10_000
    json.dumps(result)  # JSON as it is


def test_a_point_the_config_refuses_is_still_simulated_on_the_map():
    from cocarry.server.config import SessionConfig

    try:  # stiff: 5 t, 1.5 m lever, dt1 = 5 ms
        st.point_config(5000.0, 1.5, 0.005)
        pytest.skip("this build's SessionConfig accepts a sensor this stiff")
    except ValueError:
        pass
    cfg = st.point_config(5000.0, 1.5, 0.005, force=True)
    assert isinstance(cfg, SessionConfig) and cfg.sensor.dt1 == 0.005
    assert st.config_refusal(cfg) is not None
    assert st.config_refusal(default_config(2)) is None
    assert st.check_point(cfg, hold_s=4.5, antagonism_s=4.5, window=2.0)["class"] in st.CLASSES  # both scenarios run on it


# ---- experiments' results -------------------------------------------------------------


def test_heavy_experiment_reports_its_figures(tmp_path):
    result = ex.experiment_heavy(tmp_path, quiet=True, duration=6.0)
    for key in ("final_yaw_error_rad", "final_yaw_error_deg", "yaw_overshoot", "yaw_settling_time_s", "yaw_rise_time_s",
                "peak_wrench", "peak_wrench_fraction_of_limit", "settled", "stability", "mass_kg", "turn_rad"):  # fmt: skip
        assert key in result, key
    assert result["mass_kg"] == 2500.0 and result["turn_rad"] == pytest.approx(np.pi / 2)
    assert np.array(result["peak_wrench"]).shape == (2, 6)
    assert result["stability"]["class"] in st.CLASSES and isinstance(result["settled"], bool)
    assert result["settled"] == (result["stability"]["class"] == "settled" and result["stability"]["at_rest"])
    assert abs(result["final_yaw_rad"] - np.pi / 2) < 0.3  # it turned (most of) the way
    assert (tmp_path / "heavy_pose.png").exists() and (tmp_path / "heavy_wrench.png").exists()


def test_table2_rows_side_by_side_with_overshoot_and_settling(tmp_path):
    result = ex.run_experiment("table2", tmp_path, quiet=True)
    rows = {(r["method"], r["source"]): r for r in result["rows"]}
    assert set(rows) == {("proposed", "ours"), ("proposed", "paper"), ("ref10", "ours"), ("ref10", "paper"), ("traditional", "ours")}
    for (method, source), r in rows.items():
        assert {"rise_time_s", "overshoot", "settling_time_s", "noise_value_N", "solution_time_s_per_sim_s"} <= set(r)
        if source == "paper":
            assert r["overshoot"] is None and r["settling_time_s"] is None
    assert rows[("proposed", "ours")]["overshoot"] >= 0.0
    assert "90 Hz" in result["handle_noise_model"] and "held" in result["handle_noise_model"]
    assert json.loads((tmp_path / "table2.json").read_text())["rows"] == result["rows"]
    assert set(ex.METHOD_COLORS) == {"proposed", "ref10", "traditional"}


def test_sine_figures_of_a_known_lag():
    t = np.linspace(0, 20, 2001)
    goal = 0.05 * np.sin(0.2 * np.pi * t)[:, None]
    y = 0.9 * 0.05 * np.sin(0.2 * np.pi * t - np.radians(20.0))[:, None]
    fig = ex.sine_figures(t, goal, y, 0.1)
    assert fig["amplitude_ratio"][0] == pytest.approx(0.9)
    assert fig["phase_lag_deg"][0] == pytest.approx(20.0)


def test_step_figures_run_from_the_step_instant():
    t = np.arange(1, 5001) * 1e-3
    y = 0.4 * (1 - np.exp(-t / 0.5))
    fig = ex.step_figures(t, y, 0.4)
    assert fig["rise_time_s"] == pytest.approx(0.5 * math.log(9), rel=1e-3)
    assert fig["overshoot"] == 0.0
    assert fig["settling_time_s"] == pytest.approx(0.5 * math.log(50), rel=1e-3)


def test_sweep_has_both_variants_against_eq20(tmp_path):
    result = ex.experiment_sweep(tmp_path, quiet=True, which="dt2", duration=12.0)
    variants = {r["variant"] for r in result["rows"]}
    assert variants == {"at_com", "off_com"}
    refused = [r for r in result["rows"] if "refused_by_config" in r]
    assert [(r["variant"], r["dt2"]) for r in refused] == [("off_com", 0.25)]  # too much for the virtual wrist
    assert "virtual wrist" in refused[0]["refused_by_config"]
    for r in result["rows"]:
        if "refused_by_config" in r:
            continue
        assert r["eq20_offset_m"] == pytest.approx(2 * 200.0 * r["dt1"] * r["dt2"] / 500.0)
        assert math.isfinite(r["relative_error"])
    assert result["max_relative_error"]["at_com"] < 0.05
