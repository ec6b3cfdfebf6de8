"""Proportional prioritized replay (Schaul et al. 2015, §3.3): P(i) ∝ (p_i + ε)^α,
sampled from a sum tree; a max tree beside it gives the current maximum priority. With a
`priority_clip` c > 0, P(i) ∝ min(p_i + ε, c)^α: the authors' PrioritizedBuffer.py:108-110
(c = 1)."""

from __future__ import annotations

import numpy as np

from sguide.services.replay import kernels
from sguide.services.replay.base import ReplayTable, check_priorities, strata


class ProportionalTable(ReplayTable):
    """Sum-tree prioritized replay; see `services.replay.table` for the shared behaviour."""

    kind = "proportional"

    def __init__(
        self,
        capacity: int,
        obs_dim: int | None = None,
        *,
        alpha: float = 0.6,
        beta0: float = 0.4,
        beta_steps: int = 100_000,
        eps: float = 1e-6,
        priority_clip: float = 0.0,
        obs_dtype: str = "float32",
    ) -> None:
        super().__init__(capacity, obs_dim, beta0, beta_steps, obs_dtype)
        if not alpha >= 0.0:
            raise ValueError(f"replay alpha must be >= 0, got {alpha!r}")
        if not eps >= 0.0:
            raise ValueError(f"replay eps must be >= 0, got {eps!r}")
        if not priority_clip >= 0.0:
            raise ValueError(f"replay priority_clip must be >= 0, got {priority_clip!r}")
        self.alpha = float(alpha)
        self.eps = float(eps)
        self.priority_clip = float(priority_clip)
        self.leaf0 = 1 << max(
            0, (self.capacity - 1).bit_length()
        )  # leaves: [leaf0, leaf0 + capacity)
        self.tree_sum = np.zeros(2 * self.leaf0)  # of (p + eps)^alpha
        self.tree_max = np.zeros(2 * self.leaf0)  # of the raw p

    def _mass(self, priorities: np.ndarray) -> np.ndarray:
        """The sampling mass of raw priorities: (p + ε)^α, clipped first where asked."""
        shifted = priorities + self.eps
        if self.priority_clip > 0.0:
            shifted = np.minimum(shifted, self.priority_clip)
        return shifted**self.alpha

    def _set(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        mass = self._mass(priorities)
        kernels.tree_set(self.tree_sum, self.tree_max, self.leaf0, slots, mass, priorities)

    def _get(self, slots: np.ndarray) -> np.ndarray:
        return self.tree_max[self.leaf0 + slots]

    def _max_priority(self) -> float:
        return float(self.tree_max[1])

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        total = self.tree_sum[1]
        slots = np.empty(batch_size, dtype=np.int64)
        kernels.tree_find(
            self.tree_sum, self.leaf0, strata(batch_size, total, rng), self.store.size, slots
        )
        return slots, self.tree_sum[self.leaf0 + slots] / total

    def _priority_state(self) -> dict[str, np.ndarray]:
        n = self.store.size
        return {"proportional.priorities": self.tree_max[self.leaf0 : self.leaf0 + n].copy()}

    def _parse_priority_state(self, state: dict[str, np.ndarray], size: int) -> dict:
        p = np.asarray(state["proportional.priorities"], dtype=np.float64)
        if p.shape != (size,):
            raise ValueError(
                f"replay state: proportional.priorities has shape {p.shape}, expected ({size},)"
            )
        check_priorities(p, size, "replay state")
        return {"priorities": p}

    def _apply_priority_state(self, parsed: dict) -> None:
        p = parsed["priorities"]
        n = p.shape[0]
        self.tree_sum[:] = 0
        self.tree_max[:] = 0
        self.tree_sum[self.leaf0 : self.leaf0 + n] = self._mass(p)
        self.tree_max[self.leaf0 : self.leaf0 + n] = p
        # Rebuild level by level; each node is the sum of its children as after updates,
        # so the restored tree is bit-identical to the saved one.
        lo = self.leaf0 // 2
        while lo >= 1:
            left = slice(2 * lo, 4 * lo, 2)
            right = slice(2 * lo + 1, 4 * lo, 2)
            self.tree_sum[lo : 2 * lo] = self.tree_sum[left] + self.tree_sum[right]
            self.tree_max[lo : 2 * lo] = np.maximum(self.tree_max[left], self.tree_max[right])
            lo //= 2
