"""The learner's checkpoint: ``<run dir>/learner/checkpoint.safetensors``, one layout for
`sguide train` and `sguide learner`.

Tensors: everything `Learner.state_dict` holds (networks, targets, b^c, optimiser moments,
update counts). Metadata: the run's config (JSON), its experience fingerprint
(common/experience.py) and the loop's counters. Written and read through
`common.tensorfile` (atomic, format-stamped: an older layout is refused, never half-read).
A run does not resume from a checkpoint of other experience: its saved config is compared
field by field (so a checkpoint of an earlier version, stamped or not, is judged by what it
meant), and the error names the `--set` that resumes it as it was trained.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import torch

from sguide.common import tensorfile
from sguide.common.config import Config, to_dict
from sguide.common.experience import Experience, check_same
from sguide.services.learner.learner import Learner

KIND = "learner"


class CheckpointError(ValueError):
    """A learner checkpoint that is missing, unreadable, of another layout or another net."""


def save_learner(path: Path, learner: Learner, cfg: Config, meta: Mapping[str, str]) -> Path:
    """Write the learner's whole state and `meta` (str → str) to `path` atomically."""
    full = {
        "config": json.dumps(to_dict(cfg)),
        "fingerprint": Experience.of(cfg).fingerprint,
        "step": str(learner.step),
        **meta,
    }
    return tensorfile.save(path, KIND, learner.state_dict(), full)


def load_learner(path: Path, learner: Learner, cfg: Config | None = None) -> dict[str, str]:
    """Restore `learner` from `path`; returns the metadata. CheckpointError names the file
    and the problem (and `learner` is untouched unless every tensor fits, and, given the
    run's `cfg`, the checkpoint was trained with the same experience)."""
    try:
        arrays, meta = tensorfile.load(path, KIND)
        if cfg is not None:
            saved = Experience.saved(json.loads(meta.get("config", "{}")))
            check_same(saved, Experience.of(cfg), "trained")
        learner.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in arrays.items()})
    except (tensorfile.TensorFileError, ValueError) as e:
        raise CheckpointError(f"learner checkpoint {path}: {e}") from None
    return meta
