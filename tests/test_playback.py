"""Playback of a recording into the dashboard over real Zenoh: 1× or faster, pause, seek."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import keys
from cocarry.commands.bench_replay import synthesize_recording
from cocarry.recordings.playback import PlaybackConfig, Player


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("playback") / "lesson.mcap"
    synthesize_recording(path, seconds=3.0, session="lesson", events=False)
    return path


class Watcher:
    """A plain Zenoh client keeping the latest SessionState of a session."""

    def __init__(self, endpoint: str, session: str):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.z = zenoh.open(conf)
        self.session = session
        self.latest: pb.SessionState | None = None
        self.count = 0
        self._lock = threading.Lock()
        self.sub = self.z.declare_subscriber(keys.state_key(session), self._on)

    def _on(self, sample) -> None:
        st = pb.SessionState()
        st.ParseFromString(sample.payload.to_bytes())
        with self._lock:
            self.latest, self.count = st, self.count + 1

    def sim_time(self, timeout: float = 5.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.latest is not None:
                    return self.latest.sim_time
            time.sleep(0.02)
        raise AssertionError("no SessionState from the player")

    def command(self, cmd: pb.Command) -> pb.CommandReply:
        cmd.schema_version = keys.SCHEMA_VERSION
        cmd.session = self.session
        for reply in self.z.get(keys.control_key(self.session), payload=cmd.SerializeToString(), timeout=5.0):
            out = pb.CommandReply()
            out.ParseFromString(reply.ok.payload.to_bytes())
            return out
        raise AssertionError("no reply from the control queryable")

    def close(self) -> None:
        self.sub.undeclare()
        self.z.close()


def test_player_plays_pauses_seeks_and_refuses_steering(recording):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Player(PlaybackConfig(recording, listen=(endpoint,), speed=4.0)) as player:
        assert player.session == "lesson-playback" and player.duration > 2.5
        w = Watcher(endpoint, player.session)
        try:
            t0 = w.sim_time()
            time.sleep(0.4)
            assert w.sim_time() - t0 > 0.4  # faster than real time (4×): well over 0.4 s in 0.4 s
            assert w.command(pb.Command(pause=True)).ok
            time.sleep(0.1)
            paused_at = w.sim_time()
            time.sleep(0.3)
            assert w.sim_time() == paused_at
            reply = w.command(pb.Command(set_parameter=pb.SetParameter(key="playback.time", value=0.5)))
            assert reply.ok, reply.message
            time.sleep(0.2)
            assert abs(w.sim_time() - 0.5) < 0.05
            refused = w.command(pb.Command(set_parameter=pb.SetParameter(key="sensor.dt1", value=0.04)))
            assert not refused.ok and "recording" in refused.message
            status = None
            for r in w.z.get(keys.status_key(player.session), timeout=5.0):
                status = pb.Status()
                status.ParseFromString(r.ok.payload.to_bytes())
            assert status is not None and status.paused and status.recording_path == str(recording)
        finally:
            w.close()


def test_dashboard_shows_a_played_back_recording(recording):
    from cocarry.web.dashboard import Dashboard

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Player(PlaybackConfig(recording, listen=(endpoint,), speed=2.0)) as player:
        with Dashboard(connect=[endpoint], port=0) as dash:
            deadline = time.monotonic() + 20
            while player.session not in dash.sessions and time.monotonic() < deadline:
                time.sleep(0.1)
            assert player.session in dash.sessions  # discovered through the player's server token
            reply = dash.pause()
            while not reply.ok and "no session selected" in reply.message and time.monotonic() < deadline:
                time.sleep(0.1)  # discovered, not yet picked by the session picker
                reply = dash.pause()
            assert reply.ok, reply.message
            assert player.paused


def test_playback_cli_prints_one_json_object(recording):
    port = free_port()
    out = subprocess.run(
        [sys.executable, "-m", "cocarry.commands.cli", "playback", str(recording), "--listen", f"tcp/127.0.0.1:{port}",
         "--speed", "8", "--duration", "1", "--json"],
        capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["session"] == "lesson-playback" and summary["states_published"] > 10
    missing = subprocess.run([sys.executable, "-m", "cocarry.commands.cli", "playback", "/nonexistent.mcap"],
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "does not exist" in missing.stderr


def test_dashboard_shows_a_playback_read_only_with_a_time_slider(recording):
    """The dashboard recognises a player (its Status attachment), hides every live control and drives the
    player through its own: time slider, play / pause, speed (the GUI handles a click or drag sets)."""
    from cocarry.web.dashboard import Dashboard

    from test_dashboard import wait_until

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Player(PlaybackConfig(recording, listen=(endpoint,), speed=1.0, loop=True)) as player, \
            Dashboard(connect=[endpoint], port=0) as dash:
        wait_until(lambda: dash.playback_info(player.session) is not None, "the dashboard to read the player's description")
        info = dash.playback_info(player.session)
        assert info["file"] == recording.name and info["start"] == player.times[0] and info["end"] == player.times[-1]
        pc = dash.playback_controls
        wait_until(lambda: pc.folder.visible and not any(f.visible for f in dash._live_folders)
                   and dash._view is not None and not dash._view.limits_folder.visible,
                   "the playback panel shown instead of the session's controls")
        wait_until(lambda: math.isclose(pc.time.max, math.ceil((player.duration - 1e-9) / 0.01) * 0.01), "the slider to span the recording")
        pc.pause.value = True  # what a click does
        wait_until(lambda: player.paused, "the player to pause")
        pc.time.value = 1.0
        wait_until(lambda: abs(player.position - (player.times[0] + 1.0)) < 1e-6, "the player to seek 1 s in")
        wait_until(lambda: (s := dash.latest_state(player.session)) is not None and abs(s.sim_time - player.position) < 0.02,
                   "the state at the seek point to reach the dashboard")
        assert player.paused
        pc.speed.value = "4×"
        wait_until(lambda: player.describe()["speed"] == 4.0, "the player to run at 4×")
        pc.play.value = True
        wait_until(lambda: not player.paused and player.position > player.times[0] + 1.1, "the playback to run on")
        wait_until(lambda: "playing" in pc.text.content and "4×" in pc.text.content, "the panel to say it plays at 4×")
        # The recording cannot be steered: a live session's command is refused by the player.
        refused = dash.kick((10.0, 0, 0, 0, 0, 0), 0.1)
        assert not refused.ok and "recording" in refused.message


def test_player_refuses_bad_seeks_and_speeds(recording):
    with Player(PlaybackConfig(recording, listen=(f"tcp/127.0.0.1:{free_port()}",))) as player:
        for key, value in (("playback.time", float("nan")), ("playback.speed", 0.0), ("playback.speed", 1e9)):
            reply = player.command(pb.Command(set_parameter=pb.SetParameter(key=key, value=value)))
            assert not reply.ok, (key, value)
        player.seek(player.times[-1])
        assert player.command(pb.Command(resume=True)).ok
        assert player.position < player.times[-1], "resume at the end of a non-looping playback starts it again"
