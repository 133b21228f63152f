"""`cocarry bench dashboard` runs end to end (demo + real headless Chromium) and prints one JSON object."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.browser
def test_bench_dashboard_prints_tick_figures_with_and_without_browsers():
    out = subprocess.run(
        [sys.executable, "-m", "cocarry.commands.cli", "bench", "dashboard", "--browsers", "1", "--window", "2", "--json"],
        capture_output=True, text=True, timeout=240,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert result["browsers"] == 1
    for window in ("no_browser", "with_browsers"):
        assert result[window]["ticks_per_s"] > 100  # the session ticked in both windows
    assert 0 < result["tick_rate_ratio"] < 2
