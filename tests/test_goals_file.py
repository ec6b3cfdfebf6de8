"""Goals files (common/goals_file.py) and `sguide eval --goals FILE`: fixed episodes from a
file, every bad entry refused by index and world before any episode runs."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sguide.common.goals_file import (
    FORMAT_EXAMPLE,
    FixedEpisode,
    GoalsFileError,
    read_goals_file,
    write_goals_file,
)
from sguide.common.sim.world import WORLDS_DIR

# A 6 x 4 m arena (walls at x = ±3, y = ±2); a box over x in [1.5, 1.7], y in [-1.5, 1.5].
WALL = (Path(__file__).parent / "data" / "wall_ahead.toml").read_text()


@pytest.fixture
def wall_dir(tmp_path):
    """tmp_path/worlds/wall.toml; goals files go in tmp_path and name it worlds/wall.toml."""
    (tmp_path / "worlds").mkdir()
    (tmp_path / "worlds" / "wall.toml").write_text(WALL)
    return tmp_path


def _goals(folder: Path, text: str, name: str = "goals.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def test_the_documented_example_reads_as_it_says(tmp_path):
    docs = (Path(__file__).parent.parent / "docs" / "training.md").read_text()
    assert f"```toml\n{FORMAT_EXAMPLE}```" in docs  # the docs show the same example
    goals = read_goals_file(_goals(tmp_path, FORMAT_EXAMPLE))
    assert goals.episodes == (
        FixedEpisode("office", (0.0, 0.0), 1.5708, (3.0, -2.0)),
        FixedEpisode("stage", (0.0, 0.0), 0.0, (3.0, 3.0)),  # the top-level world
    )
    assert goals.worlds["office"].source == str(WORLDS_DIR / "office.toml")
    assert [w.name for w, _ in goals.by_world()] == ["office", "stage"]


def test_world_paths_are_relative_to_the_goals_file_and_grouped_in_first_appearance(wall_dir):
    text = """
