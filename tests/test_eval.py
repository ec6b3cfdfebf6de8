"""`sguide eval`: heuristic controllers alone in the stage world, and a policy file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

# Each test runs `sguide eval` (or `sguide train`) as a process of its own.
pytestmark = pytest.mark.slow

OPEN = str(Path(__file__).parent / "data" / "open.toml")
RATES = {"success_rate", "crash_rate", "timeout_rate", "mean_return", "episodes"}
DRIVE = {"time_to_goal_s", "path_length_m", "min_clearance_m", "mean_min_clearance_m"}


def _eval(*args: str) -> tuple[dict, subprocess.CompletedProcess]:
    r = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1]), r


@pytest.mark.parametrize("controller", ["pid", "oa"])
def test_each_heuristic_alone_reaches_some_goals_crashes_on_others_and_scores_below_zero(
    controller,
):
    """The paper: PID and OA alone each score below 0 total reward on average, with the
    paper's laser (one ray per beam, the default on named worlds; the sector laser of random
    worlds sees the bars' corners between the beams, and OA alone then crashes less: below)."""
    result, r = _eval(
        "--controller", controller, "--world", "stage", "--episodes", "60", "--seed", "3",
        "--set", "sim.laser_rays=1",
    )  # fmt: skip
    assert set(result) == RATES | DRIVE
    assert result["episodes"] == 60
    assert 0.0 < result["success_rate"] < 0.5
    assert result["crash_rate"] > 0.0
    assert result["success_rate"] + result["crash_rate"] + result["timeout_rate"] == pytest.approx(
        1.0
    )
    assert result["mean_return"] < 0.0
    assert "success rate" in r.stdout  # the table before the JSON line
    assert "eval:" in r.stderr  # progress


def test_oa_alone_crashes_less_with_the_sector_laser():
    one_ray, _ = _eval(
        "--controller", "oa", "--world", "stage", "--episodes", "60", "--seed", "3",
        "--set", "sim.laser_rays=1",
    )  # fmt: skip
    sector, _ = _eval(
        "--controller", "oa", "--world", "stage", "--episodes", "60", "--seed", "3",
        "--set", "sim.laser_rays=6",
    )  # fmt: skip
    assert sector["crash_rate"] < one_ray["crash_rate"]


def test_same_seed_same_goals_same_result():
    a, _ = _eval("--controller", "pid", "--episodes", "20", "--seed", "9")
    b, _ = _eval("--controller", "pid", "--episodes", "20", "--seed", "9")
    assert a == b


def test_policy_file_from_train_is_evaluated_alone(tmp_path):
    out = tmp_path / "run"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sguide.cli",
            "train",
            "--quiet",
            "--world",
            OPEN,
            "--steps",
            "600",
            "--out",
            str(out),
            "--set",
            "train.eval_episodes=3",
            "--set",
            "viz.sink=off",
        ],
        check=True,
        timeout=300,
        capture_output=True,
    )
    result, r = _eval("--policy", str(out / "policy.safetensors"), "--episodes", "5", "--seed", "1")
    assert result["episodes"] == 5 and "open" in r.stdout  # the world comes from the policy file
    assert set(result) == RATES | DRIVE

    # A goals file's fixed episodes, in the policy's world given by an absolute path.
    from sguide.common.goals_file import FixedEpisode, write_goals_file

    goals = write_goals_file(
        tmp_path / "goals.toml",
        [FixedEpisode(OPEN, (0.0, 0.0), 0.0, (1.5, 0.5)), FixedEpisode(OPEN, (1, 1), 3, (-1, -1))],
    )
    episodes = tmp_path / "episodes.jsonl"
    fixed, r = _eval("--policy", str(out / "policy.safetensors"), "--goals", str(goals),
                     "--episodes-out", str(episodes))  # fmt: skip
    assert fixed["episodes"] == 2 and "per_world" not in fixed and "DDPG policy" in r.stdout
    lines = [json.loads(line) for line in episodes.read_text().splitlines()]
    assert [(x["world"], x["index"], x["start"], x["yaw"]) for x in lines] == [
        ("open", 0, [0.0, 0.0], 0.0), ("open", 1, [1.0, 1.0], 3.0)]  # fmt: skip


