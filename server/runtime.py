"""The real-time Zenoh server around one :class:`~cocarry.server.session.SessionCore` per session.

Threads and their jobs (the physics never waits on the network):

* Zenoh's threads run the subscriber callbacks. A callback only stamps the
  wall-clock receive time, appends ``(key, bytes, time)`` to a bounded
  ``collections.deque`` (overflow drops the oldest and is counted) and wakes the
  physics thread. Queryables use Zenoh's own FIFO channels.
* One physics thread per process drives every session: drain inputs and
  queries -> ``core.submit`` / ``command`` / ``join`` -> ``core.advance(k)`` ->
  publish (stamping ``server_time_ns``) -> hand inputs/outputs to the recorder
  threads. Pacing: a session's tick ``n`` is due at ``t0 + n * dt`` of the
  monotonic clock. The thread sleeps until the next batch boundary
  (``batch_ms``, 4 ms) or until an input arrives; a fresh input is answered
  at once by running the next tick early (the session may lead the wall clock
  by ``max_lead_ticks``, 4: with 8 trainees a pose arrives every 1.4 ms, and a
  lead of 1 made many wait for the wall clock's next tick), so a pose waits for
  at most the call in progress plus its own step. While inputs, commands or joins wait (or an input
  waits for its answer), each pass advances at most ``max_batch_ticks`` ticks per session before
  draining them (low latency when the physics is slow); when all is quiet, a session behind the
  clock runs up to a batch (``batch_ms``) in one call, so a pose arriving then waits for that call.
  When a session falls more than ``max_lag_ticks`` behind the wall clock, the
  excess ticks are dropped: the session's clock slips (it runs slower than real
  time instead of spiralling) and the dropped ticks are counted as
  ``tick_overruns`` in its Status.
* One recorder thread per recorded session (``recordings.recorder``).

Status latency (``TraineeStatusReport.latency_ms``): exponential average of
the time from receiving a trainee's input to publishing the first WrenchOut
that answers it (server residence time, no clock sync needed). Clients get the
full round trip from ``WrenchOut.answers_client_time_ns``.

Unknown sessions: the server subscribes to every session's input keys
(``cocarry/v1/*/*/handle``, ``.../measured_wrench``); an input for a session
that no server owns (no ``@servers`` liveliness token) is counted
(ERROR_UNKNOWN_SESSION in every served session's Status) and answered with an
Error on ``cocarry/v1/<that session>/error``. Behind routers with many servers
turn this off (``report_unknown_sessions=False``) so each server only receives
its own sessions' traffic.

Session ownership: a session has one server, and a server that holds a session keeps it. At start-up
the server asks for the session's ``@servers`` liveliness tokens (the query ends at its final reply; its
timeout ``claim_check_s`` only matters on a slow network or a loaded machine) and refuses a session that
already has one (:class:`SessionConflictError`, ``cocarry serve`` exits 3). That one query can miss a
competitor whose token has not crossed the routers yet (two servers starting at once through different
routers), so after claiming a session the server keeps watching ``cocarry/v1/@servers/*/<session>`` (a
liveliness subscriber, plus a liveliness query every ``conflict_check_s``). For ``settle_s`` (3 s) after
its claim the session is *settling*: a competitor seen then is asked for its claim (a regular queryable
on its token key answers with the attachment ``{"claimed_ns", "server_id", "held"}``), and the newcomer
gives the session up, with the start-up refusal's message, to a competitor that holds the session, that
claimed it earlier (``(claimed_ns, server_id)``, the same on both sides), or that does not say. After
``settle_s`` the session is *held*: nothing another server says (a token, a claim, a claim query: in the
unsecured default any process on the network can say it) makes this server give it up; the conflict is
logged and announced once on the session's error key. Only with ``trust_claims`` (default: when the Zenoh
config carries access control or usrpwd credentials, i.e. a secured site where only servers may declare
``@servers`` tokens) does a held session still go to an earlier claim, as when two sites that each served
it are linked up later: that server logs an error, publishes an Error on the session's error key and
undeclares everything of that session; with no session left ``serve_forever`` raises
:class:`SessionConflictError` (exit 3).

Queries never run on the physics thread's time. Zenoh's callbacks rate-limit them per querier and kind
(``query_rate_hz``; a querier is told apart by the source info it sends, else all share one bucket; joins
also per trainee key) and answer the rest with ``reply_err``; Status is built by the physics thread at
most every ``status_every_s`` for all queries waiting, and replied by a reply thread; the config comes
from a cache; commands and joins wait in a bounded queue for the physics thread (they change the session).
Inputs go through a per-trainee-key bucket in the callback (``input_prefilter`` × the session's own
limit) before they reach the inbox, so a flood costs the loop nothing; the session's own token bucket
stays the rule (it counts and records what it refuses) and Status counts both as ERROR_RATE_LIMITED.

Recording: with ``record_dir`` every session is recorded from tick 0 to
``<record_dir>/<session>-<UTC time>.mcap`` (``cocarry serve`` defaults to
``out/recordings``); a start_recording command starts one on demand (into
``record_dir`` or ``out/recordings``), stop_recording closes it. A recording
started mid-session starts from a non-initial physics state, so only
recordings from tick 0 replay bit for bit.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import json
import logging
import math
import os
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable
from typing import Any, Protocol

import zenoh
from google.protobuf.message import Message

from ..protocol import codec, keys
from ..protocol import cocarry_pb2 as pb
from .config import CoreParams, default_config, parse_session_toml
from .messages import SessionMessages
from .session import Outputs, SessionCore

log = logging.getLogger("cocarry.runtime")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_RECORD_DIR = Path("out/recordings")
DROP = zenoh.CongestionControl.DROP


class SessionConflictError(RuntimeError):
    """Another server already owns a session this server was asked to run."""


@dataclass(frozen=True)
class SessionSpec:
    """One session to run: its name and its config (TOML file, TOML text, or the default)."""

    name: str
    config_path: Path | None = None
    config_toml: str | None = None
    n_trainees: int = 2  # for the default config
    resume_from: Any = None  # a pb.Checkpoint (a recording has one a second): the session starts there, under its TOML

    def load(self) -> tuple[Any, CoreParams]:
        """(SessionConfig, CoreParams) of this session; errors name the file."""
        if self.resume_from is not None:
            return parse_session_toml(self.resume_from.config_toml)
        if self.config_toml is not None:
            return parse_session_toml(self.config_toml)
        if self.config_path is not None:
            try:
                return parse_session_toml(Path(self.config_path).read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"session {self.name!r}: {self.config_path}: {exc}") from exc
        return default_config(n_trainees=self.n_trainees), CoreParams()

    def task(self) -> dict[str, Any]:
        """The config's ``[task]`` table (grading: target ...), recorded with the session; {} if none."""
        from .config import session_task

        try:
            text = self.config_toml if self.config_toml is not None else Path(self.config_path).read_text() if self.config_path else ""
        except OSError:
            return {}
        return session_task(text)

    @classmethod
    def parse(cls, text: str) -> "SessionSpec":
        """``NAME`` or ``NAME=CONFIG.toml`` (the ``--session`` argument)."""
        name, sep, path = text.partition("=")
        keys.check_name(name, "session")
        return cls(name=name, config_path=Path(path) if sep else None)


def default_server_id() -> str:
    """``<host>-<pid>``, squeezed into the key-name alphabet."""
    raw = f"{socket.gethostname()}-{os.getpid()}"
    cleaned = re.sub(r"[^A-Za-z0-9_.\-]", "-", raw).lstrip("-_.") or "server"
    return cleaned[-64:].lstrip("-_.") or "server"


