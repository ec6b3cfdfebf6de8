"""The replay's checkpoint: ``<run dir>/replay/checkpoint.safetensors``, one layout for
`sguide train` and `sguide replay`.

Tensors: the table's contents (``table/…``). Metadata (JSON strings): the limiter's books
(transitions inserted = the run's env steps so far, updates served), the per-actor chunk
sequences, the sampling RNG, the service counters and the replay config it was made with.
Written and read through `common.tensorfile` (atomic, format-stamped).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from sguide.common import tensorfile
from sguide.common.interfaces import Table

KIND = "replay"


class ReplayCheckpointError(ValueError):
    """A replay checkpoint that is missing, unreadable or of another layout or table."""


@dataclass
class ReplayBooks:
    """Everything beside the table's contents."""

    inserted: int = 0  # transitions ever inserted (the run's env steps)
    sampled: float = 0.0  # learner updates ever served
    seqs: dict = field(default_factory=dict)  # SeqTracker.state()
    rng: dict | None = None  # the sampling Generator's bit_generator.state
    counters: dict = field(default_factory=dict)  # the service's Counters, as a dict
    replay_config: dict = field(default_factory=dict)
    log_generation: int = 0  # the chunk log (chunklog.py) to re-insert from after a crash


def save_replay(path: Path, table: Table, books: ReplayBooks) -> Path:
    """Write the table and `books` to `path` atomically."""
    arrays = {f"table/{k}": v for k, v in table.state_dict().items()}
    meta = {
        "limiter": json.dumps({"inserted": int(books.inserted), "sampled": float(books.sampled)}),
        "seqs": json.dumps(books.seqs),
        "rng": json.dumps(books.rng),
        "counters": json.dumps(books.counters),
        "replay": json.dumps(books.replay_config),
        "log_generation": str(int(books.log_generation)),
    }
    return tensorfile.save(path, KIND, arrays, meta)


def load_replay(path: Path, table: Table) -> ReplayBooks:
    """Restore `table` from `path` and return the books; ReplayCheckpointError names the
    file and the problem."""
    try:
        arrays, meta = tensorfile.load(path, KIND)
        limiter = json.loads(meta["limiter"])
        books = ReplayBooks(
            inserted=int(limiter["inserted"]),
            sampled=float(limiter["sampled"]),
            seqs=json.loads(meta["seqs"]),
            rng=json.loads(meta["rng"]),
            counters=json.loads(meta["counters"]),
            replay_config=json.loads(meta["replay"]),
            log_generation=int(meta["log_generation"]),
        )
        table.load_state_dict({k[6:]: v for k, v in arrays.items() if k.startswith("table/")})
    except (tensorfile.TensorFileError, KeyError, TypeError, ValueError) as e:
        raise ReplayCheckpointError(f"replay checkpoint {path}: {type(e).__name__}: {e}") from None
    return books


def env_steps_done(path: Path) -> int:
    """The run's env steps so far (transitions the replay holds the books of); 0 without a
    checkpoint."""
    if not path.is_file():
        return 0
    try:
        meta = tensorfile.load_meta(path, KIND)
        return int(json.loads(meta["limiter"])["inserted"])
    except (tensorfile.TensorFileError, KeyError, TypeError, ValueError) as e:
        raise ReplayCheckpointError(f"replay checkpoint {path}: {type(e).__name__}: {e}") from None
