"""Dashboard against a server over real Zenoh (no browser): discovery, scene, commands.

The dashboard is only ever a protocol client, so these tests talk to it the
way an instructor would (its GUI handles) and check the effect on the server
through the server's own queryables.
"""

from __future__ import annotations

import contextlib
import math
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import viser.transforms as vtf
import zenoh

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import keys
from cocarry.server.config import SessionConfig, default_config
from cocarry.recordings.recorder import open_recorder
from cocarry.server.runtime import ServerConfig, SessionSpec, TrainingServer
from cocarry.server.config import default_session_toml, parse_session_toml
from cocarry.web.dashboard import (
    _History, FORCE_ARROW_M_AT_LIMIT, SATURATED_RGB, TRAINEE_PALETTE, Dashboard, SessionInfo, energy_text, saturation_text,
)  # fmt: skip

SESSION = "dashtest"


# ---- helpers shared with test_dashboard_browser.py ------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def wait_until(predicate: Callable[[], object], what: str, timeout_s: float = 30.0, poll_s: float = 0.05,
               details: Callable[[], str] | None = None) -> object:
    """Poll ``predicate`` until truthy; fail naming ``what`` (a deadline, not a timing assertion) and, if given,
    ``details()`` (what was last seen)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        # An array (e.g. a screenshot) counts as ready; anything else by its truth value.
        if isinstance(value, np.ndarray) or value:
            return value
        time.sleep(poll_s)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}" + (f"; {details()}" if details else ""))


def query(z: zenoh.Session, key: str, message_type, payload: bytes | None = None, timeout_s: float = 2.0):
    """One reply of a queryable, decoded, or None."""
    for reply in z.get(key, payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            out = message_type()
            out.ParseFromString(reply.ok.payload.to_bytes())
            return out
    return None


def server_status(z: zenoh.Session, session: str = SESSION) -> pb.Status | None:
    return query(z, keys.status_key(session), pb.Status)


def server_config(z: zenoh.Session, session: str = SESSION) -> SessionConfig | None:
    reply = query(z, keys.config_key(session), pb.JoinReply)
    return None if reply is None else parse_session_toml(reply.config_toml)[0]


SERVER_ID = "dashtest-server"


@contextlib.contextmanager
def running_server(session: str = SESSION, n_trainees: int = 2, record_dir: Path | None = None) -> Iterator[str]:
    """The real TrainingServer for ``session`` on a free loopback port; yields its Zenoh endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = ServerConfig(
        sessions=(SessionSpec(session, n_trainees=n_trainees),),
        listen=(endpoint,),
        server_id=SERVER_ID,
        record_dir=record_dir,
    )
    with TrainingServer(config, open_recorder=open_recorder):
        yield endpoint


Pose = tuple[np.ndarray, np.ndarray]  # (quaternion wxyz, position), station frame


class HandleDriver:
    """Scripted VR trainees: publish each trainee's HandlePose at ~90 Hz.

    ``poses`` maps trainee -> f(t) with t the seconds since the current script
    began; ``script(new_poses)`` switches scripts without restarting the
    sequence numbers (a restart would be refused as stale by the server).
    """

    def __init__(self, z: zenoh.Session, session: str, poses: dict[str, Callable[[float], Pose]]) -> None:
        self.z, self.session = z, session
        self.publishers = {name: z.declare_publisher(keys.handle_key(session, name)) for name in poses}
        self.script(poses)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def script(self, poses: dict[str, Callable[[float], Pose]]) -> None:
        self._script = (dict(poses), time.monotonic())

    def __enter__(self) -> "HandleDriver":
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.thread.join()

    def _loop(self) -> None:
        seq = 0
        while not self._stop.wait(1 / 90):
            seq += 1
            poses, began = self._script
            now = time.monotonic() - began
            for name, pose in poses.items():
                q, p = pose(now)
                msg = pb.HandlePose(schema_version=1, session=self.session, trainee=name, seq=seq,
                                    client_time_ns=time.time_ns(), tracking_valid=True)
                msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
                msg.pose.orientation.w, msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z = (float(v) for v in q)
                self.publishers[name].put(msg.SerializeToString())


