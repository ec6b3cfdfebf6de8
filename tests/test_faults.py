"""Zero loss and no deadlock when services die: the outbox, the chunk log, generations.

Unit tests of the pure parts (Outbox, ChunkLog, SeqTracker incarnations), then the real
stack under a real supervisord (real Zenoh on 127.0.0.1, a free port) with services
SIGKILLed mid-run: the run completes its step budget and its books (`sguide up`'s last
line) show every sent transition stored once.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from helpers import START_TIMEOUT, Stack, end_process, make_chunk, wait_until

from sguide.bench.faults import run_with_kills
from sguide.common import tensorfile
from sguide.common.policy_file import load_policy_file
from sguide.common.rundir import RunDir
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.transport.bus import open_session
from sguide.services.actor import outbox as outbox_mod
from sguide.services.actor.outbox import Outbox, OutboxFiles, load_leftovers
from sguide.services.chunklog import ChunkLog, log_files, outbox_folder, read_records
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
    stuck = limiter(9, {"0": 40}, {"0-5": 1})  # the durable point waits at seq 1

    def heard(until: float) -> list[bytes]:
        """Limiter messages every 0.5 s until `until`: what the outbox sent again."""
        again = []
        for now in np.arange(box.heard_at + 0.5, until + 1e-9, 0.5):
            again += [(float(now), p) for p in box.take(stuck, now=float(now))]
        return again

    assert box.take(stuck, now=0.5) == []  # acks for seq 0
    # Seqs 1 and 2 are overdue at 2.0, but the durable point has been still only since 0.5.
    assert heard(2.0) == []
    assert heard(2.5) == [(2.5, bytes([1])), (2.5, bytes([2]))]
    # A round that brought nothing: the next waits twice as long, and takes seq 3 too.
    assert heard(6.0) == []
    assert heard(6.5) == [(6.5, bytes([n])) for n in (1, 2, 3)]
    assert heard(14.0) == [] and heard(14.5) == [(14.5, bytes([n])) for n in (1, 2, 3)]
    assert box.take(limiter(9, {"0": 40}, {"0-5": 4}), now=14.6) == [] and len(box) == 0


def test_outbox_does_not_resend_what_is_still_arriving() -> None:
    """After an outage on a slow link, chunks can take longer than resend_after_s to be
    acknowledged while the durable point moves: sending them again would queue copies ahead
    of them (a resend storm). Silence from the replay is not a stall either."""
    box = Outbox(actor_id=1, incarnation=2, capacity=100, resend_after_s=2.0)
    for seq in range(20):
        box.add(seq, bytes([seq]), now=0.0)
    assert box.take(limiter(4, {}, {}), now=0.1) == []  # first contact: nothing acked yet
    # Cut off from 0.1 to 12.0 (no limiter messages), then the backlog arrives slowly.
    for k, now in enumerate(np.arange(12.0, 22.0, 0.5)):
        assert box.take(limiter(4, {}, {"1-2": k}), now=float(now)) == [], now
    assert list(box.chunks) == list(range(19, 20))
    # The last chunk is stuck (the durable point still at 19 from 21.5): sent again at 23.5.
    assert box.take(limiter(4, {}, {"1-2": 19}), now=23.0) == []
    assert box.take(limiter(4, {}, {"1-2": 19}), now=23.5) == [bytes([19])]
    assert box.resent == 1


def chunk_payload(actor: int, incarnation: int, seq: int, obs_dim: int = 4) -> bytes:
    """An encoded chunk of 2 transitions, its observations marked with `seq`."""
    obs = np.full((2, obs_dim), seq, np.float32)
    z = np.zeros(2, np.float32)
    batch = m.TransitionBatch(obs, np.zeros((2, 2), np.float32), z, obs, z, z, np.zeros(2, np.int8))
    return m.encode(m.TransitionChunk(actor, seq, 2 * seq, 0, batch, incarnation=incarnation))


def test_outbox_on_disk_is_left_to_the_next_process_and_pruned_as_acknowledged(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(outbox_mod, "ROTATE_CHUNKS", 3)
    folder = outbox_folder(tmp_path, 2, 41)
    box = Outbox(2, 41, capacity=100, resend_after_s=2.0, files=OutboxFiles(folder))
    payloads = [chunk_payload(2, 41, seq) for seq in range(8)]
    for seq, p in enumerate(payloads):
        box.add(seq, p, now=0.0)
    assert [g for g, _ in log_files(folder)] == [0, 1, 2]  # 3 + 3 + 2 chunks
    box.take(limiter(1, {}, {"2-41": 4}), now=0.1)  # seqs 0-3 durable: file 0 holds only those
    assert [g for g, _ in log_files(folder)] == [1, 2] and len(box) == 4
    # SIGKILLed here (no close): the next process of actor 2 finds seqs 3-7 (file 1 holds
    # the acknowledged 3 too) and sends what the replay has not acknowledged, at once.
    # Another actor's folder, and an empty one of actor 2, are not its leftovers.
    other = Outbox(3, 9, capacity=10, resend_after_s=2.0, files=OutboxFiles(tmp_path / "actor-3-9"))
    other.add(0, chunk_payload(3, 9, 0), now=0.0)
    OutboxFiles(outbox_folder(tmp_path, 2, 40)).close(empty=False)
    with (folder / "log-2.bin").open("ab") as f:  # a torn record: killed mid-append
        f.write((500).to_bytes(8, "little") + b"torn")
    (left,) = load_leftovers(tmp_path, 2, obs_dim=4, resend_after_s=2.0)
    assert not outbox_folder(tmp_path, 2, 40).exists()  # nothing in it: deleted
    assert left.folder == folder and list(left.outbox.chunks) == [3, 4, 5, 6, 7]
    assert left.outbox.take(limiter(1, {}, {"2-41": 4}), now=50.0) == payloads[4:]
    assert left.outbox.take(limiter(1, {}, {"2-41": 8}), now=50.1) == [] and not left.outbox
    left.discard()
    assert not folder.exists() and (tmp_path / "actor-3-9").exists()
    # A clean end with everything acknowledged leaves no folder behind.
    other.take(limiter(1, {}, {"3-9": 1}), now=0.2)
    other.close()
    assert not (tmp_path / "actor-3-9").exists()


def test_leftovers_skip_records_that_are_not_that_process_s_chunks(tmp_path: Path) -> None:
    folder = outbox_folder(tmp_path, 1, 7)
    log = ChunkLog(folder, 0)
    log.append(chunk_payload(1, 7, 0))
    log.append(b"not a chunk")
    log.append(chunk_payload(1, 8, 1))  # another incarnation's chunk
    log.append(chunk_payload(1, 7, 2, obs_dim=5))  # another world's observation size
    log.append(chunk_payload(1, 7, 3))
    log.close()
    (left,) = load_leftovers(tmp_path, 1, obs_dim=4, resend_after_s=2.0)
    assert list(left.outbox.chunks) == [0, 3]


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

    from sguide.services.weights import ZenohWeightSource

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


def books_after_kills(
    tmp_path: Path, steps: int, kills: list[tuple[float, str]], sets: tuple[str, ...] = ()
) -> dict:
    """`sguide up --actors 2 --steps STEPS` with the kills of `sguide bench faults` (and the
    stack overrides `sets`); the run must complete its budget; returns its books line."""
    run, rc = run_with_kills(tmp_path, steps, kills, sets=sets)
    assert rc == 0, run.text()[-4000:]
    assert "every actor finished its share" in run.text(), run.text()[-3000:]
    return run.books()


@pytest.mark.slow
def test_a_replay_killed_before_its_first_checkpoint_loses_nothing(tmp_path: Path) -> None:
    # One learner update per 4 env steps (as the kill sequence below): less learner work for
    # the same budget; the kill at 4 s stays well before the first checkpoint at 30 s. At that
    # ratio two actors on a quiet machine did 8,000 steps in ~5 s, before the kill came: the
    # budget is one the actors cannot finish before it.
    books = books_after_kills(
        tmp_path, 20000, [(4.0, "replay")], sets=("replay_service.samples_per_insert=0.25",)
    )
    assert books["env_steps"] >= 20000
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0
    assert books["chunks_stored"] == books["chunks_sent"] > 0
    assert books["learner_step"] > 0
    replay_log = (tmp_path / "runs" / "faults" / "logs" / "replay.log").read_text()
    assert "re-inserted" in replay_log  # the restarted replay read its chunk log


@pytest.mark.slow
def test_an_actor_killed_right_after_a_router_restart_loses_nothing(tmp_path: Path) -> None:
    """The router is down for OUTAGE_S (long enough for the actors to send into it), and
    actor 0 is SIGKILLed half a second after it is back: the chunks it sent into the outage
    were only in its outbox (without the outbox on disk this lost ~2,500 transitions). Its
    next process delivers them first, exactly once."""
    books = books_after_kills(tmp_path, 8000, [(5.0, "outage:router"), (0.5, "actor:actor_00")])
    assert books["env_steps"] >= 8000
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0
    assert books["chunks_stored"] == books["chunks_sent"] > 0
    run_dir = tmp_path / "runs" / "faults"
    actor_log = (run_dir / "logs" / "actor_00.log").read_text()
    assert re.search(r"delivering [1-9]\d* unacknowledged chunk\(s\) left by 1", actor_log)
    assert "delivered the" in actor_log
    assert not any((run_dir / "outbox").iterdir())  # every outbox delivered and deleted


@pytest.mark.slow
def test_an_actor_done_before_the_replay_starts_waits_for_it_and_loses_nothing(
    tmp_path: Path, free_port: int
) -> None:
    """The replay starts only after an actor has taken its whole step budget (as under
    `sguide up` on a loaded machine, where a replay took 39 s to start): the actor does not
    exit with its chunks unacknowledged (it did, when no replay had been heard from), it
    waits, says whom for, and once the replay is up sends them all again: every transition
    stored once, the outbox folder gone."""
    stack = Stack(tmp_path, free_port)
    steps = 400
    sets = ["--set", "viz.sink=off", "--set", "replay_service.stats_every_s=0.2"]
    try:
        stack.start_router()
        actor = stack.start_service(
            "actor", "actor", "--id", "0", "--steps", str(steps), *sets,
            "--set", "actor.replay_wait_s=0", "--set", "actor.weights_wait_s=0",
        )  # fmt: skip
        wait_until(
            "the actor to finish its budget and wait for a replay",
            lambda: "none heard from yet" in stack.log("actor"),
            START_TIMEOUT,
            details=lambda: stack.log("actor")[-3000:],
        )
        assert actor.poll() is None, stack.log("actor")  # still there, holding its chunks
        assert any((stack.run_dir / "outbox").iterdir())
        stack.start_service("replay", "replay", *sets)
        assert actor.wait(START_TIMEOUT) == 0, stack.log("actor")
        stack.running.discard("actor")
        stack.wait_for(
            "the replay to hold every transition",
            lambda: stack.values("replay").get("actor.0.transitions", 0) == steps,
        )
        r = stack.values("replay")
        assert r["inserted"] == steps and r["actor.0.duplicates"] == 0, r
        assert "not acknowledged" not in stack.log("actor")
        assert not any((stack.run_dir / "outbox").iterdir())
    finally:
        stack.close()


@pytest.mark.slow
def test_replay_router_actor_and_learner_killed_in_turn_the_run_completes(tmp_path: Path) -> None:
    # The sequence: replay, router, actor 1, learner, ten seconds apart, 40k steps.
    # One learner update per 4 env steps: the actors, not the learner, set the pace, so the
    # 40k steps take ~1.5 min beside the other tests, not 4-8 (the kills are over by ~60 s).
    kills = [(5.0, "replay"), (10.0, "router"), (10.0, "actor:actor_01"), (10.0, "learner")]
    books = books_after_kills(
        tmp_path, 40000, kills, sets=("replay_service.samples_per_insert=0.25",)
    )
    assert books["env_steps"] >= 40000
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0
    run_dir = tmp_path / "runs" / "faults"
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "generation 2" in learner_log
    assert "made after that checkpoint are lost" in learner_log


@pytest.mark.slow
def test_a_stopped_replay_is_found_stuck_and_restarted_and_nothing_is_lost(tmp_path: Path) -> None:
    """SIGSTOP: the process lives, its loop does not move, supervisord sees nothing wrong.
    `sguide up` finds it by its heartbeats within up.stuck_s (+ 5 s: the goal) and restarts
    it through supervisord; the run completes with every transition stored once, and the
    books count the restart."""
    stuck_s = 10.0
    run, rc = run_with_kills(tmp_path, 6000, [(3.0, "stop:replay")], stuck_s=stuck_s)
    assert rc == 0, run.text()[-4000:]
    assert "every actor finished its share" in run.text(), run.text()[-3000:]
    (took,) = run.stop_restart_s
    assert took is not None and took <= stuck_s + 5, (took, run.text()[-3000:])
    assert re.search(r"replay \(pid \d+\) stuck: its loop has not moved", run.text())
    books = run.books()
    assert books["stuck_restarts"] == 1 and books["restarts"] >= 1
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0
    assert books["chunks_stored"] == books["chunks_sent"] > 0


@pytest.mark.slow
def test_bench_faults_prints_its_books(tmp_path: Path) -> None:
    # Seed 3: the learner stopped, the router killed, an actor stopped. up.stuck_s 20, not
    # the bench's 10: beside the other tests of `make test -n 4` on 2 cores a healthy loop
    # may stall for 10 s (the restarts then counted are not the ones this test is about).
    # One learner update per 4 env steps: the actors, not the learner, set the pace (the
    # claims here are about faults, not learning), so the run needs a larger budget than the
    # default's to outlast the rounds: ~60 s of rounds, 25,500 steps took ~80 s here.
    stuck_s = 20
    done = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "bench", "faults", "--rounds", "3", "--seed", "3",
         "--no-reference", "--stuck-s", str(stuck_s), "--steps", "40000",
         "--set", "replay_service.samples_per_insert=0.25"],
        capture_output=True, text=True, timeout=900, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["rounds"] == 3 and sum(result["kills"].values()) == 1
    assert result["stops"] == {"replay": 0, "learner": 1, "actor": 1}
    assert len(result["stop_restart_s"]) == 2 and result["stop_restart_s_max"] <= stuck_s + 5
    assert result["stuck_restarts"] == 2 and result["restarts"] == 3, done.stdout[-3000:]
    assert result["rounds_done"] == 3 and result["completed"] is True
    assert result["transitions_lost"] == 0 and result["duplicates_stored"] == 0


# ----------------------------------------------------------------------------- a full disk


@contextmanager
def small_tmpfs(path: Path, size: str) -> Iterator[Path]:
    """A real size-limited filesystem (tmpfs) at `path`: writes beyond `size` fail with
    ENOSPC, as on a full disk. Skips the test where this process may not mount one."""
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a size-limited tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_write_that_does_not_fit_keeps_the_previous_file(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """What the replay and the learner checkpoint through (common.atomic.write_or_keep)."""
    from sguide.common.atomic import write_or_keep

    logger = logging.getLogger("test.disk")
    with small_tmpfs(tmp_path / "disk", "1m") as disk:
        path = disk / "learner" / "checkpoint.safetensors"
        small = {"w": np.arange(1000, dtype=np.float32)}  # 4 KB
        assert write_or_keep(lambda: tensorfile.save(path, "learner", small, {}), "it", logger)
        big = {"w": np.zeros(400_000, np.float32)}  # 1.6 MB: more than the disk holds
        with caplog.at_level(logging.ERROR, logger="test.disk"):
            assert not write_or_keep(
                lambda: tensorfile.save(path, "learner", big, {}), f"the checkpoint {path}", logger
            )
        assert f"could not write the checkpoint {path} (OSError: [Errno 28]" in caplog.text
        arrays, _meta = tensorfile.load(path, "learner")
        np.testing.assert_array_equal(arrays["w"], small["w"])  # the previous file, whole
        assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left


def test_csv_rows_on_a_full_disk_wait_whole_and_are_written_once_there_is_room(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """How `sguide train` writes metrics.csv and the evaluator eval.csv: a row that only
    partly fits (the room left in the file's last page) is cut back off, never left torn;
    the rows wait, the failure is logged once, and all are written, in order, with room."""
    from sguide.common.atomic import CsvAppender

    logger = logging.getLogger("test.csv")
    with small_tmpfs(tmp_path / "disk", "1m") as disk:
        path = disk / "metrics.csv"
        rows = CsvAppender(path, ["env_step", "note"], logger)
        assert rows.append({"env_step": 1, "note": "a"})
        written = path.read_bytes()
        ballast = fill_up(disk)
        long_note = "x" * 6000  # more than the page's room left: a partial write
        with caplog.at_level(logging.INFO, logger="test.csv"):
            assert not rows.append({"env_step": 2, "note": long_note})
            assert not rows.append({"env_step": 3, "note": "c"})
            assert path.read_bytes() == written  # nothing torn, nothing half there
            assert caplog.text.count(f"could not write rows of {path}") == 1
            ballast.unlink()
            assert rows.append({"env_step": 4, "note": "d"})
        assert f"wrote rows of {path}" in caplog.text
        got = [(r["env_step"], r["note"]) for r in whole_rows(path)]
        assert got == [("1", "a"), ("2", long_note), ("3", "c"), ("4", "d")]


def test_an_outbox_on_a_full_disk_goes_on_in_memory(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with small_tmpfs(tmp_path / "disk", "1m") as disk:
        folder = outbox_folder(disk, 0, 3)
        box = Outbox(0, 3, capacity=100, resend_after_s=2.0, files=OutboxFiles(folder))
        payloads = [chunk_payload(0, 3, seq, obs_dim=10_000) for seq in range(10)]  # 160 KB each
        with caplog.at_level(logging.ERROR):
            for seq, p in enumerate(payloads):
                box.add(seq, p, now=0.0)
        assert "going on in memory only" in caplog.text and "No space left" in caplog.text
        assert box.files is None and not folder.exists()  # no stale leftovers for a next process
        assert len(box) == 10  # nothing dropped
        assert box.take(limiter(1, {}, {"0-3": 4}), now=5.0) == [] and len(box) == 6
        # Still in memory: sent again once the replay's durable point stays put for 2 s.
        assert box.take(limiter(1, {}, {"0-3": 4}), now=6.5) == []
        assert box.take(limiter(1, {}, {"0-3": 4}), now=7.0) == payloads[4:]


@pytest.mark.slow
def test_a_full_disk_fails_replay_checkpoints_but_not_the_replay(
    tmp_path: Path, free_port: int
) -> None:
    """The run directory on a 5 MiB tmpfs; chunks of ~1 KB transitions arrive until a
    checkpoint (old one + chunk log + the new one's temp file) no longer fits. The replay
    logs the error, keeps the previous checkpoint valid and keeps serving; restarted on a
    bigger disk, that checkpoint plus its chunk log give back every transition."""
    stack = Stack(tmp_path, free_port)
    sets = [
        "--set", "replay_service.checkpoint_every_s=0.3",
        "--set", "replay_service.stats_every_s=0.2",
        "--set", "replay.capacity=20000",
        "--set", "viz.sink=off",
    ]  # fmt: skip
    with small_tmpfs(tmp_path / "disk", "5m") as disk:
        stack.run_dir = disk / "run"
        checkpoint = stack.run_dir / "replay" / "checkpoint.safetensors"
        try:
            stack.start_router()
            pub = bus.declare_publisher(stack.session, keys.transitions(stack.run_id, 0))
            stack.start_service("replay", "replay", *sets)
            stack.wait_for("the replay's subscription", lambda: pub.matching_status.matching)
            seq = 0

            def send(chunks: int, n: int = 50) -> None:
                nonlocal seq
                for _ in range(chunks):
                    pub.put(m.encode(make_chunk(0, seq, n, rng=seq)))
                    seq += 1

            def inserted() -> float:
                return stack.values("replay").get("inserted", 0)

            send(20)  # 1,000 transitions: ~1 MB checkpoints fit
            stack.wait_for("1000 inserted", lambda: inserted() == 1000)
            wait_until(
                "a checkpoint of the first 1000",
                lambda: checkpoint.exists() and meta_inserted(checkpoint) == 1000,
                30,
            )
            send(40)  # 3,000 in all: checkpoint + log + the new checkpoint no longer fit
            stack.wait_for("3000 inserted", lambda: inserted() == 3000)
            stack.wait_for(
                "failed checkpoints",
                lambda: stack.values("replay").get("checkpoint_failures", 0) >= 2,
            )
            log = stack.log("replay")
            assert "could not write the replay checkpoint" in log, log[-3000:]
            assert "No space left on device" in log
            kept = meta_inserted(checkpoint)  # the previous checkpoint, still whole
            assert 1000 <= kept < 3000
            assert not list(checkpoint.parent.glob(".*.tmp"))  # no half-written temp file
            send(1, n=5)  # still serving
            stack.wait_for("3005 inserted", lambda: inserted() == 3005)
            assert stack.stop("replay") == 0, stack.log("replay")[-3000:]  # its last try fails
            assert meta_inserted(checkpoint) == kept

            subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
            started = len(stack.log("replay"))
            stack.start_service("replay", "replay", *sets)
            stack.wait_for("serving", lambda: "serving" in stack.log("replay")[started:])
            restarted = stack.log("replay")[started:]
            assert f"{kept} inserted" in restarted and "re-inserted" in restarted, restarted
            stack.update()
            stack.latest.clear()  # the stats of the process before
            stack.wait_for("the restored replay's stats", lambda: inserted() == 3005)
            stack.wait_for(
                "a checkpoint with room",
                lambda: (
                    stack.values("replay").get("checkpoints", 0) >= 1
                    and meta_inserted(checkpoint) == 3005
                ),
            )
            assert stack.values("replay")["checkpoint_failures"] == 0
        finally:
            stack.close()


def meta_inserted(path: Path) -> int:
    """Transitions a replay checkpoint holds the books of."""
    return int(json.loads(tensorfile.load_meta(path, "replay")["limiter"])["inserted"])


def fill_up(disk: Path) -> Path:
    """A ballast file taking every free byte of `disk` (delete it to free them)."""
    ballast = disk / "ballast"
    with ballast.open("wb", buffering=0) as f:
        try:
            while f.write(bytes(1 << 20)):
                pass
        except OSError:  # ENOSPC: full
            pass
    assert os.statvfs(disk).f_bavail == 0
    return ballast


def test_a_learner_on_a_full_disk_goes_on_and_never_reuses_a_generation(
    tmp_path: Path, zenoh_router, caplog: pytest.LogCaptureFixture
) -> None:
    """The learner starts on a full disk, so its generation cannot be recorded in
    learner/progress.json: it starts anyway, its failed progress writes are logged once,
    and its weights are held back (a next start would take the same generation, and
    actors would refuse its older versions) until a write succeeds once there is room."""
    from sguide.common.config import load_config
    from sguide.services.learner.service import LearnerService

    bus_config = zenoh_router.bus_config()
    cfg = dataclasses.replace(load_config(None, ["viz.sink=off"]), bus=bus_config)
    logger = logging.getLogger("test.learner")
    with small_tmpfs(tmp_path / "disk", "2m") as disk, open_session(bus_config) as session:
        run_dir = disk / "run"
        progress = RunDir(run_dir).learner_progress
        progress.parent.mkdir(parents=True)
        progress.write_text(json.dumps({"generation": 3, "step": 500}))  # an earlier start's
        ballast = fill_up(disk)
        weights = bus.Inbox.subscribe(session, keys.weights(bus_config.run_id), capacity=16)
        with caplog.at_level(logging.INFO, logger="test.learner"):
            service = LearnerService(cfg, run_dir, resume=True, logger=logger)
            try:
                service.connect(session)
                assert service.generation == 4 and service.weights.held
                service.loop.broadcast()  # held: not sent
                assert [service.write_progress(7) for _ in range(3)] == [False] * 3
                assert json.loads(progress.read_text()) == {"generation": 3, "step": 500}
                failures = caplog.text.count(f"could not write the progress file {progress}")
                assert failures == 1, caplog.text  # once per streak, not every try
                assert "No space left on device" in caplog.text
                assert not list(progress.parent.glob(".*.tmp"))

                ballast.unlink()
                released_at = time.time()
                assert service.write_progress(7)
                assert json.loads(progress.read_text()) == {"generation": 4, "step": 7}
                assert f"wrote the progress file {progress} again" in caplog.text
                assert not service.weights.held
                first = weights.recv(30.0)
                assert first is not None, "no weights after the release"
                sent = m.decode_weights(first.payload)
                # The first weights out are those released, generation 4: none while held.
                assert sent.generation == 4 and sent.time >= released_at
            finally:
                service.close()
                weights.close()


def train_cmd(out: Path, *extra: str) -> list[str]:
    """A short `sguide train` in the open room: checkpoints and evaluations every 1000 steps."""
    sets = [
        "train.checkpoint_every=1000",
        "train.eval_every=1000",
        "train.eval_episodes=3",
        "replay.min_size=300",
        "viz.sink=off",
    ]
    world = Path(__file__).parent / "data" / "open.toml"
    cmd = [sys.executable, "-m", "sguide.cli", "train", "--quiet", "--world", str(world)]
    cmd += ["--steps", "3000", "--out", str(out), *extra]
    return cmd + [arg for s in sets for arg in ("--set", s)]


def whole_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a csv file, each checked whole: a torn line lacks its last columns."""
    text = path.read_text()
    assert text.endswith("\n"), text[-300:]
    rows = list(csv.DictReader(text.splitlines()))
    for row in rows:
        assert None not in row and None not in row.values(), row
    return rows


@pytest.mark.slow
def test_sguide_train_on_a_disk_that_fills_up_finishes_and_resumes(tmp_path: Path) -> None:
    """The run directory's disk fills up after the first checkpoint: the run still does all
    its steps, names what it could not write, leaves no torn csv line, and keeps the last
    good checkpoint whole; with room again, --resume continues from that checkpoint."""
    with small_tmpfs(tmp_path / "disk", "64m") as disk:
        out = disk / "run"
        run = RunDir(out)
        log_path = tmp_path / "train.log"  # not on the small disk
        with log_path.open("w") as log:
            proc = subprocess.Popen(train_cmd(out), stdout=subprocess.PIPE, stderr=log, text=True)
            try:
                wait_until(
                    "the first checkpoint",
                    lambda: run.trainer_checkpoint.exists() or proc.poll() is not None,
                    600,
                )
                assert proc.poll() is None, log_path.read_text()[-3000:]
                ballast = fill_up(disk)
                stdout, _ = proc.communicate(timeout=900)
            finally:
                end_process(proc)
        err = log_path.read_text()
        assert proc.returncode == 0, err[-3000:]
        assert json.loads(stdout.splitlines()[-1])["env_steps"] == 3000
        assert "No space left on device" in err
        metrics_failure = f"could not write rows of {run.metrics}"
        checkpoint_failure = f"could not write the learner checkpoint {run.learner_checkpoint}"
        assert metrics_failure in err or checkpoint_failure in err, err[-3000:]
        assert err.count(metrics_failure) <= 1, err[-3000:]  # once while the disk stays full
        whole_rows(run.metrics)
        whole_rows(run.evals)
        # The last good checkpoint, whole.
        _, trainer_meta = tensorfile.load(run.trainer_checkpoint, "trainer")
        kept_step = int(trainer_meta["env_step"])
        assert 1000 <= kept_step < 3000
        assert not list(out.rglob(".*.tmp"))
        load_policy_file(run.policy)

        ballast.unlink()
        done = subprocess.run(
            train_cmd(out, "--resume"), capture_output=True, text=True, timeout=900
        )
        assert done.returncode == 0, done.stderr[-3000:]
        assert f"resumed {out} at env step {kept_step}," in done.stderr, done.stderr[-3000:]
        assert "could not write" not in done.stderr
        rows = whole_rows(run.metrics)
        assert [int(r["episode"]) for r in rows] == list(range(len(rows)))  # each once
        assert int(rows[-1]["env_step"]) <= 3000
        _, trainer_meta = tensorfile.load(run.trainer_checkpoint, "trainer")
        assert int(trainer_meta["env_step"]) == 3000
