"""`sguide bench time-to-success`: its options, its JSON line, and tiny end-to-end runs of the
four real contenders (sguide train, sguide up, SB3 TD3 and DDPG) with a target every policy
meets at its first evaluation (0.0), or a stack that never evaluates (a lower bound)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import kill_stack

from sguide.bench import time_to_success as tts
from sguide.common.config import load_config
from sguide.services.stack import stack_pids
from sguide.services.supervisor_conf import socket_path

HAVE_SB3 = importlib.util.find_spec("stable_baselines3") is not None
needs_sb3 = pytest.mark.skipif(
    not HAVE_SB3,
    reason="stable-baselines3 is not installed (the bench extra: pip install -e .[bench])",
)
TINY = ["--eval-episodes=2", "--target=0.0", "--set=replay.min_size=100"]


def run_bench(args: list[str], out_dir: Path, timeout: float = 420) -> tuple[dict, str]:
    try:
        done = subprocess.run(
            [sys.executable, "-m", "sguide.cli", "bench", "time-to-success", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    finally:  # a bench killed by the timeout leaves its stack (own session) running
        marks = [str(socket_path(run_dir)) for run_dir in out_dir.glob("*/up")]
        left = {mark: stack_pids(mark) for mark in marks}
        for mark in marks:
            kill_stack(mark)
    out = done.stdout + done.stderr
    assert done.returncode == 0, out
    assert not any(left.values()), f"the bench left stack processes running: {left}"
    return json.loads(done.stdout.strip().splitlines()[-1]), out


def outcome(folder: Path, contender: str) -> tts.Outcome:
    return tts.load_outcome(folder / f"{contender}.json", contender)


@pytest.mark.parametrize(
    "args, named",
    [
        (["--budget=0"], "--budget"),
        (["--eval-every=-5"], "--eval-every"),
        (["--eval-episodes=0"], "--eval-episodes"),
        (["--target=1.5"], "--target"),
        (["--only=train,sac"], "--only"),
        (["--set=ddpg.no_such_field=1"], "no_such_field"),
        (["--seeds=0-x"], "--seeds"),
        (["--seeds=1,2,1"], "--seeds"),
        (["--seeds=3-1"], "--seeds"),
    ],
)
def test_bad_options_are_refused_naming_them(args, named, capsys, tmp_path):
    assert tts.main([*args, f"--out={tmp_path}"]) == 2
    assert named in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything ran


def test_summary_times_lower_bounds_and_speedup():
    s = tts.Settings(budget=100, target=0.9, seed=0, eval_every=50, eval_episodes=10)

    def evals(*points):
        return [
            {"env_step": 50 * (i + 1), "success_rate": r, "wall_s": w}
            for i, (r, w) in enumerate(points)
        ]

    outcomes = {
        "train": tts.finish("train", 100, evals((0.5, 10.0), (0.95, 20.0)), 21.0, s.target),
        "up": tts.finish("up", 100, evals((0.2, 30.0), (0.6, 60.0)), 61.0, s.target),
        "td3": tts.finish("td3", 300, evals((0.9, 80.0), (1.0, 90.0)), 80.5, s.target),
        "ddpg": tts.finish("ddpg", 300, evals((0.1, 25.0)), 50.0, s.target),
    }
    assert (outcomes["train"].reached_s, outcomes["train"].reached_env_step) == (20.0, 100)
    summary = tts.summarize(outcomes, s)
    assert summary["sguide_train_s"] == 20.0 and summary["sb3_td3_s"] == 80.0
    assert summary["sguide_up_s"] is None and summary["sb3_ddpg_s"] is None
    assert summary["lower_bound"] == {"sguide_up_s": 61.0, "sb3_ddpg_s": 50.0}
    # DDPG never got there within 50 s, less than TD3's 80: the best SB3 time is >= 50 s
    assert summary["speedup_vs_best_sb3"] == 2.5 and summary["speedup_is_lower_bound"] is True
    del outcomes["ddpg"]
    summary = tts.summarize(outcomes, s)
    assert summary["speedup_vs_best_sb3"] == 4.0 and summary["speedup_is_lower_bound"] is False
    assert tts.summarize({"td3": outcomes["td3"]}, s)["speedup_vs_best_sb3"] is None


@pytest.mark.parametrize(
    "text, seeds", [("0-4", [0, 1, 2, 3, 4]), ("3,1", [3, 1]), ("0-1,7", [0, 1, 7]), ("5", [5])]
)
def test_seeds_are_ranges_and_lists(text, seeds):
    settings, _, _ = tts.parse([f"--seeds={text}", "--seed=9"])
    assert [s.seed for s in settings] == seeds  # --seeds replaces --seed
    assert len({s.tag() for s in settings}) == len(seeds)  # a results folder each
    (one,), _, _ = tts.parse(["--seed=9"])
    assert one.seed == 9 and one.tag() == tts.parse(["--seeds=9"])[0][0].tag()


def seed_line(seed: int, **times) -> dict:
    """A seed's `summarize` line from contender -> reached time (None: never, in 500 s)."""
    s = tts.Settings(budget=100, target=0.9, seed=seed, eval_every=50, eval_episodes=10)
    outcomes = {}
    for c, t in times.items():
        evals = [{"env_step": 50, "success_rate": 0.1 if t is None else 0.95, "wall_s": t or 400}]
        outcomes[c] = tts.finish(c, s.budget_of(c), evals, 500.0 if t is None else t, s.target)
    return tts.summarize(outcomes, s)