def _ramp(start: Pose, offset_m: np.ndarray, offset_rad: np.ndarray, ramp_s: float) -> Callable[[float], Pose]:
    """A handle moving smoothly from ``start`` by the given offsets (no sample is a pose jump)."""
    q0, p0 = start

    def pose(t: float) -> Pose:
        s = min(1.0, t / ramp_s)
        return (vtf.SO3(q0) @ vtf.SO3.exp(offset_rad * s)).wxyz, p0 + offset_m * s

    return pose


def proxy_start_poses(cfg: SessionConfig) -> list[Pose]:
    """Each trainee's proxy pose at the payload's initial pose (where its handle starts)."""
    T_payload = cfg.payload.initial_pose.matrix()
    out = []
    for t in cfg.trainees:
        T = T_payload @ t.proxy.matrix()
        out.append((vtf.SO3.from_matrix(T[:3, :3]).wxyz, T[:3, 3].copy()))
    return out


def gentle_pull_m(cfg: SessionConfig, share: float = 0.5) -> float:
    """Handle offset (m, along -x) that loads each trainee to ``share`` of trainee 2's force limit.

    At rest the payload settles halfway, so each sensor sees K·offset/2 with
    K = M/(2·dt1·dt2) the sensors' stiffness.
    """
    return -2.0 * share * cfg.trainees[1].force_limit / cfg.stiffness


def gentle_poses(cfg: SessionConfig, push_m: float | None = None) -> dict[str, Callable[[float], Pose]]:
    """Trainee 1 moves its handle along x (well inside every limit), trainee 2 holds still.

    The default pulls trainee 1 outwards (-x), so both trainees' forces point
    away from the payload and their arrows are in plain view.
    """
    push_m = gentle_pull_m(cfg) if push_m is None else push_m
    start = proxy_start_poses(cfg)
    zero = np.zeros(3)
    return {
        cfg.trainees[0].name: _ramp(start[0], np.array([push_m, 0.0, 0.0]), zero, 0.5),
        cfg.trainees[1].name: _ramp(start[1], zero, zero, 1.0),
    }


def antagonism_poses(cfg: SessionConfig, ramp_s: float = 1.5, from_push_m: float = 0.0) -> dict[str, Callable[[float], Pose]]:
    """Paper §4 antagonism: trainee 1 ramps to +0.4 m / +0.4 rad, trainee 2 holds its start pose."""
    start = proxy_start_poses(cfg)
    q1, p1 = start[0]
    begin = (q1, p1 + np.array([from_push_m, 0.0, 0.0]))
    target = np.full(3, 0.4) - np.array([from_push_m, 0.0, 0.0])
    zero = np.zeros(3)
    return {
        cfg.trainees[0].name: _ramp(begin, target, np.full(3, 0.4), ramp_s),
        cfg.trainees[1].name: _ramp(start[1], zero, zero, 1.0),
    }


@dataclass
class Attached:
    dash: Dashboard
    z: zenoh.Session
    endpoint: str


@contextlib.contextmanager
def attached_dashboard(session: str = SESSION) -> Iterator[Attached]:
    with running_server(session) as endpoint, zenoh_client(endpoint) as z, Dashboard(connect=[endpoint], port=0) as dash:
        wait_until(lambda: dash.node("trainee2/force") is not None, "the dashboard to build the session's scene")
        yield Attached(dash, z, endpoint)


# ---- tests ------------------------------------------------------------------------------


