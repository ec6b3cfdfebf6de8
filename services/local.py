"""In-process implementations of the role interfaces (the Zenoh ones live in services/*)."""

from __future__ import annotations

import threading

import numpy as np

from sguide.common.interfaces import Table, Weights
from sguide.common.types import SwitchEpisode, TransitionBatch


class LatestWeights:
    """A WeightSource fed by the learner in the same process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._version = -1
        self._weights: Weights = {}

    def publish(self, version: int, weights: Weights) -> None:
        with self._lock:
            self._version, self._weights = version, weights

    def poll(self, have: int) -> tuple[int, Weights] | None:
        with self._lock:
            if self._version > have:
                return self._version, self._weights
        return None


class TableSink:
    """A TransitionSink that inserts into a local replay table and queues switch episodes."""

    def __init__(self, table: Table) -> None:
        self.table = table
        self.episodes: list[SwitchEpisode] = []
        self.inserted = 0

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        self.table.insert(batch)
        self.inserted += batch.size

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None:
        self.episodes.append(episode)

    def take_episodes(self, n: int) -> list[SwitchEpisode]:
        """The oldest `n` queued switch episodes, or none while fewer are queued (one
        switch update's worth at a time, interleaved with the DDPG updates)."""
        if len(self.episodes) < n:
            return []
        out, self.episodes = self.episodes[:n], self.episodes[n:]
        return out


def rng_state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


def set_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state