def test_summary_over_seeds_takes_medians_of_times_and_of_paired_speedups():
    lines = [
        seed_line(0, train=10.0, up=30.0, td3=40.0, ddpg=None),  # speedup 4 (40/10)
        seed_line(1, train=20.0, up=None, td3=30.0, ddpg=None),  # 1.5
        seed_line(2, train=None, up=None, td3=60.0, ddpg=90.0),  # sguide never: worst
        seed_line(3, train=15.0, up=None, td3=None, ddpg=100.0),  # 100/15 = 6.667
        seed_line(4, train=12.0, up=None, td3=None, ddpg=None),  # >= 500/12, a lower bound
    ]
    assert [line["speedup_vs_best_sb3"] for line in lines] == [4.0, 1.5, None, 6.667, 41.667]
    summary = tts.summarize_seeds(lines)
    assert summary["seeds"] == [0, 1, 2, 3, 4] and summary["per_seed"] == lines
    assert summary["statistic"] == "median" and "seed" not in summary
    # train: 10, 12, 15, 20 and one never: the median is 15
    assert summary["sguide_train_s"] == 15.0
    # up reached on one seed of five, ddpg on two: no median time; each seed's time or whole
    # wall time bounds it, ddpg's 500, 500, 90, 100, 500 -> at least 500
    assert summary["sguide_up_s"] is None and summary["sb3_ddpg_s"] is None
    assert summary["lower_bound"] == {"sguide_up_s": 500.0, "sb3_ddpg_s": 500.0}
    assert summary["sb3_td3_s"] == 60.0  # 30, 40, 60 and two nevers
    # speedups 0 (seed 2), 1.5, 4, 6.667, 41.667: the median is seed 0's
    assert summary["speedup_vs_best_sb3"] == 4.0 and summary["speedup_is_lower_bound"] is True
    assert {k: summary[k] for k in tts.SETTING_KEYS} == {k: lines[0][k] for k in tts.SETTING_KEYS}
    # no SB3 on a seed: no speedup to take a median of; sguide failing on most seeds: none
    assert tts.summarize_seeds([lines[0], seed_line(5, train=9.0)])["speedup_vs_best_sb3"] is None
    assert tts.summarize_seeds([lines[2], lines[2], lines[0]])["speedup_vs_best_sb3"] is None


@needs_sb3
def test_sb3_gets_the_actor_and_critic_learning_rates_of_the_config():
    from sguide.common.sim import TurtlebotEnv

    cfg = load_config(None, ["replay.min_size=50", "ddpg.lr_actor=2e-4", "ddpg.lr_critic=3e-3"])
    env = TurtlebotEnv(config=cfg.sim)
    try:
        model = tts.build_sb3("td3", env, cfg, seed=0, budget=120)
        model.learn(total_timesteps=120)  # 70 updates: SB3 sets the rates before each
    finally:
        env.close()
    assert [g["lr"] for g in model.actor.optimizer.param_groups] == [2e-4]
    assert [g["lr"] for g in model.critic.optimizer.param_groups] == [3e-3]
    assert model.actor.mu[0].out_features == cfg.ddpg.hidden == model.actor.mu[2].out_features
    assert model.batch_size == cfg.ddpg.batch_size and model.tau == cfg.ddpg.tau