def test_pure_helpers() -> None:
    assert saturation_text(pb.SATURATION_FORCE_Z | pb.SATURATION_TORQUE_Y) == "Fz τy"
    assert "generating" not in energy_text(pb.TraineeState(energy_to_payload_j=2.0, energy_balance_rate_w=-0.005))
    assert "generating energy</b>" in energy_text(pb.TraineeState(energy_balance_rate_w=-0.02, generating_energy=True))
    assert energy_text(None) == "**energy** –"
    assert SATURATED_RGB not in TRAINEE_PALETTE
    # Red must stay unambiguous: no trainee colour is red-dominant.
    assert all(not (r > 150 and g < 100 and b < 100) for r, g, b in TRAINEE_PALETTE)
    info = SessionInfo.from_toml("s", default_session_toml(n_trainees=3).replace(f"dt1 = {default_config().sensor.dt1}", "dt1 = 0.03"))
    assert info.payload_size == default_config().payload.size
    assert [t.name for t in info.trainees] == ["trainee1", "trainee2", "trainee3"]
    assert info.parameters["sensor.dt1"] == 0.03
    assert info.parameters["trainees.1.force_limit"] == 200.0
    with pytest.raises(ValueError):
        SessionInfo.from_toml("s", "not = [valid")
    with pytest.raises(ValueError, match="session"):
        Dashboard(session="bad/name")
    with pytest.raises(ValueError, match="update_hz"):
        Dashboard(update_hz=240)


def test_history_ring_windows_and_restarts_on_reset() -> None:
    history = _History(n_trainees=2, capacity=50)
    for tick in range(1, 81):  # more samples than the ring holds
        state = pb.SessionState(tick=tick, sim_time=tick * 0.01)
        state.team_wrench.force.x = 3.0
        state.internal_wrench.torque.z = 4.0
        history.append(state, np.full((2, 6), tick), np.zeros(6), np.full((2, 3), -tick))
    history.append(pb.SessionState(tick=80, sim_time=0.8), np.zeros((2, 6)), np.zeros(6))  # same tick: ignored
    assert history.n == 50
    idx = history.window(seconds=0.205, max_points=100)
    assert np.allclose(history.time[idx], np.arange(60, 81) * 0.01)  # chronological, the last 0.2 s
    assert np.allclose(history.wrench[idx, 1, 0], np.arange(60, 81))
    assert np.allclose(history.team[idx[-1]], (3.0, 0.0, 0.0, 4.0))
    assert np.allclose(history.energy[idx, 0, 2], -np.arange(60, 81))
    assert len(history.window(seconds=10.0, max_points=7)) == 7  # decimated
    history.append(pb.SessionState(tick=1, sim_time=0.001), np.zeros((2, 6)), np.zeros(6))  # a reset
    assert history.n == 1 and history.window(1.0, 10) is None


def test_session_picker_lists_and_switches_sessions() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = ServerConfig(
        sessions=(SessionSpec("alpha", n_trainees=2), SessionSpec("beta", n_trainees=3)),
        listen=(endpoint,),
        server_id=SERVER_ID,
    )
    with TrainingServer(config, open_recorder=open_recorder), Dashboard(connect=[endpoint], port=0, session="beta") as dash:
        wait_until(lambda: dash.node("trainee3/force") is not None, "the dashboard to show session beta (3 trainees)")
        assert dash.selected_session == "beta"
        wait_until(lambda: dash.sessions == ("alpha", "beta"), "both sessions in the picker")
        wait_until(lambda: tuple(dash.controls.session.options) == ("alpha", "beta"), "the dropdown to list both")
        dash.controls.session.value = "alpha"  # what picking it in the dropdown does
        wait_until(lambda: dash.session_info() is not None and len(dash.session_info().trainees) == 2
                   and dash.node("trainee2/force") is not None and dash.node("trainee3/force") is None,
                   "the scene rebuilt for session alpha (2 trainees)")
        assert dash.pause().ok
        with zenoh_client(endpoint) as z:
            wait_until(lambda: server_status(z, "alpha").paused, "alpha paused")
            assert not server_status(z, "beta").paused, "the command went to the wrong session"


