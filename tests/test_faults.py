"""Zero loss and no deadlock when services die: the outbox, the chunk log, generations.

Unit tests of the pure parts (Outbox, ChunkLog, SeqTracker incarnations), then the real
stack under a real supervisord (real Zenoh on 127.0.0.1, a free port) with services
SIGKILLed mid-run: the run completes its step budget and its books (`sguide up`'s last
line) show every sent transition stored once.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sguide.bench.faults import run_with_kills
from sguide.common.transport import messages as m
from sguide.services.actor.outbox import Outbox
from sguide.services.replay.chunklog import ChunkLog, log_files, read_records
from sguide.services.replay.limiter import SeqTracker


def limiter(epoch: int, counted: dict, durable: dict) -> m.LimiterMessage:
    return m.LimiterMessage(
        seq=0,
        time=0.0,
        inserted=0,
        sampled=0.0,
        samples_per_insert=1.0,
        error_buffer=1.0,
        min_size=0,
        actors=1,
        allowance=10.0,
        counted=counted,
        epoch=epoch,
        durable=durable,
    )


def test_outbox_forgets_what_is_durable_and_resends_the_rest_after_a_replay_restart() -> None:
    box = Outbox(actor_id=3, incarnation=77, capacity=4, resend_after_s=2.0)
    for seq in range(4):
        box.add(seq, f"chunk{seq}".encode(), now=0.0)
    assert box.full
    assert box.take(limiter(1, {"3": 40}, {"3-77": 2}), now=0.1) == []  # first contact
    assert len(box) == 2 and not box.full  # seqs 0 and 1 are durable
    # Another process with the same actor id (another incarnation) acknowledges nothing here.
    assert box.take(limiter(1, {"3": 40}, {"3-78": 4}), now=0.2) == [] and len(box) == 2
    # A new replay epoch: it restored an older state; everything unacknowledged goes again.
    assert box.take(limiter(2, {"3": 20}, {"3-77": 2}), now=0.3) == [b"chunk2", b"chunk3"]
    assert box.resent == 2


def test_outbox_resends_a_chunk_left_unacknowledged_too_long() -> None:
    """A router restart drops chunks in flight: the replay's durable point then waits at the
    gap, and the chunks behind it stay unacknowledged until sent again."""
    box = Outbox(actor_id=0, incarnation=5, capacity=10, resend_after_s=2.0)
    for seq in range(3):
        box.add(seq, bytes([seq]), now=0.0)
    box.add(3, bytes([3]), now=1.0)
    assert box.take(limiter(9, {"0": 40}, {"0-5": 1}), now=0.5) == []  # acks for seq 0
    assert box.take(limiter(9, {"0": 40}, {"0-5": 1}), now=1.5) == []  # not overdue yet
    assert box.take(limiter(9, {"0": 40}, {"0-5": 1}), now=2.1) == [bytes([1]), bytes([2])]
    assert box.take(limiter(9, {"0": 40}, {"0-5": 1}), now=2.5) == []  # just sent again
    assert box.take(limiter(9, {"0": 40}, {"0-5": 1}), now=3.1) == [bytes([3])]
    assert box.take(limiter(9, {"0": 40}, {"0-5": 4}), now=3.2) == [] and len(box) == 0


def test_chunk_log_survives_a_torn_tail_and_rotates(tmp_path: Path) -> None:
    log = ChunkLog(tmp_path, 0)
    for i in range(3):
        log.append(bytes([i]) * (i + 1))
    assert log.sync() and not log.sync()
    log.close()
    with (tmp_path / "log-0.bin").open("ab") as f:  # killed mid-write
        f.write((100).to_bytes(8, "little") + b"half")
    assert list(read_records(tmp_path / "log-0.bin")) == [b"\x00", b"\x01\x01", b"\x02\x02\x02"]
    log = ChunkLog(tmp_path, 0)  # reopening cuts the torn tail before appending
    log.append(b"next")
    assert log.rotate() == 1
    log.append(b"newer")
    log.sync()
    assert list(read_records(tmp_path / "log-0.bin"))[-1] == b"next"
    log.drop_before(1)
    assert [g for g, _ in log_files(tmp_path)] == [1]
    assert list(read_records(tmp_path / "log-1.bin")) == [b"newer"]
    log.close()


def test_seq_tracker_tells_a_resend_from_a_restarted_actor() -> None:
    seqs = SeqTracker()
    assert all(seqs.accept(0, s, incarnation=11) for s in range(3))
    assert not seqs.accept(0, 0, incarnation=11)  # a resend of chunk 0: a duplicate
    seqs.mark_durable()
    assert seqs.durable_map(set(), 10) == {"0-11": 3}
    assert seqs.accept(0, 0, incarnation=12)  # a new process of actor 0
    assert seqs.actors[0].restarts == 1 and seqs.durable_map(set(), 10) == {"0-12": 0}


def test_weights_of_a_restarted_learner_replace_newer_versions() -> None:
    """A restarted learner (new generation) resumes at an earlier step: its weights win."""
    import threading

    from sguide.services.actor.transport import ZenohWeightSource

    src = ZenohWeightSource.__new__(ZenohWeightSource)  # the acceptance rule only: no bus
    src._lock, src._version, src._generation, src._renewed = threading.Lock(), -1, -1, False
    src._weights, src.received = {}, 0

    def deliver(generation: int, version: int) -> bool:
        msg = m.WeightsMessage(version, version, 0.0, {"w": np.full(1, version)}, generation)
        return src.take(msg)

    assert deliver(1, 500)
    assert src.poll(-1)[0] == 500 and src.poll(500) is None
    assert not deliver(1, 400)  # a late, older message of the same learner: ignored
    assert src.poll(500) is None
    assert deliver(2, 300)  # the restarted learner, from its checkpoint at step 300
    version, weights = src.poll(500)
    assert version == 300 and weights["w"][0] == 300


# ----------------------------------------------------------------------------- the stack


def books_after_kills(tmp_path: Path, steps: int, kills: list[tuple[float, str]]) -> dict:
    """`sguide up --actors 2 --steps STEPS` with the kills of `sguide bench faults`; the run
    must complete its budget; returns its books line."""
    run, rc = run_with_kills(tmp_path, steps, kills)
    assert rc == 0, run.text()[-4000:]
    assert "every actor finished its share" in run.text(), run.text()[-3000:]
    return run.books()


@pytest.mark.slow
def test_a_replay_killed_before_its_first_checkpoint_loses_nothing(tmp_path: Path) -> None:
    books = books_after_kills(tmp_path, 8000, [(4.0, "replay")])
    assert books["env_steps"] >= 8000
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0
    assert books["chunks_stored"] == books["chunks_sent"] > 0
    assert books["learner_step"] > 0
    replay_log = (tmp_path / "runs" / "faults" / "logs" / "replay.log").read_text()
    assert "re-inserted" in replay_log  # the restarted replay read its chunk log


@pytest.mark.slow
def test_replay_router_actor_and_learner_killed_in_turn_the_run_completes(tmp_path: Path) -> None:
    # The sequence: replay, router, actor 1, learner, ten seconds apart, 40k steps.
    kills = [(5.0, "replay"), (10.0, "router"), (10.0, "actor:actor_01"), (10.0, "learner")]
    books = books_after_kills(tmp_path, 40000, kills)
    assert books["env_steps"] >= 40000
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0
    run_dir = tmp_path / "runs" / "faults"
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "generation 2" in learner_log
    assert "made after that checkpoint are lost" in learner_log


@pytest.mark.slow
def test_bench_faults_prints_its_books(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "bench", "faults", "--rounds", "3", "--seed", "1",
         "--no-reference", "--steps", "6000"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["rounds"] == 3 and sum(result["kills"].values()) == 3
    assert result["completed"] is True
    assert result["transitions_lost"] == 0 and result["duplicates_stored"] == 0
