"""Recordings made by earlier code (tests/data/*.mcap) still replay IDENTICAL with this code.

Kept on purpose: a refactor of the compiled path (one layout per record, twins merged) must not change
one bit of any output. ``two_trainees_4s.mcap`` was synthesized by ``cocarry bench replay --seconds 4
--keep``, ``demo_live_6s.mcap`` recorded by ``cocarry demo --duration 6`` (a live server, scripted
trainees over Zenoh), both by main at 8353123, before server/layout.py existed. When
``physics.PHYSICS_VERSION`` is bumped, these are refused by name (replay says so) and must be recorded
again.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from cocarry.recordings.replay import replay

DATA = Path(__file__).resolve().parent / "data"
KEPT = sorted(DATA.glob("*.mcap"))


def test_the_kept_recordings_are_there() -> None:
    assert {p.name for p in KEPT} >= {"two_trainees_4s.mcap", "demo_live_6s.mcap"}


@pytest.mark.parametrize("path", KEPT, ids=[p.name for p in KEPT])
@pytest.mark.parametrize("jobs", [1, 2])
def test_a_kept_recording_replays_identical(path: Path, jobs: int) -> None:
    result = replay(path, jobs=jobs)
    assert result.ok and result.verdict == "IDENTICAL", (result.verdict, result.first_mismatch, result.issues)
    assert result.outputs_compared > 1000 and result.checkpoints_verified >= 2
    assert result.complete and not result.damaged  # a closed, undamaged file: every output in it was compared