def test_dashboard_attaches_and_builds_scene() -> None:
    with attached_dashboard() as a:
        dash = a.dash
        assert dash.sessions == (SESSION,)
        assert dash.selected_session == SESSION
        assert dash.controls.session.value == SESSION
        info = dash.session_info()
        size = default_config().payload.size
        assert info is not None and info.payload_size == size
        payload = dash.node("payload")
        assert tuple(payload.dimensions) == size
        for name in ("trainee1", "trainee2"):
            for part in ("proxy", "ghost", "end_effector", "force", "torque"):
                assert dash.node(f"{name}/{part}") is not None, f"{name}/{part} missing"
        # Each trainee's name is written beside its grip; the panel states the arrows' scale and that the
        # station spin does nothing in the default (inertial) model, whose slider is therefore disabled.
        assert dash.node("trainee2/name").text == "trainee2"
        wait_until(lambda: "force 1 m ≙ 200 N" in dash._session_md.content, "the arrow scale in the session panel")
        wait_until(lambda: "station spin inactive" in dash._station_md.content, "the station spin said inactive")
        wait_until(lambda: dash.controls.parameters["non_inertial.orbit_rate"].disabled
                   and not dash.controls.parameters["sensor.dt1"].disabled, "the station spin slider disabled, dt1 enabled")
        assert not dash.playback_controls.folder.visible and all(f.visible for f in dash._live_folders)
        # The proxies sit where the server says (trainee 2 grips the +x face at x = +1 m).
        wait_until(lambda: np.allclose(dash.node("trainee2/proxy").position, (1.0, 0.0, 0.0), atol=1e-6), "trainee 2's proxy at +x")
        wait_until(lambda: dash.latest_status() is not None, "a status poll")
        assert dash.latest_status().server_id == SERVER_ID
        wait_until(lambda: dash.counters["states"] > 0, "a SessionState")  # 60 Hz, but the attach may be fresh
        assert dash.counters["bad_states"] == 0
        # A bad handle pose (NaN) is refused by the server: the dashboard shows its Error and the count.
        bad = pb.HandlePose(schema_version=1, session=SESSION, trainee="trainee1", seq=1, tracking_valid=True)
        bad.pose.position.x = float("nan")
        bad.pose.orientation.w = 1.0
        a.z.put(keys.handle_key(SESSION, "trainee1"), bad.SerializeToString())
        wait_until(lambda: any(e.code == pb.ERROR_NOT_FINITE and e.trainee == "trainee1" for e in dash.recent_errors()),
                   "the server's ERROR_NOT_FINITE to reach the dashboard")
        wait_until(lambda: (r := server_status(a.z).trainees[0].rejected) and all(f"{x.reason} {x.count}" in dash.trainee_text("trainee1") for x in r),
                   "trainee 1's panel to show the server's rejection counts")


def arrow_vector(arrow) -> tuple[np.ndarray, np.ndarray]:
    start, end = np.asarray(arrow.points, dtype=float)[0]
    return start, end - start


