"""The replay's checkpoint: ``<run dir>/replay/checkpoint.safetensors``, one layout for
`sguide train` and `sguide replay`.

Tensors: the table's contents (``table/…``). Metadata (JSON strings): the limiter's books
(transitions inserted = the run's env steps so far, updates served), the per-actor chunk
sequences, the sampling RNG, the service counters, the replay config it was made with, and
the experience its transitions are of (common/experience.py: the values and fingerprint).
Written and read through `common.tensorfile` (atomic, format-stamped).

A checkpoint of an earlier version reads as it meant: without per-transition discounts
(``table/store.discount``) each row's is the reading config's gamma^n, 0 where terminal;
without an experience it is taken as this run's. One of another experience is refused,
naming the fields and the `--set` that resumes it as it was made.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sguide.common import tensorfile
from sguide.common.config import Config
from sguide.common.experience import Experience, check_same
from sguide.common.interfaces import Table
from sguide.common.types import discount_before_the_field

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
    experience: Experience | None = None  # of the transitions; None: from before the field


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
    if books.experience is not None:
        meta["experience"] = json.dumps(books.experience.values)
        meta["fingerprint"] = books.experience.fingerprint
    return tensorfile.save(path, KIND, arrays, meta)


def with_discounts(arrays: dict[str, np.ndarray], bootstrap_gamma: float) -> dict[str, np.ndarray]:
    """A checkpoint's arrays, with the per-transition discounts an earlier version did not
    store filled in as it bootstrapped them (`types.discount_before_the_field`)."""
    if "table/store.done" in arrays and "table/store.discount" not in arrays:
        done = arrays["table/store.done"]
        arrays = {
            **arrays,
            "table/store.discount": discount_before_the_field(done, bootstrap_gamma),
        }
    return arrays


def saved_experience(meta: dict[str, str]) -> Experience | None:
    """The experience a checkpoint's transitions are of; None for one from before the field."""
    if "experience" not in meta:
        return None
    values = json.loads(meta["experience"])
    if not isinstance(values, dict) or not all(isinstance(v, str) for v in values.values()):
        raise ValueError("its experience metadata is not a map of strings")
    return Experience.announced(values)


def read_transitions(path: Path, cfg: Config) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(arrays, metadata) of the replay checkpoint at `path`, read for a process with config
    `cfg`: ValueError if its transitions are of other experience (naming the fields), and
    the discounts of an earlier version filled in with cfg's gamma^n."""
    arrays, meta = tensorfile.load(path, KIND)
    saved = saved_experience(meta)
    if saved is not None:
        check_same(saved, Experience.of(cfg), "its transitions were made")
    return with_discounts(arrays, cfg.ddpg.bootstrap_gamma), meta


def load_replay(path: Path, table: Table, cfg: Config) -> ReplayBooks:
    """Restore `table` from `path` for a run with config `cfg` and return the books;
    ReplayCheckpointError names the file and the problem (one of other experience, too)."""
    try:
        arrays, meta = read_transitions(path, cfg)
        limiter = json.loads(meta["limiter"])
        books = ReplayBooks(
            inserted=int(limiter["inserted"]),
            sampled=float(limiter["sampled"]),
            seqs=json.loads(meta["seqs"]),
            rng=json.loads(meta["rng"]),
            counters=json.loads(meta["counters"]),
            replay_config=json.loads(meta["replay"]),
            log_generation=int(meta["log_generation"]),
            experience=saved_experience(meta),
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
