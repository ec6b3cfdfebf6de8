"""The run's books from real files: sent (the actor's books), stored (a replay checkpoint
written by the replay's own code) and pending (an outbox folder on disk)."""

from __future__ import annotations

import shutil
from pathlib import Path

from helpers import make_chunk

from sguide.common.config import Config
from sguide.common.rundir import RunDir
from sguide.common.transport import messages as m
from sguide.services.actor.outbox import OutboxFiles
from sguide.services.books import run_books, write_actor_books
from sguide.services.chunklog import outbox_folder
from sguide.services.replay.checkpoint import ReplayBooks, save_replay
from sguide.services.replay.limiter import SeqTracker
from sguide.services.replay.table import make_table

ACTOR, INCARNATION, N = 3, 9, 5  # one actor process; N transitions per chunk


def chunks(seqs: range) -> list[m.TransitionChunk]:
    out = []
    for seq in seqs:
        chunk = make_chunk(ACTOR, seq, N, rng=seq)
        chunk.incarnation = INCARNATION
        out.append(chunk)
    return out


def write_run(root: Path, sent: range, stored: list[int], in_outbox: range) -> None:
    """An actor process that sent `sent`, a replay that stored `stored` of them (and
    checkpointed), and the actor's outbox folder holding `in_outbox`."""
    run = RunDir(root)
    write_actor_books(root, ACTOR, INCARNATION, len(sent), len(sent) * N)
    cfg = Config()
    table, tracker = make_table(cfg.replay, chunks(range(1))[0].batch.obs.shape[1]), SeqTracker()
    by_seq = {c.seq: c for c in chunks(sent)}
    for seq in stored:
        assert tracker.accept(ACTOR, seq, INCARNATION)
        table.insert(by_seq[seq].batch)
        tracker.inserted(ACTOR, N, by_seq[seq].first + N)
    books = ReplayBooks(inserted=len(stored) * N, seqs=tracker.state())
    save_replay(run.replay_checkpoint, table, books)
    files = OutboxFiles(outbox_folder(run.outbox, ACTOR, INCARNATION))
    for seq in in_outbox:
        files.append(seq, m.encode_transition_chunk(by_seq[seq]), now=0.0)
    files.close(empty=False)


def test_chunks_in_an_outbox_folder_and_not_stored_are_pending_not_lost(tmp_path: Path) -> None:
    # Chunk 2 lost in flight (the replay took 3 after it), 4 and 5 not yet arrived: the
    # folder still holds the acknowledged 0 and 1 too (files are deleted whole).
    write_run(tmp_path, range(6), [0, 1, 3], range(6))
    books = run_books(tmp_path)
    assert (books["chunks_sent"], books["chunks_stored"]) == (6, 3), books
    assert (books["chunks_pending"], books["transitions_pending"]) == (3, 3 * N), books
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0, books


def test_a_chunk_neither_stored_nor_in_the_outbox_is_lost(tmp_path: Path) -> None:
    write_run(tmp_path, range(6), [0, 1, 3], range(5))  # chunk 5: in no file
    books = run_books(tmp_path)
    assert (books["chunks_pending"], books["transitions_lost"]) == (2, N), books
    # Without the folder at all, everything the replay did not store is lost.
    shutil.rmtree(RunDir(tmp_path).outbox)
    books = run_books(tmp_path)
    assert (books["chunks_pending"], books["transitions_lost"]) == (0, 3 * N), books


def test_a_record_that_is_not_a_chunk_of_its_folder_is_not_counted_pending(
    tmp_path: Path,
) -> None:
    write_run(tmp_path, range(4), [0, 1, 2], range(3))
    folder = outbox_folder(RunDir(tmp_path).outbox, ACTOR, INCARNATION)
    files = OutboxFiles(folder)
    other = chunks(range(3, 4))[0]
    other.incarnation = INCARNATION + 1  # another process's chunk, in this one's folder
    files.append(3, m.encode_transition_chunk(other), now=0.0)
    files.log.append(b"not a chunk", flush=True)
    files.close(empty=False)
    books = run_books(tmp_path)
    assert (books["chunks_pending"], books["transitions_lost"]) == (0, N), books
