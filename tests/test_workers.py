"""`cocarry serve --workers N`, for real: the parent's Zenoh router on a free loopback port, real worker
processes, real recordings, a worker killed with SIGKILL.

* two sessions on two workers: each is served by its own worker (its Status names it), a trainee that
  connects only to the parent's endpoint gets wrenches, `cocarry status` answers through the router;
* SIGKILL one worker mid-session: the parent restarts it, its session answers again from a new
  recording that begins at the last checkpoint of the old one (tick > 0, and the tick after the restart
  is at least that), while the other session's worker never stopped (same recording, tick rising);
* a worker that dies at once on every start is not restarted forever: the parent exits 1 and names the
  session and the worker's own reason;
* which runs go through workers at all (one session or --workers 1: one process, as before).

Never port 7447; never a non-loopback address. No assertion on speed: generous polling deadlines only.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from cocarry.clients.sdk import TraineeClient
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import codec, frames, keys
from cocarry.recordings.reader import Recording
from cocarry.recordings.recorder import CHECKPOINT_TOPIC

from test_router import pose_round_trip
from test_runtime import endpoint, free_port, wait_until

REPO = Path(__file__).resolve().parents[1]
COCARRY = [sys.executable, "-m", "cocarry.commands.cli"]
START_TIMEOUT_S = 60.0  # two workers importing pinocchio and loading numba's cache on a busy 2-core box


class Parent:
    """`cocarry serve --workers ...` with its stderr (its own log and its workers', prefixed) in a file."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._file = open(log, "w")
        self.popen = subprocess.Popen([*COCARRY, "serve", *args], stdout=subprocess.DEVNULL, stderr=self._file, cwd=REPO)

    def text(self) -> str:
        if not self._file.closed:
            self._file.flush()
        return self.log.read_text()

    def alive(self) -> bool:
        assert self.popen.poll() is None, f"cocarry serve exited ({self.popen.returncode}): {self.text()}"
        return True

    def worker_pids(self, label: str) -> list[int]:
        """Pids of every start of worker ``label`` so far, from the parent's log."""
        return [int(p) for p in re.findall(rf"worker {label} \(pid (\d+),", self.text())]

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 60.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            raise AssertionError(f"cocarry serve did not stop on {signal.Signals(sig).name}: {self.text()}")
        finally:
            self._file.close()


def zenoh_client(port: int, parent: Parent) -> zenoh.Session:
    """A client session to the parent's router, once it listens (a client fails at once when nothing does)."""
    wait_until(lambda: parent.alive() and "cocarry.workers: router for" in parent.text(), START_TIMEOUT_S, "the parent's router")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def status(z: zenoh.Session, session: str, timeout: float = 1.0) -> pb.Status | None:
    for reply in z.get(keys.status_key(session), timeout=timeout):
        if reply.ok is not None:
            return codec.decode(pb.Status, reply.ok.payload.to_bytes(), max_bytes=codec.MAX_OUTPUT_BYTES)
    return None


def checkpoints(path: str | Path) -> list[pb.Checkpoint]:
    return [m.decode() for m in Recording(path, all_parts=False).messages(topics=[CHECKPOINT_TOPIC])]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_killed_worker_is_restarted_and_its_session_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    port, rec = free_port(), tmp_path / "rec"
    parent = Parent(["--workers", "2", "--listen", endpoint(port), "--session", "alpha", "--session", "beta",
                     "--record", str(rec), "--server-id", "sup"], tmp_path / "serve.log")  # fmt: skip
    try:
        with zenoh_client(port, parent) as z:
            # each session answers through the parent's router, from its own worker (round-robin: w1 alpha, w2 beta)
            def both() -> tuple[pb.Status, pb.Status] | None:
                parent.alive()
                sa, sb = status(z, "alpha"), status(z, "beta")
                return (sa, sb) if sa is not None and sb is not None else None

            sa, sb = wait_until(both, START_TIMEOUT_S, "both sessions' Status through the parent's router")
            assert (sa.server_id, sb.server_id) == ("sup-w1", "sup-w2"), parent.text()
            (w1,), (w2,) = parent.worker_pids("w1"), parent.worker_pids("w2")
            assert w1 != w2 and w1 != parent.popen.pid and _alive(w1) and _alive(w2)

            # `cocarry status` (no session named: every session) through the router sees both workers' sessions
            done = subprocess.run([*COCARRY, "status", "--connect", endpoint(port), "--json", "--timeout", "5"],
                                  capture_output=True, text=True, timeout=120, cwd=REPO)  # fmt: skip
            assert done.returncode == 0, done.stderr
            found = json.loads(done.stdout)
            text = json.dumps(found)
            assert '"sup-w1"' in text and '"sup-w2"' in text, text

            with TraineeClient("alpha", "trainee1", [endpoint(port)]) as ta, TraineeClient("beta", "trainee1", [endpoint(port)]) as tb:
                assert ta.join(timeout=10.0).accepted and tb.join(timeout=10.0).accepted
                for client, session in ((ta, "alpha"), (tb, "beta")):
                    w = pose_round_trip(client)
                    assert w.session == session and w.trainee == "trainee1"

                # beta runs past its first checkpoints (one a second) and their flush into the file (at least every second)
                old = wait_until(lambda: (s := status(z, "beta")) is not None and s.tick >= 3500 and s, START_TIMEOUT_S,
                                 "session beta to pass tick 3500")  # fmt: skip
                alpha_before = status(z, "alpha", timeout=5.0)
                assert alpha_before is not None and old.recording_path and alpha_before.recording_path

                killed_at = time.monotonic()
                os.kill(w2, signal.SIGKILL)
                alpha_ticks = [alpha_before.tick]

                def beta_back() -> pb.Status | None:
                    parent.alive()
                    s_a = status(z, "alpha", timeout=0.5)
                    if s_a is not None:  # the other session: same worker, same recording, its clock running on
                        assert s_a.server_id == "sup-w1" and s_a.recording_path == alpha_before.recording_path
                        alpha_ticks.append(s_a.tick)
                    s_b = status(z, "beta", timeout=0.5)
                    return s_b if s_b is not None and s_b.recording_path != old.recording_path else None

                after = wait_until(beta_back, START_TIMEOUT_S, "session beta to answer again from a restarted worker")
                back_s = time.monotonic() - killed_at
                pids = parent.worker_pids("w2")
                assert len(pids) == 2 and pids[1] != w2 and not _alive(w2), parent.text()
                assert after.server_id == "sup-w2"

                # it resumed from the last checkpoint of the killed worker's recording (the file is final now)
                last = checkpoints(old.recording_path)[-1]
                assert last.session == "beta" and last.tick > 0
                assert after.tick >= last.tick, (after.tick, last.tick)
                assert f"session beta resumes from tick {last.tick}," in parent.text()
                print(f"\nrestart: beta answered again {back_s:.1f} s after the SIGKILL, at tick {after.tick}, resumed from "
                      f"tick {last.tick} (last Status before the kill: tick {old.tick} or later)")  # fmt: skip
                assert Path(after.recording_path).name.endswith(f"-t{last.tick}.mcap"), after.recording_path

                # alpha was never interrupted: one worker start, ticks only rising, still answering poses
                assert parent.worker_pids("w1") == [w1] and _alive(w1)
                assert alpha_ticks == sorted(alpha_ticks) and alpha_ticks[-1] > alpha_ticks[0], alpha_ticks
                assert pose_round_trip(ta).session == "alpha"
                # and beta's trainee, who joined the killed worker, is answered by the new one
                assert pose_round_trip(tb).session == "beta"
    finally:
        rc = parent.stop(signal.SIGINT)  # a Ctrl-C (SIGTERM takes the same path)
    log = parent.log.read_text()
    assert rc == 0, log
    # SIGINT stopped the workers cleanly: every recording of a live worker is closed with its final statistics
    new = Recording(after.recording_path, all_parts=False)
    assert (new.last_stats or {}).get("final") is True, log
    assert (Recording(alpha_before.recording_path, all_parts=False).last_stats or {}).get("final") is True, log
    assert (Recording(old.recording_path, all_parts=False).last_stats or {}).get("final") is not True  # killed
    first = checkpoints(after.recording_path)[0]
    assert first.tick == last.tick and first.core_json == last.core_json
    assert new.user_metadata.get("start_tick") == str(last.tick) and new.user_metadata.get("from_initial_state") == "false"


def test_a_worker_that_dies_at_every_start_is_given_up_with_its_session_named(tmp_path: Path) -> None:
    port = free_port()
    cfg_a, cfg_b = tmp_path / "a.toml", tmp_path / "b.toml"
    shutil.copy(REPO / "server/scenarios/carry.toml", cfg_a)
    shutil.copy(REPO / "server/scenarios/carry.toml", cfg_b)
    parent = Parent(["--workers", "2", "--worker-restarts", "2", "--listen", endpoint(port), "--session", f"alpha={cfg_a}",
                     "--session", f"beta={cfg_b}", "--no-record", "--server-id", "sup"], tmp_path / "serve.log")  # fmt: skip
    try:
        with zenoh_client(port, parent) as z:
            wait_until(lambda: parent.alive() and status(z, "beta") is not None, START_TIMEOUT_S, "session beta's Status")
        (w2,) = parent.worker_pids("w2")
        cfg_b.unlink()  # not recording: a restarted beta starts afresh from its TOML, which is gone now
        os.kill(w2, signal.SIGKILL)
        rc = parent.popen.wait(timeout=3 * START_TIMEOUT_S)
    finally:
        parent.stop()
    log = parent.log.read_text()
    assert rc == 1, log
    assert "worker w2 (session(s) 'beta') died 2 times in a row" in log, log
    assert "not restarting it" in log and "b.toml" in log.split("died 2 times in a row", 1)[1], log
    assert "session beta starts afresh at tick 0" in log and "--no-record" in log, log
    (w1,) = parent.worker_pids("w1")
    wait_until(lambda: not _alive(w1), 30.0, "worker w1 to be stopped with its parent")


def test_which_runs_use_worker_processes() -> None:
    from cocarry.commands import serve_cli

    parser = argparse.ArgumentParser()
    serve_cli.configure_parser(parser)

    def count(*argv: str) -> int:
        args = parser.parse_args(list(argv))
        return serve_cli.worker_count(args, len(serve_cli.build_server_config(args).sessions))

    two = ("--session", "a", "--session", "b")
    assert count() == 1 and count("--workers", "8") == 1  # one session: this process, as always
    assert count(*two, "--workers", "1") == 1
    assert count(*two, "--workers", "2") == 2 and count(*two, "--workers", "9") == 2  # never more than sessions
    assert count(*two) == min(2, os.cpu_count() or 1)  # default: one per CPU
    assert count(*two, "--mode", "client", "--connect", "tcp/127.0.0.1:1") == 1  # a site's own Zenoh set-up: one process
    with pytest.raises(ValueError, match="cannot take --zenoh-config or --mode"):
        count(*two, "--workers", "2", "--mode", "peer")
    with pytest.raises(ValueError, match="at least 1"):
        count(*two, "--workers", "0")
    out = subprocess.run([*COCARRY, "serve", "--help"], capture_output=True, text=True, timeout=60, cwd=REPO).stdout
    flat = " ".join(out.split())
    assert "--workers N" in flat and "start afresh at tick 0" in flat and "--worker-restarts K" in flat
    assert "--resume-checkpoint" not in flat  # the parent's, not the user's


def measure_round_trips(workers: int, n: int, log: Path) -> dict[str, float]:
    """Pose -> wrench round trips (ms) of one trainee in each of two sessions, ``--workers`` 1 or 2 (not a test)."""
    import numpy as np

    port = free_port()
    parent = Parent(["--workers", str(workers), "--listen", endpoint(port), "--session", "alpha", "--session", "beta",
                     "--no-record"], log)  # fmt: skip
    try:
        def opened() -> zenoh.Session | None:
            parent.alive()
            try:
                conf = zenoh.Config()
                conf.insert_json5("mode", '"client"')
                conf.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
                return zenoh.open(conf)
            except zenoh.ZError:
                return None

        with wait_until(opened, START_TIMEOUT_S, "cocarry serve to listen") as z:
            wait_until(lambda: status(z, "alpha") and status(z, "beta"), START_TIMEOUT_S, "both sessions")
        rts: list[float] = []
        with TraineeClient("alpha", "trainee1", [endpoint(port)]) as a, TraineeClient("beta", "trainee1", [endpoint(port)]) as b:
            assert a.join(timeout=10.0).accepted and b.join(timeout=10.0).accepted
            for _ in range(n):
                for client in (a, b):
                    mine = client.my_state(client.wait_for_state(timeout=5.0))
                    t0 = time.perf_counter()
                    sent = client.publish_pose(frames.pose_to_matrix(mine.proxy))
                    client.wait_for_wrench(timeout=5.0, answering_seq=sent.seq)
                    rts.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.011)  # about 90 Hz per trainee
        rts = rts[len(rts) // 6:]  # past the start
        return {"p50_ms": float(np.percentile(rts, 50)), "p99_ms": float(np.percentile(rts, 99)), "n": len(rts)}
    finally:
        parent.stop()


if __name__ == "__main__":  # python tests/test_workers.py [--round-trips N]: the router hop's cost, printed
    import tempfile

    ap = argparse.ArgumentParser(description="pose->wrench round trips with --workers 1 and 2 (two sessions)")
    ap.add_argument("--round-trips", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=2)
    cli = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="cocarry-workers-rt-"))
    for run in range(cli.repeat):
        for w in (1, 2):
            log = tmp / f"serve-{run}-{w}.log"
            try:
                r = measure_round_trips(w, cli.round_trips, log)
            except (AssertionError, TimeoutError) as exc:
                sys.exit(f"--workers {w}: {exc} (the server's log: {log})")
            print(json.dumps({"workers": w, **r, "load_avg_1min": os.getloadavg()[0]}), flush=True)
