"""Files and messages from before per-transition discounts and experience fingerprints read
as they meant; files of other experience are refused naming the fields.

The replay's chunk log and checkpoint, an actor's outbox, a load actor's recording, a
learner checkpoint and a policy file: each written the old way (no ``discount``, no
``fingerprint``: the fields removed from what this version writes), then read back.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers import make_batch

from sguide.common import tensorfile
from sguide.common.config import Config, ConfigError, load_config
from sguide.common.experience import Experience
from sguide.common.obs import ObsLayout
from sguide.common.policy_file import load_policy_file, save_policy_file
from sguide.common.rundir import RunDir
from sguide.common.sim import layout_for
from sguide.common.transport import messages as m
from sguide.common.types import TransitionBatch
from sguide.services.actor.outbox import load_leftovers
from sguide.services.chunklog import ChunkLog, outbox_folder
from sguide.services.learner.learner import Learner
from sguide.services.load_actor import Recording
from sguide.services.replay.checkpoint import ReplayBooks, load_replay, save_replay
from sguide.services.replay.service import ReplayService
from sguide.services.replay.table import make_table

CFG = Config()
DIM = layout_for(CFG.sim, CFG.sim.world).dim
GAMMA_N = CFG.ddpg.gamma**CFG.ddpg.n_step


def old_payload(chunk: m.TransitionChunk) -> bytes:
    """`chunk` as a version before per-transition discounts and fingerprints wrote it."""
    obj = msgpack.unpackb(m.encode(chunk), raw=False)
    obj.pop("discount")
    obj.pop("fingerprint", None)
    return msgpack.packb(obj)


def as_meant(batch: TransitionBatch) -> np.ndarray:
    return np.where(batch.done == 1, 0.0, GAMMA_N).astype(np.float32)


def test_the_replay_re_inserts_old_chunks_from_its_log_with_gamma_to_the_n(
    tmp_path: Path,
) -> None:
    """A replay restarted after an upgrade reads the chunk log the old version wrote."""
    cfg = load_config(None, ["viz.sink=off", "replay.capacity=100"])
    fingerprint = Experience.of(cfg).fingerprint
    old = m.TransitionChunk(2, 0, 0, 0, make_batch(6, DIM, rng=1), incarnation=5)
    new = m.TransitionChunk(
        2, 1, 6, 0, make_batch(4, DIM, rng=2), incarnation=5, fingerprint=fingerprint
    )
    log = ChunkLog(RunDir(tmp_path).replay_checkpoint.parent, 0)
    log.append(old_payload(old))
    log.append(m.encode(new))
    log.close()
    replay = ReplayService(cfg, tmp_path, resume=True, logger=logging.getLogger("test"))
    try:
        store = replay.table.store
        assert store.size == 10
        got = store.gather(np.arange(10))
        np.testing.assert_array_equal(got.discount[:6], as_meant(old.batch))
        np.testing.assert_array_equal(got.discount[6:], new.batch.discount)
        assert (old.batch.done == 1).any() and (old.batch.done == 0).any()
    finally:
        replay.log.close()
        replay.viz.close()


def test_an_old_replay_checkpoint_loads_with_gamma_to_the_n_and_another_experience_is_refused(
    tmp_path: Path,
) -> None:
    table = make_table(CFG.replay, DIM)
    batch = make_batch(12, DIM, rng=3)
    table.insert(batch)
    path = tmp_path / "checkpoint.safetensors"
    save_replay(path, table, ReplayBooks(inserted=12, experience=Experience.of(CFG)))
    arrays, meta = tensorfile.load(path, "replay")
    assert meta["fingerprint"] == Experience.of(CFG).fingerprint
    # As the version before the fields wrote it: no discounts, no experience.
    old = tmp_path / "old.safetensors"
    del arrays["table/store.discount"]
    meta = {k: v for k, v in meta.items() if k not in ("experience", "fingerprint")}
    tensorfile.save(old, "replay", arrays, meta)
    restored = make_table(CFG.replay, DIM)
    books = load_replay(old, restored, CFG)
    assert books.inserted == 12 and books.experience is None
    np.testing.assert_array_equal(restored.store.gather(np.arange(12)).discount, as_meant(batch))
    # A run of other experience does not resume the new file: it names what differs and how.
    other = load_config(None, ["ddpg.gamma=0.95"])
    with pytest.raises(
        ValueError, match=r"ddpg\.gamma was 0\.99, now 0\.95.*--set ddpg\.gamma=0\.99"
    ):
        load_replay(path, make_table(CFG.replay, DIM), other)


def test_an_old_outbox_is_delivered_with_gamma_to_the_n(tmp_path: Path) -> None:
    folder = outbox_folder(tmp_path, 1, 7)
    log = ChunkLog(folder, 0)
    chunk = m.TransitionChunk(1, 0, 0, 0, make_batch(5, DIM, rng=4), incarnation=7)
    log.append(old_payload(chunk))
    log.close()
    (left,) = load_leftovers(tmp_path, 1, DIM, 2.0, old_discount=GAMMA_N)
    (sent,) = left.outbox.chunks.values()
    resent = m.decode_transition_chunk(sent.payload, old_discount=GAMMA_N)
    np.testing.assert_array_equal(resent.batch.discount, as_meant(chunk.batch))
    assert resent.fingerprint == ""  # from before the field: the replay admits it


def test_a_recording_of_other_experience_is_refused_naming_the_field(tmp_path: Path) -> None:
    table = make_table(CFG.replay, DIM)
    table.insert(make_batch(8, DIM, rng=5))
    path = tmp_path / "recording.safetensors"
    linear = load_config(None, ["sim.laser_scale=linear"])
    save_replay(path, table, ReplayBooks(experience=Experience.of(linear)))
    assert Recording.load(path, linear).size == 8
    with pytest.raises(ConfigError, match=r"--recording .*sim\.laser_scale was \"linear\""):
        Recording.load(path, CFG)


def test_policy_files_carry_the_fingerprint_and_refuse_overrides_that_change_experience(
    tmp_path: Path,
) -> None:
    layout = ObsLayout("laser", 3, laser_scale="log")
    path = tmp_path / "policy.safetensors"
    save_policy_file(path, Learner(layout, CFG, 0).policy_weights(), CFG)
    _arrays, meta = tensorfile.loads(path.read_bytes())
    assert meta["fingerprint"] == Experience.of(CFG).fingerprint
    _policy, cfg = load_policy_file(path, ["sim.world=office", "sim.max_steps=50"])
    assert cfg.sim.world == "office"  # another world, the same experience: fine
    with pytest.raises(ConfigError, match=r"sim\.laser_range was 5\.6, now 4\.0") as e:
        load_policy_file(path, ["sim.laser_range=4.0"])
    assert "leave out the --set" in str(e.value)
    # A file from before the stamp (and before the field) reads by its saved config.
    del meta["fingerprint"]
    sections = json.loads(meta["sguide_config"])
    weights, _ = tensorfile.loads(path.read_bytes())
    tensorfile.save(tmp_path / "old.safetensors", "policy", weights, meta)
    assert sections["sim"]["laser_scale"] == "log"
    _policy, cfg = load_policy_file(tmp_path / "old.safetensors")
    assert Experience.of(cfg) == Experience.of(CFG)