def test_missing_or_bad_policy_file_is_a_clear_error(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sguide.cli",
            "eval",
            "--policy",
            str(tmp_path / "nope.safetensors"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "nope.safetensors" in r.stderr and "not found" in r.stderr
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}")
    r = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", "--policy", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "bad.safetensors" in r.stderr


def _eval_fails(*args: str) -> str:
    r = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stdout
    return r.stderr


def test_world_dir_reports_each_world_and_the_total(tmp_path):
    from sguide.common.sim.world import world_to_toml
    from sguide.common.sim.worldgen import generate_world

    for seed in (3, 4):
        g = generate_world(seed)
        (tmp_path / f"{g.world.name}.toml").write_text(world_to_toml(g.world))
    args = ("--controller", "pid", "--episodes", "4", "--seed", "2")
    total, r = _eval(*args, "--world", str(tmp_path))
    keys = RATES | DRIVE
    assert set(total) == keys | {"per_world"}
    assert set(total["per_world"]) == {"gen-3", "gen-4"}
    assert total["episodes"] == 8
    for name, result in total["per_world"].items():
        assert set(result) == keys and result["episodes"] == 4
        # The same as evaluating that world's file alone with the same goal seed.
        alone, _ = _eval(*args, "--world", str(tmp_path / f"{name}.toml"))
        assert alone == result
        assert f"in world {name}" in r.stdout
    for key in ("success_rate", "crash_rate", "timeout_rate", "mean_return"):
        per = [result[key] for result in total["per_world"].values()]
        assert total[key] == pytest.approx(sum(per) / 2)


def test_empty_world_dir_or_a_bad_world_file_is_a_clear_error(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    err = _eval_fails("--controller", "pid", "--world", str(empty))
    assert str(empty) in err and "no world files" in err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "a.toml").write_text((Path(OPEN)).read_text())
    (bad / "b.toml").write_text(Path(OPEN).read_text().replace('kind = "laser"', 'kind = "sonar"'))
    err = _eval_fails("--controller", "pid", "--world", str(bad))
    assert "b.toml" in err and "sensor.kind" in err and "sonar" in err
    (bad / "b.toml").write_bytes(b"\xff\xfe not toml")
    err = _eval_fails("--controller", "pid", "--world", str(bad))
    assert "b.toml" in err


def test_each_episodes_event_is_kept_in_goal_order_and_pooled():
    from sguide.common.config import load_config
    from sguide.common.evaluate import controller_act, pooled, run_episodes
    from sguide.common.sim import TurtlebotEnv, sample_goal_set

    cfg = load_config(None, ["sim.world=stage"])
    env = TurtlebotEnv(config=cfg.sim)
    try:
        act = controller_act("pid", env.layout, cfg, 0)
        goals = sample_goal_set(env.world, 12, 3)
        a = run_episodes(env, act, goals[:8])
        b = run_episodes(env, act, goals[8:])
        again = run_episodes(env, act, goals[:8])
    finally:
        env.close()
    assert len(a.events) == 8 and set(a.events) <= {"reach", "crash", "timeout"}
    assert a.events.count("reach") / 8 == a.success_rate
    assert a.events.count("crash") / 8 == a.crash_rate
    assert again.events == a.events  # the same goals, the same episodes
    assert pooled([a, b]).events == a.events + b.events


def test_on_step_sees_every_reset_and_step_of_each_episode():
    from sguide.common.config import load_config
    from sguide.common.evaluate import controller_act, run_episodes
    from sguide.common.sim import TurtlebotEnv, sample_goal_set

    cfg = load_config(None, ["sim.world=stage"])
    env = TurtlebotEnv(config=cfg.sim)
    seen: list[tuple[int, int, str | None]] = []  # (episode, info steps, event)
    try:
        goals = sample_goal_set(env.world, 4, 3)
        act = controller_act("pid", env.layout, cfg, 0)
        result = run_episodes(env, act, goals, on_step=lambda i, info: seen.append(
            (i, info["steps"], info["event"])))  # fmt: skip
    finally:
        env.close()
    for i, event in enumerate(result.events):
        mine = [(steps, ev) for ep, steps, ev in seen if ep == i]
        assert [steps for steps, _ in mine] == list(range(len(mine)))  # the reset, then each step
        assert mine[-1][1] == event and all(ev is None for _, ev in mine[:-1])
    assert len(seen) == len(goals) + round(result.mean_steps * len(goals))


def _episodes(tmp_path: Path, name: str, *args: str) -> tuple[list[dict], str]:
    out = tmp_path / f"{name}.jsonl"
    _, r = _eval(*args, "--episodes-out", str(out))
    return [json.loads(line) for line in out.read_text().splitlines()], r.stderr


def test_preset_sets_the_controllers_episode_rules_and_a_later_set_wins_with_a_warning(tmp_path):
    """--preset authors: OA's time-outs come at their 201 actions (the default: 200); a --set of
    a field the preset fixes wins and is named with both values."""
    oa = ("--controller", "oa", "--world", "stage", "--episodes", "6", "--seed", "3")
    authors, _ = _episodes(tmp_path, "authors", *oa, "--preset", "authors")
    default, _ = _episodes(tmp_path, "default", *oa)
    assert {e["steps"] for e in authors if e["event"] == "timeout"} == {201}
    assert {e["steps"] for e in default if e["event"] == "timeout"} == {200}
    short, stderr = _episodes(
        tmp_path, "short", *oa, "--preset", "authors", "--set", "sim.max_steps=40"
    )
    assert "sim.max_steps=201; overridden to sim.max_steps=40" in stderr
    assert max(e["steps"] for e in short) <= 40


def test_preset_with_a_policy_file_is_refused(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", "--policy", str(tmp_path / "p.safetensors")]
        + ["--preset", "authors"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert "--preset is for --controller" in r.stderr
