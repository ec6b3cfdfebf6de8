"""Replay and learner checkpoints survive a SIGKILL: real processes, real Zenoh on 127.0.0.1.

Replay: contents, counters and per-actor sequence numbers come back after a kill that
follows a periodic checkpoint. Learner: the restarted learner resumes at the checkpointed
step with exactly the checkpointed state (its first broadcast equals the checkpoint's
weights, its shutdown checkpoint equals the one it loaded) and keeps learning from there.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
from test_services import START_TIMEOUT, Stack, make_chunk, publish_until_counted, sample_once

from sguide.common import tensorfile
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m

pytestmark = pytest.mark.slow  # real processes, SIGKILLs and restarts


def test_replay_restores_its_contents_after_sigkill(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    rng = np.random.default_rng(11)
    sets = [
        "--set",
        "replay.min_size=20",
        "--set",
        "replay_service.stats_every_s=0.2",
        "--set",
        "replay_service.checkpoint_every_s=0.5",
        "--set",
        "viz.sink=off",
    ]
    chunks = [make_chunk(2, seq, 20, rng) for seq in range(7)]
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *sets)
        pub = bus.declare_publisher(stack.session, keys.transitions(stack.run_id, 2))
        publish_until_counted(
            stack, pub, chunks[0], lambda: stack.values("replay").get("actor.2.chunks") == 1
        )
        for chunk in chunks[1:6]:
            pub.put(m.encode(chunk))
        stack.wait_for(
            "6 chunks", lambda: stack.values("replay").get("actor.2.chunks") == 6, timeout=30
        )
        done = stack.values("replay")["checkpoints"]
        stack.wait_for(
            "a periodic checkpoint after them",
            lambda: stack.values("replay").get("checkpoints", 0) >= done + 1,
            timeout=30,
        )
        stack.stop("replay", signal.SIGKILL)

        saved, _ = tensorfile.load(stack.run_dir / "replay" / "checkpoint.safetensors", "replay")
        assert saved["table/store.obs"].shape == (120, 124)
        stack.restart("replay2", "replay", *sets)
        r = stack.values("replay")
        assert r["size"] == 120 and r["inserted"] == 120 and r["actor.2.chunks"] == 6
        assert r["actor.2.transitions"] == 120 and r["actor.2.gaps"] == 0

        # Same stored transitions: every sampled row is one of those published.
        published = np.concatenate([c.batch.obs for c in chunks[:6]])
        reply = sample_once(stack, batch_size=64)
        assert reply.status == "ok" and reply.table_size == 120
        for row in reply.batches[0].transitions.obs:
            assert np.any(np.all(published == row, axis=1))
        # The per-actor sequence state came back too: seq 3 again is a duplicate, seq 6 is new.
        dups = r["actor.2.duplicates"]  # seq 0 may have been sent twice while the route formed
        pub.put(m.encode(chunks[3]))
        pub.put(m.encode(chunks[6]))
        stack.wait_for(
            "the duplicate and the new chunk",
            lambda: (
                stack.values("replay").get("actor.2.chunks") == 7
                and stack.values("replay").get("actor.2.duplicates") == dups + 1
            ),
            timeout=30,
        )
        r = stack.values("replay")
        assert r["size"] == 140 and r["actor.2.gaps"] == 0
        assert stack.stop("replay2") == 0
    finally:
        stack.close()


MIN_SIZE, BUFFER, CHECKPOINT_EVERY = (
    100,
    50,
    50,
)  # budget 1000 - 100 + 50 = 950 updates, a multiple of 50


def test_learner_resumes_its_checkpoint_after_sigkill(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    rng = np.random.default_rng(5)
    sets = [
        "--set",
        f"replay.min_size={MIN_SIZE}",
        "--set",
        "replay_service.samples_per_insert=1",
        "--set",
        f"replay_service.error_buffer={BUFFER}",
        "--set",
        "replay_service.stats_every_s=0.2",
        "--set",
        "learner.stats_every_s=0.2",
        "--set",
        f"learner.checkpoint_every={CHECKPOINT_EVERY}",
        "--set",
        "learner.broadcast_every=10",
        "--set",
        "viz.sink=off",
    ]
    ckpt = stack.run_dir / "learner" / "checkpoint.safetensors"
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *sets)
        pub = bus.declare_publisher(stack.session, keys.transitions(stack.run_id, 0))
        publish_until_counted(
            stack, pub, make_chunk(0, 0, 50, rng), lambda: stack.values("replay").get("size") == 50
        )
        for seq in range(1, 20):
            pub.put(m.encode(make_chunk(0, seq, 50, rng)))
        stack.wait_for(
            "1000 transitions", lambda: stack.values("replay").get("size") == 1000, timeout=30
        )
        budget = 1000 - MIN_SIZE + BUFFER

        stack.start_service("learner", "learner", *sets)
        stack.wait_for(
            "the learner to use the whole budget and checkpoint it",
            lambda: (
                stack.values("learner").get("step") == budget
                and stack.values("learner").get("checkpoints", 0) >= 1
                and stack.values("replay").get("rate_limited", 0) > 0
            ),
        )
        stack.stop("learner", signal.SIGKILL)
        saved, meta = tensorfile.load(ckpt, "learner")
        assert int(saved["learner.step"]) == int(meta["step"]) == budget

        # Restart: the first broadcast is the checkpoint's policy at the checkpoint's step.
        weights = bus.Inbox.latest(stack.session, keys.weights(stack.run_id))
        try:
            time.sleep(0.5)
            weights.drain()  # anything the killed learner had sent
            stack.restart("learner2", "learner", *sets)
            item = weights.recv(START_TIMEOUT)
            assert item is not None, stack.all_logs()
        finally:
            weights.close()
        msg = m.decode_weights(item.payload)
        assert msg.version == budget
        for name, value in msg.weights.items():
            np.testing.assert_array_equal(value, saved[name], err_msg=name)
        stack.wait_for(
            "the restarted learner's stats", lambda: stack.values("learner").get("step") == budget
        )
        # No data, no updates: its shutdown checkpoint holds exactly the state it loaded.
        assert stack.stop("learner2") == 0
        again, _ = tensorfile.load(ckpt, "learner")
        assert set(again) == set(saved)
        for name in saved:
            assert np.array_equal(again[name], saved[name]), name

        # Restart with more data: it learns on from the checkpointed step, not from 0, and
        # stops by itself at --max-updates.
        learner3 = stack.restart("learner3", "learner", *sets, "--max-updates", str(budget + 120))
        assert stack.values("learner")["step"] == budget
        for seq in range(20, 24):
            pub.put(m.encode(make_chunk(0, seq, 50, rng)))
        assert learner3.wait(START_TIMEOUT) == 0, stack.log("learner3")
        stack.running.discard("learner3")
        final, _ = tensorfile.load(ckpt, "learner")
        assert int(final["learner.step"]) == budget + 120
        assert not np.array_equal(final["actor.fc0.weight"], saved["actor.fc0.weight"])
        assert stack.stop("replay") == 0
    finally:
        stack.close()
