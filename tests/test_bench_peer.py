"""``cocarry bench physics --peer mujoco`` (issue 18): the equivalent MuJoCo scene and the bench's report.

Real MuJoCo throughout; timings are printed by the command, never asserted on (only that they are
positive and that the ratio is the quotient of the two figures printed).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from cocarry.commands.cli import main  # noqa: E402
from cocarry.commands.peer_mujoco import build_scene, scene_xml  # noqa: E402
from cocarry.server.config import default_config  # noqa: E402
from cocarry.server.config import default_session_toml, parse_session_toml

COCARRY = [sys.executable, "-m", "cocarry.commands.cli"]


def session(n: int):
    return parse_session_toml(default_session_toml(n))[0]


@pytest.mark.parametrize("n", [1, 2, 5])
def test_the_scene_has_a_free_payload_and_a_welded_3p3r_robot_on_a_soft_handle_per_trainee(n: int) -> None:
    cfg = session(n)
    model, data = build_scene(cfg)
    J = mujoco.mjtJoint
    types = list(model.jnt_type)
    assert model.njnt == 6 * n + 1 and model.nv == 6 * n + 6 and model.nq == 6 * n + 7
    assert types.count(J.mjJNT_FREE) == 1 and types.count(J.mjJNT_SLIDE) == 3 * n and types.count(J.mjJNT_HINGE) == 3 * n
    assert model.neq == 2 * n and all(t == mujoco.mjtEq.mjEQ_WELD for t in model.eq_type)
    assert model.nmocap == n
    assert model.opt.timestep == cfg.dt == 1e-3
    payload = model.body("payload").id
    assert model.body_mass[payload] == pytest.approx(cfg.payload.mass)
    assert np.allclose(model.body_inertia[payload], cfg.payload.inertia)
    assert np.allclose(model.geom_size[model.body_geomadr[payload]], np.array(cfg.payload.size) / 2)
    for i in range(n):
        for name, kind, axis in (("px", J.mjJNT_SLIDE, 0), ("py", J.mjJNT_SLIDE, 1), ("pz", J.mjJNT_SLIDE, 2),
                                 ("rz", J.mjJNT_HINGE, 2), ("ry", J.mjJNT_HINGE, 1), ("rx", J.mjJNT_HINGE, 0)):  # fmt: skip
            joint = model.joint(f"t{i}_{name}")
            assert joint.type == kind and np.argmax(np.abs(joint.axis)) == axis
        grasp, handle = model.equality(f"t{i}_grasp"), model.equality(f"t{i}_handle")
        ee = model.body(f"t{i}_ee").id
        assert (grasp.obj1id, grasp.obj2id) == (ee, payload)
        assert (handle.obj1id, handle.obj2id) == (model.body(f"t{i}_handle").id, ee)
        assert handle.solref[0] == pytest.approx(math.sqrt(2 * cfg.sensor.dt1 * cfg.sensor.dt2))
        assert model.body_mocapid[model.body(f"t{i}_handle").id] == i
        # the robot's home configuration holds the proxy, as cocarry places its bases
        proxy = cfg.payload.initial_pose.matrix() @ cfg.trainees[i].proxy.matrix()
        assert np.allclose(data.xpos[ee], proxy[:3, 3]) and np.allclose(data.mocap_pos[i], proxy[:3, 3])
    assert np.abs(data.efc_pos).max() < 1e-9  # every weld satisfied at the start


def test_the_scene_follows_the_session_config() -> None:
    cfg = default_config(3, {"payload.mass": 800.0, "payload.size": [1.0, 1.0, 2.0], "robot.wrist_offsets": [[0.05, 0, 0], [0, 0, 0.04], [0.02, 0, 0]]})
    model, data = build_scene(cfg, 2)  # the first two trainees of three
    assert model.nmocap == 2 and model.neq == 4
    payload = model.body("payload").id
    assert model.body_mass[payload] == pytest.approx(800.0)
    assert np.allclose(model.body_inertia[payload], cfg.payload.inertia)
    for i in range(2):  # with a wrist offset too, the end effector starts at the proxy
        proxy = cfg.payload.initial_pose.matrix() @ cfg.trainees[i].proxy.matrix()
        assert np.allclose(data.xpos[model.body(f"t{i}_ee").id], proxy[:3, 3])
    with pytest.raises(ValueError, match="3 trainees"):
        scene_xml(cfg, 4)


def _step(model, data, steps: int) -> None:
    for _ in range(steps):
        mujoco.mj_step(model, data)
        assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))


@pytest.mark.parametrize("n", [2, 8])
def test_the_payload_follows_the_handles_and_stays_when_they_hold_still(n: int) -> None:
    cfg = session(n)
    model, data = build_scene(cfg)
    start = data.qpos[:3].copy()
    _step(model, data, 200)  # handles at their proxies: nothing pulls
    assert np.abs(data.qpos[:3] - start).max() < 1e-6
    data.mocap_pos[:, 0] += 0.05  # every handle 5 cm along +x
    _step(model, data, 200)  # 200 ms
    moved = data.qpos[:3] - start
    assert moved[0] > 1e-3, moved
    assert abs(moved[1]) < 0.1 * moved[0] and abs(moved[2]) < 0.1 * moved[0]
    for i in range(n):  # the grasps hold: each end effector stays at its proxy on the payload
        proxy = data.xpos[model.body("payload").id] + data.xmat[model.body("payload").id].reshape(3, 3) @ np.array(cfg.trainees[i].proxy.position)
        assert np.linalg.norm(data.xpos[model.body(f"t{i}_ee").id] - proxy) < 1e-3


def test_bench_physics_peer_mujoco_json_prints_both_figures_and_their_ratio() -> None:
    done = subprocess.run(
        [*COCARRY, "bench", "physics", "--peer", "mujoco", "--trainees", "2", "--json", "--seconds", "0.05", "--repeats", "1", "--ticks", "100"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)  # exactly one JSON object on stdout
    peer = result["peer"]
    assert peer["name"] == "mujoco" and peer["version"] == mujoco.__version__
    assert "not the same method" in peer["method"] and "soft weld" in peer["scene"]
    assert list(peer["per_trainees"]) == ["2"] and list(result["compiled_us_per_tick"]) == ["2"]
    row = peer["per_trainees"]["2"]
    assert row["compiled_us_per_tick"] == result["compiled_us_per_tick"]["2"] > 0
    assert row["mujoco_us_per_step"] > 0 and set(row["mujoco_us_per_step_by_solver"]) == {"Newton", "CG", "PGS"}
    assert row["mujoco_us_per_step"] == min(row["mujoco_us_per_step_by_solver"].values())
    assert row["mujoco_us_per_step_by_solver"][row["mujoco_solver"]] == row["mujoco_us_per_step"]
    assert row["ratio_mujoco_to_ours"] == pytest.approx(row["mujoco_us_per_step"] / row["compiled_us_per_tick"])


def test_bench_physics_text_and_help_say_what_the_peer_is(capsys) -> None:
    assert main(["bench", "physics", "--peer", "mujoco", "--trainees", "1", "--seconds", "0.02", "--repeats", "1", "--ticks", "20"]) == 0
    text = capsys.readouterr().out
    assert "1 trainees: cocarry" in text and "MuJoCo" in text and "ratio MuJoCo / cocarry" in text
    assert "not the same method" in text and "its fastest solver here" in text
    with pytest.raises(SystemExit):
        main(["bench", "physics", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--peer" in help_text and "not the same method" in help_text and "MuJoCo solves constraints" in help_text


def test_without_mujoco_the_bench_says_how_to_install_it(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "mujoco", None)  # Python's own way to make `import mujoco` fail
    with pytest.raises(SystemExit) as exc:
        main(["bench", "physics", "--peer", "mujoco", "--json"])
    message = str(exc.value.code)
    assert "MuJoCo is not installed" in message and "pip install mujoco" in message
    assert capsys.readouterr().out == ""  # said before any case ran: nothing half-printed on stdout


def test_each_stock_solver_steps_the_scene_to_the_same_answer() -> None:
    """The bench compares with MuJoCo's fastest solver: each solves this equality-only scene alike."""
    cfg = session(2)
    finals = {}
    for solver in ("Newton", "CG", "PGS"):
        model, data = build_scene(cfg)
        model.opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{solver.upper()}")
        data.mocap_pos[:, 0] += 0.05
        _step(model, data, 300)
        finals[solver] = data.qpos.copy()
    assert finals["Newton"][0] - cfg.payload.initial_pose.position[0] > 1e-3
    for solver in ("CG", "PGS"):
        assert np.abs(finals[solver] - finals["Newton"]).max() < 1e-4, solver
