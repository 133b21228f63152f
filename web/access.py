"""Who may act through the dashboard's page: the websocket Origin check and the access token.

Viser serves the page and its websocket on one port and has no hook for the
opening handshake, so :func:`hooked_viser_server` builds the ``ViserServer``
with the ``process_request`` of the ``websockets`` server it starts wrapped
by ours. The wrap is installed only while that one constructor runs (under a
lock) and applies only to viser's own websocket handler; if viser ever stops
starting its server that way the wrap is not applied and we refuse to start
(fail closed) rather than serve an unguarded dashboard.

The policy (:class:`AccessPolicy`):

* a websocket upgrade whose ``Origin`` is not one of the dashboard's own
  origins (``http://127.0.0.1:PORT``, ``http://localhost:PORT``, the bound
  host's, and any ``allowed_origins`` given, e.g. a reverse proxy's
  ``https://lab.example.org``) is refused with HTTP 403 before any message
  is exchanged. A request without ``Origin`` (not a browser) is let through:
  a web page cannot omit it, so it is no cross-site request;
* a connection *controls* only with the start's access token: in the page's
  URL (``/?token=...``, which sets an HttpOnly, SameSite=Strict cookie for
  the websocket that follows, as notebook servers do), in the websocket's
  own URL, or as ``Authorization: Bearer``. Any other connection is a
  read-only viewer: it sees the scene and the plots, its inputs are refused.
"""

from __future__ import annotations

import argparse
import contextlib
import hmac
import os
import http
import secrets
import socket
import threading
import urllib.parse
import weakref
from collections.abc import Callable, Iterable, Iterator

import websockets.asyncio.server as ws_server

TOKEN_QUERY = "token"
TOKEN_BYTES = 24
"""Random bytes of a per-start token (``secrets.token_urlsafe``: 32 characters)."""


def new_token() -> str:
    """A fresh random access token (URL-safe)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def cookie_name(port: int) -> str:
    """The token cookie's name; per port, because cookies are shared by every port of a host."""
    return f"cocarry-dashboard-{port}"