@dataclass(frozen=True)
class ServerConfig:
    """Everything a :class:`TrainingServer` process needs.

    Zenoh: with no ``listen``, ``connect`` or ``zenoh_config`` the server is the
    embedded default (a peer listening on ``tcp/127.0.0.1:7447``, multicast
    scouting off). A ``zenoh_config`` JSON5 file is used as is; explicit
    ``listen``/``connect`` endpoints override its endpoint lists, and an
    explicit ``mode`` its mode.

    ``mode`` None (the default) picks one: the file's mode with a
    ``zenoh_config``; else *client* when ``connect`` is given without
    ``listen`` (a server behind routers: measured with zenoh 1.10, peers
    attached to a router miss each other's liveliness tokens, so duplicate
    sessions would go unnoticed); else *peer*.
    """

    sessions: tuple[SessionSpec, ...] = (SessionSpec("demo"),)
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: Path | None = None
    mode: str | None = None
    server_id: str = field(default_factory=default_server_id)
    record_dir: Path | None = None
    batch_ms: float = 4.0  # pacing period when no input waits for an answer
    max_batch_ticks: int = 1  # ticks per session per pass while inputs wait to be drained (latency under load)
    max_lag_ticks: int = 50  # beyond this lag the session clock slips (counted as overruns)
    max_lead_ticks: int = 4  # fresh inputs may run ticks early, up to this far ahead of the wall clock
    inbox_size: int = 8192  # input messages buffered between Zenoh callbacks and the physics
    report_unknown_sessions: bool = True
    token_check_s: float = 0.5  # how long to wait for other servers' tokens before claiming a session
    claim_check_s: float = 10.0  # the start-up token query's timeout (it ends at its final reply, at once on an idle network)
    settle_s: float = 3.0  # after claiming, a session defers to any other claimant this long; then it is held
    trust_claims: bool | None = None  # a held session yields to an earlier claim (None: only with Zenoh access control)
    conflict_check_s: float = 1.0  # after the claim: re-query the session's @servers tokens this often (0: subscriber only)
    claim_query_s: float = 1.0  # timeout of a query for another server's claim time
    status_latency_alpha: float = 0.1
    query_rate_hz: float = 200.0  # queries a second per querier and kind (status, config, control, join), burst as many
    status_every_s: float = 0.01  # the physics thread builds a session's Status for waiting queries at most this often
    input_prefilter: float = 2.0  # inputs per trainee key beyond this × its rate limit are dropped in the Zenoh callback
    # Zenoh ingress downsampling of every trainee input key on the server's own session (security.input_interceptors):
    # a flood's excess dies in Zenoh before any Python runs, but so does the second of two inputs put back to back
    # (a minimum interval per key), uncounted; off by default so that every malformed input is counted once.
    downsample_inputs: bool = False
    gil_switch_interval_s: float | None = 0.0005  # callbacks get the GIL within ~0.5 ms of a physics burst
    recorder_queue: int = 50000
    checkpoint_interval_s: float = 1.0  # a recording gets a SessionCore checkpoint this often (and at its start)
    rotate_bytes: int | None = None  # recordings split into parts of about this size (each begins with a checkpoint)
    rotate_duration_s: float | None = None  # ... or this long

    def __post_init__(self) -> None:
        keys.check_name(self.server_id, "server id")
        names = [s.name for s in self.sessions]
        if not names:
            raise ValueError("a server needs at least one session")
        if len(set(names)) != len(names):
            raise ValueError(f"session names must be unique, got {names}")
        if self.mode not in (None, "peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, got {self.mode!r}")
        if not (math.isfinite(self.batch_ms) and 0 < self.batch_ms <= 20.0):
            raise ValueError(f"batch_ms (--batch-ms) must be within (0, 20] ms: the longest a quiet session is stepped in one call; got {self.batch_ms!r}")
        if self.max_batch_ticks < 1 or self.max_lag_ticks < self.max_batch_ticks:
            raise ValueError("need max_batch_ticks >= 1 and max_lag_ticks >= max_batch_ticks")
        if not (math.isfinite(self.checkpoint_interval_s) and self.checkpoint_interval_s > 0):
            raise ValueError(f"checkpoint_interval_s must be a positive number of seconds, got {self.checkpoint_interval_s!r}")

    @property
    def resolved_mode(self) -> str | None:
        """The Zenoh mode the server runs in (None: the ``zenoh_config`` file's)."""
        if self.mode is not None:
            return self.mode
        if self.zenoh_config is not None:
            return None
        return "client" if self.connect and not self.listen else "peer"

    def zenoh(self) -> zenoh.Config:
        """The Zenoh config of this server (see the class docstring)."""
        if self.zenoh_config is not None:
            try:
                conf = zenoh.Config.from_file(str(self.zenoh_config))
            except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
                raise ValueError(f"zenoh config {self.zenoh_config}: {exc}") from exc
        else:
            conf = zenoh.Config()
            conf.insert_json5("scouting/multicast/enabled", "false")
        if self.resolved_mode is not None:
            conf.insert_json5("mode", f'"{self.resolved_mode}"')
        listen = list(self.listen)
        if not listen and not self.connect and self.zenoh_config is None:
            listen = [DEFAULT_LISTEN]
        if listen or self.zenoh_config is None:
            conf.insert_json5("listen/endpoints", _json_list(listen))
        if self.connect or self.zenoh_config is None:
            conf.insert_json5("connect/endpoints", _json_list(self.connect))
        return conf


def _json_list(items: list[str] | tuple[str, ...]) -> str:
    return "[" + ", ".join(f'"{e}"' for e in items) + "]"


