"""``cocarry serve --workers N``: the sessions spread over N worker processes behind one Zenoh router.

The parent process runs no physics. It opens a Zenoh router (as ``cocarry router`` does) on the
``--listen`` endpoints the user gave (and connects it to the ``--connect`` ones), plus one extra
loopback endpoint ``tcp/127.0.0.1:<free port>`` for its workers. Each worker is a ``cocarry serve
--workers 1`` child in client mode connected to that loopback endpoint, with its own server id
``<server-id>-w<k>`` and the sessions it owns: session number ``i`` (in the order given) goes to worker
``i mod N`` (round-robin). Trainees, dashboards and ``cocarry status`` connect to the parent's endpoints
exactly as to a one-process server; Zenoh routes each session's keys to the worker that declared them.
No message passes through anything but Zenoh: the parent only supervises.

Supervision: a worker that exits while the parent is not stopping (killed, crashed, any exit code but
3) is started again with the same server id and the same sessions, each resumed from its last
:class:`pb.Checkpoint` (``SessionSpec(resume_from=...)``): the newest one in the recordings that the dead
worker wrote (found in the record directory by session name and server id; a recording carries one a
``--checkpoint-interval``, and a killed writer loses at most its last second), else the one that
worker itself had resumed from. Without a recording (``--no-record``) there is no checkpoint and the
session starts afresh at tick 0 (logged). The restarted worker records to a new file. A worker that dies
within :data:`QUICK_DEATH_S` of its start ``restart_limit`` times in a row is not started again: the
parent stops the others and exits 1, naming the worker's sessions and the reason (its exit code or
signal and its last message). Exit code 3 from a worker (its sessions are served by another server) is
not retried; the parent exits 3 once no worker is left.

SIGINT/SIGTERM to the parent: every worker gets SIGTERM (each closes its recordings), the parent waits
for them (``STOP_TIMEOUT_S``), then closes the router. Workers run in their own process group (a
Ctrl-C in the terminal reaches only the parent, which stops them in order) and get SIGTERM from the
kernel if the parent dies (Linux ``PR_SET_PDEATHSIG``), so none outlives it.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import glob
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from ..protocol import codec, keys
from ..protocol import cocarry_pb2 as pb
from ..server.runtime import DEFAULT_LISTEN, ServerConfig

log = logging.getLogger("cocarry.workers")

QUICK_DEATH_S = 30.0  # a worker that dies sooner than this after its start died "quickly"
DEFAULT_RESTART_LIMIT = 5  # quick deaths in a row before the parent gives up
STOP_TIMEOUT_S = 30.0  # how long stopping workers may take to close their recordings
TOKEN_GONE_S = 10.0  # how long a restart waits for the dead worker's @servers tokens to leave the router
WORKER_ENV = "COCARRY_WORKER_OF"  # set in a worker's environment: the parent's pid
_RECORDING_RE = r"-\d{8}T\d{6}Z-t\d+(?:-part\d{4})?\.mcap"


def worker_id(base: str, index: int) -> str:
    """Server id of worker ``index`` (1-based): ``<base>-w<index>``, within the 64-character name limit."""
    suffix = f"-w{index}"
    return keys.check_name(base[: 64 - len(suffix)].rstrip("-_.") + suffix, "server id")


def assign(session_names: list[str], n_workers: int) -> list[list[str]]:
    """Round-robin by order given: session ``i`` goes to worker ``i mod n`` (every worker gets one at least).

    >>> assign(["a", "b", "c"], 2)
    [['a', 'c'], ['b']]
    """
    n = max(1, min(n_workers, len(session_names)))
    return [session_names[k::n] for k in range(n)]


def worker_init() -> None:
    """In a worker (started by :class:`Supervisor`): die with the parent (SIGTERM, so recordings close)."""
    parent = os.environ.pop(WORKER_ENV, None)
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the parent died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def latest_checkpoint(record_dir: Path, session: str, server_id: str, exclude: set[Path]) -> tuple[pb.Checkpoint, Path] | None:
    """The newest readable checkpoint of ``session`` in the recordings ``server_id`` wrote into
    ``record_dir`` (files in ``exclude`` left out), with its file; None if there is none."""
    from ..recordings.reader import Recording
    from ..recordings.recorder import CHECKPOINT_TOPIC

    pattern = re.compile(re.escape(session) + _RECORDING_RE)
    found = []
    for path in record_dir.glob(f"{glob.escape(session)}-*.mcap"):
        if path in exclude or not pattern.fullmatch(path.name):
            continue
        try:
            found.append((path.stat().st_mtime_ns, path.name, path))
        except OSError:
            continue
    for _mtime, _name, path in sorted(found, reverse=True):
        try:
            rec = Recording(path, all_parts=False)
            if rec.session != session or rec.user_metadata.get("server_id") != server_id:
                continue
            last = None
            for m in rec.messages(topics=[CHECKPOINT_TOPIC]):
                try:
                    cp = m.decode()
                except Exception:  # noqa: BLE001 - an unreadable checkpoint is passed over
                    continue
                if isinstance(cp, pb.Checkpoint) and cp.session == session and cp.core_json:
                    last = cp
        except (OSError, ValueError) as exc:
            log.warning("session %s: cannot read %s for a checkpoint (%s)", session, path, exc)
            continue
        if last is not None:
            return last, path
    return None


def _recordings_of(record_dir: Path | None, sessions: list[str]) -> set[Path]:
    if record_dir is None:
        return set()
    return {p for s in sessions for p in record_dir.glob(f"{glob.escape(s)}-*.mcap")}


def _free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _how_it_ended(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def _names(sessions: list[str]) -> str:
    return ", ".join(repr(s) for s in sessions)


@dataclass
class Worker:
    """One worker slot: its sessions, its current process, what its sessions resume from."""

    index: int
    server_id: str
    sessions: list[str]
    session_args: list[str]  # the --session arguments, as given
    extra_args: list[str]
    proc: subprocess.Popen | None = None
    started_mono: float = 0.0
    incarnation: int = 0
    quick_deaths: int = 0
    restart_at: float | None = None
    files_before: set[Path] = field(default_factory=set)
    resume: dict[str, pb.Checkpoint] = field(default_factory=dict)
    tail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=40))
    relay: threading.Thread | None = None
    waiting_ready: set[str] = field(default_factory=set)
    done: bool = False  # not restarted again (exit 3, or stopping)

    @property
    def label(self) -> str:
        return f"w{self.index}"

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def last_message(self) -> str:
        """The worker's last ``cocarry serve:`` line (its own account of why it stopped), else its last line."""
        lines = [line.strip() for line in self.tail if line.strip()]
        for line in reversed(lines):
            if line.startswith("cocarry serve:"):
                return line
        return lines[-1] if lines else ""


