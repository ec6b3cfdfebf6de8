"""What every replay table shares: storage, insertion keys, priority validation, the β
schedule and importance weights. The per-kind priority structure is a subclass's; see
`services.replay.table` for the behaviour all of them document."""

from __future__ import annotations

import numpy as np

from sguide.common.types import SampledBatch, TransitionBatch
from sguide.services.replay import kernels
from sguide.services.replay.storage import TransitionStore

FLOAT32_MAX = float(np.finfo(np.float32).max)
FLOAT64_MAX = float(np.finfo(np.float64).max)


def check_priorities(
    priorities: object, n: int, where: str, limit: float = FLOAT64_MAX
) -> np.ndarray:
    """`priorities` as float64 [n], or ValueError naming what is wrong with them."""
    try:
        p = np.asarray(priorities, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"{where}: priorities must be numbers, got {type(priorities).__name__}"
        ) from None
    if p.shape != (n,):
        raise ValueError(f"{where}: priorities have shape {p.shape}, expected ({n},)")
    if n and not (p.min() >= 0.0 and p.max() <= limit):  # one pass each; NaN and inf fail
        if np.isnan(p).any():
            raise ValueError(
                f"{where}: priorities contain NaN at positions {np.flatnonzero(np.isnan(p))[:8].tolist()}"
            )
        if np.isinf(p).any():
            raise ValueError(
                f"{where}: priorities contain inf at positions {np.flatnonzero(np.isinf(p))[:8].tolist()}"
            )
        if (p < 0).any():
            raise ValueError(f"{where}: priorities must be >= 0, got {float(p.min())!r}")
        kept_as = "float32" if limit == FLOAT32_MAX else "float64"
        raise ValueError(
            f"{where}: priorities must be <= {limit:g} (kept as {kept_as}), got {float(p.max())!r}"
        )
    return p


