"""Dashboard access control over a real websocket (the ``websockets`` client, speaking viser's protocol).

An attacker's page cannot open the websocket (its Origin is refused with HTTP 403
before any message), and a page without the start's access token is a read-only
viewer: it receives the scene, but its button presses and slider moves are dropped
before viser's GUI sees them. The effect is checked at the server (its status and
config queryables), never only in the dashboard.
"""

from __future__ import annotations

import math
import threading
import urllib.error
import urllib.request

import msgspec
import pytest
import viser
import websockets.exceptions
import zstandard
from websockets.sync.client import connect

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.web.access import cookie_name, local_origins
from cocarry.web.dashboard import Dashboard

from test_dashboard import SESSION, attached_dashboard, running_server, server_config, server_status, wait_until

VISER_PROTOCOL = f"viser-v{viser.__version__}"
EVIL = "http://evil.example"


def camera_message() -> bytes:
    """What a browser sends first: its camera (viser registers a client on it)."""
    return msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, -3.0, 1.0), "fov": 1.0,
        "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800, "look_at": (0.0, 0.0, 0.0),
        "up_direction": (0.0, 0.0, 1.0),
    })


def gui_update(handle, **updates) -> bytes:
    """The message a browser sends when a button is pressed (``value=True``) or a slider moved."""
    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": updates})


class Page:
    """A raw websocket client of the dashboard (what a browser tab is, minus the rendering)."""

    def __init__(self, dash: Dashboard, origin: str | None, query: str = "", headers: dict | None = None) -> None:
        self.ws = connect(f"ws://127.0.0.1:{dash.port}/{query}", origin=origin, subprotocols=[VISER_PROTOCOL],
                          additional_headers=headers, open_timeout=30, max_size=None)
        self.received = bytearray()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self.ws.send(camera_message())

    def _read(self) -> None:
        # viser's frames: [u64 msgpack size][u64 compressed size][zstd(msgpack)][binary buffers]
        zstd = zstandard.ZstdDecompressor()
        try:
            for frame in self.ws:
                size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
                inner = zstd.decompress(frame[16:16 + compressed], max_output_size=size)
                with self._lock:
                    self.received += inner
        except websockets.exceptions.ConnectionClosed:
            pass

    def saw(self, text: str) -> bool:
        with self._lock:
            return text.encode() in self.received

    def press(self, handle) -> None:
        self.ws.send(gui_update(handle, value=True))

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=10)


def refused_handshake(dash: Dashboard, origin: str, query: str = "") -> int:
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        connect(f"ws://127.0.0.1:{dash.port}/{query}", origin=origin, subprotocols=[VISER_PROTOCOL], open_timeout=30)
    return refused.value.response.status_code


def test_a_cross_origin_websocket_is_refused_even_with_the_token() -> None:
    with attached_dashboard() as a:
        dash = a.dash
        assert dash.token and len(dash.token) >= 32 and f"?token={dash.token}" in dash.url
        # The attack of issue 15: a page on another site opens the websocket and presses Pause, Reset, Resume.
        assert refused_handshake(dash, EVIL) == 403
        # Knowing the token (in the URL or as its cookie) does not help a foreign page.
        assert refused_handshake(dash, EVIL, f"?token={dash.token}") == 403
        assert refused_handshake(dash, f"http://evil.example:{dash.port}") == 403  # DNS rebinding: right port, wrong name
        assert refused_handshake(dash, "null") == 403  # a sandboxed iframe or a file:// page
        assert dash.access.counters["refused_origin"] == 4
        assert dash.access.last_refused_origin == "null"
        assert dash.server.get_clients() == {}, "a refused page became a client"
        # Nothing reached the server: it is running, and the dashboard sent nothing.
        status = server_status(a.z)
        assert status is not None and not status.paused
        assert list(dash.command_log) == [] and dash.counters["commands"] == 0
        # The same presses from the dashboard's own origin with its token do act (the test can fail).
        page = Page(dash, origin=f"http://127.0.0.1:{dash.port}", query=f"?token={dash.token}")
        try:
            wait_until(lambda: len(dash.server.get_clients()) == 1, "the instructor's page to connect")
            page.press(dash.controls.pause)
            wait_until(lambda: server_status(a.z).paused, "the server to pause on the instructor's press")
            page.press(dash.controls.resume)
            wait_until(lambda: not server_status(a.z).paused, "the server to resume on the instructor's press")
        finally:
            page.close()


