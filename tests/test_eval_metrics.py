"""Time to goal, path length and clearance (common/evaluate.py) on a hand-worked straight drive.

The world `WALL` (tests/data/wall_ahead.toml) is a 6 x 4 m arena (walls at x = ±3, y = ±2) with one wall ahead: a box
over x in [1.5, 1.7], y in [-1.5, 1.5]. The robot drives straight at 0.5 m/s, heading +x
(0.1 m a step of 0.2 s, sim.control_dt), in the kinematic mode (exact unicycle). Robot
radius 0.176 m, goal reached below 0.3 m.

- EP_LONG: from (-1, 0) to the goal (1.05, 0): the distance is 2.05 - 0.1 n, below 0.3 first
  at n = 18 (x = 0.8): 3.6 s, 1.8 m. The nearest obstacle is the wall ahead at the end,
  1.5 - 0.8 = 0.7 m (the walls are 2 m away): clearance 0.7 - 0.176 = 0.524 m.
- EP_SHORT: from (-0.5, 1.6) to (1.05, 1.6): 1.55 - 0.1 n < 0.3 at n = 13: 2.6 s, 1.3 m; the
  wall at y = 2 is 0.4 m away all along (the box's corner ends 0.707 m off): 0.224 m.
- EP_CRASH: from (0, -1), heading +x, goal (-2, -1) behind: the base touches the box's face
  at x = 1.5 - 0.176 = 1.324, so the step to x = 1.4 (the 14th) crashes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sguide.common.config import SimConfig
from sguide.common.evaluate import pooled, run_episodes
from sguide.common.sim import TurtlebotEnv

WALL = Path(__file__).parent / "data" / "wall_ahead.toml"
# (start, goal) of each hand-worked episode; heading 0 for all.
EP_LONG = ((-1.0, 0.0), (1.05, 0.0))
EP_SHORT = ((-0.5, 1.6), (1.05, 1.6))
EP_CRASH = ((0.0, -1.0), (-2.0, -1.0))


def straight(obs, info):
    return np.array([0.5, 0.0])


@pytest.fixture
def wall_env():
    env = TurtlebotEnv(world=WALL, config=SimConfig(control_dt=0.2))
    assert env.motion == "kinematic" and env.realism is None
    yield env
    env.close()


def drive(env, *episodes):
    return run_episodes(
        env, straight, [(goal, 0.0) for _, goal in episodes], starts=[s for s, _ in episodes]
    )


def test_time_path_and_clearance_of_a_straight_drive_worked_by_hand(wall_env):
    result = drive(wall_env, EP_LONG, EP_SHORT, EP_CRASH)
    assert result.events == ("reach", "reach", "crash")
    long, short, crash = result.records
    assert (long.steps, short.steps, crash.steps) == (18, 13, 14)
    assert long.time_s == pytest.approx(3.6) and short.time_s == pytest.approx(2.6)
    assert long.path_m == pytest.approx(1.8) and short.path_m == pytest.approx(1.3)
    assert long.min_clearance_m == pytest.approx(0.524)
    assert short.min_clearance_m == pytest.approx(0.224)
    # The crash is recorded as it drove (1.4 m, overlapping the box by 0.076 m) ...
    assert crash.path_m == pytest.approx(1.4)
    assert crash.min_clearance_m == pytest.approx(1.5 - 1.4 - 0.176)
    assert (crash.start, crash.goal, crash.yaw) == ((0.0, -1.0), (-2.0, -1.0), 0.0)
    # ... and left out of the figures, which are over the two successes.
    assert result.drive() == pytest.approx({
        "time_to_goal_s": (3.6 + 2.6) / 2,
        "path_length_m": (1.8 + 1.3) / 2,
        "min_clearance_m": 0.224,
        "mean_min_clearance_m": (0.524 + 0.224) / 2,
    })  # fmt: skip
    report = result.report()
    assert report["success_rate"] == pytest.approx(2 / 3) and report["episodes"] == 3
    assert set(report) == set(result.summary()) | set(result.drive())


def test_no_success_gives_no_drive_figures(wall_env):
    result = drive(wall_env, EP_CRASH)
    assert result.drive() == dict.fromkeys(
        ("time_to_goal_s", "path_length_m", "min_clearance_m", "mean_min_clearance_m")
    )


def test_pooled_drive_figures_weigh_each_world_by_its_successes(wall_env):
    one = drive(wall_env, EP_LONG)
    two = drive(wall_env, EP_LONG, EP_SHORT)
    crash_only = drive(wall_env, EP_CRASH)
    total = pooled([one, two, crash_only])
    # Over the three successes (3.6, 3.6, 2.6 s), not the worlds' means (3.6, 3.1, none).
    assert total.drive()["time_to_goal_s"] == pytest.approx((3.6 + 3.6 + 2.6) / 3)
    assert total.drive()["path_length_m"] == pytest.approx((1.8 + 1.8 + 1.3) / 3)
    assert total.drive()["min_clearance_m"] == pytest.approx(0.224)  # the smallest of all
    assert total.drive()["mean_min_clearance_m"] == pytest.approx((0.524 * 2 + 0.224) / 3)
    assert total.episodes == 4 and total.success_rate == pytest.approx(3 / 4)
    assert total.mean_steps == pytest.approx((18 + 18 + 13 + 14) / 4)
    # A world with no success adds nothing to the figures, and takes nothing away.
    assert pooled([crash_only, one]).drive() == pytest.approx(one.drive())


def test_starts_must_match_the_goals(wall_env):
    with pytest.raises(ValueError, match="2 starts for 1 goals"):
        run_episodes(wall_env, straight, [((1.05, 0.0), 0.0)], starts=[(-1.0, 0.0)] * 2)
