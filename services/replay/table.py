"""Replay tables (Schaul et al. 2015, "Prioritized Experience Replay").

Three tables behind the `common.interfaces.Table` protocol, chosen by `make_table`:

- `RankTable` (default): p_i = 1 / rank(i), P(i) = p_i^α / Σ_k p_k^α. The ranking is a
  binary max-heap over the priorities, read as an approximately sorted array (heap
  position k = rank k + 1, as in Schaul's implementation): the maximum is always rank 1,
  an item whose priority rises sifts up at once, and the whole array is re-sorted
  exactly every `resort_every` priority-changing calls.
- `ProportionalTable`: P(i) = (p_i + ε)^α / Σ_k (p_k + ε)^α over a sum tree.
- `UniformTable`: P(i) = 1/N; priorities are validated and kept but not used.

Common behaviour:

- Priorities passed in are raw (e.g. |TD error| or the actor's estimate); the table
  applies α. `insert(batch, None)` gives new transitions the current maximum priority
  (1.0 in an empty table), so each is likely to be replayed soon.
- Sampling is stratified: the probability mass is cut into `batch_size` equal segments
  and one transition is drawn from each (by inverse CDF within the segment, so every
  draw has marginal probability P(i)). Draws are with replacement across segments.
- Importance weights: w_i = (N·P(i))^(−β), divided by the largest weight in the batch,
  as float32 (the batch's largest weight is 1).
- β: `sample(..., beta=None)` uses the table's schedule, β = β0 + (1 − β0)·t/beta_steps
  capped at 1, where t counts `sample` calls so far (one per learner update); pass
  `beta=` to override for one call. The count is part of `state_dict`.
- FIFO eviction at capacity. Each slot carries an insertion key (a counter over all
  transitions ever inserted); `update_priorities` skips entries whose key no longer
  matches (the slot was overwritten), counts them in `stale_updates`, and returns how
  many it applied. NaN, inf or negative priorities raise ValueError before anything
  changes.
- `state_dict()` holds plain numpy arrays only (safetensors can save it);
  `load_state_dict` restores a table of the same kind and capacity so that the same rng
  gives the same future samples (a bad state raises ValueError and changes nothing).
- `priorities(indices)` reads stored raw priorities; `max_priority`, `beta`, `capacity`,
  `stale_updates` and `samples_drawn` are there for metrics.
- Not thread-safe: the owner (the replay service, or `sguide train`) serialises calls.
- Inner loops are numba-compiled (`services.replay.kernels`, cached in __pycache__).
"""

from __future__ import annotations

import numpy as np

from sguide.common.config import ReplayConfig, choices_of
from sguide.common.interfaces import Table
from sguide.services.replay.base import ReplayTable, check_priorities, strata
from sguide.services.replay.proportional import ProportionalTable
from sguide.services.replay.rank import RankTable

__all__ = [
    "ProportionalTable",
    "RankTable",
    "ReplayTable",
    "UniformTable",
    "check_priorities",
    "make_table",
]


class UniformTable(ReplayTable):
    """Uniform replay. Priorities are validated and stored (for `priorities()`), never used;
    `max_priority` is the largest ever given."""

    kind = "uniform"

    def __init__(
        self, capacity: int, obs_dim: int | None = None, *, obs_dtype: str = "float32"
    ) -> None:
        super().__init__(capacity, obs_dim, beta0=1.0, beta_steps=1, obs_dtype=obs_dtype)
        self.raw = np.zeros(self.capacity)
        self.max_seen = 1.0

    def _set(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        self.raw[slots] = priorities
        if priorities.size:
            self.max_seen = max(self.max_seen, float(priorities.max()))

    def _get(self, slots: np.ndarray) -> np.ndarray:
        return self.raw[slots]

    def _max_priority(self) -> float:
        return self.max_seen

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        n = self.store.size
        # strata() over [0, n) keeps the draw stratified like the other tables.
        slots = np.minimum(strata(batch_size, n, rng).astype(np.int64), n - 1)
        return slots, np.full(batch_size, 1.0 / n)

    def _priority_state(self) -> dict[str, np.ndarray]:
        return {
            "uniform.priorities": self.raw[: self.store.size].copy(),
            "uniform.max_seen": np.array([self.max_seen]),
        }

    def _parse_priority_state(self, state: dict[str, np.ndarray], size: int) -> dict:
        p = np.asarray(state["uniform.priorities"], dtype=np.float64)
        if p.shape != (size,):
            raise ValueError(
                f"replay state: uniform.priorities has shape {p.shape}, expected ({size},)"
            )
        check_priorities(p, size, "replay state")
        return {
            "priorities": p,
            "max_seen": float(np.asarray(state["uniform.max_seen"]).reshape(1)[0]),
        }

    def _apply_priority_state(self, parsed: dict) -> None:
        n = parsed["priorities"].shape[0]
        self.raw[:] = 0
        self.raw[:n] = parsed["priorities"]
        self.max_seen = parsed["max_seen"]


def obs_storage_dtype(cfg: ReplayConfig, sensor: str) -> str:
    """The precision the table keeps observations in: `replay.obs_dtype`, where "auto" is
    float16 for depth images and float32 for laser scans."""
    if cfg.obs_dtype != "auto":
        return cfg.obs_dtype
    return "float16" if sensor == "depth" else "float32"


def make_table(cfg: ReplayConfig, obs_dim: int, sensor: str = "laser") -> Table:
    """The table `cfg.kind` names, sized and parameterised from `cfg`, for observations of
    `obs_dim` from a `sensor` ("laser" or "depth") world."""
    obs_dtype = obs_storage_dtype(cfg, sensor)
    if cfg.kind == "rank":
        return RankTable(
            cfg.capacity,
            obs_dim,
            alpha=cfg.alpha,
            beta0=cfg.beta0,
            beta_steps=cfg.beta_steps,
            resort_every=cfg.resort_every,
            obs_dtype=obs_dtype,
        )
    if cfg.kind == "proportional":
        return ProportionalTable(
            cfg.capacity,
            obs_dim,
            alpha=cfg.alpha_proportional,
            beta0=cfg.beta0_proportional,
            beta_steps=cfg.beta_steps,
            eps=cfg.eps,
            priority_clip=cfg.priority_clip,
            obs_dtype=obs_dtype,
        )
    if cfg.kind == "uniform":
        return UniformTable(cfg.capacity, obs_dim, obs_dtype=obs_dtype)
    known = ", ".join(choices_of(ReplayConfig, "kind"))
    raise ValueError(f"replay.kind = {cfg.kind!r} is not one of {known}")
