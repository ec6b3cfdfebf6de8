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
    """The paper: PID and OA alone each score below 0 total reward on average."""
    result, r = _eval(
        "--controller", controller, "--world", "stage", "--episodes", "60", "--seed", "3"
    )
    assert set(result) == {"success_rate", "crash_rate", "timeout_rate", "mean_return", "episodes"}
    assert result["episodes"] == 60
    assert 0.0 < result["success_rate"] < 0.5
    assert result["crash_rate"] > 0.0
    assert result["success_rate"] + result["crash_rate"] + result["timeout_rate"] == pytest.approx(
        1.0
    )
    assert result["mean_return"] < 0.0
    assert "success rate" in r.stdout  # the table before the JSON line
    assert "eval:" in r.stderr  # progress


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
