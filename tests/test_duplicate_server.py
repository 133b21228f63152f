"""A session is served by exactly one server, even when two servers claim it through different routers.

The claim a server makes at start-up (one liveliness query) can miss a
competitor whose token has not crossed the routers yet; then both would serve
the session. The runtime keeps watching ``cocarry/v1/@servers/*/<session>``
after the claim and resolves a conflict deterministically: the server with
the smaller ``(claimed_ns, server_id)`` keeps the session, the other stops
serving it (Error on the session's error key, exit code 3 when it has no
session left). Real `cocarry router` / `cocarry serve` subprocesses on free
loopback ports (never 7447).
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import keys
from cocarry.server.runtime import ServerConfig, SessionSpec, TrainingServer

from test_router import START_TIMEOUT_S, Proc, endpoint, free_port, start_router, wait_until, zenoh_client

REFUSED_AT_START = "is already served by another server"
STEPPED_DOWN = "stopped serving session"


def claim_held(z: zenoh.Session, server_id: str, session: str) -> bool:
    """Whether ``server_id`` says it holds ``session`` (past its settling window): the claim queryable's reply
    attachment. A query without an attachment of its own claims nothing."""
    for reply in z.get(keys.server_token_key(server_id, session), timeout=2.0):
        if reply.ok is not None and reply.ok.attachment is not None:
            return json.loads(reply.ok.attachment.to_bytes()).get("held") is True
    return False


def status_server_ids(z: zenoh.Session, session: str, timeout: float = 1.0) -> list[str]:
    """server_id of every Status reply for ``session`` (all queryables, no consolidation: duplicates show)."""
    ids = []
    for reply in z.get(keys.status_key(session), target=zenoh.QueryTarget.ALL,
                       consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            ids.append(pb.Status.FromString(reply.ok.payload.to_bytes()).server_id)
    return sorted(ids)


def serve(tmp: Path, router_port: int, session: str, server_id: str) -> Proc:
    """`cocarry serve` connected to one router; no --mode: --connect without --listen means client mode."""
    return Proc(["serve", "--connect", endpoint(router_port), "--session", session, "--server-id", server_id,
                 "--no-record", "--no-unknown-session-reports", "--trust-server-claims"],  # (two sites linking up: issue 15)
                tmp / f"serve-{server_id}.log")


def stop_all(*procs: Proc | None) -> None:
    """Stop every process (SIGKILL the ones SIGTERM does not stop), then report the first failure."""
    failures = []
    for proc in procs:
        if proc is None:
            continue
        try:
            proc.stop(expect_rc=None)
        except AssertionError as exc:  # it had to be killed: still stop the others first
            failures.append(exc)
    if failures:
        raise failures[0]


@dataclass
class TwoRouters:
    centre: int  # router port
    room: int  # a second router connected to the centre one
    tmp: Path


@pytest.fixture(scope="module")
def two_routers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TwoRouters]:
    tmp = tmp_path_factory.mktemp("dup")
    centre, room = free_port(), free_port()
    r1, _ = start_router(tmp, centre)
    r2, _ = start_router(tmp, room, "--connect", endpoint(centre), name="room")
    try:
        yield TwoRouters(centre, room, tmp)
    finally:
        stop_all(r2, r1)


def _race_once(fab: TwoRouters, rep: int) -> str:
    """Start two servers for one session at once through two routers; return how the loser lost."""
    session = f"dup{rep}"
    procs = {f"srv-c{rep}": serve(fab.tmp, fab.centre, session, f"srv-c{rep}"),
             f"srv-r{rep}": serve(fab.tmp, fab.room, session, f"srv-r{rep}")}
    try:
        with zenoh_client(fab.centre) as z:
            def one_left() -> str | None:
                exited = [sid for sid, p in procs.items() if p.popen.poll() is not None]
                assert len(exited) < 2, {sid: p.stderr() for sid, p in procs.items()}
                return exited[0] if exited else None

            loser = wait_until(one_left, START_TIMEOUT_S + 10, f"one of two servers of {session} to give way")
            (winner,) = set(procs) - {loser}
            log = procs[loser].stderr()
            assert procs[loser].popen.returncode == 3, log
            how = "refused at start" if REFUSED_AT_START in log else "stepped down"
            if how == "stepped down":
                assert f"{STEPPED_DOWN} '{session}'" in log and winner in log, log
            # from now on every Status answer, over time, comes from the winner alone
            wait_until(lambda: status_server_ids(z, session) == [winner], 10.0, f"{winner} alone answering status")
            for _ in range(5):
                time.sleep(0.2)
                assert status_server_ids(z, session) == [winner]
            assert procs[winner].popen.poll() is None, procs[winner].stderr()
        return how
    finally:
        stop_all(*procs.values())


def test_two_servers_racing_for_a_session_through_two_routers_leave_one(two_routers: TwoRouters) -> None:
    outcomes = [_race_once(two_routers, rep) for rep in range(5)]
    print("duplicate-server races:", {o: outcomes.count(o) for o in set(outcomes)})


# ---- a late duplicate: two sites serve the same session, then their routers get linked ---------
def test_when_two_sites_link_up_the_earlier_claim_keeps_the_session(tmp_path: Path) -> None:
    """The older server keeps the session even with the larger server id; the newer one exits 3."""
    site_a, site_b, bridge = free_port(), free_port(), free_port()
    ra, _ = start_router(tmp_path, site_a, name="site-a")
    rb, _ = start_router(tmp_path, site_b, name="site-b")
    old = serve(tmp_path, site_a, "shared", "zz-old")
    new: Proc | None = None
    rbridge: Proc | None = None
    try:
        with zenoh_client(site_a) as za, zenoh_client(site_b) as zb:
            wait_until(lambda: status_server_ids(za, "shared") == ["zz-old"], START_TIMEOUT_S, "zz-old serving at site A")
            new = serve(tmp_path, site_b, "shared", "aa-new")
            wait_until(lambda: status_server_ids(zb, "shared") == ["aa-new"], START_TIMEOUT_S, "aa-new serving at site B")
            errors: list[pb.Error] = []
            zb.declare_subscriber(keys.error_key("shared"), lambda s: errors.append(pb.Error.FromString(s.payload.to_bytes())))
            # both sites serve the session settled (held) before they link: this is the late duplicate, not a start-up race
            wait_until(lambda: claim_held(za, "zz-old", "shared") and claim_held(zb, "aa-new", "shared"), START_TIMEOUT_S,
                       "both servers past their settling window")  # fmt: skip
            # the link comes up: both servers now see each other's claim
            rbridge, _ = start_router(tmp_path, bridge, "--connect", endpoint(site_a), "--connect", endpoint(site_b), name="bridge")
            rc = new.popen.wait(timeout=START_TIMEOUT_S)
            log = new.stderr()
            assert rc == 3, log
            assert f"{STEPPED_DOWN} 'shared'" in log and "'zz-old' serves it too" in log, log
            assert "earlier claim keeps the session" in log, log
            wait_until(lambda: errors, 5.0, "the step-down Error on cocarry/v1/shared/error")
            assert "aa-new" in errors[0].message and "zz-old" in errors[0].message, errors[0]
            for z in (za, zb):  # both sites see the old server alone
                wait_until(lambda: status_server_ids(z, "shared") == ["zz-old"], 10.0, "zz-old alone answering status")
            assert old.popen.poll() is None, old.stderr()
            assert "claims it too, but later" in old.stderr()
    finally:
        stop_all(new, old, rbridge, rb, ra)


def test_a_server_that_loses_one_session_keeps_serving_the_others(tmp_path: Path) -> None:
    """In process: the newer server gives up only the shared session; trainees of it get answers from the owner."""
    from cocarry.clients.sdk import TraineeClient
    from test_router import pose_round_trip

    site_a, site_b, bridge = free_port(), free_port(), free_port()
    ra, _ = start_router(tmp_path, site_a, name="site-a")
    rb, _ = start_router(tmp_path, site_b, name="site-b")
    rbridge = None
    owner = TrainingServer(ServerConfig(sessions=(SessionSpec("shared"),), connect=(endpoint(site_a),), server_id="owner",
                                        report_unknown_sessions=False, trust_claims=True))
    late = TrainingServer(ServerConfig(sessions=(SessionSpec("shared"), SessionSpec("own")), connect=(endpoint(site_b),),
                                       server_id="late", trust_claims=True))  # reports unknown sessions: must not report "shared" once given up
    try:
        owner.start()
        late.start()
        assert late.config.resolved_mode == "client"
        with TraineeClient("shared", "trainee1", [endpoint(site_b)]) as trainee, zenoh_client(site_a) as za, zenoh_client(site_b) as zb:
            assert trainee.query_status(timeout=5.0).server_id == "late"
            wait_until(lambda: claim_held(za, "owner", "shared") and claim_held(zb, "late", "shared"), START_TIMEOUT_S,
                       "both servers past their settling window")  # fmt: skip (a late duplicate, not a start-up race)
            rbridge, _ = start_router(tmp_path, bridge, "--connect", endpoint(site_a), "--connect", endpoint(site_b), name="bridge")
            wait_until(lambda: late.session_names == ("own",), 15.0, "late to give up session shared")
            assert "shared" in late.lost_sessions and "'owner' serves it too" in late.lost_sessions["shared"]
            assert owner.session_names == ("shared",) and not owner.lost_sessions
            with zenoh_client(site_b) as z:
                wait_until(lambda: status_server_ids(z, "shared") == ["owner"], 10.0, "owner alone answering shared")
                assert status_server_ids(z, "own") == ["late"]  # the other session is still served
            # the trainee, still on site B, is now served by the owner
            wait_until(lambda: trainee.query_status(timeout=2.0).server_id == "owner", 10.0, "the trainee's status from owner")
            assert pose_round_trip(trainee).session == "shared"
            err = trainee.wait_for_error(timeout=5.0)
            assert "'late' stopped serving session 'shared'" in err.message, err
            time.sleep(0.3)
            # inputs for the given-up session are the owner's business, never "unknown session" at late
            assert late.unknown_session_rejected == 0
            assert not late._stop.is_set()
    finally:
        late.stop()
        owner.stop()
        stop_all(rbridge, rb, ra)


def test_connect_without_listen_means_client_mode(tmp_path: Path) -> None:
    ep = endpoint(free_port())
    mode = lambda **kw: ServerConfig(**kw).zenoh().get_json("mode")  # noqa: E731
    assert mode() == '"peer"'  # the embedded default listens
    assert mode(connect=(ep,)) == '"client"'
    assert mode(connect=(ep,), listen=(endpoint(free_port()),)) == '"peer"'
    assert mode(connect=(ep,), mode="peer") == '"peer"'
    conf = tmp_path / "peer.json5"
    conf.write_text('{ mode: "peer", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }\n' % ep)
    assert mode(zenoh_config=conf, connect=(ep,)) == '"peer"'  # a file's mode is kept ...
    assert mode(zenoh_config=conf, mode="client") == '"client"'  # ... unless --mode says otherwise
    from cocarry.commands import serve_cli
    import argparse

    parser = argparse.ArgumentParser()
    serve_cli.configure_parser(parser)
    assert serve_cli.build_server_config(parser.parse_args(["--connect", ep])).resolved_mode == "client"
    assert "client with --connect and no --listen" in parser.format_help().replace("\n", " ").replace("  ", " ")