class Supervisor:
    """The parent of ``cocarry serve --workers N``: the router, the workers, their restarts."""

    def __init__(
        self,
        args: argparse.Namespace,
        config: ServerConfig,
        n_workers: int,
        worker_args: list[str],
        restart_limit: int = DEFAULT_RESTART_LIMIT,
    ) -> None:
        self.args = args
        self.config = config
        self.record_dir = config.record_dir
        self.restart_limit = max(1, restart_limit)
        self.stop_event = threading.Event()
        self.z: zenoh.Session | None = None
        self.worker_endpoint = ""
        self.tmp = Path(tempfile.mkdtemp(prefix="cocarry-workers-"))
        names = [s.name for s in config.sessions]
        texts = dict(zip(names, args.session)) if args.session else {}
        self.workers: list[Worker] = []
        for k, owned in enumerate(assign(names, n_workers), start=1):
            extra = list(worker_args)
            # Unknown-session reports need every input of every session: only worker 1 keeps them (the others
            # subscribe to their own sessions' keys only, or each would receive the whole site's traffic).
            if k > 1 and "--no-unknown-session-reports" not in extra:
                extra.append("--no-unknown-session-reports")
            session_args = [a for s in owned for a in ("--session", texts.get(s, s))]
            self.workers.append(Worker(k, worker_id(config.server_id, k), owned, session_args, extra))

    # ---- the router ----------------------------------------------------------------
    def open_router(self) -> None:
        """The parent's Zenoh router: the user's endpoints plus a loopback one for the workers."""
        from . import router_cli

        listen = list(self.config.listen) or ([] if self.config.connect else [DEFAULT_LISTEN])
        last: Exception | None = None
        for _attempt in range(5):
            self.worker_endpoint = f"tcp/127.0.0.1:{_free_loopback_port()}"
            conf = router_cli.build_config(argparse.Namespace(
                config=None, listen=[*listen, self.worker_endpoint], connect=list(self.config.connect), adminspace=False))
            try:
                self.z = zenoh.open(conf)
                break
            except zenoh.ZError as exc:
                last = exc
                time.sleep(0.1)
        if self.z is None:
            from ..protocol.zenoh_text import zenoh_error

            text = zenoh_error(last) if last is not None else "unknown error"
            where = ", ".join(listen) or "its endpoints"
            if "already in use" in text:
                raise RuntimeError(f"cannot listen on {where}: the address is already in use (another `cocarry serve` or "
                                   "`cocarry demo` running there?); stop it, or choose another port with "
                                   "--listen tcp/127.0.0.1:<port>")  # fmt: skip
            raise RuntimeError(f"cannot open the Zenoh router on {where} ({text}); check the --listen/--connect endpoints")
        if self.args.echo:  # bench latency's I/O floor, under the parent's id (each worker echoes under its own)
            from .serve_cli import bench_echo

            self._echo = bench_echo(self.config.server_id)(self.z)
        log.info("router for %d worker(s) listening on %s%s; workers connect on %s", len(self.workers),
                 ", ".join(listen) or "(no endpoint of its own)",
                 f", connected to {', '.join(self.config.connect)}" if self.config.connect else "", self.worker_endpoint)  # fmt: skip

    # ---- workers ---------------------------------------------------------------------
    def spawn(self, w: Worker) -> None:
        """Start (or restart) worker ``w`` with its sessions, resumed from ``w.resume``'s checkpoints."""
        w.incarnation += 1
        resume_args: list[str] = []
        for name, cp in w.resume.items():
            path = self.tmp / f"{w.label}-{name}-{w.incarnation}.checkpoint"
            path.write_bytes(cp.SerializeToString())
            resume_args += ["--resume-checkpoint", f"{name}={path}"]
        cmd = [sys.executable, "-m", "cocarry.commands.cli", "serve", "--workers", "1", "--connect", self.worker_endpoint,
               "--server-id", w.server_id, *w.session_args, *w.extra_args, *resume_args]  # fmt: skip
        w.files_before = _recordings_of(self.record_dir, w.sessions)
        w.tail.clear()
        w.proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, errors="replace", bufsize=1,
            start_new_session=True, env={**os.environ, WORKER_ENV: str(os.getpid())},
        )  # fmt: skip
        w.started_mono = time.monotonic()
        w.restart_at = None
        w.waiting_ready = set(w.sessions)
        w.relay = threading.Thread(target=self._relay, args=(w, w.proc), name=f"cocarry-{w.label}-stderr", daemon=True)
        w.relay.start()
        how = "started" if w.incarnation == 1 else f"restarted (start #{w.incarnation})"
        log.info("worker %s (pid %d, server id %s) %s for session(s) %s", w.label, w.proc.pid, w.server_id, how, _names(w.sessions))

    def _relay(self, w: Worker, proc: subprocess.Popen) -> None:
        """A worker's stderr, line by line, into the parent's, prefixed with the worker's label."""
        assert proc.stderr is not None
        for line in proc.stderr:
            w.tail.append(line)
            try:
                sys.stderr.write(f"[{w.label}] {line}")
                sys.stderr.flush()
            except (OSError, ValueError):
                pass

    def _tokens_of(self, w: Worker) -> list[str]:
        assert self.z is not None
        found = []
        for name in w.sessions:
            try:
                for reply in self.z.liveliness().get(keys.server_token_key(w.server_id, name), timeout=1.0):
                    if reply.ok is not None:
                        found.append(str(reply.ok.key_expr))
            except zenoh.ZError:
                pass
        return found

    def _on_death(self, w: Worker, rc: int) -> int | None:
        """A worker exited unasked: plan its restart (None), or the parent's exit code when it must not be."""
        assert w.proc is not None
        if w.relay is not None:
            w.relay.join(timeout=5.0)
        lived = time.monotonic() - w.started_mono
        why = _how_it_ended(rc)
        said = w.last_message()
        if rc == 3:  # its sessions are served by another server (refused at start-up, or given up later)
            w.done = True
            log.error("worker %s stopped (%s): %s; its session(s) %s are not restarted here", w.label, why,
                      said or "another server serves its sessions", _names(w.sessions))  # fmt: skip
            if all(x.done for x in self.workers):
                print(f"cocarry serve: no session left: {said or 'every session is served by another server'}", file=sys.stderr)
                return 3
            return None
        w.quick_deaths = w.quick_deaths + 1 if lived < QUICK_DEATH_S else 0
        if w.quick_deaths >= self.restart_limit:
            print(
                f"cocarry serve: worker {w.label} (session(s) {_names(w.sessions)}) died {w.quick_deaths} times in a row "
                f"within {QUICK_DEATH_S:g} s of starting; the last time {why}" + (f" ({said})" if said and rc > 0 else "")
                + "; not restarting it. Fix the cause named above and start cocarry serve again.",
                file=sys.stderr,
            )  # fmt: skip
            return 1
        log.warning("worker %s (session(s) %s) %s after %.1f s%s; restarting it", w.label, _names(w.sessions), why, lived,
                    f" ({said})" if said and rc > 0 else "")  # fmt: skip
        for name in w.sessions:
            self._plan_resume(w, name)
        delay = 0.0 if w.quick_deaths == 0 else min(8.0, 0.5 * 2 ** (w.quick_deaths - 1))
        w.restart_at = time.monotonic() + max(delay, 0.2)
        return None

    def _plan_resume(self, w: Worker, name: str) -> None:
        if self.record_dir is None:
            w.resume.pop(name, None)
            log.warning("session %s starts afresh at tick 0 in the restarted worker %s: nothing is recorded (--no-record), "
                        "so there is no checkpoint to resume from", name, w.label)  # fmt: skip
            return
        found = latest_checkpoint(Path(self.record_dir), name, w.server_id, w.files_before)
        if found is not None:
            cp, path = found
            w.resume[name] = cp
            log.info("session %s resumes from tick %d, its last checkpoint (in %s)", name, cp.tick, path)
        elif name in w.resume:
            log.info("session %s: the dead worker recorded no checkpoint; it resumes again from tick %d", name, w.resume[name].tick)
        else:
            log.warning("session %s starts afresh at tick 0: the dead worker's recording holds no checkpoint yet", name)

    def _check_ready(self, w: Worker) -> None:
        """Log once per start when each of the worker's sessions answers a status query through the router."""
        assert self.z is not None
        for name in sorted(w.waiting_ready):
            try:
                for reply in self.z.get(keys.status_key(name), timeout=0.3):
                    if reply.ok is None:
                        continue
                    st = codec.decode(pb.Status, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
                    if st.server_id == w.server_id:
                        w.waiting_ready.discard(name)
                        log.info("session %s served by worker %s at tick %d%s", name, w.label, st.tick,
                                 f", recording to {st.recording_path}" if st.recording_path else "")  # fmt: skip
            except Exception:  # noqa: BLE001 - not up yet, or a bad reply: ask again next round
                pass

    # ---- the whole run ------------------------------------------------------------------
    def request_stop(self, *_args: Any) -> None:
        self.stop_event.set()

    def run(self, duration: float | None = None) -> int:
        """Open the router, start the workers, supervise until a signal or ``duration``; the exit code."""
        try:
            self.open_router()
        except RuntimeError as exc:
            print(f"cocarry serve: {exc}", file=sys.stderr)
            return 2
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.request_stop)
            signal.signal(signal.SIGTERM, self.request_stop)
        code = 0
        deadline = None if duration is None else time.monotonic() + duration
        try:
            for w in self.workers:
                self.spawn(w)
            if self.record_dir is None:
                log.warning("not recording (--no-record): a worker that dies is restarted with its sessions afresh at tick 0")
            while not self.stop_event.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                for w in self.workers:
                    if w.done or self.stop_event.is_set():
                        continue
                    if w.proc is not None and w.restart_at is None:
                        rc = w.proc.poll()
                        if rc is not None:
                            result = self._on_death(w, rc)
                            if result is not None:
                                return (code := result)
                            continue
                        if w.waiting_ready:
                            self._check_ready(w)
                    elif w.restart_at is not None and time.monotonic() >= w.restart_at:
                        left = self._tokens_of(w)
                        if left and time.monotonic() < w.restart_at + TOKEN_GONE_S:
                            continue  # the router has not dropped the dead worker's claims yet
                        self.spawn(w)
                self.stop_event.wait(0.1)
        finally:
            self._stop_workers()
            self._close()
        return code

    def _stop_workers(self) -> None:
        running = [w for w in self.workers if w.alive()]
        for w in running:
            try:
                w.proc.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
            except OSError:
                pass
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for w in running:
            try:
                w.proc.wait(timeout=max(0.1, deadline - time.monotonic()))  # type: ignore[union-attr]
            except subprocess.TimeoutExpired:
                log.error("worker %s did not stop within %g s; killed (its recordings may end without their final statistics)",
                          w.label, STOP_TIMEOUT_S)  # fmt: skip
                w.proc.kill()  # type: ignore[union-attr]
                w.proc.wait()  # type: ignore[union-attr]
            if w.proc.returncode not in (0, None):  # type: ignore[union-attr]
                log.warning("worker %s ended: %s", w.label, _how_it_ended(w.proc.returncode))  # type: ignore[union-attr]
        for w in self.workers:
            if w.relay is not None:
                w.relay.join(timeout=5.0)

    def _close(self) -> None:
        z, self.z = self.z, None
        if z is not None:
            try:
                z.close()
            except zenoh.ZError:
                pass
        for path in self.tmp.glob("*"):
            try:
                path.unlink()
            except OSError:
                pass
        try:
            self.tmp.rmdir()
        except OSError:
            pass
        log.info("stopped (%d worker(s))", len(self.workers))


def describe_plan(config: ServerConfig, n_workers: int) -> str:
    """One line: which worker serves which sessions (for the log)."""
    names = [s.name for s in config.sessions]
    return "; ".join(f"{worker_id(config.server_id, k)}: {_names(owned)}" for k, owned in enumerate(assign(names, n_workers), 1))