def test_without_the_token_a_page_is_a_read_only_viewer() -> None:
    with attached_dashboard() as a:
        dash = a.dash
        own = f"http://localhost:{dash.port}"
        viewer = Page(dash, origin=own)
        instructor = None
        try:
            # The viewer sees the session: the scene's nodes and the panels reach it.
            wait_until(lambda: viewer.saw(f"/cocarry/{SESSION}/payload") and viewer.saw("Read-only view"),
                       "the viewer to receive the scene and its read-only note")
            wait_until(lambda: len(dash.server.get_clients()) == 1, "the viewer to be a client")
            (client_id,) = dash.server.get_clients()
            assert not dash.may_control(client_id)
            # Its presses and slider moves are refused before they reach the GUI.
            dt1 = dash.controls.parameters["sensor.dt1"]
            wait_until(lambda: not dt1.disabled, "the dt1 slider to show the server's value")
            dt1_before = server_config(a.z).sensor.dt1
            for handle in (dash.controls.pause, dash.controls.reset, dash.controls.resume, dash.controls.stop_recording):
                viewer.press(handle)
            viewer.ws.send(gui_update(dt1, value=dt1_before + 0.05))
            wait_until(lambda: dash.counters["refused_inputs"] >= 5, "the viewer's five inputs to be refused")
            # Refused means dropped: nothing is queued that could still act later.
            assert not server_status(a.z).paused
            assert math.isclose(server_config(a.z).sensor.dt1, dt1_before)
            assert math.isclose(dt1.value, dt1_before), "the shared slider moved"
            assert list(dash.command_log) == []
            # The instructor's page (the token through its cookie, as a browser carries it) controls.
            with urllib.request.urlopen(dash.url, timeout=30) as reply:
                cookie = reply.headers["Set-Cookie"]
            assert cookie.startswith(f"{cookie_name(dash.port)}={dash.token};") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
            with urllib.request.urlopen(dash.viewer_url, timeout=30) as reply:
                assert reply.headers["Set-Cookie"] is None  # no token, no cookie
            instructor = Page(dash, origin=own, headers={"Cookie": cookie.split(";")[0]})
            wait_until(lambda: len(dash.server.get_clients()) == 2, "the instructor's page to connect")
            instructor.press(dash.controls.pause)
            wait_until(lambda: server_status(a.z).paused, "the server to pause on the instructor's press")
            # The server may report paused before the dashboard has logged its reply: wait for the log.
            wait_until(lambda: len(dash.command_log) > 0, "the pause to be logged")
            assert [r.label for r in dash.command_log] == ["pause"]
            assert dash.access.counters["controllers"] == 1 and dash.access.counters["viewers"] == 1
        finally:
            viewer.close()
            if instructor is not None:
                instructor.close()


def test_a_wrong_token_is_a_viewer_and_no_token_mode_lets_every_own_page_control() -> None:
    with running_server() as endpoint:
        with Dashboard(connect=[endpoint], port=0, access_token="fixed-token-for-the-proxy") as dash:
            assert dash.token == "fixed-token-for-the-proxy" and dash.url.endswith("?token=fixed-token-for-the-proxy")
            page = Page(dash, origin=f"http://127.0.0.1:{dash.port}", query="?token=not-the-token")
            try:
                wait_until(lambda: len(dash.server.get_clients()) == 1, "the page to connect")
                assert not dash.may_control(next(iter(dash.server.get_clients())))
            finally:
                page.close()
        with Dashboard(connect=[endpoint], port=0, access_token=False, allowed_origins=["https://lab.example.org"]) as dash:
            assert dash.token is None and dash.url == dash.viewer_url
            assert refused_handshake(dash, EVIL) == 403  # the Origin check stays on
            page = Page(dash, origin="https://lab.example.org")  # the reverse proxy's public origin
            try:
                wait_until(lambda: len(dash.server.get_clients()) == 1, "the proxied page to connect")
                assert dash.may_control(next(iter(dash.server.get_clients())))
            finally:
                page.close()
    with pytest.raises(ValueError, match="8 characters"):
        Dashboard(access_token="short")
    with pytest.raises(ValueError, match="scheme://host"):
        Dashboard(allowed_origins=["lab.example.org"])


def test_own_origins() -> None:
    assert {"http://127.0.0.1:9000", "http://localhost:9000", "http://[::1]:9000"} <= local_origins("127.0.0.1", 9000)
    assert "http://10.1.2.3:9000" in local_origins("10.1.2.3", 9000)
    assert not any("evil" in o for o in local_origins("0.0.0.0", 9000))


def test_cli_prints_the_token_url_and_the_read_only_url() -> None:
    import subprocess
    import sys

    with running_server() as endpoint:
        proc = subprocess.Popen(
            [sys.executable, "-m", "cocarry.commands.cli", "dashboard", "--connect", endpoint, "--port", "0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            first, second = proc.stdout.readline(), proc.stdout.readline()
            assert "?token=" in first, first + proc.stderr.read()
            assert "read-only" in second and "token" in second
            url = first[first.index("http://"):].split()[0]
            with urllib.request.urlopen(url, timeout=30) as reply:
                assert reply.headers["Set-Cookie"].startswith("cocarry-dashboard-")
        finally:
            proc.send_signal(2)
            proc.communicate(timeout=30)
        assert proc.returncode == 0
