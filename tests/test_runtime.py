"""TrainingServer over real Zenoh on free loopback ports (never 7447).

Also holds the small helpers test_bad_input.py and test_trainee_cli.py import.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cocarry.clients.sdk import TraineeClient
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import codec, frames, keys
from cocarry.server.config import default_config
from cocarry.recordings.recorder import open_recorder
from cocarry.server.runtime import ServerConfig, SessionConflictError, SessionSpec, TrainingServer
from cocarry.server.config import CoreParams, parse_session_toml, session_toml

REPO = Path(__file__).resolve().parents[1]
COCARRY = [sys.executable, "-m", "cocarry.commands.cli"]


# ---- helpers (imported by the other runtime test modules) ------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def wait_until(predicate: Callable[[], object], timeout: float = 10.0, what: str = "condition", interval: float = 0.02) -> object:
    """Poll ``predicate`` until truthy (returns its value) or fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def fast_session_toml(n_trainees: int = 2, **params: object) -> str:
    """Default physics with short timeouts, so tests see releases within a fraction of a second."""
    base = {"release_timeout_s": 0.3, "stale_after_s": 0.03}
    base.update(params)
    return session_toml(default_config(n_trainees=n_trainees), CoreParams(**base))


def zenoh_client(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint(port)}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def query(z: zenoh.Session, key: str, reply_type: type, payload: bytes | None = None, timeout: float = 2.0):
    for reply in z.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            msg = codec.decode(reply_type, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
            assert not isinstance(msg, codec.Rejection), msg
            return msg
    return None


def status_of(z: zenoh.Session, session: str) -> pb.Status | None:
    return query(z, keys.status_key(session), pb.Status)


def trainee_report(status: pb.Status, trainee: str) -> pb.TraineeStatusReport:
    return next(t for t in status.trainees if t.trainee == trainee)


def rejected(report_or_status, reason: str) -> int:
    return sum(r.count for r in report_or_status.rejected if r.reason == reason)


class PoseSender:
    """A background 90 Hz VR trainee holding its proxy pose (the 'other trainee' of the bad-input tests)."""

    def __init__(self, z: zenoh.Session, session: str, trainee: str, T: np.ndarray, rate_hz: float = 90.0) -> None:
        self.z, self.session, self.trainee, self.T, self.period = z, session, trainee, T, 1.0 / rate_hz
        self.seq = 0
        self.answers: list[pb.WrenchOut] = []
        self._stop = threading.Event()
        self._pub = z.declare_publisher(keys.handle_key(session, trainee), express=True)
        self._sub = z.declare_subscriber(keys.wrench_key(session, trainee), self._on_wrench)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_wrench(self, sample: zenoh.Sample) -> None:
        self.answers.append(pb.WrenchOut.FromString(sample.payload.to_bytes()))

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.seq += 1
            msg = pb.HandlePose(
                schema_version=1, session=self.session, trainee=self.trainee, seq=self.seq,
                client_time_ns=time.time_ns(), pose=frames.matrix_to_pose(self.T), tracking_valid=True,
            )
            self._pub.put(msg.SerializeToString())

    def __enter__(self) -> "PoseSender":
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._sub.undeclare()
        self._pub.undeclare()


def handle_pose(session: str, trainee: str, seq: int, T: np.ndarray, **fields: object) -> pb.HandlePose:
    msg = pb.HandlePose(
        schema_version=1, session=session, trainee=trainee, seq=seq, client_time_ns=time.time_ns(),
        pose=frames.matrix_to_pose(T), tracking_valid=True,
    )
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def initial_proxy(n_trainees: int, i: int) -> np.ndarray:
    from cocarry.server.physics import SessionModel

    return SessionModel(default_config(n_trainees=n_trainees)).initial_state().proxy_T[i].copy()


# ---- fixtures ---------------------------------------------------------------------
@pytest.fixture
def port() -> int:
    return free_port()


def make_server(port: int, *specs: SessionSpec, **kwargs: object) -> TrainingServer:
    specs = specs or (SessionSpec("rt", config_toml=fast_session_toml()),)
    return TrainingServer(ServerConfig(sessions=specs, listen=(endpoint(port),), server_id=f"test-{port}", **kwargs), open_recorder=open_recorder)


# ---- tests --------------------------------------------------------------------------
def test_pose_in_wrench_out_state_and_status(port):
    with make_server(port) as server:
        with TraineeClient("rt", "trainee1", [endpoint(port)]) as client:
            reply = client.join(timeout=3.0)
            assert reply.accepted
            assert parse_session_toml(reply.config_toml)[1].release_timeout_s == 0.3
            state = client.wait_for_state(timeout=3.0)
            T = frames.pose_to_matrix(client.my_state(state).proxy)
            for k in range(45):  # 0.5 s at 90 Hz, moving 2 cm
                client.publish_pose(frames.position_quaternion_to_matrix(T[:3, 3] + [0.0005 * k, 0, 0], [1, 0, 0, 0]))
                time.sleep(1 / 90)
            answer = client.wait_for_wrench(timeout=2.0, answering_seq=45)
            assert answer.trainee == "trainee1" and answer.server_time_ns > 0 and answer.status == pb.TRAINEE_STATUS_ACTIVE
            assert client.round_trips_ns, "no WrenchOut answered a pose"
            mine = wait_until(lambda: (s := client.my_state()) is not None and s.last_seq == 45 and s, what="state with seq 45")
            assert mine.status in (pb.TRAINEE_STATUS_ACTIVE, pb.TRAINEE_STATUS_STALE)
            status_a = client.query_status()
            time.sleep(0.5)
            status_b = client.query_status()
    report = trainee_report(status_a, "trainee1")
    assert status_a.server_id == f"test-{port}" and report.accepted == 45
    assert report.receive_rate_hz > 30.0 and report.latency_ms > 0.0
    assert status_b.tick - status_a.tick > 25  # the loop keeps ticking between queries (margin: shared CPU)
    assert status_a.tick_rate_hz > 0.0
    assert trainee_report(status_a, "trainee2").status == pb.TRAINEE_STATUS_WAITING


def test_config_and_control_queryables(port):
    with make_server(port):
        z = zenoh_client(port)
        try:
            cfg_reply = query(z, keys.config_key("rt"), pb.JoinReply)
            assert cfg_reply.accepted and parse_session_toml(cfg_reply.config_toml)[0].trainee_names == ("trainee1", "trainee2")
            # what a Join asking no rate is granted
            assert cfg_reply.wrench_every_ticks == parse_session_toml(cfg_reply.config_toml)[1].wrench_every_ticks

            def command(**action: object) -> pb.CommandReply:
                cmd = pb.Command(schema_version=1, session="rt", **action)
                return query(z, keys.control_key("rt"), pb.CommandReply, payload=cmd.SerializeToString())

            assert command(pause=True).ok
            assert wait_until(lambda: status_of(z, "rt").paused, what="paused status")
            bad = command(set_parameter=pb.SetParameter(key="sensor.nope", value=1.0))
            assert not bad.ok and "sensor.nope" in bad.message
            assert command(set_parameter=pb.SetParameter(key="sensor.dt1", value=0.04)).ok
            cfg_after = parse_session_toml(query(z, keys.config_key("rt"), pb.JoinReply).config_toml)[0]
            assert cfg_after.sensor.dt1 == 0.04
            assert command(resume=True).ok and not status_of(z, "rt").paused
            garbage = query(z, keys.control_key("rt"), pb.CommandReply, payload=b"\xff\xff\xff")
            assert not garbage.ok
            assert rejected(status_of(z, "rt"), "ERROR_BAD_COMMAND") >= 1
        finally:
            z.close()


def test_two_sessions_in_one_process_are_independent(port):
    specs = (SessionSpec("alpha", config_toml=fast_session_toml()), SessionSpec("beta", config_toml=fast_session_toml(n_trainees=1)))
    with make_server(port, *specs) as server:
        z = zenoh_client(port)
        try:
            T = initial_proxy(2, 0)
            with PoseSender(z, "alpha", "trainee1", T) as sender:
                wait_until(lambda: trainee_report(status_of(z, "alpha"), "trainee1").accepted > 10, what="alpha accepted poses")
            beta = status_of(z, "beta")
            assert [t.trainee for t in beta.trainees] == ["trainee1"]
            assert trainee_report(beta, "trainee1").accepted == 0
            assert sender.answers and all(w.session == "alpha" for w in sender.answers)
            assert set(server.session_names) == {"alpha", "beta"}
        finally:
            z.close()


def test_second_server_for_the_same_session_is_refused(port):
    with make_server(port):
        other = TrainingServer(
            ServerConfig(
                sessions=(SessionSpec("rt"),), listen=(endpoint(free_port()),), connect=(endpoint(port),), server_id="intruder"
            )
        )
        with pytest.raises(SessionConflictError, match=rf"already served.*@servers/test-{port}/rt"):
            other.start()
        other.stop()
        # a different session next to it is fine
        neighbour = TrainingServer(
            ServerConfig(sessions=(SessionSpec("other"),), listen=(endpoint(free_port()),), connect=(endpoint(port),), server_id="neighbour")
        )
        with neighbour:
            z = zenoh_client(port)
            try:
                assert wait_until(lambda: status_of(z, "other"), what="neighbour status via the first server").server_id == "neighbour"
            finally:
                z.close()


def test_presence_is_tracked(port):
    with make_server(port) as server:
        with TraineeClient("rt", "trainee2", [endpoint(port)]):
            wait_until(lambda: "trainee2" in server.presence("rt"), what="presence token seen")
        wait_until(lambda: "trainee2" not in server.presence("rt"), what="presence token gone")


def test_live_recording_replays_bit_for_bit(port, tmp_path):
    from cocarry.recordings.replay import replay

    with make_server(port, record_dir=tmp_path, checkpoint_interval_s=0.1) as server:
        with TraineeClient("rt", "trainee1", [endpoint(port)]) as client:
            client.join(timeout=3.0)
            T = frames.pose_to_matrix(client.my_state(client.wait_for_state(timeout=3.0)).proxy)
            for k in range(40):
                client.publish_pose(frames.position_quaternion_to_matrix(T[:3, 3] + [0, 0.001 * k, 0], [1, 0, 0, 0]))
                time.sleep(1 / 90)
            client.publish_raw(b"\x00junk")  # a rejected input is part of the recording too
            client.set_parameter("trainees.0.force_limit", 300.0)
            client.wait_for_wrench(timeout=2.0)
        path = Path(server.status("rt").recording_path)
    files = list(tmp_path.glob("rt-*.mcap"))
    assert files == [path]
    result = replay(path)
    assert result.ok, result.to_dict()
    assert result.inputs >= 42 and result.outputs_compared > 100 and result.mismatches == 0
    assert result.checkpoints_verified >= 5  # the live core's states, every 0.1 s, reproduced exactly
    halves = replay(path, jobs=2)  # cut at a checkpoint, the halves replayed side by side
    assert halves.ok and len(halves.segments) == 2, halves.to_dict()
    assert (halves.inputs, halves.outputs_compared, halves.checkpoints_verified) == (
        result.inputs, result.outputs_compared, result.checkpoints_verified)  # fmt: skip


def test_serve_subprocess_sigterm_exits_zero_and_closes_recording(port, tmp_path):
    config = tmp_path / "s.toml"
    config.write_text(fast_session_toml())
    proc = subprocess.Popen(
        [*COCARRY, "serve", "--listen", endpoint(port), "--session", f"sub={config}", "--record", str(tmp_path / "rec")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )
    try:
        z = zenoh_client_retry(port)
        try:
            assert wait_until(lambda: status_of(z, "sub"), timeout=20.0, what="server status").session == "sub"
        finally:
            z.close()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped" in err and "recording closed" in err
    from cocarry.recordings.reader import Recording

    (recording,) = (tmp_path / "rec").glob("sub-*.mcap")
    assert Recording(recording).session == "sub"


def zenoh_client_retry(port: int, timeout: float = 20.0) -> zenoh.Session:
    """A client session, retrying while the server subprocess is still starting."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh_client(port)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def test_serve_help_answers():
    out = subprocess.run([*COCARRY, "serve", "--help"], capture_output=True, text=True, timeout=60, env={**os.environ})
    assert out.returncode == 0
    for flag in ("--listen", "--connect", "--zenoh-config", "--session", "--record", "--no-record", "--duration"):
        assert flag in out.stdout


def test_serve_refuses_a_bad_session_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[payload]\nmass = -3\n")
    out = subprocess.run(
        [*COCARRY, "serve", "--listen", endpoint(free_port()), "--session", f"x={bad}", "--no-record", "--duration", "1"],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 2 and "bad.toml" in out.stderr


def test_serve_checkpoint_interval_is_checked_where_the_config_loads():
    import argparse

    from cocarry.commands import serve_cli

    parser = argparse.ArgumentParser()
    serve_cli.configure_parser(parser)
    assert serve_cli.build_server_config(parser.parse_args(["--checkpoint-interval", "0.25"])).checkpoint_interval_s == 0.25
    with pytest.raises(ValueError, match="checkpoint_interval_s"):
        serve_cli.build_server_config(parser.parse_args(["--checkpoint-interval", "0"]))


def test_demo_runs_server_and_both_trainees(tmp_path):
    port = free_port()
    out = subprocess.run(
        [*COCARRY, "demo", "--listen", endpoint(port), "--duration", "4", "--no-dashboard", "--record", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    import json

    summary = json.loads(out.stdout)
    assert set(summary["trainees"]) == {"trainee1", "trainee2"}
    for name, t in summary["trainees"].items():
        assert t["accepted"] > 20, (name, t)
    assert summary["ticks"] > 1000 and summary["recording"].startswith(str(tmp_path))
    assert "cocarry demo: trainee1: leads" in out.stderr and "cocarry demo: trainee2: follows" in out.stderr


def test_zenoh_config_file_is_used(tmp_path):
    port = free_port()
    conf = tmp_path / "zenoh.json5"
    conf.write_text(
        '{ mode: "peer", listen: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }\n' % endpoint(port)
    )
    server = TrainingServer(ServerConfig(sessions=(SessionSpec("zc"),), zenoh_config=conf, server_id="zc-test"))
    with server:
        z = zenoh_client(port)
        try:
            assert wait_until(lambda: status_of(z, "zc"), what="status through the configured endpoint").server_id == "zc-test"
        finally:
            z.close()
    with pytest.raises(ValueError, match="zenoh config"):
        ServerConfig(zenoh_config=tmp_path / "missing.json5").zenoh()


def test_start_and_stop_recording_commands(port, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # on-demand recordings go to out/recordings under the working directory
    with make_server(port) as server:
        with TraineeClient("rt", "trainee1", [endpoint(port)], role=pb.ROLE_INSTRUCTOR) as instructor:
            assert not instructor.query_status().recording
            assert instructor.start_recording().ok
            started = wait_until(lambda: (st := instructor.query_status()).recording and st, what="recording on")
            path = Path(started.recording_path)
            assert path.parent == Path("out/recordings") and "-t" in path.name
            assert wait_until(lambda: instructor.wait_for_state(1.0).recording, what="state says recording")
            time.sleep(0.3)  # some recorded ticks
            assert instructor.stop_recording().ok
            wait_until(lambda: not instructor.query_status().recording, what="recording off")
    from cocarry.recordings.reader import Recording

    assert Recording(tmp_path / path).session == "rt"
    from cocarry.recordings.replay import replay

    # started mid-session: exact from the checkpoint the recording opens with
    wait_until(lambda: Recording(tmp_path / path).last_stats is not None, what="recording closed")
    late = replay(tmp_path / path)
    assert late.ok and late.first_tick > 0 and late.outputs_compared > 10, late.to_dict()
    assert any("first checkpoint" in note for note in late.notes)


def test_outputs_no_one_hears_and_nothing_records_are_not_built(port):
    """SessionStates and WrenchOuts go only to those who subscribe (Zenoh's matching status): with no
    subscriber and no recording the server builds none of them; a subscriber gets them at once, and when it
    leaves they stop again."""
    with make_server(port) as server:
        srt = server._runtime("rt")
        assert srt.recorder is None
        wait_until(lambda: srt.unheard > 200, what="outputs the server did not build")
        assert srt.published == 0  # not one WrenchOut or SessionState built for nobody
        z = zenoh_client(port)
        try:
            states: list[bytes] = []
            sub = z.declare_subscriber(keys.state_key("rt"), lambda s: states.append(s.payload.to_bytes()))
            wait_until(lambda: len(states) >= 3, what="SessionStates once someone subscribes")
            assert pb.SessionState.FromString(states[-1]).session == "rt"
            assert srt.heard[keys.state_key("rt")] and not srt.heard[keys.wrench_key("rt", "trainee1")]
            sub.undeclare()
            wait_until(lambda: not srt.heard[keys.state_key("rt")], what="the state publisher to see its subscriber leave")
            unheard = srt.unheard  # (a pass already under way when it flipped may still build one: let it end)
            wait_until(lambda: srt.unheard > unheard + 50, what="outputs not built again")
            built, unheard = srt.published, srt.unheard
            wait_until(lambda: srt.unheard > unheard + 100, what="more outputs not built")
            assert srt.published == built
        finally:
            z.close()


def test_a_quiet_session_does_not_hold_up_a_busy_one(port):
    """Two sessions in one server; the physics thread visits only the sessions due or touched. A pose to one
    is answered and a Command to the other is served while the other side stays idle, and both keep their
    1 kHz clocks (ticks counted by the server, no wall-clock assertion)."""
    specs = (SessionSpec("rt", config_toml=fast_session_toml()), SessionSpec("quiet", config_toml=fast_session_toml()))
    with make_server(port, *specs) as server:
        with TraineeClient("rt", "trainee1", [endpoint(port)]) as client:
            assert client.join(timeout=3.0).accepted
            T = initial_proxy(2, 0)
            for k in range(1, 31):
                client.publish_pose(T)
                client.wait_for_wrench(timeout=5.0, answering_seq=k)  # each pose answered before the next
            z = zenoh_client(port)
            try:
                cmd = pb.Command(schema_version=1, session="quiet", pause=True)
                assert query(z, keys.control_key("quiet"), pb.CommandReply, payload=cmd.SerializeToString()).ok
                assert wait_until(lambda: status_of(z, "quiet").paused, what="the quiet session paused")
            finally:
                z.close()
        ticks = {name: server.core(name).tick for name in ("rt", "quiet")}
        wait_until(lambda: all(server.core(n).tick > ticks[n] + 100 for n in ticks), what="both sessions ticking on")


@pytest.mark.parametrize("batch_ms", [0.0, -1.0, 25.0, math.nan])
def test_a_batch_period_out_of_range_is_refused_naming_the_bound(batch_ms: float):
    with pytest.raises(ValueError, match=r"batch_ms \(--batch-ms\) must be within \(0, 20\] ms"):
        ServerConfig(sessions=(SessionSpec("rt"),), batch_ms=batch_ms)
