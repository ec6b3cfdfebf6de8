"""One run directory for `sguide train` and `sguide up`: each continues a run the other began.

Real processes: `sguide train` in one process, then `sguide up` (real supervisord, real Zenoh
on 127.0.0.1, a free port) on the same run directory, then `sguide train --resume` again.
Also: checkpoints of an older layout are refused with a clear error, never half-read.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy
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


def test_tensorfile_streams_strided_views_that_safetensors_reads_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A record array's fields are strided views, as a replay table's state hands them out.
    rows = np.zeros(1000, dtype=[("obs", np.float16, (7,)), ("reward", np.float32), ("c", np.int8)])
    rng = np.random.default_rng(0)
    rows["obs"] = rng.uniform(0, 1, (1000, 7))
    rows["reward"] = rng.normal(size=1000)
    rows["c"] = rng.integers(0, 3, 1000)
    arrays = {
        "obs": rows["obs"][:900],
        "reward": rows["reward"][:900],
        "c": rows["c"],
        "scalar": np.float64(2.5),
        "empty": np.zeros((0, 4), np.int64),
    }
    assert not arrays["obs"].flags.c_contiguous
    monkeypatch.setattr(tensorfile, "CHUNK_BYTES", 100)  # many slices per array
    monkeypatch.setattr(tensorfile, "MAP_BYTES", 64)  # the bigger arrays come back mapped
    path = tensorfile.save(tmp_path / "r.safetensors", "replay", arrays, {"k": "v"})
    by_library = safetensors.numpy.load_file(str(path))  # the format, as its own reader sees it
    mine, meta = tensorfile.load(path, "replay")
    assert meta["k"] == "v"
    for name, want in arrays.items():
        for got in (by_library[name], mine[name]):
            assert got.dtype == want.dtype and got.shape == np.shape(want)
            np.testing.assert_array_equal(got, want)
    assert isinstance(mine["obs"], np.memmap)
    before = path.read_bytes()
    mine["obs"][0, 0] = 9.0  # copy-on-write: the loaded array is writable, the file unchanged
    assert path.read_bytes() == before
    # Network blobs are written the same way and parsed by the library.
    blob_arrays, _ = tensorfile.loads(tensorfile.dumps(arrays))
    np.testing.assert_array_equal(blob_arrays["obs"], arrays["obs"])


def test_a_replay_checkpoint_is_written_without_a_copy_of_the_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Saving holds one slice at a time: a depth run's table is GBs, three copies of it
    (the state, the bytes, the file buffer) would not fit in memory."""
    from sguide.common.config import Config, ReplayConfig
    from sguide.common.types import TransitionBatch
    from sguide.services.replay.checkpoint import ReplayBooks, load_replay, save_replay
    from sguide.services.replay.table import make_table

    dim, n = 4804, 3000  # a 2 x 40 x 60 depth stack: ~29 MB of float16 observations
    cfg = ReplayConfig(capacity=n)
    table = make_table(cfg, dim, "depth")
    obs = np.random.default_rng(1).uniform(0, 1, (n, dim)).astype(np.float32)
    z = np.zeros(n, np.float32)
    table.insert(
        TransitionBatch(obs, np.zeros((n, 2), np.float32), z, obs, z, z, z.astype(np.int8))
    )
    del obs
    stored = table.store.rows.nbytes
    monkeypatch.setattr(tensorfile, "CHUNK_BYTES", 1 << 20)
    tracemalloc.start()
    try:
        save_replay(tmp_path / "checkpoint.safetensors", table, ReplayBooks())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < stored / 4, (peak, stored)
    restored = make_table(cfg, dim, "depth")
    tracemalloc.start()
    try:
        load_replay(tmp_path / "checkpoint.safetensors", restored, Config())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # The new table itself, plus slices: not the file's contents on top.
    assert peak < stored * 1.25, (peak, stored)
    slots = np.arange(0, n, 7)
    np.testing.assert_array_equal(
        restored.store.gather(slots).next_obs, table.store.gather(slots).next_obs
    )
