"""The run directory, ``runs/<run-id>/``: one layout whichever way a run was started.
(docs/architecture.md, "The run directory").

`sguide train --out runs/X` (all roles in one process) and `sguide up --run-id X` (the
stack) read and write the same files, so either continues a run the other began:

| path                                   | written by                          |
|----------------------------------------|-------------------------------------|
| ``learner/checkpoint.safetensors``     | the learning loop (train, learner)  |
| ``learner/progress.json``              | sguide learner: its generation (starts) and newest broadcast step |
| ``replay/checkpoint.safetensors``      | the replay table's owner            |
| ``train/checkpoint.safetensors``       | sguide train only: its actor's RNG, noise, guidance — for an exact resume |
| ``policy.safetensors``                 | the newest DDPG policy              |
| ``policy_best.safetensors``            | the best DDPG-alone evaluation      |
| ``metrics.csv``, ``eval.csv``          | per-episode rows, evaluations       |
| ``viz/*.rrd``                          | the Rerun recording, files per process |
| ``outbox/actor-<id>-<incarnation>/``   | sguide actor: its sent chunks until the replay acknowledges them |
| ``books/actor-<id>-<incarnation>.json``| sguide actor: what it has sent (services/books.py) |
| ``logs/``, ``supervisord.conf``        | sguide up                           |
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunDir:
    root: Path

    @property
    def learner_checkpoint(self) -> Path:
        return self.root / "learner" / "checkpoint.safetensors"

    @property
    def learner_progress(self) -> Path:
        return self.root / "learner" / "progress.json"

    @property
    def replay_checkpoint(self) -> Path:
        return self.root / "replay" / "checkpoint.safetensors"

    @property
    def trainer_checkpoint(self) -> Path:
        return self.root / "train" / "checkpoint.safetensors"

    @property
    def policy(self) -> Path:
        return self.root / "policy.safetensors"

    @property
    def policy_best(self) -> Path:
        return self.root / "policy_best.safetensors"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def evals(self) -> Path:
        return self.root / "eval.csv"

    @property
    def viz(self) -> Path:
        return self.root / "viz"

    @property
    def outbox(self) -> Path:
        return self.root / "outbox"
