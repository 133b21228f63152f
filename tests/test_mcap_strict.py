"""Recordings read by the MCAP project's own Python reader (``mcap``, not ours) in strict log-time order.

Every file must: open with ``make_reader``, carry no profile (the empty string; the
well-known ones are ROS's), list its messages in non-decreasing log time in file
order, give the same messages in file order and in ``log_time_order=True`` order, and
agree on the message count with the summary the reader finds. The files are the
repository's own (``recordings/*.mcap`` and any other tracked ``*.mcap``) and ones
recorded here: through the session core, through a live server with a trainee over
Zenoh, and through a RecorderThread fed by racing threads (whose receive times go
backwards across threads, the case the recorder must order).
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from cocarry.clients.sdk import TraineeClient
from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import frames
from cocarry.commands.bench_replay import synthesize_recording
from cocarry.recordings.reader import Recording
from cocarry.recordings.recorder import RecorderThread, SessionRecorder
from tests.test_runtime import endpoint, free_port, make_server

REPO = Path(__file__).resolve().parents[1]


def repository_recordings() -> list[Path]:
    found = set(REPO.glob("recordings/*.mcap")) | set(REPO.glob("out/recordings/*.mcap"))  # (the demo records there)
    try:
        tracked = subprocess.run(["git", "ls-files", "*.mcap"], cwd=REPO, capture_output=True, text=True, check=True).stdout
        found.update(REPO / line for line in tracked.split())
    except (OSError, subprocess.CalledProcessError):
        pass
    return sorted(p for p in found if p.is_file())


def check_strict(path: Path) -> int:
    """Read ``path`` with mcap's reader both ways; returns the message count."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
        file_order = [(c.topic, m.sequence, m.log_time) for _s, c, m in reader.iter_messages(log_time_order=False)]
    times = [t for _topic, _seq, t in file_order]
    backwards = [(a, b) for a, b in zip(file_order, file_order[1:]) if b[2] < a[2]]
    assert not backwards, f"{path.name}: {len(backwards)} log times go backwards, first {backwards[0]}"
    assert times == sorted(times)
    with open(path, "rb") as f:
        strict = [(c.topic, m.sequence, m.log_time) for _s, c, m in make_reader(f).iter_messages(log_time_order=True)]
    assert strict == file_order  # in strict log-time order the messages come as written
    if summary is not None and summary.statistics is not None:
        assert summary.statistics.message_count == len(file_order)
    return len(file_order)


_OWN = repository_recordings()


@pytest.mark.parametrize(
    "path",
    [pytest.param(p, id=str(p.relative_to(REPO))) for p in _OWN]
    or [pytest.param(None, marks=pytest.mark.skip(reason="no recordings/*.mcap, out/recordings/*.mcap nor tracked *.mcap in this checkout"))],
)
def test_repository_recordings_read_strictly(path: Path) -> None:
    assert check_strict(path) > 0


def test_a_recording_through_the_session_core_reads_strictly(tmp_path: Path) -> None:
    path = tmp_path / "core.mcap"
    assert synthesize_recording(path, seconds=0.5, n_trainees=2, seed=5)["error"] is None
    n = check_strict(path)
    assert n == sum(d["recorded"] for d in Recording(path).summary()["topics"].values())


def test_a_live_server_recording_reads_strictly(tmp_path: Path) -> None:
    port = free_port()
    with make_server(port, record_dir=tmp_path, checkpoint_interval_s=0.2) as server:
        with TraineeClient("rt", "trainee1", [endpoint(port)]) as one, TraineeClient("rt", "trainee2", [endpoint(port)]) as two:
            one.join(timeout=3.0)
            two.join(timeout=3.0)
            poses = [frames.pose_to_matrix(c.my_state(c.wait_for_state(timeout=3.0)).proxy) for c in (one, two)]
            for k in range(60):
                for c, T in zip((one, two), poses):
                    c.publish_pose(frames.position_quaternion_to_matrix(T[:3, 3] + [0, 0.001 * k, 0], [1, 0, 0, 0]))
                time.sleep(1 / 120)
            one.wait_for_wrench(timeout=2.0)
        path = Path(server.status("rt").recording_path)
    assert check_strict(path) > 100
    # and the receive times are still there: the inputs' publish time is their receive time
    for m in Recording(path).messages(prefixes=["/in/"]):
        rec = m.decode()
        assert m.publish_time_ns == rec.receive_time_ns and m.log_time_ns >= rec.receive_time_ns


def test_inputs_stamped_out_of_order_are_logged_in_order_and_keep_their_receive_times(tmp_path: Path) -> None:
    # two subscriber threads stamp receive times, then queue: the one that stamped first may queue
    # second (here made so, deterministically: every odd input was received 0.5 ms before the one before it)
    path = tmp_path / "race.mcap"
    thread = RecorderThread(SessionRecorder(path, "s1", "", foxglove=False, chunk_size=4096)).start()
    base = time.time_ns()
    stamped = {}
    for i in range(800):
        name = ("alice", "bob")[i % 2]
        t = base + i * 1_000_000 - (1_500_000 if i % 2 else 0)
        stamped[(name, i)] = t
        thread.put_input(pb.RecordedInput(key=f"cocarry/v1/s1/{name}/handle", receive_time_ns=t, apply_tick=i))
        if i % 100 == 0:
            thread.put_output("cocarry/v1/s1/state", pb.SessionState(tick=i), t + 10)
    thread.stop()
    assert check_strict(path) == 808
    kept, publish = {}, []
    for m in Recording(path).messages(prefixes=["/in/"]):
        rec = m.decode()
        kept[(rec.key.split("/")[3], rec.apply_tick)] = (rec.receive_time_ns, m.publish_time_ns)
        publish.append(m.publish_time_ns)
    assert publish != sorted(publish)  # the receive times do go backwards in file order ...
    assert all(kept[k] == (t, t) for k, t in stamped.items())  # ... and are kept as they were