class ReplayTable:
    """Storage, keys, validation, β schedule and weights; subclasses hold the priorities."""

    kind = ""
    _priority_limit = FLOAT64_MAX

    def __init__(
        self,
        capacity: int,
        obs_dim: int | None,
        beta0: float,
        beta_steps: int,
        obs_dtype: str = "float32",
    ) -> None:
        if not 0.0 <= beta0 <= 1.0:
            raise ValueError(f"replay beta0 must be in [0, 1], got {beta0!r}")
        if int(beta_steps) <= 0:
            raise ValueError(f"replay beta_steps must be > 0, got {beta_steps!r}")
        self.store = TransitionStore(capacity, obs_dim, obs_dtype)
        self.beta0 = float(beta0)
        self.beta_steps = int(beta_steps)
        self.samples_drawn = 0  # sample() calls so far: drives the β schedule
        self.stale_updates = 0  # update_priorities entries skipped: slot overwritten since sampled

    def __len__(self) -> int:
        return self.store.size

    @property
    def capacity(self) -> int:
        return self.store.capacity

    @property
    def beta(self) -> float:
        """β the next `sample(beta=None)` uses."""
        return min(1.0, self.beta0 + (1.0 - self.beta0) * self.samples_drawn / self.beta_steps)

    @property
    def max_priority(self) -> float:
        """Priority given to transitions inserted without one."""
        return self._max_priority() if self.store.size else 1.0

    def insert(self, batch: TransitionBatch, priorities: np.ndarray | None = None) -> None:
        n = self.store.check(batch)
        if priorities is None:
            p = np.full(n, self.max_priority)
        else:
            p = check_priorities(priorities, n, "replay insert", self._priority_limit)
        if n == 0:
            return
        slots = self.store.write(batch)
        self._set(slots, p[n - slots.shape[0] :])

    def sample(
        self, batch_size: int, rng: np.random.Generator, beta: float | None = None
    ) -> SampledBatch:
        n = self.store.size
        if n == 0:
            raise ValueError("replay sample: the table is empty")
        if int(batch_size) <= 0:
            raise ValueError(f"replay sample: batch_size must be > 0, got {batch_size!r}")
        if beta is None:
            beta = self.beta
        elif not 0.0 <= beta <= 1.0:
            raise ValueError(f"replay sample: beta must be in [0, 1], got {beta!r}")
        self.samples_drawn += 1
        slots, probs = self._draw(int(batch_size), rng)
        weights = np.empty(slots.shape[0], dtype=np.float32)
        kernels.importance_weights(probs, n, float(beta), weights)
        return SampledBatch(self.store.gather(slots), slots, self.store.keys[slots], weights)

    def update_priorities(
        self, indices: np.ndarray, keys: np.ndarray, priorities: np.ndarray
    ) -> int:
        indices = np.asarray(indices, dtype=np.int64)
        keys = np.asarray(keys, dtype=np.int64)
        p = np.asarray(priorities, dtype=np.float64)
        n = indices.shape[0] if indices.ndim == 1 else -1
        if n < 0 or keys.shape != indices.shape or p.shape != indices.shape:
            raise ValueError(
                f"update_priorities: indices {indices.shape}, keys {keys.shape} and priorities {p.shape} "
                "must be equal 1-D shapes"
            )
        live = np.empty(n, dtype=np.bool_)
        applied = kernels.check_update(
            indices, keys, self.store.keys, p, self._priority_limit, live
        )
        if applied < 0:  # say exactly what was wrong
            self.store.live(indices, keys)
            check_priorities(p, n, "update_priorities", self._priority_limit)
            raise AssertionError("check_update and the validators disagree")  # pragma: no cover
        self.stale_updates += n - applied
        if applied == n:
            self._set(indices, p)
        elif applied:
            self._set(indices[live], p[live])
        return applied

    def priorities(self, indices: np.ndarray) -> np.ndarray:
        """The raw priorities (float64) stored for filled slots `indices`."""
        indices = np.asarray(indices, dtype=np.int64)
        if indices.size and (indices.min() < 0 or indices.max() >= self.store.size):
            raise ValueError(f"replay priorities: indices must be in [0, {self.store.size})")
        return self._get(indices)

    def state_dict(self) -> dict[str, np.ndarray]:
        state = self.store.state_dict()
        state["table.kind"] = np.frombuffer(self.kind.encode(), dtype=np.uint8).copy()
        state["table.counters"] = np.array([self.samples_drawn, self.stale_updates], dtype=np.int64)
        state.update(self._priority_state())
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore `state_dict()` output. Everything is checked before anything changes,
        so a bad state raises ValueError and leaves the table as it was."""
        try:
            kind = bytes(np.asarray(state["table.kind"], dtype=np.uint8)).decode(errors="replace")
            if kind != self.kind:
                raise ValueError(
                    f"replay state is of a {kind!r} table, this table is {self.kind!r}"
                )
            samples_drawn, stale_updates = (
                int(v) for v in np.asarray(state["table.counters"]).reshape(2)
            )
            store = self.store.parse_state(state)
            priority = self._parse_priority_state(state, store["size"])
        except KeyError as e:
            raise ValueError(f"replay state lacks {e}") from None
        if samples_drawn < 0 or stale_updates < 0:
            raise ValueError("replay state: negative table counters")
        self.store.apply_state(store)
        self.samples_drawn, self.stale_updates = samples_drawn, stale_updates
        self._apply_priority_state(priority)

    # ------------------------------------------------------------------ per kind
    def _set(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        raise NotImplementedError

    def _get(self, slots: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Stratified draw: (slots int64, P(slot) float64)."""
        raise NotImplementedError

    def _max_priority(self) -> float:
        raise NotImplementedError

    def _priority_state(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def _parse_priority_state(self, state: dict[str, np.ndarray], size: int) -> dict:
        """The priority part of `state`, checked against `size` stored slots; no side effects."""
        raise NotImplementedError

    def _apply_priority_state(self, parsed: dict) -> None:
        raise NotImplementedError


def strata(batch_size: int, total: float, rng: np.random.Generator) -> np.ndarray:
    """One uniform point in each of `batch_size` equal segments of [0, total)."""
    return (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