@pytest.mark.slow
@needs_sb3
def test_all_four_reach_a_zero_target_at_their_first_evaluation_and_a_rerun_skips_them(
    tmp_path,
):
    args = ["--budget=20000", "--eval-every=300", *TINY, f"--out={tmp_path}"]
    summary, out = run_bench(args, tmp_path)
    (folder,) = tmp_path.iterdir()
    times = {key: summary[key] for key in tts.CONTENDERS.values()}
    assert all(isinstance(t, float) and t > 0 for t in times.values()), summary
    assert summary["lower_bound"] == {} and summary["speedup_is_lower_bound"] is False
    best_sguide = min(times["sguide_train_s"], times["sguide_up_s"])
    best_sb3 = min(times["sb3_td3_s"], times["sb3_ddpg_s"])
    assert summary["speedup_vs_best_sb3"] == round(best_sb3 / best_sguide, 3)
    assert summary["budget"] == 20000 and summary["sb3_budget"] == 60000
    for c, key in tts.CONTENDERS.items():
        o = outcome(folder, c)
        assert len(o.evals) == 1, o  # stopped at the first evaluation
        assert o.reached_s == times[key] <= o.wall_s
        assert 0.0 <= o.evals[0]["success_rate"] <= 1.0
    # train evaluates at the episode end after env step 300; SB3 at step 300 itself; the
    # stack at learner step 300, i.e. past 300 + replay.min_size inserted transitions
    assert 300 <= outcome(folder, "train").reached_env_step < 300 + 200
    assert (
        outcome(folder, "td3").reached_env_step == outcome(folder, "ddpg").reached_env_step == 300
    )
    assert outcome(folder, "up").reached_env_step >= 300
    assert (folder / "train" / "eval.csv").is_file() and (folder / "up.log").is_file()

    again, out = run_bench(args, tmp_path, timeout=120)
    assert again == summary
    assert out.count("measured before") == 4, out


@pytest.mark.slow
def test_several_seeds_run_each_once_and_end_with_their_medians(tmp_path):
    base = ["--budget=1500", "--eval-every=300", "--only=train", *TINY, f"--out={tmp_path}"]
    first, _ = run_bench([*base, "--seed=1"], tmp_path)
    summary, out = run_bench([*base, "--seeds=0-2"], tmp_path)
    assert out.count("measured before") == 1, out  # seed 1's result is reused, not rerun
    assert summary["seeds"] == [0, 1, 2] and summary["per_seed"][1] == first
    for seed, line in zip([0, 1, 2], summary["per_seed"], strict=True):
        assert line["seed"] == seed and f"seed {seed}: {json.dumps(line)}" in out
    times = sorted(line["sguide_train_s"] for line in summary["per_seed"])
    assert summary["sguide_train_s"] == times[1] > 0
    assert len(list(tmp_path.iterdir())) == 3  # one results folder per seed
    assert summary["speedup_vs_best_sb3"] is None  # SB3 was left out


@pytest.mark.slow
@needs_sb3
def test_a_contender_that_never_reaches_the_target_is_a_lower_bound(tmp_path):
    # The stack's evaluator waits for learner step 100000 and never evaluates; SB3 evaluates
    # its last policy at the end of its budget (3 x 600 steps).
    args = ["--budget=600", "--eval-every=100000", "--only=up,ddpg", *TINY, f"--out={tmp_path}"]
    summary, _ = run_bench(args, tmp_path)
    (folder,) = tmp_path.iterdir()
    up = outcome(folder, "up")
    assert summary["sguide_up_s"] is None and up.evals == []
    assert summary["lower_bound"] == {"sguide_up_s": up.wall_s} and up.wall_s > 0
    ddpg = outcome(folder, "ddpg")
    assert ddpg.reached_env_step == 1800 and summary["sb3_ddpg_s"] == ddpg.reached_s
    assert summary["sguide_train_s"] is None and summary["sb3_td3_s"] is None  # not run
    assert summary["speedup_vs_best_sb3"] is None  # no sguide time to compare
