"""`sguide train` in one process: learning, determinism, checkpoint → kill → resume."""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sguide.common.config import load_config, preset_overrides
from sguide.common.policy_file import load_policy_file, read_policy_file
from sguide.common.rundir import RunDir
from sguide.services.train import Trainer

OPEN = str(Path(__file__).parent / "data" / "open.toml")


def _cfg(out: Path, steps: int, *extra: str):
    return load_config(
        None,
        [
            f"sim.world={OPEN}",
            f"train.steps={steps}",
            f"train.out={out}",
            "train.eval_episodes=40",
            "train.eval_every=0",
            "train.checkpoint_every=0",
            "replay.min_size=500",
            *extra,
        ],
    )


def _train(cfg):
    trainer = Trainer(cfg, quiet=True)
    try:
        return trainer.run()
    finally:
        trainer.close()


@pytest.mark.slow
def test_learning_beats_a_learner_with_updates_disabled(tmp_path):
    """DDPG alone after a small SGuidance budget reaches goals in the open room; the same
    run with learning disabled (no updates ever: min_size above the budget) does not.
    The paper's DDPG update (with the return-to-go): the default's TD3 critics and averaged
    actor start slower (RESULTS.md), too slow for a budget this small."""
    steps = 8000
    paper = [*preset_overrides("paper"), "switch.return_kind=to_go", "train.eval_every=2000"]
    working = _train(_cfg(tmp_path / "on", steps, *paper))
    disabled = _train(_cfg(tmp_path / "off", steps, *paper, f"replay.min_size={steps + 1}"))
    assert disabled.learner_steps == 0
    assert working.learner_steps > 0.8 * steps - 500
    # An untrained policy drives straight on and mostly crashes into the walls (≈5 %
    # success); after the small budget DDPG alone reaches about half of the goals.
    assert working.best_success >= 0.45, working.best_success
    assert disabled.best_success < 0.2, disabled.best_success
    # The files a user looks at are there and consistent with the run.
    rows = list(csv.DictReader((tmp_path / "on" / "metrics.csv").open()))
    assert len(rows) == working.episodes
    assert int(rows[-1]["env_step"]) <= steps
    for r in rows:
        assert (
            abs(float(r["usage_ddpg"]) + float(r["usage_pid"]) + float(r["usage_oa"]) - 1.0) < 1e-3
        )
    policy, cfg = load_policy_file(tmp_path / "on" / "policy.safetensors")
    assert cfg.sim.world == OPEN


@pytest.mark.slow
def test_same_seed_same_run(tmp_path):
    a = _train(_cfg(tmp_path / "a", 1200, "replay.min_size=300"))
    b = _train(_cfg(tmp_path / "b", 1200, "replay.min_size=300"))
    wa, _ = read_policy_file(tmp_path / "a" / "policy.safetensors")
    wb, _ = read_policy_file(tmp_path / "b" / "policy.safetensors")
    assert a.learner_steps == b.learner_steps > 0
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k])
    assert (tmp_path / "a" / "metrics.csv").read_text().splitlines()[1:] != []
    ma = [r["episode_return"] for r in csv.DictReader((tmp_path / "a" / "metrics.csv").open())]
    mb = [r["episode_return"] for r in csv.DictReader((tmp_path / "b" / "metrics.csv").open())]
    assert ma == mb


def _cmd(out: Path, steps: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "sguide.cli",
        "train",
        "--quiet",
        "--world",
        OPEN,
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--set",
        "train.eval_every=0",
        "--set",
        "train.checkpoint_every=800",
        "--set",
        "replay.min_size=300",
        "--set",
        "train.eval_episodes=5",
        *extra,
    ]


@pytest.mark.slow
def test_killed_run_resumes_where_it_stopped(tmp_path):
    """A run SIGKILLed after a checkpoint and resumed ends with exactly the policy of an
    uninterrupted run (same seed), and metrics.csv has each episode once."""
    steps = 2400
    subprocess.run(_cmd(tmp_path / "ref", steps), check=True, timeout=600)
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cmd(out, steps))
    ckpt = RunDir(out).trainer_checkpoint  # written last of the checkpoint's files
    deadline = time.monotonic() + 300
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = subprocess.run(
        _cmd(out, steps, "--resume"), check=True, timeout=600, capture_output=True, text=True
    )
    assert re.search(r"resumed .* at env step (8[0-9][0-9]|9[0-9][0-9]|1[0-9]{3}),", done.stderr)
    ref, _ = read_policy_file(tmp_path / "ref" / "policy.safetensors")
    got, _ = read_policy_file(out / "policy.safetensors")
    for k in ref:
        np.testing.assert_array_equal(ref[k], got[k], err_msg=k)
    ref_rows = (tmp_path / "ref" / "metrics.csv").read_text().splitlines()
    got_rows = (out / "metrics.csv").read_text().splitlines()
    strip = lambda rows: [",".join(r.split(",")[:-1]) for r in rows]  # noqa: E731 - drop wall_s
    assert strip(got_rows) == strip(ref_rows)


@pytest.mark.slow
def test_bad_option_is_a_clear_error(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sguide.cli",
            "train",
            "--set",
            "ddpg.gamma=2",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "ddpg.gamma" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "train", "--world", str(tmp_path / "nope.toml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "nope.toml" in r.stderr
