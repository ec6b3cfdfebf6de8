"""One run directory for `sguide train` and `sguide up`: each continues a run the other began.

Real processes: `sguide train` in one process, then `sguide up` (real supervisord, real Zenoh
on 127.0.0.1, a free port) on the same run directory, then `sguide train --resume` again.
Also: checkpoints of an older layout are refused with a clear error, never half-read.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import free_port

from sguide.common import tensorfile
from sguide.common.rundir import RunDir

pytestmark = pytest.mark.slow

OPEN = str(Path(__file__).parent / "data" / "open.toml")
SMALL = [
    "--set",
    "replay.min_size=300",
    "--set",
    "train.eval_every=0",
    "--set",
    "train.eval_episodes=3",
    "--set",
    "viz.sink=off",
    "--set",
    f"sim.world={OPEN}",
]


def sguide(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sguide.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def books(run: RunDir) -> tuple[int, int]:
    """(learner step, replay env steps) recorded in the run's checkpoints."""
    _, learner_meta = tensorfile.load(run.learner_checkpoint, "learner")
    _, replay_meta = tensorfile.load(run.replay_checkpoint, "replay")
    return int(learner_meta["step"]), int(json.loads(replay_meta["limiter"])["inserted"])


def test_train_then_up_then_train_continue_one_run(tmp_path: Path) -> None:
    run = RunDir(tmp_path / "runs" / "x")
    done = sguide(
        "train", "--quiet", "--out", str(run.root), "--steps", "1500", *SMALL, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    learner_step, env_steps = books(run)
    assert env_steps == 1500 and learner_step > 1000
    table_size = len(tensorfile.load(run.replay_checkpoint, "replay")[0]["table/store.keys"])

    up = sguide(
        "up",
        "--run-id",
        "x",
        "--actors",
        "1",
        "--port",
        str(free_port()),
        "--steps",
        "3000",
        "--every",
        "1",
        *SMALL,
        cwd=tmp_path,
        timeout=400,
    )
    assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
    assert "continuing at env step 1500" in up.stdout
    learner_after_up, env_after_up = books(run)
    # The stack took the replay's contents and the learner's step, and added its share.
    assert env_after_up >= 3000, (env_after_up, up.stdout[-2000:])
    assert learner_after_up > learner_step
    assert (
        len(tensorfile.load(run.replay_checkpoint, "replay")[0]["table/store.keys"]) >= table_size
    )

    again = sguide(
        "train",
        "--out",
        str(run.root),
        "--steps",
        str(env_after_up + 500),
        "--resume",
        *SMALL,
        cwd=tmp_path,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"at env step {env_after_up}" in again.stderr
    final_step, final_env = books(run)
    assert final_env == env_after_up + 500 and final_step > learner_after_up
    summary = json.loads(again.stdout.strip().splitlines()[-1])
    assert summary["env_steps"] == env_after_up + 500


def test_checkpoints_of_an_older_layout_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "old"
    out.mkdir()
    # The earlier layout: everything in one unstamped file at the run's top.
    (out / "checkpoint.safetensors").write_bytes(tensorfile.dumps({"x": np.zeros(2)}, {"k": "v"}))
    done = sguide(
        "train", "--quiet", "--out", str(out), "--steps", "400", "--resume", *SMALL, cwd=tmp_path
    )
    assert done.returncode == 2
    assert "older sguide layout" in done.stderr and "checkpoint.safetensors" in done.stderr

    # A learner checkpoint without the format stamp (written before it existed).
    run = RunDir(tmp_path / "old2")
    run.learner_checkpoint.parent.mkdir(parents=True)
    run.learner_checkpoint.write_bytes(tensorfile.dumps({"x": np.zeros(2)}, {"step": "5"}))
    done = sguide(
        "train",
        "--quiet",
        "--out",
        str(run.root),
        "--steps",
        "400",
        "--resume",
        *SMALL,
        cwd=tmp_path,
    )
    assert done.returncode == 2
    assert "older sguide layout" in done.stderr and str(run.learner_checkpoint) in done.stderr
    # Nothing was overwritten by the refused run.
    assert tensorfile.loads(run.learner_checkpoint.read_bytes())[1] == {"step": "5"}


def test_tensorfile_refuses_another_kind(tmp_path: Path) -> None:
    path = tensorfile.save(tmp_path / "p.safetensors", "policy", {"a": np.ones(3, np.float32)}, {})
    with pytest.raises(
        tensorfile.TensorFileError, match="expected a 'learner/2' file but it is a 'policy/1'"
    ):
        tensorfile.load(path, "learner")
    arrays, meta = tensorfile.load(path, "policy")
    assert arrays["a"].tolist() == [1.0, 1.0, 1.0] and meta[tensorfile.FORMAT_KEY] == "policy/1"
    with pytest.raises(tensorfile.TensorFileError, match="file not found"):
        tensorfile.load(tmp_path / "nope.safetensors", "policy")
    (tmp_path / "bad.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(tensorfile.TensorFileError, match="bad.safetensors: not valid safetensors"):
        tensorfile.load(tmp_path / "bad.safetensors", "policy")
    # The header alone: the same metadata, the same refusals.
    assert tensorfile.load_meta(path, "policy") == meta
    with pytest.raises(tensorfile.TensorFileError, match="but it is a 'policy/1'"):
        tensorfile.load_meta(path, "learner")
    with pytest.raises(tensorfile.TensorFileError, match="bad.safetensors: not a valid"):
        tensorfile.load_meta(tmp_path / "bad.safetensors", "policy")
