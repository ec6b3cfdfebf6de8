"""Rank-based prioritized replay (Schaul et al. 2015, §3.3): p_i = 1/rank(i),
P(i) = p_i^α / Σ_k p_k^α.

The ranking is a binary max-heap over the priorities, read as an approximately sorted
array: heap position k counts as rank k + 1, as in Schaul's implementation. The maximum
is always at rank 1 and a raised priority sifts up at once, so "a priority update moves
the item in rank" holds immediately at the top and approximately below it (an item sits
at the heap level its priority earns, not at its exact rank). Every `resort_every`
priority-changing calls (insert or update_priorities) the array is re-sorted exactly;
the re-sort merges the items changed since the last sort into the unchanged, still
sorted rest (see `kernels.heap_resort`), so it costs one pass, not a full sort.

Sampling inverts the exact CDF of rank^-α over the current size (a prefix-sum table
computed once for the capacity), one draw per equal-mass segment.
"""

from __future__ import annotations

import numpy as np

from sguide.services.replay import kernels
from sguide.services.replay.base import FLOAT32_MAX, ReplayTable


class RankTable(ReplayTable):
    """Rank-based prioritized replay; priorities are kept as float32."""

    kind = "rank"
    _priority_limit = FLOAT32_MAX

    def __init__(
        self,
        capacity: int,
        obs_dim: int | None = None,
        *,
        alpha: float = 0.7,
        beta0: float = 0.5,
        beta_steps: int = 100_000,
        resort_every: int = 1000,
        obs_dtype: str = "float32",
    ) -> None:
        super().__init__(capacity, obs_dim, beta0, beta_steps, obs_dtype)
        if not alpha >= 0.0:
            raise ValueError(f"replay alpha must be >= 0, got {alpha!r}")
        if int(resort_every) <= 0:
            raise ValueError(f"replay resort_every must be > 0, got {resort_every!r}")
        if self.capacity >= 2**31:
            raise ValueError(f"rank table capacity must be < 2**31, got {self.capacity}")
        cap = self.capacity
        self.alpha = float(alpha)
        self.resort_every = int(resort_every)
        self.changes_since_sort = 0  # priority-changing calls since the last re-sort
        self.heap_size = 0  # equals len(self) between calls
        self.heap_pri = np.zeros(cap, dtype=np.float32)
        self.heap_slot = np.zeros(cap, dtype=np.int32)
        self.slot_pos = np.full(cap, -1, dtype=np.int32)
        # The order at the last re-sort, and the slots changed since.
        self.snap_size = 0
        self.snap_pri = np.zeros(cap, dtype=np.float32)
        self.snap_slot = np.zeros(cap, dtype=np.int32)
        self.n_dirty = 0
        self.dirty = np.zeros(cap, dtype=np.uint8)
        self.dirty_list = np.zeros(cap, dtype=np.int32)
        # cum_mass[k] = Σ_{r<=k} r^-α: the unnormalised rank CDF for every table size.
        self.cum_mass = np.zeros(cap + 1)
        np.cumsum(np.arange(1, cap + 1, dtype=np.float64) ** -self.alpha, out=self.cum_mass[1:])

    def resort(self) -> None:
        """Sort the heap array exactly by descending priority (it stays a valid heap)."""
        self.snap_size = kernels.heap_resort(
            self.heap_pri,
            self.heap_slot,
            self.slot_pos,
            self.heap_size,
            self.snap_pri,
            self.snap_slot,
            self.snap_size,
            self.dirty,
            self.dirty_list,
            self.n_dirty,
        )
        self.n_dirty = 0
        self.changes_since_sort = 0

    def _set(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        self.heap_size, self.n_dirty = kernels.heap_set(
            self.heap_pri,
            self.heap_slot,
            self.slot_pos,
            self.heap_size,
            slots,
            priorities,  # cast to the heap's int32/float32 inside
            self.dirty,
            self.dirty_list,
            self.n_dirty,
        )
        self.changes_since_sort += 1
        if self.changes_since_sort >= self.resort_every:
            self.resort()

    def _get(self, slots: np.ndarray) -> np.ndarray:
        return self.heap_pri[self.slot_pos[slots]].astype(np.float64)

    def _max_priority(self) -> float:
        return float(self.heap_pri[0])

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        slots = np.empty(batch_size, dtype=np.int64)
        probs = np.empty(batch_size)
        kernels.rank_draw(
            self.cum_mass,
            self.heap_size,
            self.alpha,
            rng.random(batch_size),
            self.heap_slot,
            slots,
            probs,
        )
        return slots, probs

    def _priority_state(self) -> dict[str, np.ndarray]:
        n = self.heap_size
        return {
            "rank.heap_pri": self.heap_pri[:n].copy(),
            "rank.heap_slot": self.heap_slot[:n].copy(),
            "rank.snap_pri": self.snap_pri[: self.snap_size].copy(),
            "rank.snap_slot": self.snap_slot[: self.snap_size].copy(),
            "rank.dirty_list": self.dirty_list[: self.n_dirty].copy(),
            "rank.changes_since_sort": np.array([self.changes_since_sort], dtype=np.int64),
        }

    def _parse_priority_state(self, state: dict[str, np.ndarray], size: int) -> dict:
        parsed = {
            "heap_pri": np.asarray(state["rank.heap_pri"], dtype=np.float32),
            "heap_slot": np.asarray(state["rank.heap_slot"], dtype=np.int64),
            "snap_pri": np.asarray(state["rank.snap_pri"], dtype=np.float32),
            "snap_slot": np.asarray(state["rank.snap_slot"], dtype=np.int64),
            "dirty_list": np.asarray(state["rank.dirty_list"], dtype=np.int64),
            "changes_since_sort": int(np.asarray(state["rank.changes_since_sort"]).reshape(1)[0]),
        }
        _check_rank_state(size, **{k: v for k, v in parsed.items() if k != "changes_since_sort"})
        return parsed

    def _apply_priority_state(self, parsed: dict) -> None:
        n = parsed["heap_slot"].shape[0]
        for arr in (self.heap_pri, self.heap_slot, self.snap_pri, self.snap_slot, self.dirty):
            arr[:] = 0
        self.slot_pos[:] = -1
        self.heap_pri[:n] = parsed["heap_pri"]
        self.heap_slot[:n] = parsed["heap_slot"]
        self.slot_pos[parsed["heap_slot"]] = np.arange(n, dtype=np.int32)
        self.heap_size = n
        self.snap_size = parsed["snap_slot"].shape[0]
        self.snap_pri[: self.snap_size] = parsed["snap_pri"]
        self.snap_slot[: self.snap_size] = parsed["snap_slot"]
        self.n_dirty = parsed["dirty_list"].shape[0]
        self.dirty_list[: self.n_dirty] = parsed["dirty_list"]
        self.dirty[parsed["dirty_list"]] = 1
        self.changes_since_sort = parsed["changes_since_sort"]


def _check_rank_state(n, heap_pri, heap_slot, snap_pri, snap_slot, dirty_list) -> None:
    """ValueError unless the saved heap and snapshot describe the n stored slots."""

    def fail(what: str) -> None:
        raise ValueError(f"replay state: rank table {what}")

    if heap_pri.shape != (n,) or heap_slot.shape != (n,):
        fail(f"heap has shapes {heap_pri.shape}, {heap_slot.shape}; expected ({n},)")
    if n and not np.array_equal(np.sort(heap_slot), np.arange(n)):
        fail("heap slots are not a permutation of the stored slots")
    if n > 1 and not (heap_pri[(np.arange(1, n) - 1) // 2] >= heap_pri[1:]).all():
        fail("heap priorities violate the heap order")
    if not (np.isfinite(heap_pri).all() and (heap_pri >= 0).all()):
        fail("heap priorities must be finite and >= 0")
    if snap_pri.shape != snap_slot.shape or snap_slot.shape[0] > n:
        fail("snapshot shapes are inconsistent")
    covered = np.zeros(n, dtype=np.int64)
    for part in (snap_slot, dirty_list):
        if part.size and (part.min() < 0 or part.max() >= n or np.unique(part).size != part.size):
            fail("snapshot or dirty slots are out of range or repeated")
        np.add.at(covered, part, 1)
    if not (covered >= 1).all():
        fail("snapshot and dirty slots do not cover every stored slot")