class _Buckets:
    """Token buckets by key (thread-safe, bounded: past ``max_keys`` keys, new ones share one bucket)."""

    def __init__(self, max_keys: int = 4096) -> None:
        self._state: dict[Any, list[float]] = {}
        self._lock = threading.Lock()
        self._max_keys = max_keys

    def take(self, key: Any, rate: float, burst: float, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            state = self._state.get(key)
            if state is None:
                if len(self._state) >= self._max_keys:
                    key = "*"
                    state = self._state.get(key)
                if state is None:
                    state = self._state[key] = [burst, now]
            tokens = min(burst, state[0] + (now - state[1]) * rate)
            state[1] = now
            if tokens < 1.0:
                state[0] = tokens
                return False
            state[0] = tokens - 1.0
            return True


def _querier(query: zenoh.Query) -> str:
    """Who asks: the querier's Zenoh id when it says (source info), else one shared name for all who do not."""
    try:
        info = query.source_info
        if info is not None and info.source_id is not None:
            return str(info.source_id.zid)
    except Exception:  # noqa: BLE001 - no source info in this Zenoh build
        pass
    return "anonymous"


@dataclass(frozen=True)
class RecordingRequest:
    """What the server asks of a recorder when a session starts recording (``TrainingServer(open_recorder=...)``)."""

    path: Path
    session: str
    config_toml: str
    metadata: dict[str, str]
    payload_size: tuple[float, ...]
    rotate_bytes: int | None
    rotate_duration_s: float | None
    max_queue: int


class Recorder(Protocol):
    """A running recording, fed from the physics thread (``recordings.recorder.RecorderThread`` is one)."""

    def put_input(self, recorded: Any) -> bool: ...
    def put_output(self, key: str, message: Any, log_time_ns: int) -> bool: ...
    def put_checkpoint(self, make: Callable[[], Any], log_time_ns: int) -> bool: ...
    def stop(self) -> Any: ...


OpenRecorder = Callable[[RecordingRequest], Recorder]
"""Starts a recording (``cocarry serve`` passes ``recordings.recorder.open_recorder``): the server itself
writes no file format, so it imports nothing above it (tests/test_layers.py)."""


class _SessionRuntime:
    """Runtime bookkeeping of one session (used only from the physics thread, except counters read by status)."""

    def __init__(self, server: "TrainingServer", core: SessionCore) -> None:
        self.server = server
        self.core = core
        self.messages = SessionMessages.of(core)  # its output rows' messages
        self.name = core.session
        self.dt_ns = int(round(core.cfg.dt * 1e9))
        self.batch_ticks = max(1, round(server.config.batch_ms * 1e6 / self.dt_ns))
        self.t0_ns = 0
        self.overruns = 0
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.declared: list[Any] = []
        self.queryables: dict[str, Any] = {}
        self.token: Any = None
        self.claimed_ns = 0  # wall clock when this server claimed the session (0: not yet)
        self.claimed_mono = 0.0  # monotonic clock then (the settling period runs on it)
        self.claim_queryable: Any = None  # answers other servers' questions about the claim
        self.recorder: Recorder | None = None
        self.next_checkpoint_tick = 0  # the recording's next SessionCore checkpoint is due at this tick
        self.recording_path = ""
        self.latency_ms: dict[str, float] = {}
        self.answered_seq: dict[str, int] = {}
        self.presence: set[str] = set()
        self.rate_ticks = 0
        self.rate_start_ns = 0
        self.tick_rate_hz = 0.0
        self.published = 0
        # when the physics thread next needs this session (monotonic ns; 0: at once) and whether an input,
        # command or join came since its last pass: a pass visits only the sessions due or touched
        self.due_ns = 0
        self.touched = False
        # Whether anyone subscribes to each output key (Zenoh's matching status, kept by a listener): an output no
        # one hears and nothing records is not built (a SessionState of 4 trainees costs ~70 us to build)
        self.heard: dict[str, bool] = {}
        self.unheard = 0  # outputs not built for that reason
        self.status_waiting: collections.deque[Any] = collections.deque(maxlen=4096)  # status queries (Zenoh threads)
        self.status_built_ns = 0  # when the physics thread last built this session's Status for them
        self.config_reply: tuple[Any, Any, bytes] = (None, None, b"")  # (cfg, params, JoinReply bytes)
        self.prefiltered: collections.Counter[str] = collections.Counter()  # trainee -> inputs dropped in the callback

    def has_unanswered(self) -> bool:
        return any(s.answer_pending for s in self.core.slots)


class TrainingServer:
    """The authoritative training server: Zenoh I/O around one SessionCore per session.

    Use as ``with TrainingServer(config) as server: server.serve_forever()``;
    ``stop()`` (thread-safe, also from a signal handler) ends ``serve_forever``.
    """

    def __init__(
        self, config: ServerConfig | None = None, open_recorder: OpenRecorder | None = None,
        on_open: Callable[[zenoh.Session], list[Any]] | None = None,
    ) -> None:  # fmt: skip
        """``open_recorder``: starts a session's recording (:data:`OpenRecorder`; None: no recording).
        ``on_open``: declarations a command adds to the server's Zenoh session once it is open (``cocarry
        serve --echo``: bench latency's echo); they are undeclared with the server's own."""
        self.config = config or ServerConfig()
        self._open_recorder = open_recorder
        self._on_open = on_open
        self._sessions: dict[str, _SessionRuntime] = {}
        for spec in self.config.sessions:
            cfg, params = spec.load()
            if self.config.record_dir is not None:
                params = dataclasses.replace(params, recording=True)
            if spec.resume_from is not None:  # a restarted worker's session, from its last checkpoint
                core = SessionCore.from_checkpoint(spec.resume_from.config_toml, spec.name, spec.resume_from.core_json)
                core.recording = core.recording or self.config.record_dir is not None
            else:
                core = SessionCore(cfg, spec.name, params)
            self._sessions[spec.name] = _SessionRuntime(self, core)
            self._sessions[spec.name].task = spec.task()
        self._inbox: collections.deque[tuple[str, bytes, int]] = collections.deque(maxlen=self.config.inbox_size)
        self._presence_events: collections.deque[tuple[str, str, bool]] = collections.deque(maxlen=4096)
        self.inbox_dropped = 0
        self._wake = threading.Event()
        self._query_buckets = _Buckets()
        self._input_buckets = _Buckets()
        self.queries_limited = 0
        self._commands: collections.deque[tuple[str, _SessionRuntime, Any, int]] = collections.deque(maxlen=1024)
        self._replies: "queue.SimpleQueue[tuple[list[Any], str, bytes] | None]" = queue.SimpleQueue()  # (queries, reply key, data)
        self._reply_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None
        self._zenoh: zenoh.Session | None = None
        self._declared: list[Any] = []
        # Other servers' claims: session -> server ids with a live @servers token; and claims
        # learnt from other servers' claim queries: (session, server id) -> claimed_ns.
        self._foreign_tokens: dict[str, set[str]] = {}  # kept by the liveliness subscriber (PUT/DELETE)
        self._polled_tokens: dict[str, set[str]] = {}  # our sessions' tokens found by the last poll (replaced each poll)
        self._claimants: dict[tuple[str, str], tuple[int, bool]] = {}  # -> (claimed_ns, held)
        self._foreign_lock = threading.Lock()
        self._claims_wake = threading.Event()
        self._trust_auto: bool | None = None
        self._claims_thread: threading.Thread | None = None
        self._drop_requests: collections.deque[tuple[str, str]] = collections.deque()  # (session, reason)
        self._dropped: dict[str, _SessionRuntime] = {}  # sessions given up to another server
        self.lost_sessions: dict[str, str] = {}
        """Sessions this server stopped serving because another server owns them: name -> reason."""
        self.unknown_session_rejected = 0
        self._unknown_counts: collections.Counter[str] = collections.Counter()
        self._unknown_last_error_ns: dict[str, int] = {}
        self.loop_error: BaseException | None = None
        self._closers: list[threading.Thread] = []
        self._old_switch_interval: float | None = None

    # ---- lifetime ---------------------------------------------------------------
    def __enter__(self) -> "TrainingServer":
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    @property
    def session_names(self) -> tuple[str, ...]:
        """The sessions this server serves (not those it gave up to another server)."""
        return tuple(self._sessions)

    def _runtime(self, session: str) -> _SessionRuntime:
        srt = self._sessions.get(session) or self._dropped.get(session)
        if srt is None:
            raise KeyError(session)
        return srt

    def core(self, session: str) -> SessionCore:
        """The SessionCore of ``session`` (read it only when the server is stopped, or accept races)."""
        return self._runtime(session).core

    def start(self) -> None:
        """Open Zenoh, claim every session (refusing ones another server owns), start the physics thread."""
        if self._zenoh is not None:
            return
        from . import physics

        physics.warm_up()  # compile (or load from numba's cache) before the first tick's deadline: explicit, not at import
        try:
            self._zenoh = zenoh.open(self._zenoh_config())
        except zenoh.ZError as exc:
            from ..protocol.zenoh_text import zenoh_error

            text = zenoh_error(exc)
            if "already in use" in text:
                where = ", ".join(self.config.listen) or "its endpoint"
                raise RuntimeError(f"cannot listen on {where}: the address is already in use (another `cocarry serve` or "
                                   "`cocarry demo` running there?); stop it, or choose another port with "
                                   "--listen tcp/127.0.0.1:<port>") from exc  # fmt: skip
            raise RuntimeError(f"cannot open Zenoh ({text}); is another server already listening on the endpoint?") from exc
        try:
            self._declare_all()
        except BaseException:
            self._close_zenoh()
            raise
        if self.config.gil_switch_interval_s is not None:
            self._old_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.config.gil_switch_interval_s)
        now = time.monotonic_ns()
        for srt in self._sessions.values():
            srt.t0_ns = now - srt.core.tick * srt.dt_ns
            srt.rate_start_ns = now
            if srt.core.recording:
                self._start_recording(srt)
        self._thread = threading.Thread(target=self._run_loop, name="cocarry-physics", daemon=True)
        self._thread.start()
        self._claims_thread = threading.Thread(target=self._watch_claims, name="cocarry-claims", daemon=True)
        self._claims_thread.start()
        self._reply_thread = threading.Thread(target=self._reply_loop, name="cocarry-replies", daemon=True)
        self._reply_thread.start()
        log.info(
            "server %s serving session(s) %s; zenoh %s",
            self.config.server_id,
            ", ".join(self._sessions),
            self._endpoints_text(),
        )

    def _zenoh_config(self) -> zenoh.Config:
        """The server's Zenoh config; with ``downsample_inputs`` plus ingress downsampling of every served trainee's
        input key (Zenoh drops a flood's excess before any Python runs: security.input_interceptors), appended to
        the file's own."""
        from . import security

        conf = self.config.zenoh()
        if not self.config.downsample_inputs:
            return conf
        rates: dict[str, float] = {}
        for srt in self._sessions.values():
            rates.update(security.input_rate_limits(srt.name, srt.core.cfg, srt.core.params))
        block = security.input_interceptors(rates, rule_id=f"cocarry-server-{self.config.server_id}").get("downsampling", [])
        if block:
            try:
                existing = json.loads(conf.get_json("downsampling") or "[]") or []
            except Exception:  # noqa: BLE001 - no such key
                existing = []
            conf.insert_json5("downsampling", json.dumps([*existing, *block]))
        return conf

    def _endpoints_text(self) -> str:
        listen = list(self.config.listen) or ([] if self.config.connect or self.config.zenoh_config else [DEFAULT_LISTEN])
        mode = self.config.resolved_mode
        parts = [f"{mode} mode" if mode else "mode from the config file"]
        if listen:
            parts.append("listening on " + ", ".join(listen))
        if self.config.connect:
            parts.append("connected to " + ", ".join(self.config.connect))
        if self.config.zenoh_config:
            parts.append(f"config {self.config.zenoh_config}")
        return "; ".join(parts)

    def _declare_all(self) -> None:
        z = self._zenoh
        assert z is not None
        # Learn which sessions other servers own (for conflicts and unknown-session reports).
        self._declared.append(
            z.liveliness().declare_subscriber(keys.all_servers(), self._on_server_token, history=True)
        )
        if self.config.connect or self.config.zenoh_config is not None:
            self._wait_for_peers(z)
        for srt in self._sessions.values():
            self._claim(z, srt)
        for srt in self._sessions.values():
            self._declare_session(z, srt)
        if self.config.report_unknown_sessions:
            for leaf in (keys.HANDLE, keys.MEASURED_WRENCH):
                self._declared.append(z.declare_subscriber(f"{keys.PREFIX}/*/*/{leaf}", self._on_input))
        else:
            for srt in self._sessions.values():
                srt.declared.append(z.declare_subscriber(keys.all_handles(srt.name), self._on_input))
                srt.declared.append(z.declare_subscriber(keys.all_measured_wrenches(srt.name), self._on_input))
        if self._on_open is not None:
            self._declared.extend(self._on_open(z))

    def _wait_for_peers(self, z: zenoh.Session) -> None:
        """Give the links to routers/peers a moment, so the token check sees the network."""
        deadline = time.monotonic() + self.config.token_check_s
        while time.monotonic() < deadline:
            info = z.info
            if list(info.routers_zid()) or list(info.peers_zid()):
                time.sleep(0.05)  # routing tables follow the link
                return
            time.sleep(0.02)

    def _claim(self, z: zenoh.Session, srt: _SessionRuntime) -> None:
        mine = keys.server_token_key(self.config.server_id, srt.name)
        owners = []
        # The query ends with its final reply (at once on an idle network); its timeout only matters when an
        # answer is slow, as on a loaded machine, where a short one let a second server in (issue 15).
        for reply in z.liveliness().get(keys.servers_of(srt.name), timeout=max(self.config.claim_check_s, self.config.token_check_s)):
            if reply.ok is not None and str(reply.ok.key_expr) != mine:
                owners.append(str(reply.ok.key_expr))
        with self._foreign_lock:  # and any token the liveliness subscriber's history brought meanwhile
            owners += [keys.server_token_key(sid, srt.name) for sid in sorted(self._foreign_tokens.get(srt.name, ()))
                       if keys.server_token_key(sid, srt.name) not in owners]  # fmt: skip
        if owners:
            raise SessionConflictError(
                f"session {srt.name!r} is already served by another server ({', '.join(owners)}); "
                f"stop that server, or pick another session name with --session NAME"
            )
        srt.claimed_ns = time.time_ns()
        srt.claimed_mono = time.monotonic()
        # the claim queryable first: whoever sees the token can at once ask when it was claimed
        srt.claim_queryable = z.declare_queryable(
            mine, lambda query, name=srt.name: self._on_claim_query(name, query), complete=True
        )
        srt.token = z.liveliness().declare_token(mine)

    def _declare_session(self, z: zenoh.Session, srt: _SessionRuntime) -> None:
        core = srt.core
        # Not express: an express put writes its own TCP frame in this (the physics) thread, 22-40 us
        # each; a queued put costs 2 us and Zenoh's TX task sends at once when the link is idle
        # (same round trip on loopback) and coalesces a tick's burst of WrenchOuts into one frame.
        # The wrenches outrank the state on the link.
        for name in core.trainee_names:
            key = core.wrench_keys[name]
            srt.publishers[key] = z.declare_publisher(key, priority=zenoh.Priority.INTERACTIVE_HIGH, congestion_control=DROP)
        # DROP, all of them, chosen (SPEC.md §1): the physics thread never waits on a full queue; a WrenchOut is
        # superseded 4 ms later, a SessionState 17 ms later, an Error's count rides in the next one
        srt.publishers[core.state_key] = z.declare_publisher(core.state_key, congestion_control=DROP)
        srt.publishers[core.error_key] = z.declare_publisher(core.error_key, congestion_control=DROP)
        for key in (*core.wrench_keys.values(), core.state_key):
            pub = srt.publishers[key]

            def heard(status: zenoh.MatchingStatus, key: str = key) -> None:
                srt.heard[key] = status.matching

            srt.declared.append(pub.declare_matching_listener(heard))
            # (setdefault: a subscriber the listener saw meanwhile is newer than this first reading)
            srt.heard.setdefault(key, pub.matching_status.matching)
        # Queries are taken in Zenoh's callbacks, rate-limited per querier there, and never wait in the physics
        # thread's way: Status is built for all waiting queries at most every status_every_s and replied by the
        # reply thread, the config from a cache, commands and joins handed to the physics thread (they change it).
        srt.queryables = {
            kind: z.declare_queryable(key, lambda query, kind=kind, srt=srt: self._on_query(kind, srt, query))
            for kind, key in (("status", keys.status_key(srt.name)), ("config", keys.config_key(srt.name)),
                              ("control", keys.control_key(srt.name)), ("join", keys.all_joins(srt.name)))
        }  # fmt: skip
        srt.declared.extend(srt.queryables.values())
        srt.declared.append(
            z.liveliness().declare_subscriber(
                keys.all_presence(srt.name), lambda sample, name=srt.name: self._on_presence(name, sample), history=True
            )
        )

    def serve_forever(self, duration: float | None = None) -> None:
        """Block until :meth:`stop` (or a signal handler calling it), or ``duration`` seconds."""
        self.start()
        deadline = None if duration is None else time.monotonic() + duration
        while not self._stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            remaining = 0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic()))
            self._stop.wait(remaining)
        if self.loop_error is not None:
            raise RuntimeError(f"physics thread failed: {self.loop_error!r}")
        if self.lost_sessions and not self._sessions:
            raise SessionConflictError("; ".join(self.lost_sessions.values()))

    def request_stop(self) -> None:
        """Ask the server to stop (safe from a signal handler); ``serve_forever`` returns."""
        self._stop.set()
        self._wake.set()

    def stop(self) -> None:
        """Stop the physics, undeclare everything, flush and close recordings, close Zenoh. Idempotent."""
        self.request_stop()
        if self._stopped.is_set():
            return
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self._claims_wake.set()
        if self._reply_thread is not None:
            self._replies.put(None)
            self._reply_thread.join(timeout=10.0)
            self._reply_thread = None
        if self._claims_thread is not None and self._claims_thread.is_alive():
            self._claims_thread.join(timeout=10.0)
            self._claims_thread = None
        for srt in [*self._sessions.values(), *self._dropped.values()]:
            self._undeclare_session(srt)
            self._stop_recording(srt, wait=True)
        for closer in self._closers:
            closer.join(timeout=30.0)
        self._closers.clear()
        for entity in self._declared:
            _undeclare(entity)
        self._declared.clear()
        self._close_zenoh()
        if self._old_switch_interval is not None:
            sys.setswitchinterval(self._old_switch_interval)
            self._old_switch_interval = None
        self._stopped.set()
        log.info("server %s stopped", self.config.server_id)

    def _undeclare_session(self, srt: _SessionRuntime) -> None:
        """Undeclare everything of one session: token first (other servers see it go), then the rest."""
        if srt.token is not None:
            _undeclare(srt.token)
            srt.token = None
        for entity in srt.declared:
            _undeclare(entity)
        srt.declared.clear()
        for pub in srt.publishers.values():
            _undeclare(pub)
        srt.publishers.clear()
        srt.queryables = {}
        if srt.claim_queryable is not None:
            _undeclare(srt.claim_queryable)
            srt.claim_queryable = None

    def _close_zenoh(self) -> None:
        z, self._zenoh = self._zenoh, None
        if z is not None:
            try:
                z.close()
            except zenoh.ZError:
                pass

    # ---- Zenoh callbacks (never touch a SessionCore) --------------------------------
    def _on_input(self, sample: zenoh.Sample) -> None:
        receive_ns = time.time_ns()
        key = str(sample.key_expr)
        if not self._prefilter(key):
            return
        payload = sample.payload
        # Bound what sits in the queue: anything over the limit is rejected as oversized
        # anyway, so keep just enough bytes to prove it (the recording holds the same bytes).
        data = payload.to_bytes() if len(payload) <= codec.MAX_MESSAGE_BYTES else payload.to_bytes()[: codec.MAX_MESSAGE_BYTES + 1]
        if len(self._inbox) == self._inbox.maxlen:
            self.inbox_dropped += 1
        self._inbox.append((key, data, receive_ns))
        self._wake.set()

    def _prefilter(self, key: str) -> bool:
        """Whether an input may go on to the physics thread: a bucket per trainee key at ``input_prefilter`` ×
        the session's own limit (which stays the rule: it counts and records what it refuses), so a flood is
        cut here, in Zenoh's thread, before it costs the loop anything; the drops are counted as rate-limited.
        Keys of no served trainee share one bucket."""
        parts = key.split("/")
        srt = self._sessions.get(parts[2]) if len(parts) == 5 else None
        slot = srt.core._by_name.get(parts[3]) if srt is not None else None
        factor = self.config.input_prefilter
        if slot is None:
            return self._input_buckets.take("*", 2000.0, 2000.0)  # unknown session or trainee: reported, not flooded
        p = srt.core.params
        rate = srt.core._refill_per_s[slot.role]
        if self._input_buckets.take(key, rate * factor, p.burst * factor):
            return True
        srt.prefiltered[slot.name] += 1
        return False

    def _on_presence(self, session: str, sample: zenoh.Sample) -> None:
        parsed = keys.parse_presence_key(str(sample.key_expr))
        if parsed is not None:
            self._presence_events.append((session, parsed[1], sample.kind == zenoh.SampleKind.PUT))

    def _on_server_token(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_server_token_key(str(sample.key_expr))
        if parsed is None or parsed[0] == self.config.server_id:
            return
        server_id, session = parsed
        with self._foreign_lock:
            owners = self._foreign_tokens.setdefault(session, set())
            if sample.kind == zenoh.SampleKind.PUT:
                owners.add(server_id)
            else:
                owners.discard(server_id)
                if not owners:
                    del self._foreign_tokens[session]
        if session in self._sessions and sample.kind == zenoh.SampleKind.PUT:
            self._claims_wake.set()  # one of our sessions: resolve the conflict now

    def _on_claim_query(self, session: str, query: zenoh.Query) -> None:
        """Another server asks when we claimed ``session`` (its own claim rides in the query's attachment)."""
        srt = self._sessions.get(session)
        if srt is None:
            return  # given up meanwhile: no reply, the asker sees our token go
        asker = _parse_claim(query.attachment)
        held = self._held(srt)
        if asker is not None and asker[1] != self.config.server_id and (not held or self.trusts_claims):
            with self._foreign_lock:  # (a held session is not given up because someone says it claimed it first)
                self._claimants[(session, asker[1])] = (asker[0], asker[2])
            self._claims_wake.set()
        query.reply(
            keys.server_token_key(self.config.server_id, session),
            self._claim_status(session),
            attachment=_claim_attachment(srt.claimed_ns, self.config.server_id, held),
        )

    def _held(self, srt: _SessionRuntime) -> bool:
        """Whether ``srt`` is past its settling period: held, never deferred to another claimant after that
        (unless :attr:`trusts_claims`)."""
        return srt.claimed_mono > 0 and time.monotonic() - srt.claimed_mono >= self.config.settle_s

    @property
    def trusts_claims(self) -> bool:
        """Whether a held session still yields to another server's earlier claim: only where a claim cannot be
        forged, i.e. Zenoh access control decides who may declare ``@servers`` tokens (``trust_claims``)."""
        if self.config.trust_claims is not None:
            return self.config.trust_claims
        if self._trust_auto is None:
            conf = self.config.zenoh()

            def value(key: str) -> str:
                try:
                    return conf.get_json(key).strip()
                except Exception:  # noqa: BLE001 - no such key in this config
                    return "null"

            # a secured site (`cocarry security init`): the server logs in to routers whose ACL lets only
            # servers declare @servers tokens, or runs the access control itself
            self._trust_auto = value("access_control/enabled") == "true" or value("transport/auth/usrpwd/user") not in ("null", '""')
        return self._trust_auto

    def _claim_status(self, session: str) -> bytes:
        # no SessionCore access here (a Zenoh thread): the names are all the asker needs
        return pb.Status(schema_version=keys.SCHEMA_VERSION, session=session, server_id=self.config.server_id).SerializeToString()

    # ---- session ownership after the claim (the claims thread) -----------------------------
    def _watch_claims(self) -> None:
        """Find other servers claiming our sessions and resolve each conflict (see the module docstring)."""
        period = self.config.conflict_check_s
        next_poll = time.monotonic() + period if period > 0 else float("inf")
        tries: collections.Counter[tuple[str, str]] = collections.Counter()
        warned: set[tuple[str, str]] = set()
        while not self._stop.is_set():
            self._claims_wake.wait(max(0.0, min(next_poll - time.monotonic(), 0.5)))
            self._claims_wake.clear()
            if self._stop.is_set():
                return
            try:
                if time.monotonic() >= next_poll:
                    next_poll = time.monotonic() + period
                    self._poll_server_tokens()
                self._resolve_conflicts(tries, warned)
            except Exception:  # noqa: BLE001 - a closing session must not kill the watch
                if not self._stop.is_set():
                    log.exception("session ownership check failed")

    def _poll_server_tokens(self) -> None:
        """Backup for a missed token sample: ask for every served session's @servers tokens."""
        z = self._zenoh
        if z is None:
            return
        for name in self.session_names:
            found = set()
            for reply in z.liveliness().get(keys.servers_of(name), timeout=self.config.token_check_s):
                parsed = keys.parse_server_token_key(str(reply.ok.key_expr)) if reply.ok is not None else None
                if parsed is not None and parsed[0] != self.config.server_id and parsed[1] == name:
                    found.add(parsed[0])
            with self._foreign_lock:
                # replaced, not merged: a server that died since drops out (its DELETE may be missed too)
                self._polled_tokens[name] = found

    def _resolve_conflicts(self, tries: collections.Counter[tuple[str, str]], warned: set[tuple[str, str]]) -> None:
        """Who keeps a session two servers claim. A session still settling (``settle_s`` after its claim)
        defers to a server that holds it, or claimed it earlier (``(claimed_ns, server_id)``, as two
        newcomers both compute it), or does not say: the newcomer refuses the session as at start. A held
        session is never given up because of what another server says (a token, a claim: in the unsecured
        default anyone on the network can say it); the conflict is logged and announced on the session's
        error key instead. Only with :attr:`trusts_claims` does a held session still go to an earlier claim."""
        me = self.config.server_id
        trust = self.trusts_claims
        for name, srt in list(self._sessions.items()):
            with self._foreign_lock:
                others = set(self._foreign_tokens.get(name, ())) | self._polled_tokens.get(name, set())
                asked = {sid: ns for (session, sid), ns in self._claimants.items() if session == name}
            held = self._held(srt)
            for other in sorted(others | set(asked)):
                if other == me or (name, other) in warned:
                    continue
                if held and not trust:
                    warned.add((name, other))
                    self._announce_kept(name, srt, other)
                    continue
                claim = asked.get(other)
                if claim is None and other in others:
                    claim = self._ask_claim(name, srt, other)
                if claim is None:
                    tries[(name, other)] += 1
                    if tries[(name, other)] < 3:
                        self._claims_wake.set()  # ask again soon (the other's queryable may still be on its way)
                        time.sleep(0.1)
                        continue
                    with self._foreign_lock:
                        still_there = other in self._foreign_tokens.get(name, ()) or other in self._polled_tokens.get(name, ())
                    if not still_there:
                        del tries[(name, other)]  # it went away while we asked: no conflict left
                        continue
                    log.warning("session %s: server %s does not say when it claimed the session; comparing server ids only", name, other)
                    claim = (-1, False)  # unknown: only the server ids decide, the same way on both sides
                claimed, other_held = claim
                if not held and other_held:
                    mine_first = False  # a newcomer defers to a server holding the session
                else:
                    mine_first = (srt.claimed_ns, me) < (claimed, other) if claimed >= 0 else me < other
                if mine_first:
                    warned.add((name, other))
                    log.warning(
                        "session %s: server %s claims it too, but later (%s vs our %s ns); it must stop serving it",
                        name, other, claimed if claimed >= 0 else "unknown", srt.claimed_ns,
                    )
                else:
                    reason = self._conflict_reason(name, srt, other, claimed) if held else self._refusal_reason(name, other, other_held)
                    self._drop_requests.append((name, reason))
                    self._wake.set()
                    break  # this session is lost: no need to compare it with anyone else
            with self._foreign_lock:
                for sid in asked:  # handled; a claim query arriving meanwhile stays for the next round
                    self._claimants.pop((name, sid), None)

    def _refusal_reason(self, name: str, other: str, other_held: bool) -> str:
        """Why a newcomer (a session still settling) gives the session up: the start-up refusal's words."""
        why = "it holds the session" if other_held else "it claimed the session first"
        return (
            f"session {name!r} is already served by another server ({keys.server_token_key(other, name)}: {why}; "
            f"this server {self.config.server_id!r} had claimed it {self.config.settle_s:g} s ago at most and stops serving it); "
            f"stop that server, or pick another session name with --session NAME"
        )

    def _announce_kept(self, name: str, srt: _SessionRuntime, other: str) -> None:
        """A held session claimed by another server (or by anyone declaring its token): keep it, say so once."""
        message = (
            f"server {other!r} claims session {name!r} too; server {self.config.server_id!r} holds it "
            f"(since {srt.claimed_ns} ns, Unix time) and keeps serving it. If {other!r} is a real server, stop it; "
            f"a session is given up only by its own server (see docs/deployment.md, trust)"
        )
        log.warning("%s", message)
        z = self._zenoh
        if z is None:
            return
        err = pb.Error(schema_version=keys.SCHEMA_VERSION, session=name, code=pb.ERROR_UNSPECIFIED, message=message, count=1)
        try:
            z.put(keys.error_key(name), err.SerializeToString())
        except zenoh.ZError:
            log.warning("session %s: could not publish the conflict notice", name)

    def _ask_claim(self, name: str, srt: _SessionRuntime, other: str) -> tuple[int, bool] | None:
        """When ``other`` claimed ``name`` and whether it holds it (None if it did not answer); the question
        carries our own claim."""
        z = self._zenoh
        if z is None:
            return None
        replies = z.get(
            keys.server_token_key(other, name),
            payload=self._claim_status(name),
            attachment=_claim_attachment(srt.claimed_ns, self.config.server_id, self._held(srt)),
            timeout=self.config.claim_query_s,
        )
        for reply in replies:
            if reply.ok is not None:
                claim = _parse_claim(reply.ok.attachment)
                if claim is not None and claim[1] == other:
                    return claim[0], claim[2]
        return None

    def _conflict_reason(self, name: str, srt: _SessionRuntime, other: str, claimed: int) -> str:
        me = self.config.server_id
        if claimed >= 0:
            when = f"it claimed the session at {claimed} ns, this server at {srt.claimed_ns} ns (Unix time)"
            rule = "the earlier claim keeps the session" if claimed != srt.claimed_ns else "equal times: the smaller server id keeps it"
        else:
            when, rule = "its claim time is unknown", "the smaller server id keeps the session"
        return (
            f"server {me!r} stopped serving session {name!r}: server {other!r} serves it too and keeps it "
            f"({when}; {rule}). Trainees of {name!r} are served by {other!r}; "
            f"to run both, give this server's session another name with --session NAME"
        )

    def _apply_drops(self) -> None:
        """Physics thread: give up the sessions the claims thread found owned by another server."""
        while self._drop_requests:
            name, reason = self._drop_requests.popleft()
            srt = self._sessions.get(name)
            if srt is None:
                continue
            log.error("%s", reason)
            err = pb.Error(schema_version=keys.SCHEMA_VERSION, session=name, code=pb.ERROR_UNSPECIFIED, message=reason, count=1)
            try:
                pub = srt.publishers.get(srt.core.error_key)
                if pub is not None:
                    pub.put(err.SerializeToString())
            except zenoh.ZError:
                log.warning("session %s: could not publish the step-down error", name)
            if srt.recorder is not None:
                srt.recorder.put_output(srt.core.error_key, err, time.time_ns())
            self._undeclare_session(srt)
            self._stop_recording(srt, wait=False)
            # swap in new dicts: other threads read these without the physics thread's help
            self._dropped = {**self._dropped, name: srt}
            self._sessions = {k: v for k, v in self._sessions.items() if k != name}
            self.lost_sessions[name] = reason
            if not self._sessions:
                log.error("server %s has no session left; stopping", self.config.server_id)
                self.request_stop()

    # ---- the physics thread -----------------------------------------------------------
    def _run_loop(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.clear()
                if self._drop_requests:
                    self._apply_drops()
                self._drain_inputs()
                self._drain_presence()
                if self._commands:
                    self._serve_commands()
                for srt in self._sessions.values():
                    self._serve_queries(srt)
                now = time.monotonic_ns()
                wake_at = now + int(self.config.batch_ms * 1e6)
                for srt in self._sessions.values():
                    # (a wake for one trainee's pose leaves the other sessions alone: with 16 sessions a pass
                    # over all of them cost more than the pose's own tick)
                    if srt.due_ns > now and not srt.touched:
                        wake_at = min(wake_at, srt.due_ns)
                        continue
                    srt.touched = False
                    try:
                        srt.due_ns = self._advance_session(srt, now)
                    except Exception as exc:  # noqa: BLE001 - one session's failure must not stop the others
                        srt.due_ns = now + int(self.config.batch_ms * 1e6)  # tried again a batch later, not in a spin
                        self._session_failed(srt, f"the server failed to advance it ({type(exc).__name__}: {exc})", exc)
                    wake_at = min(wake_at, srt.due_ns)
                delay = (wake_at - time.monotonic_ns()) * 1e-9
                if delay > 0:
                    self._wake.wait(delay)
        except BaseException as exc:  # noqa: BLE001 - reported by serve_forever; never silently lost
            self.loop_error = exc
            log.exception("physics thread failed")
            self._stop.set()

    def _advance_session(self, srt: _SessionRuntime, now: int) -> int:
        """Advance one session towards the wall clock; return when it next needs the thread."""
        core = srt.core
        behind = (now - srt.t0_ns) // srt.dt_ns - core.tick
        if behind > self.config.max_lag_ticks:
            dropped = behind - self.config.max_lag_ticks
            srt.overruns += dropped
            srt.t0_ns += dropped * srt.dt_ns
            behind = self.config.max_lag_ticks
        # While inputs, commands or joins wait, or an input waits for its answer, one tick a pass, so they are taken
        # in and answered soon; when quiet, a whole batch in one call (the same outputs, tick for tick: a quiet
        # tick's fixed cost, ~40 us for 4 trainees, is paid once a batch)
        busy = self._inbox or self._commands or srt.has_unanswered()
        cap = self.config.max_batch_ticks if busy else max(self.config.max_batch_ticks, srt.batch_ticks)
        n = min(max(behind, 0), cap)
        if n == 0 and behind > -self.config.max_lead_ticks and srt.has_unanswered():
            n = 1  # answer a fresh input now: the session may lead the wall clock by max_lead_ticks
        if n > 0:
            outputs = core.advance(n)
            srt.rate_ticks += n
            self._publish(srt, outputs)
            if srt.recorder is not None and core.tick >= srt.next_checkpoint_tick:
                self._checkpoint(srt)
        elapsed = now - srt.rate_start_ns
        if elapsed >= 250_000_000:  # tick rate over 0.25 s windows, smoothed
            rate = srt.rate_ticks * 1e9 / elapsed
            srt.tick_rate_hz = rate if srt.tick_rate_hz == 0.0 else 0.5 * (srt.tick_rate_hz + rate)
            srt.rate_ticks = 0
            srt.rate_start_ns = now
        if behind > n:
            return now  # still behind: come straight back after draining inputs
        next_tick = core.tick + (1 if srt.has_unanswered() else srt.batch_ticks - core.tick % srt.batch_ticks)
        return srt.t0_ns + next_tick * srt.dt_ns

    def _session_failed(self, srt: _SessionRuntime, why: str, exc: BaseException | None = None) -> None:
        """The last line behind the core's own guard: pause the session (a recorded pause command, so a
        replay pauses where it did), say why on its error key, and go on serving the other sessions."""
        if exc is not None:
            log.error("session %s: %s", srt.name, why, exc_info=exc)
        else:
            log.error("session %s: %s", srt.name, why)
        try:
            pause = pb.Command(schema_version=keys.SCHEMA_VERSION, session=srt.name, pause=True).SerializeToString()
            _reply, recorded = srt.core.command(pause, time.time_ns())
            if srt.recorder is not None:
                srt.recorder.put_input(recorded)
        except Exception:  # noqa: BLE001 - the core itself is broken: stop ticking it
            log.exception("session %s: could not pause it", srt.name)
        srt.t0_ns = time.monotonic_ns() - srt.core.tick * srt.dt_ns  # no catching up on the ticks lost meanwhile
        err = pb.Error(schema_version=keys.SCHEMA_VERSION, session=srt.name, code=pb.ERROR_UNSPECIFIED, count=1,
                       message=f"session {srt.name!r} paused: {why}; nothing of it was published; send reset, then resume")
        try:
            pub = srt.publishers.get(srt.core.error_key)
            if pub is not None:
                pub.put(err.SerializeToString())
        except zenoh.ZError:
            pass

    @staticmethod
    def _finite_output(msg: Message) -> bool:
        """Whether an output about to be published is finite where a trainee's hands or eyes would feel it."""
        if isinstance(msg, pb.WrenchOut):
            f, t = msg.wrench.force, msg.wrench.torque
            return math.isfinite(f.x + f.y + f.z + t.x + t.y + t.z)
        if isinstance(msg, pb.SessionState):
            p, v, w = msg.payload_pose.position, msg.payload_twist.linear, msg.payload_twist.angular
            return math.isfinite(p.x + p.y + p.z + v.x + v.y + v.z + w.x + w.y + w.z)
        return True

    def _drain_inputs(self) -> None:
        inbox = self._inbox
        while inbox:
            try:
                key, data, receive_ns = inbox.popleft()
            except IndexError:
                break
            parts = key.split("/")
            srt = self._sessions.get(parts[2]) if len(parts) == 5 else None
            if srt is None:
                self._unknown_session(key, parts)
                continue
            recorded = srt.core.submit(key, data, receive_ns)
            srt.touched = True
            if srt.recorder is not None:
                srt.recorder.put_input(recorded)

    def _unknown_session(self, key: str, parts: list[str]) -> None:
        name = parts[2] if len(parts) == 5 else ""
        if name in self._dropped:
            return  # given up to another server, which serves it
        with self._foreign_lock:
            if self._foreign_tokens.get(name):
                return  # another server's session: not ours to judge
        self.unknown_session_rejected += 1
        count_key = name if len(self._unknown_counts) < 1024 or name in self._unknown_counts else "*"
        self._unknown_counts[count_key] += 1
        if not keys.is_valid_name(name) or self._zenoh is None:
            return
        now = time.monotonic_ns()
        if now - self._unknown_last_error_ns.get(count_key, -(10**18)) < 100_000_000:
            return  # at most 10 Errors a second per unknown session
        self._unknown_last_error_ns[count_key] = now
        trainee = parts[3] if keys.is_valid_name(parts[3]) else ""
        served = ", ".join(self._sessions)
        err = pb.Error(
            schema_version=keys.SCHEMA_VERSION,
            session=name,
            trainee=trainee,
            code=pb.ERROR_UNKNOWN_SESSION,
            message=f"no server runs session {name!r} (this server {self.config.server_id!r} runs: {served}); "
            f"check the session name, or start a server with --session {name}",
            count=self._unknown_counts[count_key],
        )
        try:
            self._zenoh.put(keys.error_key(name), err.SerializeToString())
        except zenoh.ZError:
            log.warning("could not publish the unknown-session error for %r", name)

    def _drain_presence(self) -> None:
        while self._presence_events:
            session, trainee, alive = self._presence_events.popleft()
            srt = self._sessions.get(session)
            if srt is None:
                continue
            if alive:
                srt.presence.add(trainee)
                known = trainee in srt.core.trainee_names
                log.info("session %s: trainee %s connected%s", session, trainee, "" if known else " (not in the config)")
            else:
                srt.presence.discard(trainee)
                log.info(
                    "session %s: trainee %s disconnected; released after %.3g s without input",
                    session,
                    trainee,
                    srt.core.params.release_timeout_s,
                )

    def _on_query(self, kind: str, srt: _SessionRuntime, query: zenoh.Query) -> None:
        """Zenoh thread: rate-limit the querier, then queue the query for whoever answers it."""
        who = _querier(query)
        rate = self.config.query_rate_hz
        limited = not self._query_buckets.take((kind, who), rate, rate)
        if kind == "join" and not limited:  # joins also per trainee key, whoever asks
            limited = not self._query_buckets.take(("join", str(query.key_expr)), 5.0, 10.0)
        if limited:
            self.queries_limited += 1
            try:
                query.reply_err(f"rate limited: more than {rate:g} {kind} queries a second from this client".encode())
            except zenoh.ZError:
                pass
            query.drop()
            return
        if kind == "status":
            srt.status_waiting.append(query)
        elif kind == "config":
            self._replies.put(([query], keys.config_key(srt.name), self._config_reply(srt)))
        elif len(self._commands) == self._commands.maxlen:
            self.queries_limited += 1
            query.reply_err(b"server busy: too many commands and joins waiting")
            query.drop()
        else:
            self._commands.append((kind, srt, query, time.time_ns()))
            self._wake.set()

    def _config_reply(self, srt: _SessionRuntime) -> bytes:
        cfg, params, data = srt.config_reply
        core = srt.core
        if cfg is not core.cfg or params is not core.params:  # (frozen: a change replaces them)
            cfg, params = core.cfg, core.params
            from .config import session_toml

            text = session_toml(cfg, params)
            every = params.wrench_every_ticks  # (what a Join asking no rate is granted)
            data = pb.JoinReply(schema_version=keys.SCHEMA_VERSION, accepted=True, config_toml=text, wrench_every_ticks=every,
                                wrench_rate_hz=core.wrench_rate_hz(every)).SerializeToString()  # fmt: skip
            srt.config_reply = (cfg, params, data)
        return data

    def _reply_loop(self) -> None:
        """The reply thread: answers queries with bytes made elsewhere, so no reply costs the physics thread."""
        while True:
            job = self._replies.get()
            if job is None:
                return
            queries, key, data = job
            for query in queries:
                try:
                    # on the session's own key, not the query's (a wildcard status query through a router
                    # would otherwise keep one reply for all servers: Zenoh consolidates by key)
                    query.reply(key, data)
                except zenoh.ZError:
                    pass
                except Exception:  # noqa: BLE001 - a bad query must not stop the replies
                    log.exception("reply failed")
                finally:
                    query.drop()

    def _serve_queries(self, srt: _SessionRuntime) -> None:
        """Physics thread: one Status for every status query waiting, at most every ``status_every_s``."""
        waiting = srt.status_waiting
        if not waiting:
            return
        now = time.monotonic_ns()
        if now - srt.status_built_ns < self.config.status_every_s * 1e9:
            return
        srt.status_built_ns = now
        queries = []
        while waiting:
            try:
                queries.append(waiting.popleft())
            except IndexError:
                break
        try:
            data = self.status(srt.name).SerializeToString()
        except Exception:  # noqa: BLE001
            log.exception("session %s: status failed", srt.name)
            data = b""
        self._replies.put((queries, keys.status_key(srt.name), data))

    def _serve_commands(self) -> None:
        """Physics thread: apply the commands and joins the callbacks queued (they change the core)."""
        handlers = {"control": self._reply_control, "join": self._reply_join}
        while self._commands:
            try:
                kind, srt, query, _receive_ns = self._commands.popleft()
            except IndexError:
                break
            if srt.name not in self._sessions:
                query.drop()
                continue
            srt.touched = True
            try:
                handlers[kind](srt, query)
            except Exception:  # noqa: BLE001 - a bad query must not stop the loop
                log.exception("session %s: %s query failed", srt.name, kind)
            finally:
                query.drop()

    def _reply_control(self, srt: _SessionRuntime, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        reply, recorded = srt.core.command(payload, time.time_ns())
        if srt.recorder is not None:
            srt.recorder.put_input(recorded)
        query.reply(query.key_expr, reply.SerializeToString())
        log.info("session %s: command -> ok=%s %s", srt.name, reply.ok, reply.message)
        if srt.core.recording and srt.recorder is None:
            self._start_recording(srt)
        elif not srt.core.recording and srt.recorder is not None:
            self._stop_recording(srt, wait=False)

    def _reply_join(self, srt: _SessionRuntime, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        key = str(query.key_expr)
        reply, recorded = srt.core.join(key, payload, time.time_ns())
        if srt.recorder is not None:
            srt.recorder.put_input(recorded)
        query.reply(query.key_expr, reply.SerializeToString())
        log.info("session %s: join %s -> %s %s", srt.name, key.split("/")[-2], reply.accepted, reply.reason)

    def _publish(self, srt: _SessionRuntime, outputs: Outputs) -> None:
        if not outputs:
            return
        now_ns = time.time_ns()
        core = srt.core
        alpha = self.config.status_latency_alpha
        make = srt.messages
        heard = srt.heard if srt.recorder is None else None  # (a recording keeps every output)
        for key, row in outputs:
            if heard is not None and not heard.get(key, True):
                srt.unheard += 1
                continue
            msg = make.message(row)  # the core speaks rows; the wire, messages
            if not self._finite_output(msg):  # (the core's guard stops these first: this is the belt to its braces)
                self._session_failed(srt, f"a non-finite {type(msg).__name__} for {key}")
                return
            if isinstance(msg, pb.WrenchOut):
                msg.server_time_ns = now_ns
                if msg.answers_seq and srt.answered_seq.get(msg.trainee) != msg.answers_seq:
                    srt.answered_seq[msg.trainee] = msg.answers_seq
                    received = core.last_receive_time_ns(msg.trainee)
                    if received:
                        sample_ms = (now_ns - received) * 1e-6
                        old = srt.latency_ms.get(msg.trainee)
                        srt.latency_ms[msg.trainee] = sample_ms if old is None else old + alpha * (sample_ms - old)
            elif isinstance(msg, pb.SessionState):
                msg.server_time_ns = now_ns
            pub = srt.publishers.get(key)
            data = msg.SerializeToString()
            try:
                if pub is not None:
                    pub.put(data)
                elif self._zenoh is not None:
                    self._zenoh.put(key, data)
            except zenoh.ZError:
                log.warning("session %s: publish on %s failed", srt.name, key)
            srt.published += 1
            if srt.recorder is not None:
                srt.recorder.put_output(key, msg, now_ns)

    # ---- status -------------------------------------------------------------------
    def status(self, session: str) -> pb.Status:
        """The full Status of ``session`` (core fields + server id, overruns, tick rate, latency, recording)."""
        srt = self._runtime(session)
        msg = srt.core.status()
        msg.server_id = self.config.server_id
        msg.tick_overruns = srt.overruns
        msg.tick_rate_hz = srt.tick_rate_hz
        msg.recording = srt.recorder is not None
        msg.recording_path = srt.recording_path
        for report in msg.trainees:
            report.latency_ms = srt.latency_ms.get(report.trainee, 0.0)
            cut = srt.prefiltered.get(report.trainee, 0)  # dropped in the Zenoh callback, before the session's bucket
            if cut:
                entry = next((e for e in report.rejected if e.reason == "ERROR_RATE_LIMITED"), None)
                if entry is None:
                    report.rejected.append(pb.RejectCount(reason="ERROR_RATE_LIMITED", count=cut))
                else:
                    entry.count += cut
        extra = {"ERROR_UNKNOWN_SESSION": self.unknown_session_rejected, "INBOX_OVERFLOW": self.inbox_dropped,
                 "QUERY_RATE_LIMITED": self.queries_limited}
        for entry in msg.rejected:
            if entry.reason in extra:
                entry.count += extra.pop(entry.reason)
        for reason, count in extra.items():
            if count:
                msg.rejected.append(pb.RejectCount(reason=reason, count=count))
        return msg

    def presence(self, session: str) -> set[str]:
        """Trainees whose presence token is alive (as last seen by the physics thread)."""
        return set(self._runtime(session).presence)

    # ---- recording ------------------------------------------------------------------
    def _start_recording(self, srt: _SessionRuntime) -> None:
        if self._open_recorder is None:
            log.warning("session %s: recording asked for, but this server was started without a recorder "
                        "(cocarry serve and cocarry demo have one; TrainingServer(open_recorder=...) in code)", srt.name)
            return
        directory = Path(self.config.record_dir or DEFAULT_RECORD_DIR)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = directory / f"{srt.name}-{stamp}-t{srt.core.tick}.mcap"
        request = RecordingRequest(
            path=path,
            session=srt.name,
            config_toml=srt.core.config_toml(),
            metadata={
                "server_id": self.config.server_id,
                "start_tick": str(srt.core.tick),
                "from_initial_state": "true" if srt.core.tick == 0 else "false",
                **({"task": json.dumps(srt.task)} if getattr(srt, "task", None) else {}),
            },
            payload_size=tuple(srt.core.cfg.payload.size),
            rotate_bytes=self.config.rotate_bytes,
            rotate_duration_s=self.config.rotate_duration_s,
            max_queue=self.config.recorder_queue,
        )
        try:
            srt.recorder = self._open_recorder(request)
        except (OSError, ValueError) as exc:
            log.error("session %s: cannot record to %s: %s", srt.name, path, exc)
            return
        srt.recording_path = str(path)
        self._checkpoint(srt)  # first thing in the file: a recording started late replays from here
        log.info("session %s: recording to %s", srt.name, path)

    def _checkpoint(self, srt: _SessionRuntime) -> None:
        """Record the core's checkpoint (physics thread, between ticks: inputs since go after it)."""
        srt.recorder.put_checkpoint(srt.core.checkpoint_later(), time.time_ns())  # the JSON is made on the recorder thread
        srt.next_checkpoint_tick = srt.core.tick + max(1, round(self.config.checkpoint_interval_s / srt.core.cfg.dt))

    def _stop_recording(self, srt: _SessionRuntime, wait: bool) -> None:
        recorder, srt.recorder = srt.recorder, None
        if recorder is None:
            return

        def finish() -> None:
            try:
                stats = recorder.stop()
                log.info(
                    "session %s: recording closed (%s messages, %s dropped) %s",
                    srt.name,
                    stats.get("messages"),
                    sum(t.get("dropped", 0) for t in stats.get("topics", {}).values()),
                    srt.recording_path,
                )
            except Exception:  # noqa: BLE001
                log.exception("session %s: closing the recording failed", srt.name)

        if wait:
            finish()
        else:  # closing drains the queue and writes the summary: never on the physics thread
            closer = threading.Thread(target=finish, name="cocarry-recorder-close", daemon=False)
            closer.start()
            self._closers.append(closer)


def _claim_attachment(claimed_ns: int, server_id: str, held: bool = False) -> bytes:
    """The claim record riding in claim queries and replies (Status has no field for it yet)."""
    return json.dumps({"claimed_ns": int(claimed_ns), "server_id": server_id, "held": bool(held)}).encode()


def _parse_claim(attachment: Any) -> tuple[int, str, bool] | None:
    """(claimed_ns, server_id, held) of a claim attachment, None if missing or malformed."""
    if attachment is None:
        return None
    try:
        record = json.loads(attachment.to_bytes())
        claimed, server_id, held = int(record["claimed_ns"]), str(record["server_id"]), record.get("held", False) is True
    except (ValueError, TypeError, KeyError, AttributeError):
        return None
    return (claimed, server_id, held) if claimed > 0 and keys.is_valid_name(server_id) else None


def _undeclare(entity: Any) -> None:
    try:
        entity.undeclare()
    except Exception:  # noqa: BLE001 - already gone with the session
        pass


def install_signal_handlers(server: TrainingServer) -> None:
    """SIGINT/SIGTERM -> ``server.request_stop()`` (only from the main thread)."""

    def handler(signum: int, _frame: object) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        server.request_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
