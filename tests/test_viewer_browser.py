"""The live view as a person sees it: a short real run's recording in the real Rerun web viewer
(`rerun --web-viewer --bind 127.0.0.1`), in headless Chromium, judged from screenshots.

Skipped where Chromium or Playwright is missing (the reason says how to install them); .ci/run
installs Chromium. Nothing here is timed: the long timeouts only turn a hang into a failure
(on a busy 2-core machine the viewer's first frame with data takes 20-90 s).
"""

from __future__ import annotations

import csv
import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sguide.common.viz.blueprint import (
    CURVES_TABS,
    LEARNER_KEYS,
    LOSS_KEYS,
    default_blueprint,
)
from sguide.common.viz.read import read_rrd, recording_ids
from sguide.common.viz.web import (
    CHROMIUM_FLAGS,
    INSTALL_HINT,
    LEGEND_COLORS,
    Browser,
    ViewerError,
    WebViewer,
    check_recordings,
    chromium_path,
    color_pixels,
    grid_cells,
    missing_on_map,
    panel_boxes,
    saturated_pixels,
)
from sguide.common.viz.world import ROBOT_RADIUS, WALL_COLOR

pytestmark = [
    pytest.mark.slow,  # a real browser on a real run
    pytest.mark.skipif(
        chromium_path() is None or importlib.util.find_spec("playwright") is None,
        reason=f"the browser test needs Chromium and Playwright: {INSTALL_HINT}",
    ),
]

