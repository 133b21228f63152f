"""grade: a scripted recording with closed-form answers, through the real recorder and CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.recordings.grade import apply_rubric, grade, load_rubric, target_from_config
from cocarry.recordings.recorder import SessionRecorder
from cocarry.commands.cli import main as cocarry_main

TAU, D = 0.4, 0.5  # first-order move of 0.5 m in +x with time constant 0.4 s
P0 = np.array([1.0, -2.0, 0.5])
TARGET = P0 + [D, 0.0, 0.0]
DURATION = 4.0
RIPPLE_FROM = 3.0  # alice's force ripples (+-2 N at 62.5 Hz) from here on
CONFIG = "[payload]\nsize = [1.0, 1.0, 1.0]\n[task.target]\nposition = [1.5, -2.0, 0.5]\n"


def x_of(t: float) -> float:
    return D * (1.0 - math.exp(-t / TAU))


def alice_fx(t: float) -> float:
    return 300.0 + (2.0 * math.sin(2 * math.pi * 62.5 * t) if t >= RIPPLE_FROM else 0.0)


def bob_saturated(t: float) -> bool:
    return 1.0 <= t < 2.0 - 1e-9


def bob_generating(t: float) -> bool:
    return 2.5 <= t < 3.0 - 1e-9


@pytest.fixture(scope="module")
def scripted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("grade") / "scripted.mcap"
    with SessionRecorder(path, "g1", CONFIG, foxglove=False) as rec:
        for k in range(int(DURATION * 1000) + 1):  # SessionState at 1 kHz, WrenchOut at 250 Hz
            t = k * 1e-3
            ns = 1_000_000_000 + k * 1_000_000
            st = pb.SessionState(schema_version=1, session="g1", tick=k, sim_time=t)
            st.payload_pose.position.x, st.payload_pose.position.y, st.payload_pose.position.z = P0 + [x_of(t), 0, 0]
            st.payload_pose.orientation.w = 1.0
            st.payload_twist.linear.x = D / TAU * math.exp(-t / TAU)
            st.team_wrench.force.x = 200.0
            st.internal_wrench.force.x = 200.0
            for name, fx in (("alice", 300.0), ("bob", -100.0)):
                tr = st.trainees.add(trainee=name, status=pb.TRAINEE_STATUS_ACTIVE)
                tr.wrench.force.x = fx
                # the energy observer: alice's 300 N does work on the payload, bob's -100 N takes it out
                work = fx * x_of(t)
                tr.energy_to_payload_j, tr.energy_from_payload_j = max(work, 0.0), max(-work, 0.0)
                tr.energy_from_hand_j = abs(work) + 1.0
                tr.energy_balance_rate_w = -0.5 if name == "bob" and bob_generating(t) else 0.02
                tr.generating_energy = name == "bob" and bob_generating(t)
            rec.write("/out/g1/state", st, ns)
            if k % 4 == 0:
                for name, fx, sat in (
                    ("alice", alice_fx(t), 0),
                    ("bob", -100.0, pb.SATURATION_FORCE_X if bob_saturated(t) else 0),
                ):
                    w = pb.WrenchOut(schema_version=1, session="g1", trainee=name, tick=k, sim_time=t, saturation=sat,
                                     status=pb.TRAINEE_STATUS_ACTIVE)  # fmt: skip
                    w.wrench.force.x = fx
                    w.wrench.torque.z = 3.0 if name == "alice" else 0.0
                    rec.write(f"/out/g1/{name}/wrench", w, ns)
    return path


def test_team_metrics_match_the_first_order_closed_form(scripted: Path) -> None:
    rubric = {"target": {"tolerance_m": 0.01, "hold_s": 0.0, "settle_band": 0.02}, "criteria": []}
    r = grade(scripted, rubric)
    team = r["team"]
    assert r["target_source"] == "config"
    assert team["target_m"] == pytest.approx(TARGET.tolist())
    assert team["rise_time_s"] == pytest.approx(TAU * math.log(9.0), abs=1e-5)
    assert team["overshoot"] == pytest.approx(0.0, abs=1e-12)
    assert team["settling_time_s"] == pytest.approx(TAU * math.log(50.0), abs=1e-5)
    t_arrive = TAU * math.log(D / 0.01)
    assert team["time_to_target_s"] == pytest.approx(t_arrive, abs=1e-5)
    assert team["residual_speed_m_s"] == pytest.approx(0.01 / TAU, rel=5e-3)  # D/tau e^{-t/tau} at arrival
    assert team["final_position_error_m"] == pytest.approx(D * math.exp(-DURATION / TAU), rel=1e-6)
    assert team["max_lateral_deviation_m"] == pytest.approx(0.0, abs=1e-12)
    assert team["internal_force_fraction"] == pytest.approx(0.5)
    assert team["team_force_mean_n"] == pytest.approx(200.0)


def test_trainee_metrics(scripted: Path) -> None:
    r = grade(scripted, {"target": {"steady_from_s": RIPPLE_FROM}, "criteria": []})
    alice, bob = r["trainees"]["alice"], r["trainees"]["bob"]
    assert alice["source"] == bob["source"] == "WrenchOut"
    assert alice["samples"] == 1001
    assert bob["time_saturated_s"] == pytest.approx(1.0, abs=1e-9)  # 250 samples x 4 ms
    assert bob["time_force_saturated_s"] == pytest.approx(1.0, abs=1e-9)
    assert bob["time_torque_saturated_s"] == 0.0 and alice["time_saturated_s"] == 0.0
    assert alice["load_share"] == pytest.approx(0.75, abs=1e-3)
    assert bob["load_share"] == pytest.approx(0.25, abs=1e-3)
    assert alice["force_noise_n"] == pytest.approx(4.0, abs=1e-9)  # 62.5 Hz at 250 Hz: samples hit +-2 N
    assert bob["force_noise_n"] == 0.0
    assert alice["force_peak_n"] == pytest.approx(302.0)
    assert alice["torque_mean_nm"] == pytest.approx(3.0)
    assert alice["time_active_s"] == pytest.approx(DURATION + 0.004, abs=1e-9)


def test_energy_metrics_are_the_last_states_and_the_time_flagged(scripted: Path) -> None:
    """The coupling's energy in the report: the last SessionState's cumulative values, the time the
    coupling was flagged as generating energy (500 states of 1 ms), the lowest balance rate."""
    r = grade(scripted, {"criteria": []})
    alice, bob = r["trainees"]["alice"], r["trainees"]["bob"]
    assert alice["energy_to_payload_j"] == pytest.approx(300.0 * x_of(DURATION)) and alice["energy_from_payload_j"] == 0.0
    assert bob["energy_from_payload_j"] == pytest.approx(100.0 * x_of(DURATION)) and bob["energy_to_payload_j"] == 0.0
    assert bob["energy_from_hand_j"] == pytest.approx(100.0 * x_of(DURATION) + 1.0)
    assert bob["time_generating_energy_s"] == pytest.approx(0.5, abs=1e-9) and alice["time_generating_energy_s"] == 0.0
    assert bob["energy_balance_rate_min_w"] == -0.5 and alice["energy_balance_rate_min_w"] == pytest.approx(0.02)


def test_cli_target_overrides_config_and_rubric_scores(scripted: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rubric = tmp_path / "r.toml"
    rubric.write_text(
        'name = "t"\npass_score = 60\n[target]\ntolerance_m = 0.01\nhold_s = 0.2\n'
        '[[criteria]]\nmetric = "team.rise_time_s"\nmax = 1.0\nweight = 2\n'
        '[[criteria]]\nmetric = "trainees.*.time_saturated_s"\nmax = 0.5\nweight = 2\n'
        '[[criteria]]\nmetric = "team.final_position_error_m"\nmax = 0.001\n'
    )
    out = tmp_path / "out"
    code = cocarry_main(["grade", str(scripted), "--rubric", str(rubric), "--out", str(out), "--json", "--target", "1.5,-2.0,0.5"])
    assert code == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)  # exactly one JSON object on stdout
    assert "rise_time_s" in captured.err and "alice" in captured.err  # the table went to stderr
    assert report["target_source"] == "cli"
    rub = report["rubric"]
    verdicts = {c["metric"]: c["passed"] for c in rub["criteria"]}
    assert verdicts == {
        "team.rise_time_s": True,
        "trainees.alice.time_saturated_s": True,
        "trainees.bob.time_saturated_s": False,
        "team.final_position_error_m": True,
    }
    assert rub["score"] == pytest.approx(100 * (2 + 1 + 1) / 5)  # bob's half of weight 2 failed
    assert rub["passed"] is True
    assert Path(report["json"]).exists()
    assert [Path(p).name for p in report["plots"]] == ["scripted.payload.png", "scripted.wrench.png", "scripted.energy.png"]
    assert all(Path(p).stat().st_size > 10_000 for p in report["plots"])
    # --strict turns a failing rubric into exit 1
    strict = tmp_path / "strict.toml"
    strict.write_text('pass_score = 100\n[[criteria]]\nmetric = "trainees.*.time_saturated_s"\nmax = 0.5\n')
    assert cocarry_main(["grade", str(scripted), "--rubric", str(strict), "--no-plots", "--strict", "--out", str(out)]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_default_rubric_loads_and_unmeasured_criteria_are_left_out_of_the_score() -> None:
    rubric = load_rubric()
    assert rubric["name"] == "default" and len(rubric["criteria"]) >= 5
    assert rubric["source"].startswith("the packaged default")
    criteria = [{"metric": "team.time_to_target_s", "max": 5}, {"metric": "team.overshoot", "max": 0.2}]
    # nothing measured: no score, no pass, and each says why
    res = apply_rubric({"team": {"time_to_target_s": None}, "trainees": {}}, {"criteria": criteria})
    assert [c["status"] for c in res["criteria"]] == ["not measured", "not measured"]
    assert res["criteria"][1]["reason"].startswith("no such metric")
    assert res["score"] is None and not res["passed"] and res["not_measured"] == 2
    # one measured and met, one not measurable (its reason given by the report): 100 %, passed
    team = {"time_to_target_s": None, "overshoot": 0.1, "missing": {"time_to_target_s": ["not measured", "no target"]}}
    res = apply_rubric({"team": team, "trainees": {}}, {"criteria": criteria})
    assert res["criteria"][0]["status"] == "not measured" and res["criteria"][0]["reason"] == "no target"
    assert res["score"] == 100.0 and res["passed"] and res["measured"] == 1
    # a metric missing because the team failed it fails
    team["missing"]["time_to_target_s"] = ["failed", "the payload never arrived"]
    res = apply_rubric({"team": team, "trainees": {}}, {"criteria": criteria})
    assert res["criteria"][0]["status"] == "failed" and res["score"] == 50.0 and not res["passed"]


def test_bad_rubric_and_target_are_refused(scripted: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[[criteria]]\nmetric = "team.x"\n')
    with pytest.raises(ValueError, match="max/min/equals"):
        load_rubric(bad)
    assert cocarry_main(["grade", str(scripted), "--rubric", str(bad)]) == 2
    assert "max/min/equals" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cocarry_main(["grade", str(scripted), "--target", "1,2"])


def test_target_from_config_variants() -> None:
    assert target_from_config("[task]\ntarget = [1, 2, 3]\n") == [1.0, 2.0, 3.0]
    assert target_from_config("[payload.target]\nposition = [0, 0, 1]\n") == [0.0, 0.0, 1.0]
    assert target_from_config("[payload]\nmass = 3\n") is None
    assert target_from_config("not toml [") is None


def test_no_target_gives_nulls_not_crashes(tmp_path: Path) -> None:
    path = tmp_path / "nt.mcap"
    with SessionRecorder(path, "g1", "[payload]\n", foxglove=False) as rec:
        for k in range(50):
            st = pb.SessionState(session="g1", tick=k, sim_time=k * 0.01)
            st.payload_pose.orientation.w = 1.0
            rec.write("/out/g1/state", st, k)
            rec.write("/out/g1/carol/wrench", pb.WrenchOut(session="g1", trainee="carol", tick=k, sim_time=k * 0.01), k)
    r = grade(path)
    assert r["target_source"] is None
    carol = r["trainees"]["carol"]  # only in WrenchOuts: her coupling's energy is not known
    assert carol["energy_to_payload_j"] is None and carol["time_generating_energy_s"] is None
    assert "time_to_target_s" not in r["team"] and "no target" in r["team"]["note"]
    unmeasured = {c["metric"]: c["reason"] for c in r["rubric"]["criteria"] if c["status"] == "not measured"}
    assert "no target" in unmeasured["team.time_to_target_s"]
    assert r["target"]["position_m"] is None and r["rubric"]["not_measured"] >= 3


# ------------------------------------------------- damaged and unclosed files
def _chunks(path: Path) -> list[tuple[int, int]]:
    import struct

    data, pos, found = path.read_bytes(), 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            found.append((pos, length))
        if op == 0x02:
            break
        pos += 9 + length
    return found


def test_a_flipped_bit_is_reported_and_grading_exits_non_zero(scripted: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    chunks = _chunks(scripted)
    offset, length = chunks[len(chunks) // 2]
    data = bytearray(scripted.read_bytes())
    data[offset + 9 + length - 64] ^= 0x01
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    assert cocarry_main(["grade", str(bad), "--no-plots", "--out", str(tmp_path / "g"), "--json"]) == 1
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["recording"]["damaged"] is True
    assert any(f"@{offset}: corrupt_chunk" in i for i in doc["issues"])
    assert f"WARNING: the recording is damaged: 1 corrupt chunk(s), the first in flipped.mcap at byte {offset}" in out.err
    # the clean file: exit 0, nothing flagged
    assert cocarry_main(["grade", str(scripted), "--no-plots", "--out", str(tmp_path / "g2"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["recording"] == {"complete": True, "incomplete_parts": [], "damaged": False, "damage": [], "summary": ""}


def test_an_unclosed_file_is_graded_and_flagged(scripted: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(scripted.read_bytes()[: _chunks(scripted)[-2][0]])
    assert cocarry_main(["grade", str(cut), "--no-plots", "--out", str(tmp_path / "g"), "--json"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["recording"]["complete"] is False and doc["recording"]["damaged"] is False
    assert f"mcap recover {cut}" in doc["recording"]["summary"] and "was not closed" in out.err
    assert doc["team"]["duration_s"] < DURATION - 0.1  # what was flushed, graded


def test_a_file_that_is_not_a_recording_is_refused_by_name(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\0" * 500)
    assert cocarry_main(["grade", str(junk), "--no-plots", "--out", str(tmp_path / "g")]) == 2
    assert "NOT A RECORDING" in capsys.readouterr().err


# ------------------------------------------- the shipped scenarios, graded out of the box
@pytest.fixture(scope="module")
def demo_team(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cocarry.commands.demo import simulate_team

    return simulate_team(tmp_path_factory.mktemp("team") / "carry.mcap", seconds=8.0)  # the demo's scenario and team


@pytest.fixture(scope="module")
def poor_team(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cocarry.commands.demo import TEAM, TeamMember, simulate_team

    refuses = TeamMember("trainee2", (0.0,) * 6, 4.0, "holds still instead of carrying")
    return simulate_team(tmp_path_factory.mktemp("poor") / "poor.mcap", team=(TEAM[0], refuses), seconds=8.0)


def test_every_shipped_scenario_carries_a_task_with_a_target() -> None:
    from cocarry.commands.demo import scenario_path
    from cocarry.server.config import parse_session_toml, session_task

    names = sorted(p.stem for p in scenario_path().parent.glob("*.toml"))
    assert {"carry", "antagonism", "single", "team4", "real_robot"} <= set(names)
    for name in names:
        text = scenario_path(name).read_text()
        parse_session_toml(text)  # the [task] table is no physics key
        task = session_task(text)
        assert len(task["target"]["position"]) == 3 and task["description"], name


def test_the_demo_team_in_the_shipped_scenario_passes_the_default_rubric(demo_team: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cocarry_main(["grade", str(demo_team), "--no-plots", "--out", str(tmp_path), "--json", "--strict"]) == 0
    out = capsys.readouterr()
    report = json.loads(out.out)
    assert report["target"] == {"position_m": [0.5, 0.3, 0.0], "source": "task",
                                "described_as": "the scenario's [task] target, recorded with the session"}  # fmt: skip
    assert report["task"]["description"].startswith("carry the payload")
    rub = report["rubric"]
    assert rub["passed"] and rub["score"] >= 70 and rub["not_measured"] == 0, rub
    assert rub["source"].startswith("the packaged default")
    assert "target: [0.500, 0.300, 0.000] m, from the scenario's [task] target" in out.err
    assert "rubric default (the packaged default (recordings/rubrics/default.toml)): score" in out.err and ": PASS" in out.err
    # a realistic team: the payload arrives, nobody sits at a limit, and saturation fits inside the active time
    assert report["team"]["time_to_target_s"] < 8.0
    for name, tm in report["trainees"].items():
        assert tm["time_saturated_s"] <= tm["time_active_s"] and tm["saturated_fraction"] < 0.25, (name, tm)
        assert 0.3 < tm["load_share"] < 0.7


def test_a_poor_team_fails_with_the_reasons(poor_team: Path) -> None:
    report = grade(poor_team)
    rub = report["rubric"]
    assert not rub["passed"] and rub["score"] < 50, rub
    why = {c["metric"]: (c["status"], c["reason"]) for c in rub["criteria"]}
    assert why["team.time_to_target_s"][0] == "failed" and "never stayed within 0.05 m of the target" in why["team.time_to_target_s"][1]
    assert why["team.residual_speed_m_s"] == ("failed", "the payload never arrived")
    assert why["team.final_position_error_m"][0] == "failed" and "> max 0.05" in why["team.final_position_error_m"][1]
    assert why["trainees.trainee2.saturated_fraction"][0] == "failed"
    for tm in report["trainees"].values():
        assert tm["time_saturated_s"] <= tm["time_active_s"]


def test_the_server_records_the_scenarios_task_and_grade_uses_it(tmp_path: Path) -> None:
    from cocarry.commands.demo import scenario_path
    from cocarry.server.runtime import SessionSpec
    from tests.test_runtime import make_server, free_port, wait_until

    with make_server(free_port(), SessionSpec("rt", config_path=scenario_path("carry")), record_dir=tmp_path) as server:
        wait_until(lambda: server.core("rt").tick > 200, timeout=20, what="200 ticks")
        path = Path(server.status("rt").recording_path)
    report = grade(path)
    assert report["target"]["source"] == "task" and report["target"]["position_m"] == [0.5, 0.3, 0.0]
    # nobody joined: the payload never went anywhere (failed), and what needs trainees is not measured, saying why
    why = {c["metric"]: (c["status"], c["reason"]) for c in report["rubric"]["criteria"]}
    assert why["team.time_to_target_s"][0] == "failed" and not report["rubric"]["passed"]
    assert why["trainees.trainee1.saturated_fraction"] == ("not measured", "the trainee was never active")
    assert why["team.internal_force_fraction"] == ("not measured", "no force on the payload at all")
