"""`cocarry trainee` subprocesses against an in-process TrainingServer over real Zenoh (free loopback port)."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import numpy as np
import pytest

from cocarry.clients.scripted import MotionSpec, load_csv_motion, make_motion, offset_pose
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.server.config import default_config
from cocarry.server.runtime import SessionSpec
from cocarry.server.config import CoreParams, session_toml
from core_messages import session_state
from test_runtime import COCARRY, endpoint, fast_session_toml, free_port, initial_proxy, make_server, trainee_report, wait_until


def trainee_cli(port: int, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*COCARRY, "trainee", "--session", "tc", "--connect", endpoint(port), *args],
        capture_output=True, text=True, timeout=timeout,
    )


@pytest.fixture
def server():
    port = free_port()
    with make_server(port, SessionSpec("tc", config_toml=fast_session_toml())) as srv:
        srv.port = port
        yield srv


def test_help_answers():
    out = subprocess.run([*COCARRY, "trainee", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for flag in ("--motion", "--csv", "--rate", "--jitter-ms", "--loss", "--seed", "--duration", "--connect", "--real-robot"):
        assert flag in out.stdout


def test_sine_with_jitter_and_loss_reaches_the_server(server):
    out = trainee_cli(server.port, "--trainee", "trainee1", "--motion", "sine", "--duration", "1.5",
                      "--jitter-ms", "3", "--loss", "0.1", "--seed", "3", "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["sent"] + summary["lost"] == 135  # 1.5 s at 90 Hz
    assert 3 <= summary["lost"] <= 30
    assert summary["wrenches"] > 100 and summary["round_trip_ms"]["n"] > 50
    # loopback: (nearly) all arrive; the last ones may still be on their way when the client exits
    report = wait_until(
        lambda: (r := trainee_report(server.status("tc"), "trainee1")).accepted >= summary["sent"] - 3 and r,
        timeout=5.0, what="the trainee's samples accepted",
    )
    assert report.accepted <= summary["sent"]
    assert not report.rejected  # lost samples leave seq gaps, which are fine


def test_csv_motion_moves_the_handle(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("t,x,z\n0,0,0\n0.5,0.04,0.01\n")
    port = free_port()
    # a long release timeout: the handle is read after the client has exited
    with make_server(port, SessionSpec("tc", config_toml=fast_session_toml(release_timeout_s=30.0))) as server:
        out = trainee_cli(port, "--trainee", "trainee2", "--motion", "csv", "--csv", str(path), "--duration", "1.0")
        assert out.returncode == 0, out.stderr
        state = session_state(server.core("tc"))
    handle = next(t.handle for t in state.trainees if t.trainee == "trainee2")
    start = initial_proxy(2, 1)[:3, 3]
    # re-anchored on the first sample (offset 0 at t=0): the command moved by the file's last offset
    assert handle.position.x - start[0] == pytest.approx(0.04, abs=2e-3)
    assert handle.position.z - start[2] == pytest.approx(0.01, abs=2e-3)


def test_bad_csv_and_unreachable_server_fail_clearly(server, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,x\n0,0\n")
    out = trainee_cli(server.port, "--trainee", "trainee1", "--motion", "csv", "--csv", str(bad), "--duration", "1")
    assert out.returncode == 2 and "must name t" in out.stderr
    out = trainee_cli(free_port(), "--trainee", "trainee1", "--duration", "1", timeout=60)
    assert out.returncode == 1 and "cocarry trainee:" in out.stderr


def test_unknown_trainee_is_refused_at_join(server):
    out = trainee_cli(server.port, "--trainee", "mallory", "--duration", "1")
    assert out.returncode == 1 and "mallory" in out.stderr


def test_simulated_real_robot_pushes_the_payload():
    cfg = default_config(n_trainees=2)
    trainees = (cfg.trainees[0], dataclasses.replace(cfg.trainees[1], role="real"))
    toml = session_toml(dataclasses.replace(cfg, trainees=trainees), CoreParams(release_timeout_s=0.3))
    port = free_port()
    with make_server(port, SessionSpec("tc", config_toml=toml)) as srv:
        out = trainee_cli(port, "--trainee", "trainee2", "--real-robot", "--motion", "step", "--step-time", "0",
                          "--target", "0.05 0 0 0 0 0", "--rate", "250", "--duration", "1.0", "--json")
        assert out.returncode == 0, out.stderr
        summary = json.loads(out.stdout)
        core = srv.core("tc")
        state = session_state(core)
    assert summary["wrenches"] > 100
    assert trainee_report(srv.status("tc"), "trainee2").accepted > 150
    # pulled 5 cm toward +x through a critically damped grip: moved that way, without blowing up
    assert 0.005 < state.payload_pose.position.x < 0.08
    assert next(t for t in state.trainees if t.trainee == "trainee2").role == pb.ROLE_REAL_ROBOT


def test_motions_are_what_they_say(tmp_path):
    hold = make_motion(MotionSpec("hold"))
    assert hold(3.0).tolist() == [0.0] * 6
    sine = make_motion(MotionSpec("sine", amplitude=(0.1,) * 6, frequency_hz=0.5))
    assert sine(0.5) == pytest.approx([0.1] * 6)
    step = make_motion(MotionSpec("step", target=(0.2, 0, 0, 0, 0, 0), step_time=1.0))
    assert step(0.99)[0] == 0.0 and step(1.0)[0] == 0.2
    antagonist = make_motion(MotionSpec("antagonist", ramp_s=2.0))
    assert antagonist(0.0).tolist() == [0.0] * 6 and antagonist(5.0) == pytest.approx([0.4] * 6)
    assert 0.0 < antagonist(1.0)[0] < 0.4
    csv = tmp_path / "c.csv"
    csv.write_text("t,rz\n0,0\n2,1.0\n")
    assert load_csv_motion(csv)(1.0)[5] == pytest.approx(0.5)
    T = offset_pose(np.eye(4), np.array([0.1, 0, 0, 0, 0, np.pi / 2]))
    assert T[:3, 3].tolist() == [0.1, 0.0, 0.0] and T[1, 0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="csv"):
        MotionSpec("csv")
