"""A run's books: what the actors sent against what the replay stored, from the run's files.

Each actor process writes ``<run dir>/books/actor-<id>-<incarnation>.json`` (chunks and
transitions it has sent), rewritten for every chunk after the chunk is in its outbox on
disk and before it is published; the replay's checkpoint holds what it stored, per actor
id (across that id's processes), and its table. `run_books` compares them after a run
(`sguide up` prints it as its last line; the fault bench checks it). A SIGKILLed actor's
file may miss the one chunk it had just put in its outbox: its next process delivers that
chunk, so stored can exceed sent by it; a loss is never hidden nor invented.

``duplicates_stored`` is counted in the table itself: rows whose (obs, action, next_obs)
bytes repeat — a simulator never repeats a transition exactly, a resent chunk stored twice
would.

``chunks_pending`` / ``transitions_pending``: what is in an actor process's outbox folder on
disk (``<run dir>/outbox/``) and not stored by the replay — an actor stopped before the
replay acknowledged its last chunks (its drain at exit timed out, e.g. over a slow link).
That is not lost: the next process of the actor id delivers it before its own chunks. So
``transitions_lost`` = sent - stored - pending, per actor id.

``restarts`` and ``stuck_restarts``: every `sguide up` of the run writes
``<run dir>/books/up-<pid>.json`` with the service processes it saw supervisord start again
(whatever ended the one before: a crash, a kill, a restart for being stuck) and those it
restarted itself because their loop had not moved for ``up.stuck_s``; the books sum them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from sguide.common import tensorfile
from sguide.common.atomic import atomic_write_bytes
from sguide.common.rundir import RunDir
from sguide.common.transport import messages as m
from sguide.services.chunklog import ActorSeqs, log_files, outbox_folders, read_records

FIELDS = (
    "env_steps",
    "chunks_sent",
    "chunks_stored",
    "transitions_lost",
    "chunks_pending",
    "transitions_pending",
    "duplicates_stored",
    "learner_step",
    "restarts",
    "stuck_restarts",
)


def books_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "books"


def write_actor_books(
    run_dir: Path, actor: int, incarnation: int, chunks: int, transitions: int
) -> None:
    """An actor process's sent counts (atomic: a reader never sees half a file)."""
    data = {
        "actor": actor,
        "incarnation": incarnation,
        "chunks": chunks,
        "transitions": transitions,
    }
    path = books_dir(run_dir) / f"actor-{actor}-{incarnation}.json"
    atomic_write_bytes(path, json.dumps(data).encode(), fsync=False)  # rewritten per chunk


def write_up_books(run_dir: Path, up_pid: int, restarts: int, stuck_restarts: int) -> None:
    """One `sguide up` process's restart counts (atomic; rewritten as they change)."""
    data = {"restarts": restarts, "stuck_restarts": stuck_restarts}
    path = books_dir(run_dir) / f"up-{up_pid}.json"
    atomic_write_bytes(path, json.dumps(data).encode(), fsync=False)


def _restarts(run_dir: Path) -> tuple[int, int]:
    """(restarts, stuck restarts) of every `sguide up` of the run."""
    restarts = stuck = 0
    for p in sorted(books_dir(run_dir).glob("up-*.json")):
        d = json.loads(p.read_text())
        restarts, stuck = restarts + int(d["restarts"]), stuck + int(d["stuck_restarts"])
    return restarts, stuck


def _sent(run_dir: Path) -> dict[int, tuple[int, int]]:
    """Per actor id: (chunks, transitions) sent by all its processes."""
    out: dict[int, tuple[int, int]] = {}
    for p in sorted(books_dir(run_dir).glob("actor-*.json")):
        d = json.loads(p.read_text())
        c, t = out.get(int(d["actor"]), (0, 0))
        out[int(d["actor"])] = (c + int(d["chunks"]), t + int(d["transitions"]))
    return out


def _pending(run: RunDir, seqs: dict[str, dict]) -> dict[int, tuple[int, int]]:
    """Per actor id: (chunks, transitions) in its processes' outbox folders that the replay
    has not stored (a folder keeps acknowledged chunks until its file is full: skipped).
    A record that is not a valid chunk of its folder's process is skipped: the actor's next
    process skips it too (services/actor/outbox.py, load_leftovers)."""
    out: dict[int, tuple[int, int]] = {}
    for actor, incarnation, folder in outbox_folders(run.outbox):
        known = seqs.get(str(actor))  # none yet: an empty ActorSeqs holds nothing
        stored = ActorSeqs(**known) if known is not None else ActorSeqs()
        for _g, path in log_files(folder):
            for record in read_records(path):
                try:  # any discount: only the counts are read
                    chunk = m.decode_transition_chunk(record, old_discount=1.0)
                except m.MessageError:
                    continue
                if chunk.actor != actor or chunk.incarnation != incarnation:
                    continue
                if not stored.holds(chunk.seq, incarnation):
                    c, t = out.get(actor, (0, 0))
                    out[actor] = (c + 1, t + chunk.batch.size)
    return out


def duplicate_rows(arrays: dict[str, np.ndarray]) -> int:
    """Rows of the table whose transition bytes repeat an earlier row's."""
    parts = [arrays[f"table/store.{k}"] for k in ("obs", "action", "next_obs")]
    if any(p.size == 0 for p in parts):
        return 0
    seen: set[bytes] = set()
    dupes = 0
    for row in zip(*(np.ascontiguousarray(p).reshape(len(p), -1) for p in parts), strict=True):
        h = hashlib.blake2b(b"".join(r.tobytes() for r in row), digest_size=16).digest()
        dupes += h in seen
        seen.add(h)
    return dupes


def run_books(run_dir: Path) -> dict[str, int]:
    """The books of the run in `run_dir` (FIELDS), from its files."""
    run = RunDir(Path(run_dir))
    sent = _sent(run.root)
    stored: dict[int, tuple[int, int]] = {}
    seqs: dict[str, dict] = {}
    env_steps = duplicates = 0
    if run.replay_checkpoint.exists():
        arrays, meta = tensorfile.load(run.replay_checkpoint, "replay")
        env_steps = int(json.loads(meta["limiter"])["inserted"])
        seqs = json.loads(meta["seqs"])
        for a, s in seqs.items():
            stored[int(a)] = (int(s["chunks"]), int(s["transitions"]))
        duplicates = duplicate_rows(arrays)
    pending = _pending(run, seqs)
    learner_step = 0
    if run.learner_checkpoint.exists():
        learner_step = int(tensorfile.load_meta(run.learner_checkpoint, "learner")["step"])
    lost = sum(
        max(0, t - stored.get(a, (0, 0))[1] - pending.get(a, (0, 0))[1])
        for a, (_c, t) in sent.items()
    )
    restarts, stuck_restarts = _restarts(run.root)
    return {
        "env_steps": env_steps,
        "chunks_sent": sum(c for c, _ in sent.values()),
        "chunks_stored": sum(c for c, _ in stored.values()),
        "transitions_lost": lost,
        "chunks_pending": sum(c for c, _ in pending.values()),
        "transitions_pending": sum(t for _, t in pending.values()),
        "duplicates_stored": duplicates,
        "learner_step": learner_step,
        "restarts": restarts,
        "stuck_restarts": stuck_restarts,
    }
