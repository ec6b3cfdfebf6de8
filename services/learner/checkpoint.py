"""The learner's checkpoint: ``<run dir>/learner/checkpoint.safetensors``, one layout for
`sguide train` and `sguide learner`.

Tensors: everything `Learner.state_dict` holds (networks, targets, b^c, optimiser moments,
update counts). Metadata: the run's config (JSON) and the loop's counters. Written and read
through `common.tensorfile` (atomic, format-stamped: an older layout is refused, never
half-read).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import torch

from sguide.common import tensorfile
from sguide.common.config import Config, to_dict
from sguide.services.learner.learner import Learner

KIND = "learner"


class CheckpointError(ValueError):
    """A learner checkpoint that is missing, unreadable, of another layout or another net."""


def save_learner(path: Path, learner: Learner, cfg: Config, meta: Mapping[str, str]) -> Path:
    """Write the learner's whole state and `meta` (str → str) to `path` atomically."""
    full = {"config": json.dumps(to_dict(cfg)), "step": str(learner.step), **meta}
    return tensorfile.save(path, KIND, learner.state_dict(), full)


def load_learner(path: Path, learner: Learner) -> dict[str, str]:
    """Restore `learner` from `path`; returns the metadata. CheckpointError names the file
    and the problem (and `learner` is untouched unless every tensor fits)."""
    try:
        arrays, meta = tensorfile.load(path, KIND)
        learner.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in arrays.items()})
    except (tensorfile.TensorFileError, ValueError) as e:
        raise CheckpointError(f"learner checkpoint {path}: {e}") from None
    return meta
