"""The dashboard in a real headless Chromium (Debian's /usr/bin/chromium, WebGL via SwiftShader).

One page session walks through what an instructor does: the page loads and
draws the payload and the trainees' arrows, Pause pauses the server, the dt1
slider changes the server's parameter, and an antagonism that saturates
trainee 2 turns its arrow red. Every effect is checked at the server (its
status/config queryables, its state broadcast) or in the rendered pixels.
The screenshots are saved under artifacts/ (git-ignored).
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import rgb_to_hsv
from PIL import Image

from cocarry.protocol import cocarry_pb2 as pb
from cocarry.protocol import keys
from cocarry.web.dashboard import PLOT_WINDOW_S, Dashboard

from test_dashboard import (
    SESSION,
    HandleDriver,
    antagonism_poses,
    gentle_poses,
    gentle_pull_m,
    running_server,
    server_config,
    server_status,
    wait_until,
    zenoh_client,
)

playwright_sync = pytest.importorskip("playwright.sync_api")

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
# --disable-gpu still leaves WebGL on ANGLE's SwiftShader (software Vulkan)
# with this Chromium; no --use-angle / --enable-unsafe-swiftshader flag is needed.
VIEWPORT = {"width": 1400, "height": 900}
SCENE_BOX = (320, 170, 1030, 890)
"""Pixels of the 3-D view clear of the GUI panel (right) and the notification toast (top left)."""
DEADLINE_S = 120.0
"""How long any one step may take before the test fails. Generous on purpose: on a
loaded 2-core machine one software-rendered screenshot can take 10+ s; a
healthy run finishes each step in a few seconds."""
SHOT_POLL_S = 0.5
"""Pause between screenshot polls: back-to-back captures starve the page's own
rendering and websocket handling under software WebGL."""
DEADLINE_MS = int(DEADLINE_S * 1000)
ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"


def pixels(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB").crop(SCENE_BOX)).astype(int)


def _hue_mask(im: np.ndarray, hue_ranges: tuple[tuple[float, float], ...], min_saturation: float) -> np.ndarray:
    """Pixels whose hue (degrees) falls in one of ``hue_ranges``, saturated and bright enough to be a colour."""
    hsv = rgb_to_hsv(im / 255.0)
    hue, sat, val = hsv[..., 0] * 360.0, hsv[..., 1], hsv[..., 2]
    in_hue = np.zeros(hue.shape, dtype=bool)
    for lo, hi in hue_ranges:
        in_hue |= (hue >= lo) & (hue <= hi)
    return in_hue & (sat >= min_saturation) & (val >= 0.45)


def is_red(im: np.ndarray) -> np.ndarray:
    # Loose saturation so a red arrow seen through the translucent payload still counts.
    return _hue_mask(im, ((0.0, 15.0), (345.0, 360.0)), 0.35)


def is_blue(im: np.ndarray) -> np.ndarray:
    return _hue_mask(im, ((195.0, 235.0),), 0.3)  # trainee 1 (31, 119, 220): hue 214°


def is_green(im: np.ndarray) -> np.ndarray:
    return _hue_mask(im, ((115.0, 160.0),), 0.3)  # trainee 2 (20, 170, 60): hue 136°


def count_red(im: np.ndarray) -> int:
    return int(is_red(im).sum())


def new_pixels(test, im: np.ndarray, before: np.ndarray) -> int:
    """Pixels of colour ``test`` in ``im`` that were not that colour in ``before`` (the frames' own axes cancel)."""
    return int((test(im) & ~test(before)).sum())


class StateWatch:
    """The test's own subscription to the server's SessionState (independent of the dashboard)."""

    def __init__(self, z) -> None:
        self.latest: pb.SessionState | None = None
        self.lock = threading.Lock()
        self.sub = z.declare_subscriber(keys.state_key(SESSION), self._on)

    def _on(self, sample) -> None:
        state = pb.SessionState()
        state.ParseFromString(sample.payload.to_bytes())
        with self.lock:
            self.latest = state

    def trainee(self, index: int) -> pb.TraineeState | None:
        with self.lock:
            return None if self.latest is None or len(self.latest.trainees) <= index else self.latest.trainees[index]


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: `make system-deps` installs Debian's chromium")
    with playwright_sync.sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.mark.timeout(900)
def test_instructor_session_in_headless_chromium(browser) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    with running_server() as endpoint, zenoh_client(endpoint) as z, Dashboard(connect=[endpoint], port=0) as dash:
        watch = StateWatch(z)
        cfg = server_config(z)
        wait_until(lambda: dash.node("trainee2/force") is not None, "the dashboard to build the scene", timeout_s=DEADLINE_S)
        page = browser.new_page(viewport=VIEWPORT)
        page.set_default_timeout(DEADLINE_MS)
        console: list[str] = []
        page.on("console", lambda m: console.append(m.text))
        page.goto(dash.url)
        page.wait_for_selector("canvas", timeout=DEADLINE_MS)
        page.get_by_text("Connected").or_(page.get_by_text("cocarry instructor")).first.wait_for(timeout=DEADLINE_MS)
        page.get_by_text(f"{SESSION}", exact=False).first.wait_for(timeout=DEADLINE_MS)
        assert any("WebGL support: true" in line for line in console), console[:10]

        def shot(name: str) -> np.ndarray:
            path = ARTIFACTS / name
            page.screenshot(path=str(path))
            return pixels(path)

        # 1. The page draws the payload; no handle yet, so no arrows.
        def payload_drawn() -> np.ndarray | None:
            im = shot("dashboard_idle.png")
            return im if im.std() > 8 else None

        idle = wait_until(payload_drawn, "the 3-D view to render", poll_s=SHOT_POLL_S, timeout_s=DEADLINE_S)
        base_red = count_red(idle)

        with HandleDriver(z, SESSION, gentle_poses(cfg)) as driver:
            # 2. A gentle pull: trainee 1's (blue) and trainee 2's (green) arrows appear, nothing red.
            wait_until(lambda: (t := watch.trainee(1)) is not None and abs(t.wrench.force.x) > 0.3 * cfg.trainees[1].force_limit, "trainee 2 to feel the pull", timeout_s=DEADLINE_S)

            def arrows_drawn() -> np.ndarray | None:
                im = shot("dashboard_arrows.png")
                ok = new_pixels(is_blue, im, idle) > 300 and new_pixels(is_green, im, idle) > 300
                return im if ok else None

            arrows = wait_until(arrows_drawn, "blue and green arrows in the view", poll_s=SHOT_POLL_S, timeout_s=DEADLINE_S)
            assert watch.trainee(1).saturation == 0
            assert count_red(arrows) < base_red + 150, "red before anything saturates"

            # 2b. The live plots have data: trainee 2's wrench plot shows its pull (legend values under the pointer,
            # and its lines drawn on the canvas), the team plot a non-zero internal force.
            page.get_by_role("tab", name="Trainees").click(no_wait_after=True)
            limit2 = cfg.trainees[1].force_limit
            title2 = "trainee2: wrench at its proxy, proxy frame"
            wrench_values = wait_until(
                lambda: (v := plot_values(page, title2)) and all(math.isfinite(x) for x in v) and abs(v[0]) > 0.2 * limit2 and v,
                "trainee 2's wrench plot to show its pull", poll_s=SHOT_POLL_S, timeout_s=DEADLINE_S)
            # The window is the current one: the time under the pointer (90 % across) is within the last
            # PLOT_WINDOW_S of the session's clock, not a stale range.
            # The pointer moves a little between polls: uPlot refreshes its legend on a pointer move.
            seen: dict[str, object] = {"polls": 0}

            def current_window() -> list[float]:
                seen["polls"] += 1
                v = plot_values(page, title2, with_time=True, across=0.9 - 0.01 * (seen["polls"] % 2))
                latest = watch.latest.sim_time if watch.latest is not None else math.nan
                seen.update(legend=v, server_sim_time=latest, charts_sent=dash.plotted_range)
                return v if v and latest - PLOT_WINDOW_S - 5.0 <= v[0] <= latest else []

            legend_t = wait_until(current_window, "trainee 2's plot to show the current window", poll_s=SHOT_POLL_S,
                                  timeout_s=DEADLINE_S, details=lambda: f"last seen {seen}")[0]
            page.get_by_role("tab", name="Team").click(no_wait_after=True)
            team_values = wait_until(
                lambda: (v := plot_values(page, "team: combined vs internal (squeeze) wrench")) and all(math.isfinite(x) for x in v) and v[1] > 1.0 and v,
                "the team plot to show the squeeze", poll_s=SHOT_POLL_S, timeout_s=DEADLINE_S)
            page.get_by_role("tab", name="Control").click(no_wait_after=True)

            # 3. Pause, through the button, is seen by the server.
            page.get_by_role("button", name="Pause").click()
            wait_until(lambda: server_status(z).paused, "the server to pause after the Pause click", timeout_s=DEADLINE_S)
            page.get_by_role("button", name="Resume").click()
            wait_until(lambda: not server_status(z).paused, "the server to resume after the Resume click", timeout_s=DEADLINE_S)

            # 4. The dt1 slider, moved with the keyboard (5 steps of 1 ms), changes the server's dt1.
            before = server_config(z).sensor.dt1
            thumb = page.get_by_role("slider").first
            thumb.focus()
            for _ in range(5):
                thumb.press("ArrowRight")
            wait_until(lambda: math.isclose(server_config(z).sensor.dt1, before + 0.005, abs_tol=1e-9), "the server's dt1 to follow the slider", timeout_s=DEADLINE_S)
            assert math.isclose(dash.controls.parameters["sensor.dt1"].value, before + 0.005, abs_tol=1e-9)

            # 5. Antagonism: trainee 1 pulls hard, trainee 2 holds still and saturates; its arrow turns red.
            driver.script(antagonism_poses(cfg, from_push_m=gentle_pull_m(cfg)))
            wait_until(lambda: (t := watch.trainee(1)) is not None and t.saturation != 0, "trainee 2 to saturate", timeout_s=DEADLINE_S)

            def red_drawn() -> np.ndarray | None:
                im = shot("dashboard.png")
                return im if count_red(im) > base_red + 1500 else None

            final = wait_until(red_drawn, "a red (saturated) arrow in the view", poll_s=SHOT_POLL_S, timeout_s=DEADLINE_S)
        page.close()

    # The saved screenshot: not blank, the payload's grey and a saturated red in quantity.
    assert final.std() > 8
    assert len(np.unique(final.reshape(-1, 3) // 16, axis=0)) > 20, "the view is nearly uniform"
    assert count_red(final) > base_red + 1500
    print(f"red px idle {base_red} -> saturated {count_red(final)}; new blue px {new_pixels(is_blue, arrows, idle)}, "
          f"new green px {new_pixels(is_green, arrows, idle)} with the arrows; screenshot {ARTIFACTS / 'dashboard.png'}; "
          f"trainee 2's plot legend {wrench_values} at t = {legend_t}, team {team_values}")


# ---- plots and playback ---------------------------------------------------------------


def plot_values(page, title: str, with_time: bool = False, across: float = 0.9) -> list[float]:
    """The values a uPlot chart's legend shows with the pointer over its plot area (uPlot shows "--" where a
    series has no data); [] while the chart is not there. The chart is found by its title. ``with_time``:
    the time under the pointer first (the x scale follows the data: a current time means a current window);
    ``across``: where the pointer goes, as a fraction of the plot's width."""
    chart = page.locator(".uplot").filter(has=page.get_by_text(title, exact=True)).first
    if chart.count() == 0 or not chart.is_visible():
        return []
    over = chart.locator(".u-over")
    over.scroll_into_view_if_needed()  # the GUI panel scrolls: a chart below its fold is not under any pointer
    box = over.bounding_box()
    if box is None:
        return []
    # Towards the right end: the newest samples (the left end of a young window has none yet).
    page.mouse.move(box["x"] + across * box["width"], box["y"] + 0.5 * box["height"])
    values = []
    for cell in chart.locator(".u-series .u-value").all()[0 if with_time else 1:]:  # [0] is the time column
        text = cell.inner_text().strip()
        try:
            values.append(float(text.replace("−", "-")))
        except ValueError:
            values.append(math.nan)
    return values


@pytest.fixture(scope="module")
def played(tmp_path_factory):
    from cocarry.commands.bench_replay import synthesize_recording

    path = tmp_path_factory.mktemp("playback") / "lesson.mcap"
    synthesize_recording(path, seconds=6.0, session="lesson", events=False)
    return path


@pytest.mark.timeout(900)
def test_playback_is_read_only_and_seekable_in_headless_chromium(browser, played) -> None:
    from cocarry.recordings.playback import PlaybackConfig, Player

    from test_dashboard import free_port

    ARTIFACTS.mkdir(exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Player(PlaybackConfig(played, listen=(endpoint,), speed=1.0, loop=True)) as player, \
            Dashboard(connect=[endpoint], port=0) as dash:
        wait_until(lambda: dash.node("trainee2/force") is not None, "the dashboard to build the scene", timeout_s=DEADLINE_S)
        page = browser.new_page(viewport=VIEWPORT)
        page.set_default_timeout(DEADLINE_MS)
        page.goto(dash.url)
        page.get_by_role("button", name="Pause playback").wait_for(timeout=DEADLINE_MS)
        page.get_by_text("recording played back", exact=False).first.wait_for(timeout=DEADLINE_MS)

        # Read-only: nothing that would act on a live session is on the page.
        for live in ("Start recording", "Stop recording", "Reset", "Kick", "Pause", "Resume"):
            assert not page.get_by_role("button", name=live, exact=True).is_visible(), f"{live!r} shown in a playback"
        assert page.get_by_text("recording on").count() == 0 and page.get_by_text("recording off").count() == 0
        sliders = [s for s in page.get_by_role("slider").all() if s.is_visible()]
        assert len(sliders) == 1, "only the time slider: no editable gains or limits"
        time_slider = sliders[0]

        # Pause, then seek with the time slider (keyboard: End = the end, Home = the start) and its number box.
        page.get_by_role("button", name="Pause playback").click(no_wait_after=True)
        wait_until(lambda: player.paused, "the player to pause", timeout_s=DEADLINE_S)
        start, end = player.times[0], player.times[-1]
        time_slider.focus()
        time_slider.press("End")
        wait_until(lambda: abs(player.position - end) < 1e-6, "the player to seek to the end", timeout_s=DEADLINE_S)
        wait_until(lambda: (s := dash.latest_state()) is not None and abs(s.sim_time - end) < 0.05,
                   "the played state at the end to reach the dashboard", timeout_s=DEADLINE_S)
        page.get_by_text(f"{end - start:.2f} / {end - start:.2f} s", exact=False).first.wait_for(timeout=DEADLINE_MS)
        time_slider.press("Home")
        wait_until(lambda: abs(player.position - start) < 1e-6, "the player to seek to the start", timeout_s=DEADLINE_S)
        number = next(i for i in page.locator("input[type=text]").all() if i.is_visible() and i.input_value().startswith("0"))
        number.fill("2.5")
        number.press("Enter")
        wait_until(lambda: abs(player.position - (start + 2.5)) < 1e-6, "the player to seek 2.5 s in", timeout_s=DEADLINE_S)
        assert player.paused, "a seek started the playback"

        # Speed, then play: the clock runs on from the seek point.
        next(i for i in page.locator("input:not([type=hidden])").all() if i.is_visible() and i.input_value() == "1×").click(no_wait_after=True)
        page.get_by_role("option", name="4×").click(no_wait_after=True)
        wait_until(lambda: player.describe()["speed"] == 4.0, "the player to run at 4×", timeout_s=DEADLINE_S)
        page.get_by_role("button", name="Play", exact=True).click(no_wait_after=True)
        wait_until(lambda: not player.paused and player.position > start + 2.6, "the playback to run on", timeout_s=DEADLINE_S)
        page.screenshot(path=str(ARTIFACTS / "playback.png"))

        # The plots of a playback have data too.
        page.get_by_role("tab", name="Trainees").click(no_wait_after=True)
        title = "trainee1: wrench at its proxy, proxy frame"
        values = wait_until(lambda: (v := plot_values(page, title)) and all(math.isfinite(x) for x in v) and any(x != 0 for x in v) and v,
                            "trainee 1's wrench plot to show values", poll_s=SHOT_POLL_S, timeout_s=DEADLINE_S)

        # A viewer without the token sees the playback, with its controls disabled.
        viewer = browser.new_page(viewport=VIEWPORT)
        viewer.set_default_timeout(DEADLINE_MS)
        viewer.goto(dash.viewer_url)
        viewer.get_by_text("Read-only view", exact=False).first.wait_for(timeout=DEADLINE_MS)
        wait_until(lambda: viewer.get_by_role("button", name="Pause playback").is_disabled()
                   and viewer.get_by_role("button", name="Play", exact=True).is_disabled(),
                   "the viewer's playback buttons to be disabled", timeout_s=DEADLINE_S)
        viewer.close()
        page.close()
    print(f"playback: seeks to the end, the start and +2.5 s, 4×, play; trainee 1's plot legend {values}")
