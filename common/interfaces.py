"""Role interfaces (cf. Acme acme/core.py). Zenoh is one implementation behind them;
in-process implementations make `sguide train` and the tests run in one process.

The observation sources are here too, below the roles: the actor steps an `ActorSource`
whoever provides it (the sim, a robot: services/sources.py, which also picks one; a
recording, services/load_actor.py).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from sguide.common.obs import ObsLayout
from sguide.common.types import SampledBatch, SwitchEpisode, TransitionBatch

Weights = dict[str, np.ndarray]


@runtime_checkable
class TransitionSink(Protocol):
    """Where an actor puts its experience. Must never block the actor for long."""

    def add_transitions(self, batch: TransitionBatch, version: int) -> None: ...

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None: ...


class DroppedExperience:
    """A TransitionSink that keeps nothing, only counts (a deployed robot, a benchmark
    that measures the actor and not replay)."""

    transitions = 0

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        self.transitions += len(batch.reward)

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None:
        pass


@runtime_checkable
class WeightSource(Protocol):
    """Where an actor gets policy weights. `poll` never blocks: the newest weights if a
    version newer than `have` exists, else None."""

    def poll(self, have: int) -> tuple[int, Weights] | None: ...


@runtime_checkable
class Table(Protocol):
    """A replay table: the in-process object behind the replay service."""

    def __len__(self) -> int: ...

    def insert(self, batch: TransitionBatch, priorities: np.ndarray | None = None) -> None: ...

    def sample(self, batch_size: int, rng: np.random.Generator) -> SampledBatch: ...

    def update_priorities(
        self, indices: np.ndarray, keys: np.ndarray, priorities: np.ndarray
    ) -> int: ...


@runtime_checkable
class WeightSink(Protocol):
    """Where the learner puts policy weights: the other side of a WeightSource."""

    def publish(self, version: int, weights: Weights) -> None: ...


@runtime_checkable
class PrioritySink(Protocol):
    """Where the learner sends the new priorities of a sampled batch (a Table has this)."""

    def update_priorities(
        self, indices: np.ndarray, keys: np.ndarray, priorities: np.ndarray
    ) -> int | None: ...


class ObservationSource(Protocol):
    """The sim or a real robot: Gymnasium's reset/step with the env's info keys."""

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]: ...

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]: ...


@runtime_checkable
class ActorSource(ObservationSource, Protocol):
    """Observations and actions of one robot, simulated or real: the loop's
    ObservationSource (reset / step) plus what the actor service needs around it."""

    layout: ObsLayout
    world: Any  # the common.sim World, for the view; None for a real robot

    def close(self) -> None: ...
