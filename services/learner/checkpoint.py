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
from sguide.common.config import Config, saved_value, to_dict
from sguide.services.learner.learner import Learner

KIND = "learner"


class CheckpointError(ValueError):
    """A learner checkpoint that is missing, unreadable, of another layout or another net."""


def save_learner(path: Path, learner: Learner, cfg: Config, meta: Mapping[str, str]) -> Path:
    """Write the learner's whole state and `meta` (str → str) to `path` atomically."""
    full = {"config": json.dumps(to_dict(cfg)), "step": str(learner.step), **meta}
    return tensorfile.save(path, KIND, learner.state_dict(), full)


# Fields a resumed run must share with its checkpoint: they give the observations in its
# networks (and its replay) their meaning, yet a change in them leaves every tensor's shape
# as it was, so loading alone would not notice.
OBSERVATION_FIELDS = (
    "sim.laser_scale",
    "sim.laser_rays",
    "sim.laser_range",
    "sim.laser_fov_deg",
    "sim.depth_range",
)


def load_learner(path: Path, learner: Learner, cfg: Config | None = None) -> dict[str, str]:
    """Restore `learner` from `path`; returns the metadata. CheckpointError names the file
    and the problem (and `learner` is untouched unless every tensor fits, and, given the
    run's `cfg`, the checkpoint was trained on the same OBSERVATION_FIELDS)."""
    try:
        arrays, meta = tensorfile.load(path, KIND)
        if cfg is not None:
            check_observation_fields(json.loads(meta.get("config", "{}")), cfg)
        learner.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in arrays.items()})
    except (tensorfile.TensorFileError, ValueError) as e:
        raise CheckpointError(f"learner checkpoint {path}: {e}") from None
    return meta


def check_observation_fields(saved: dict, cfg: Config) -> None:
    """ValueError naming each OBSERVATION_FIELDS value the saved config (`to_dict` JSON)
    differs in from `cfg`, and the override that resumes it as trained."""
    now = to_dict(cfg)
    differ, fix = [], []
    for name in OBSERVATION_FIELDS:
        section, _, key = name.partition(".")
        was = saved_value(saved, name)
        if was != now[section][key]:
            differ.append(f"{name} was {was!r}, this run has {now[section][key]!r}")
            fix.append(f"--set {name}={was}")
    if differ:
        raise ValueError(
            f"trained on other observations ({'; '.join(differ)}); resume it as it was "
            f"trained: {' '.join(fix)}"
        )