def test_arrows_follow_the_wrench_and_turn_red_when_saturated() -> None:
    with attached_dashboard() as a:
        dash = a.dash
        cfg = server_config(a.z)
        limit2 = cfg.trainees[1].force_limit
        with HandleDriver(a.z, SESSION, gentle_poses(cfg)) as driver:
            # A gentle pull: trainee 2's force arrow, in its own colour, starts at its proxy and
            # is FORCE_ARROW_M_AT_LIMIT long at the smallest force limit (its own), along the force (proxy frame = station axes here).
            wait_until(lambda: (s := dash.latest_state()) and abs(s.trainees[1].wrench.force.x) > 0.1 * limit2, "trainee 2 to feel the pull")
            arrow = dash.node("trainee2/force")

            def arrow_matches_state() -> bool:
                # Compared with the newest state, so retried until the dashboard has drawn a settled one.
                t2 = dash.latest_state().trainees[1]
                if not arrow.visible or t2.saturation != 0:
                    return False
                start, vec = arrow_vector(arrow)
                proxy = np.array([t2.proxy.position.x, t2.proxy.position.y, t2.proxy.position.z])
                force = np.array([t2.wrench.force.x, t2.wrench.force.y, t2.wrench.force.z])
                expected = FORCE_ARROW_M_AT_LIMIT * np.linalg.norm(force) / limit2
                return (
                    np.allclose(start, proxy, atol=0.02)
                    and abs(np.linalg.norm(vec) - expected) < 0.1 * expected
                    and np.dot(vec, force) > 0.95 * np.linalg.norm(vec) * np.linalg.norm(force)
                )

            wait_until(arrow_matches_state, "trainee 2's force arrow to match its wrench")
            # Trainee 1's pull does work on the payload, trainee 2's hold takes it out: their panels and energy plots show it.
            wait_until(lambda: (s := dash.latest_state()).trainees[0].energy_to_payload_j > 0.0 and s.trainees[1].energy_from_payload_j > 0.0,
                       "trainee 1's coupling to put energy into the payload, trainee 2's to take it out")
            wait_until(lambda: "**energy** into payload" in dash.trainee_text("trainee1"), "trainee 1's panel to show its energy")
            plots = dash._view.energy_plots
            wait_until(lambda: len(plots["trainee1"].data[0]) > 2 and float(np.max(plots["trainee1"].data[1])) > 0.0
                       and float(np.max(plots["trainee2"].data[2])) > 0.0, "the energy plots to have data")
            assert not any(t.generating_energy for t in dash.latest_state().trainees)  # the default coupling is passive
            assert tuple(arrow.colors.reshape(-1)[:3]) == TRAINEE_PALETTE[1]
            ghost = dash.node("trainee1/ghost")
            wait_until(lambda: ghost.visible, "trainee 1's handle ghost")
            # Antagonism: trainee 2 saturates; the arrow of each saturated part turns red.
            driver.script(antagonism_poses(cfg, from_push_m=gentle_pull_m(cfg)))
            wait_until(lambda: (s := dash.latest_state()) and s.trainees[1].saturation != 0, "trainee 2 to saturate")

            def red_arrows() -> list[str]:
                mask = dash.latest_state().trainees[1].saturation
                parts = [p for p, bits in (("force", 0b000111), ("torque", 0b111000)) if mask & bits]
                nodes = [dash.node(f"trainee2/{p}") for p in parts]
                ok = parts and all(n.visible and tuple(n.colors.reshape(-1)[:3]) == SATURATED_RGB for n in nodes)
                return parts if ok else []

            assert wait_until(red_arrows, "trainee 2's saturated arrows to turn red")


def test_pause_button_pauses_the_server_through_the_protocol() -> None:
    with attached_dashboard() as a:
        dash = a.dash
        assert server_status(a.z).paused is False
        dash.controls.pause.value = True  # what a click does: fires the button's callbacks
        wait_until(lambda: server_status(a.z).paused, "the server to report paused")
        wait_until(lambda: dash.command_log and dash.command_log[-1].ok, "the server's acknowledgement")
        assert dash.command_log[-1].label == "pause"
        wait_until(lambda: dash.latest_state().paused, "a paused SessionState")
        dash.controls.resume.value = True
        wait_until(lambda: not server_status(a.z).paused, "the server to resume")


def test_sliders_set_parameters_and_follow_the_server() -> None:
    with attached_dashboard() as a:
        dash = a.dash
        dt1 = dash.controls.parameters["sensor.dt1"]
        initial = server_config(a.z).sensor.dt1
        wait_until(lambda: not dt1.disabled and math.isclose(dt1.value, initial), "dt1 slider to show the server's value")
        dt1.value = initial + 0.015
        wait_until(lambda: math.isclose(server_config(a.z).sensor.dt1, initial + 0.015), "the server's dt1 to change")
        limit = dash._view.limit_sliders["trainees.1.force_limit"]
        limit.value = 250.0
        wait_until(lambda: server_config(a.z).trainees[1].force_limit == 250.0, "trainee 2's force limit to change")
        # The dashboard re-reads the config after an acknowledged change.
        wait_until(lambda: dash.session_info().trainees[1].force_limit == 250.0, "the dashboard to re-read the config")
        # A change made by someone else shows up on the slider.
        reply = query(a.z, keys.control_key(SESSION), pb.CommandReply,
                      pb.Command(schema_version=1, session=SESSION, set_parameter=pb.SetParameter(key="sensor.t3", value=0.25)).SerializeToString())
        assert reply.ok
        dash.select_session(SESSION)  # marks the config stale, as any command does
        wait_until(lambda: math.isclose(dash.controls.parameters["sensor.t3"].value, 0.25), "the t3 slider to follow")
        # A refused parameter is reported, not raised.
        refused = dash.set_parameter("sensor.no_such_gain", 1.0)
        assert not refused.ok and "no_such_gain" in refused.message