# A small walled room with one box: a few hundred steps of training give reaches and crashes.
SMALL_WORLD = """
name = "small"
[arena]
size = [3.0, 3.0]  # ARENA_M
[[boxes]]
center = [0.9, 0.0]
size = [0.3, 0.8]
[start]
pose = [0.0, 0.0]
[goals]
exclude_center = 0.6
clearance = 0.3
[sensor]
kind = "laser"
"""
ARENA_M = 3.0  # the small world's width
CONTROLLERS = ("DDPG", "PID", "OA")
DRAWN = 150  # coloured pixels of a drawn curve (a plot legend's swatch alone is ~50)
LOAD_S = 300.0  # the first frame with data
SWITCH_S = 150.0  # a newly sent layout drawn


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real `sguide train` run of 600 steps, evaluated every 200."""
    out = tmp_path_factory.mktemp("viewer")
    world = out / "small.toml"
    world.write_text(SMALL_WORLD)
    command = [sys.executable, "-m", "sguide.cli", "train", "--quiet", "--world", str(world)]
    command += ["--steps", "600", "--out", str(out / "run")]
    for setting in (
        "train.eval_every=200",
        "train.eval_episodes=5",
        "train.checkpoint_every=0",
        "replay.min_size=100",
    ):
        command += ["--set", setting]
    subprocess.run(command, check=True, timeout=600, capture_output=True)
    return out / "run"


def _drawn(image: Image.Image, box: tuple[int, int, int, int]) -> bool:
    return saturated_pixels(image, box) >= DRAWN


def robot_disc_pixels(image: Image.Image) -> float | None:
    """The area of the robot's disc on the map, scaled from the arena's outline (None while
    the walls are not drawn yet)."""
    left, top, right, bottom = panel_boxes(image.size)["map"]
    px = np.asarray(image.crop((left, top, right, bottom)), dtype=np.int64)
    xs = np.nonzero((np.abs(px - np.array(WALL_COLOR)).max(axis=2) <= 6).any(axis=0))[0]
    if len(xs) < 2:
        return None
    per_metre = (xs.max() - xs.min()) / ARENA_M
    return math.pi * (ROBOT_RADIUS * per_metre) ** 2


def test_the_live_view_shows_a_real_run_in_a_real_browser(run: Path, tmp_path: Path) -> None:
    with (run / "metrics.csv").open() as f:
        episodes = list(csv.DictReader(f))
    events = {e["event"] for e in episodes}
    assert {"reach", "crash"} <= events, f"the run must have reaches and crashes, got {events}"
    for ctl in ("ddpg", "pid", "oa"):
        assert sum(float(e[f"usage_{ctl}"]) for e in episodes) > 0, f"{ctl} never drove"
    recordings = check_recordings(sorted((run / "viz").glob("*.rrd")))
    rows = read_rrd(recordings)
    logged = {path for path in rows}
    assert {f"learner/{k}" for k in LOSS_KEYS} <= logged, "the run logs every loss"
    assert {"curves/eval/success_rate", "curves/success_rate/0"} <= logged
    (recording,) = set(recording_ids(recordings[0]))

    with WebViewer(recordings) as viewer, Browser() as browser:
        page = browser.open(viewer.url)

        def first_tabs_missing(image: Image.Image) -> list[str]:
            boxes = panel_boxes(image.size)
            disc = robot_disc_pixels(image)
            if disc is None:  # still loading: the map's walls come first
                return ["the arena's walls on the map"]
            # More of each controller's colour than the robot's disc alone (it wears the colour
            # of whoever drives), and some of each end marker's.
            least = round(disc) + 500
            missing = [f"{n} on the map" for n in missing_on_map(image, CONTROLLERS, least)]
            missing += [f"{n} on the map" for n in missing_on_map(image, ("reach", "crash"))]
            legend = boxes["legend"]
            missing += [
                f"{name} in the legend"
                for name, color in LEGEND_COLORS.items()
                if color_pixels(image, legend, color) < 40
            ]
            if not _drawn(image, boxes["curves"]):
                missing.append(f"the {CURVES_TABS[0]} curves")
            cells = grid_cells(boxes["stats"], len(LOSS_KEYS))
            missing += [
                f"the {k} plot"
                for k, c in zip(LOSS_KEYS, cells, strict=True)
                if not _drawn(image, c)
            ]
            return missing

        try:
            image = page.wait_for(first_tabs_missing, timeout_s=LOAD_S)
        finally:
            if page.last_image is not None:
                page.last_image.save(tmp_path / "failed.png")  # for whoever reads the failure
        image.save(tmp_path / "view.png")

        # Every other curve tab: a layout with that tab open, sent to the viewer.
        for curves_tab, stats_tab in (
            ("Episode return", "Learner"),
            ("Success", "Learner"),
            ("Evaluation", "Losses"),
        ):
            viewer.send_blueprint(default_blueprint(curves_tab, stats_tab), recording)

            def tab_missing(image: Image.Image, curves_tab=curves_tab, stats_tab=stats_tab):
                boxes = panel_boxes(image.size)
                missing = [] if _drawn(image, boxes["curves"]) else [f"the {curves_tab} curves"]
                if stats_tab == "Learner":
                    # A plot for each learner figure this run logs, and only for those.
                    cells = grid_cells(boxes["stats"], len(LEARNER_KEYS))
                    for key, cell in zip(LEARNER_KEYS, cells, strict=True):
                        expected = f"learner/{key}" in logged
                        if _drawn(image, cell) != expected:
                            missing.append(f"the {key} plot {'drawn' if expected else 'empty'}")
                return missing

            try:
                page.wait_for(tab_missing, timeout_s=SWITCH_S)
            except ViewerError as e:
                page.screenshot(tmp_path / f"{curves_tab}.png")
                raise AssertionError(f"{curves_tab} / {stats_tab}: {e}") from None
        assert not page.panics(), page.problems()


def test_a_browser_without_webgl_fails_with_the_consoles_reason(run: Path) -> None:
    recordings = check_recordings(sorted((run / "viz").glob("*.rrd")))
    no_webgl = (*CHROMIUM_FLAGS, "--disable-3d-apis")
    with WebViewer(recordings) as viewer, Browser(args=no_webgl) as browser:
        page = browser.open(viewer.url)
        with pytest.raises(ViewerError, match="webgl2 not available") as failed:
            page.wait_for(lambda image: missing_on_map(image, CONTROLLERS), timeout_s=LOAD_S)
    assert "the viewer failed" in str(failed.value)