def _header_cookies(header: str | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for part in (header or "").split(";"):
        name, sep, value = part.strip().partition("=")
        if sep:
            out[name.strip()] = value.strip()
    return out


def local_origins(host: str, port: int) -> set[str]:
    """``http://NAME:PORT`` for the names a browser on this machine (or, bound to every interface, the
    network) may use to reach the page.

    >>> sorted(local_origins("127.0.0.1", 8080))[:2]
    ['http://127.0.0.1:8080', 'http://[::1]:8080']
    """
    names = {"127.0.0.1", "localhost", "[::1]"}
    if host not in ("", "0.0.0.0", "::"):
        names.add(f"[{host}]" if ":" in host else host)
    else:
        with contextlib.suppress(OSError):
            hostname = socket.gethostname()
            names |= {hostname, socket.getfqdn()}
            for info in socket.getaddrinfo(hostname, None):
                addr = str(info[4][0])
                names.add(f"[{addr}]" if ":" in addr else addr)
    return {f"http://{name}:{port}" for name in names}


class AccessPolicy:
    """The Origin allow-list and the token check of one dashboard (thread-safe; the web thread calls it).

    Args:
        token: the access token; ``None`` = no token, every allowed-origin connection controls.
        host: the address the page is served on (for its own origins).
        port: a callable giving the bound port (known only once the server listens).
        allowed_origins: extra origins allowed to open the websocket (a reverse proxy's public origin).
    """

    def __init__(self, token: str | None, host: str, port: Callable[[], int], allowed_origins: Iterable[str] = ()) -> None:
        self.token = token
        self.host = host
        self._port = port
        self.extra_origins = {o.rstrip("/") for o in allowed_origins}
        self._lock = threading.Lock()
        self._controls: weakref.WeakKeyDictionary[object, bool] = weakref.WeakKeyDictionary()
        self.counters = {"refused_origin": 0, "viewers": 0, "controllers": 0}
        self.last_refused_origin: str | None = None
        self._own: tuple[int, set[str]] | None = None

    def origins(self) -> set[str]:
        """Every origin allowed to open the websocket."""
        port = self._port()
        if self._own is None or self._own[0] != port:
            self._own = (port, local_origins(self.host, port))
        return self._own[1] | self.extra_origins

    def token_ok(self, candidate: str | None) -> bool:
        if self.token is None:
            return True
        return candidate is not None and hmac.compare_digest(candidate.encode(), self.token.encode())

    def _request_token(self, request) -> str | None:
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
        if query.get(TOKEN_QUERY):
            return query[TOKEN_QUERY][0]
        auth = request.headers.get("Authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip()
        return _header_cookies(request.headers.get("Cookie")).get(cookie_name(self._port()))

    def may_control(self, connection: object) -> bool:
        """Whether a websocket connection (a ``ServerConnection``) presented the token."""
        with self._lock:
            return self._controls.get(connection, False)

    def process_request(self, connection, request, inner):
        """``process_request`` of the websocket server: the Origin check, the token, then viser's own."""
        if request.headers.get("Upgrade", "").lower() == "websocket":
            origin = request.headers.get("Origin")
            if origin is not None and origin.rstrip("/") not in self.origins():
                with self._lock:
                    self.counters["refused_origin"] += 1
                    self.last_refused_origin = origin
                return connection.respond(
                    http.HTTPStatus.FORBIDDEN,
                    f"cocarry dashboard: websocket from origin {origin} refused; open the dashboard's own URL\n",
                )
            controls = self.token_ok(self._request_token(request))
            with self._lock:
                self._controls[connection] = controls
                self.counters["controllers" if controls else "viewers"] += 1
            return inner(connection, request) if inner is not None else None
        response = inner(connection, request) if inner is not None else None
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
        given = query.get(TOKEN_QUERY, [None])[0]
        if response is not None and self.token is not None and given is not None and self.token_ok(given):
            response.headers["Set-Cookie"] = f"{cookie_name(self._port())}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        return response


# ---- command-line options (`cocarry dashboard`, `cocarry playback --dashboard`) ------------------

TOKEN_ENV = "COCARRY_DASHBOARD_TOKEN"


def add_access_arguments(parser: argparse.ArgumentParser) -> None:
    """--allow-origin and --no-token (shared with `cocarry playback --dashboard`)."""
    parser.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="also accept the page's websocket from this origin, e.g. https://lab.example.org behind a reverse proxy "
        "(repeatable; default: only the dashboard's own http://127.0.0.1:PORT, http://localhost:PORT)",
    )
    parser.add_argument(
        "--no-token",
        action="store_true",
        help=f"no access token: every page the Origin check lets in controls the session (default: a random token per "
        f"start, or ${TOKEN_ENV} if set)",
    )


def access_token(args: argparse.Namespace) -> str | bool:
    if getattr(args, "no_token", False):
        return False
    return os.environ.get(TOKEN_ENV) or True


def start_message(dash) -> str:
    """What `cocarry dashboard` prints first: the instructor's URL, and the read-only one."""
    if dash.token is None:
        return f"cocarry dashboard: {dash.url}  (port {dash.port}; no access token: every page controls; Zenoh {', '.join(dash.connect)})"
    return (
        f"cocarry dashboard: {dash.url}  (port {dash.port}; Zenoh {', '.join(dash.connect)})\n"
        f"cocarry dashboard: open that URL (it carries this start's access token) to control the session; "
        f"{dash.viewer_url} without the token is a read-only view"
    )



_HOOK_LOCK = threading.Lock()
_pending: Callable | None = None
_applied = False
_VISER_HANDLER = "WebsockServer._background_worker.<locals>.ws_handler"


class _HookedServe(ws_server.serve):
    """``websockets.asyncio.server.serve`` with the pending hook wrapped around viser's ``process_request``."""

    def __init__(self, handler, *args, process_request=None, **kwargs) -> None:
        global _applied
        hook = _pending if getattr(handler, "__qualname__", "") == _VISER_HANDLER else None
        if hook is not None:
            inner = process_request

            def process_request(connection, request):  # noqa: F811 - the wrapped one
                return hook(connection, request, inner)

            _applied = True
        super().__init__(handler, *args, process_request=process_request, **kwargs)


@contextlib.contextmanager
def _hooked(hook: Callable) -> Iterator[None]:
    global _pending, _applied
    with _HOOK_LOCK:
        original = ws_server.serve
        ws_server.serve = _HookedServe  # type: ignore[misc]
        _pending, _applied = hook, False
        try:
            yield
        finally:
            ws_server.serve = original  # type: ignore[misc]
            _pending = None


def hooked_viser_server(policy: AccessPolicy, **kwargs):
    """A ``viser.ViserServer(**kwargs)`` whose websocket handshake goes through ``policy``."""
    import viser

    with _hooked(policy.process_request):
        server = viser.ViserServer(**kwargs)
        applied = _applied
    if not applied:
        server.stop()
        raise RuntimeError(
            "cannot guard the dashboard's websocket with this viser version (its server is not started "
            "through websockets.asyncio.server.serve); refusing to serve an unguarded dashboard"
        )
    return server


__all__ = ["AccessPolicy", "TOKEN_ENV", "access_token", "add_access_arguments", "cookie_name", "hooked_viser_server",
           "local_origins", "new_token", "start_message"]