[[episodes]]
world = "worlds/wall.toml"
start = [-1.0, 0.0]
yaw = 0.0
goal = [1.05, 0.0]
[[episodes]]
world = "stage"
start = [0.0, 0.0]
yaw = 1
goal = [3, 3]
[[episodes]]
world = "./worlds/wall.toml"
start = [-0.5, 1.6]
yaw = -0.5
goal = [1.05, 1.6]
"""
    goals = read_goals_file(_goals(wall_dir, text))
    groups = goals.by_world()
    assert [w.name for w, _ in groups] == ["wall-ahead", "stage"]
    assert [i for i, _ in groups[0][1]] == [0, 2]  # the same file, however it is written
    assert groups[1][1][0][1] == FixedEpisode("stage", (0.0, 0.0), 1.0, (3.0, 3.0))


def test_written_goals_files_read_back_equal(wall_dir):
    episodes = [
        FixedEpisode(wall_dir / "worlds" / "wall.toml", (-1.0, 0.0), 0.1, (1.05, 0.0)),
        FixedEpisode("stage", (0.0, 0.0), -math.pi, (3.0, 3.0)),
        FixedEpisode("worlds/wall.toml", (-0.5, 1.6), 1e-07, (1.05, 1.6)),
    ]
    path = write_goals_file(wall_dir / "bench.toml", episodes, header="a benchmark\nof 3")
    text = path.read_text()
    assert text.startswith("# a benchmark\n# of 3\n")
    assert 'world = "worlds/wall.toml"' in text  # the Path, relative to the goals file
    goals = read_goals_file(path)
    assert goals.episodes[1:] == tuple(episodes[1:])
    assert goals.episodes[0] == FixedEpisode("worlds/wall.toml", (-1.0, 0.0), 0.1, (1.05, 0.0))


def test_writing_refuses_what_no_file_can_hold(tmp_path):
    with pytest.raises(GoalsFileError, match=r"episodes\[0\]\.yaw: expected a finite number"):
        write_goals_file(tmp_path / "g.toml", [FixedEpisode("stage", (0, 0), math.nan, (3, 3))])
    with pytest.raises(GoalsFileError, match="no episodes"):
        write_goals_file(tmp_path / "g.toml", [])
    assert not (tmp_path / "g.toml").exists()


GOOD = {"world": '"worlds/wall.toml"', "start": "[-1.0, 0.0]", "yaw": "0.0", "goal": "[1.05, 0.0]"}

# (what is changed in an otherwise good episode, what the error must say)
BAD_ENTRIES = [
    ({"start": "[1.6, 0.0]"}, "start (1.6, 0) is inside obstacle boxes[0]"),
    (
        {"start": "[1.4, 0.0]"},
        "start (1.4, 0) is within the robot radius (0.176 m) of obstacle boxes[0]",
    ),
    ({"start": "[-2.9, 0.0]"}, "start (-2.9, 0) is within the robot radius (0.176 m) of a wall"),
    ({"start": "[0.0, 2.5]"}, "start (0, 2.5) is outside the arena"),
    ({"goal": "[1.6, 1.0]"}, "goal (1.6, 1) is inside obstacle boxes[0]"),
    ({"goal": "[3.5, 0.0]"}, "goal (3.5, 0) is outside the arena"),
    ({"goal": "[3.0, 0.0]"}, "goal (3, 0) is outside the arena"),  # on the wall
    ({"world": '"nowhere.toml"'}, "unknown world 'nowhere.toml'"),
    ({"world": '"random"'}, "world 'random' is not one world"),
    ({"world": "3"}, "world: expected a world name or path, got 3"),
    ({"start": None}, "missing key(s): start"),
    ({"yaw": None, "goal": None}, "missing key(s): yaw, goal"),
    ({"world": None}, "missing key(s): world"),
    ({"speed": "1.0"}, "speed: unknown key"),
    ({"yaw": '"north"'}, "yaw: expected a number, got 'north'"),
    ({"yaw": "nan"}, "yaw: expected a finite number"),
    ({"yaw": "true"}, "yaw: expected a number, got True"),
    ({"start": "[0.0, 0.0, 0.0]"}, "start: expected a list of 2 numbers"),
    ({"goal": '[1.0, "x"]'}, "goal[1]: expected a number, got 'x'"),
    ({"goal": "1.0"}, "goal: expected a list of 2 numbers"),
]


def _episode(changes: dict) -> str:
    fields = GOOD | changes
    return "[[episodes]]\n" + "".join(f"{k} = {v}\n" for k, v in fields.items() if v is not None)


@pytest.mark.parametrize(("changes", "problem"), BAD_ENTRIES)
def test_a_bad_entry_is_named_by_index_and_world(wall_dir, changes, problem):
    path = _goals(wall_dir, _episode({}) + _episode(changes))
    with pytest.raises(GoalsFileError) as e:
        read_goals_file(path)
    message = str(e.value)
    assert str(path) in message and "1 of 2 episodes are bad" in message
    world = changes.get("world", GOOD["world"])
    world = "None" if world is None else repr(json.loads(world))  # as TOML decodes it
    assert f"episodes[1] (world {world}): {problem}" in message
    assert "episodes[0]" not in message


def test_every_bad_entry_is_listed(wall_dir):
    path = _goals(wall_dir, _episode({"goal": "[3.5, 0.0]"}) + _episode({}) * 2
                  + _episode({"world": '"nowhere"'}))  # fmt: skip
    with pytest.raises(GoalsFileError) as e:
        read_goals_file(path)
    lines = str(e.value).splitlines()
    assert "2 of 4 episodes are bad" in lines[0]
    assert lines[1].strip().startswith("episodes[0] (world 'worlds/wall.toml'): goal (3.5, 0)")
    assert lines[2].strip().startswith("episodes[3] (world 'nowhere'): unknown world")


def test_a_default_world_serves_the_entries_that_name_none(wall_dir):
    text = 'world = "worlds/wall.toml"\n' + _episode({"world": None})
    assert read_goals_file(_goals(wall_dir, text)).episodes[0].world == "worlds/wall.toml"
    bad = 'world = "worlds/wall.toml"\n' + _episode({"world": None, "goal": "[1.6, 0.0]"})
    with pytest.raises(GoalsFileError, match=r"episodes\[0\] \(world 'worlds/wall.toml'\): goal"):
        read_goals_file(_goals(wall_dir, bad))


def test_a_bad_world_file_is_named_with_the_entry(wall_dir):
    (wall_dir / "worlds" / "sonar.toml").write_text(WALL.replace('"laser"', '"sonar"'))
    with pytest.raises(GoalsFileError) as e:
        read_goals_file(_goals(wall_dir, _episode({"world": '"worlds/sonar.toml"'})))
    assert "episodes[0] (world 'worlds/sonar.toml')" in str(e.value)
    assert "sonar.toml: sensor.kind" in str(e.value)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("", "episodes: expected one or more [[episodes]] tables, got none"),
        ("episodes = []", "episodes: expected one or more [[episodes]] tables, got []"),
        ("episodes = 3", "episodes: expected one or more"),
        ('seed = 1\n[[episodes]]\nworld = "stage"', "seed: unknown key"),
        ("world = 2\n" + _episode({}), "world: expected a world name or path, got 2"),
        ("[[episodes]\n", "not valid TOML"),
    ],
)
def test_a_bad_file_is_named(wall_dir, text, problem):
    path = _goals(wall_dir, text)
    with pytest.raises(GoalsFileError, match=rf"^{re.escape(str(path))}: .*{re.escape(problem)}"):
        read_goals_file(path)
    with pytest.raises(GoalsFileError, match="goals file not found"):
        read_goals_file(wall_dir / "missing.toml")


# ------------------------------------------------------------------ sguide eval --goals


def _eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.slow
def test_eval_runs_a_goals_files_episodes_in_each_world_and_in_total(wall_dir):
    from sguide.common.config import load_config
    from sguide.common.evaluate import EPISODE_KEYS, controller_act, run_episodes
    from sguide.common.sim import TurtlebotEnv

    wall = [((-1.0, 0.0), 0.0, (1.05, 0.0)), ((-0.5, 1.6), 0.3, (1.05, 1.6)),
            ((0.0, -1.0), 0.0, (-2.0, -1.0))]  # fmt: skip
    stage = [((0.0, 0.0), 0.0, (3.0, 3.0)), ((0.0, 0.0), 2.0, (-3.0, 2.5))]
    episodes = [FixedEpisode("worlds/wall.toml", *wall[0]), FixedEpisode("stage", *stage[0])]
    episodes += [FixedEpisode("worlds/wall.toml", *e) for e in wall[1:]]
    episodes += [FixedEpisode("stage", *stage[1])]
    path = write_goals_file(wall_dir / "goals.toml", episodes)
    out = wall_dir / "episodes.jsonl"
    r = _eval("--controller", "pid", "--goals", str(path), "--episodes-out", str(out))
    assert r.returncode == 0, r.stderr
    total = json.loads(r.stdout.splitlines()[-1])
    assert "PID alone in world wall-ahead" in r.stdout and "in world stage" in r.stdout
    assert f"all 2 worlds of {path}" in r.stdout and "time to goal (s)" in r.stdout
    assert set(total["per_world"]) == {"wall", "stage"}
    assert total["per_world"]["wall"]["episodes"] == 3 and total["episodes"] == 5

    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert all(tuple(x) == EPISODE_KEYS for x in lines)
    assert [(x["world"], x["index"]) for x in lines] == [
        ("wall", 0), ("wall", 2), ("wall", 3), ("stage", 1), ("stage", 4)]  # fmt: skip
    for x in lines:  # each line is its file entry's episode, driven from its start
        e = episodes[x["index"]]
        assert (tuple(x["goal"]), tuple(x["start"]), x["yaw"]) == (e.goal, e.start, e.yaw)
        assert x["time_s"] == pytest.approx(x["steps"] * 0.2)
    reached = [x for x in lines if x["event"] == "reach"]
    assert reached, "PID reaches some of these goals"
    assert total["time_to_goal_s"] == pytest.approx(
        sum(x["time_s"] for x in reached) / len(reached))  # fmt: skip
    assert total["min_clearance_m"] == min(x["min_clearance_m"] for x in reached)

    # The same episodes through the Python API give the same figures.
    cfg = load_config(None, [f"sim.world={wall_dir / 'worlds' / 'wall.toml'}"])
    env = TurtlebotEnv(config=cfg.sim)
    try:
        act = controller_act("pid", env.layout, cfg, 12345)
        api = run_episodes(env, act, [(g, y) for _, y, g in wall], starts=[s for s, _, _ in wall])
    finally:
        env.close()
    assert api.report() == pytest.approx(total["per_world"]["wall"])


@pytest.mark.slow
def test_eval_goals_with_one_world_gives_its_keys_alone(wall_dir):
    path = _goals(wall_dir, _episode({}))
    r = _eval("--controller", "oa", "--goals", str(path))
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.splitlines()[-1])
    assert "per_world" not in result and result["episodes"] == 1
    assert {"time_to_goal_s", "path_length_m", "min_clearance_m", "mean_min_clearance_m"} <= set(
        result
    )


@pytest.mark.slow
def test_eval_refuses_a_bad_goals_file_before_any_episode(wall_dir):
    path = _goals(wall_dir, _episode({}) + _episode({"start": "[1.6, 0.0]"}))
    out = wall_dir / "episodes.jsonl"
    r = _eval("--controller", "pid", "--goals", str(path), "--episodes-out", str(out))
    assert r.returncode == 2 and "success rate" not in r.stdout
    assert "episodes[1] (world 'worlds/wall.toml'): start (1.6, 0)" in r.stderr
    assert not any(line.startswith("eval") for line in r.stderr.splitlines())  # no progress
    assert not out.exists()


@pytest.mark.slow
def test_eval_refuses_a_world_of_another_observation_layout(wall_dir):
    text = _episode({}) + _episode({"world": '"gazebo"', "start": "[0.0, 0.0]", "goal": "[2, 2]"})
    r = _eval("--controller", "pid", "--goals", str(_goals(wall_dir, text)))
    assert r.returncode == 2 and "success rate" not in r.stdout
    assert "gazebo" in r.stderr and "depth sensor" in r.stderr


@pytest.mark.slow
def test_eval_goals_does_not_take_episodes_or_a_world(wall_dir):
    path = str(_goals(wall_dir, _episode({})))
    r = _eval("--controller", "pid", "--goals", path, "--episodes", "5")
    assert r.returncode == 2 and "--episodes does not apply with --goals" in r.stderr
    r = _eval("--controller", "pid", "--goals", path, "--world", "stage")
    assert r.returncode == 2 and "not allowed with argument" in r.stderr
    r = _eval("--controller", "pid", "--goals", path, "--episodes-out", str(wall_dir / "no/x"))
    assert r.returncode == 2 and "not a file in an existing folder" in r.stderr


# ------------------------------------------------------------------ scripts/compare_episodes.py

COMPARE = Path(__file__).parent.parent / "scripts" / "compare_episodes.py"


def _line(index: int, event: str, time_s: float, path_m: float, clearance: float, goal=(1, 0)):
    return json.dumps({
        "world": "wall", "index": index, "goal": list(goal), "start": [0.0, 0.0], "yaw": 0.0,
        "event": event, "steps": round(time_s / 0.2), "time_s": time_s, "path_m": path_m,
        "min_clearance_m": clearance, "return": 1.0,
    })  # fmt: skip


def _compare(tmp_path, a: list[str], b: list[str]) -> subprocess.CompletedProcess:
    (tmp_path / "a.jsonl").write_text("".join(f"{x}\n" for x in a))
    (tmp_path / "b.jsonl").write_text("".join(f"{x}\n" for x in b))
    return subprocess.run(
        [sys.executable, str(COMPARE), str(tmp_path / "a.jsonl"), str(tmp_path / "b.jsonl")],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_two_evaluations_compare_on_the_goals_both_reached(tmp_path):
    a = [_line(0, "reach", 4.0, 2.0, 0.3), _line(1, "reach", 6.0, 3.0, 0.1),
         _line(2, "reach", 9.0, 9.0, 0.0), _line(3, "crash", 1.0, 0.5, -0.1)]  # fmt: skip
    b = [_line(0, "reach", 3.0, 2.5, 0.2), _line(1, "reach", 5.0, 2.5, 0.4),
         _line(2, "timeout", 40.0, 9.0, 0.5), _line(3, "reach", 2.0, 1.0, 0.2)]  # fmt: skip
    r = _compare(tmp_path, a, b)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert (summary["both_reached"], summary["only_a"], summary["only_b"]) == (2, 1, 1)
    assert summary["a"] == pytest.approx({"time_to_goal_s": 5.0, "path_length_m": 2.5,
        "min_clearance_m": 0.1, "mean_min_clearance_m": 0.2})  # fmt: skip
    assert summary["b"] == pytest.approx({"time_to_goal_s": 4.0, "path_length_m": 2.5,
        "min_clearance_m": 0.2, "mean_min_clearance_m": 0.3})  # fmt: skip


def test_comparing_other_episodes_is_refused(tmp_path):
    a = [_line(0, "reach", 4.0, 2.0, 0.3)]
    r = _compare(tmp_path, a, [_line(0, "reach", 4.0, 2.0, 0.3, goal=(2, 0))])
    assert r.returncode == 2 and "another start, heading or goal" in r.stderr
    r = _compare(tmp_path, a, [_line(1, "reach", 4.0, 2.0, 0.3)])
    assert r.returncode == 2 and "different episodes" in r.stderr
    r = _compare(tmp_path, a, ['{"world": "wall"}'])
    assert r.returncode != 0 and "b.jsonl:1: not an --episodes-out line" in r.stderr


@pytest.mark.slow
def test_a_planner_and_a_controller_compare_on_a_goals_file(wall_dir):
    episodes = [FixedEpisode("worlds/wall.toml", (-1.0, 0.0), 0.0, (1.05, 0.0)),
                FixedEpisode("worlds/wall.toml", (0.0, -1.0), 0.0, (-2.0, -1.0)),
                FixedEpisode("stage", (0.0, 0.0), 0.0, (3.0, 3.0))]  # fmt: skip
    goals = str(write_goals_file(wall_dir / "goals.toml", episodes))
    totals = {}
    for name in ("oracle", "pid"):
        r = _eval("--controller", name, "--goals", goals, "--episodes-out",
                  str(wall_dir / f"{name}.jsonl"))  # fmt: skip
        assert r.returncode == 0, r.stderr
        totals[name] = json.loads(r.stdout.splitlines()[-1])
    assert totals["oracle"]["success_rate"] == 1.0  # the planner with the map reaches them all
    r = subprocess.run(
        [sys.executable, str(COMPARE), str(wall_dir / "oracle.jsonl"), str(wall_dir / "pid.jsonl")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.splitlines()[-1])
    assert summary["episodes"] == 3 and summary["only_b"] == 0
    assert summary["both_reached"] == round(totals["pid"]["success_rate"] * 3)
    assert summary["both_reached"] + summary["only_a"] == 3