def test_kick_reset_and_recording_commands_are_acknowledged(tmp_path: Path) -> None:
    # With a record dir the server records from tick 0; the buttons stop and restart it.
    with running_server(record_dir=tmp_path) as endpoint, zenoh_client(endpoint) as z, Dashboard(connect=[endpoint], port=0) as dash:
        wait_until(lambda: dash.node("trainee2/force") is not None, "the dashboard to build the scene")
        wait_until(lambda: server_status(z).recording, "the server to record from tick 0")
        # While recording, only "Stop recording" is offered; while not, only "Start recording".
        wait_until(lambda: dash.controls.start_recording.disabled and not dash.controls.stop_recording.disabled,
                   "Start recording disabled while recording")
        dash.controls.stop_recording.value = True
        wait_until(lambda: not server_status(z).recording, "recording to stop")
        wait_until(lambda: not dash.controls.start_recording.disabled and dash.controls.stop_recording.disabled,
                   "Stop recording disabled while not recording")
        dash.controls.start_recording.value = True
        wait_until(lambda: server_status(z).recording, "recording to start again")
        # The server may report recording before the dashboard has logged the reply: wait for the log.
        wait_until(lambda: dash.command_log[-1].label == "start recording", "the start to be logged")
        assert dash.command_log[-1].ok, dash.command_log[-1]
        dash.controls.kick.value = True
        wait_until(lambda: dash.command_log[-1].label == "kick", "the kick to be sent")
        assert dash.command_log[-1].ok, dash.command_log[-1]
        # The kick moves the payload (500 N along x for 0.2 s by default).
        wait_until(lambda: abs(dash.latest_state().payload_twist.linear.x) > 1e-3, "the payload to move after the kick")
        wait_until(lambda: abs(dash.latest_state().payload_pose.position.x) > 1e-3, "the payload to drift away")
        assert dash.reset().ok
        # Reset puts the payload back at rest at its initial pose (the origin by default).
        wait_until(lambda: abs(dash.latest_state().payload_pose.position.x) < 1e-4
                   and abs(dash.latest_state().payload_twist.linear.x) < 1e-6, "the payload back at rest at the origin")
        dash.controls.stop_recording.value = True
        wait_until(lambda: not server_status(z).recording, "recording to stop")
    assert list(tmp_path.glob("*.mcap")), "no recording written"


def test_no_server_is_reported_not_raised() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Dashboard(connect=[endpoint], port=0, query_timeout_s=0.3) as dash:
        assert dash.sessions == ()
        assert dash.controls.session.value == "(no session yet)"
        reply = dash.pause()
        assert not reply.ok and "no session" in reply.message
        reply = dash.send_command(pb.Command(pause=True), session="ghost")
        assert not reply.ok and "no reply" in reply.message
        assert dash.counters["query_failures"] >= 1
    with pytest.raises(RuntimeError, match="runs once"):
        dash.start()


def test_cli_serves_the_page_and_exits_cleanly() -> None:
    with running_server() as endpoint:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cocarry.commands.cli", "dashboard", "--connect", endpoint, "--port", "0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            line = proc.stdout.readline()
            assert "http://127.0.0.1:" in line, line + proc.stderr.read()
            url = line[line.index("http://"):].split()[0]
            html = urllib.request.urlopen(url, timeout=10).read().decode()
            assert "<html" in html.lower()
        finally:
            proc.send_signal(2)  # SIGINT, what Ctrl-C sends
            out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
