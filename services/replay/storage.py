"""Fixed-capacity FIFO ring of transitions, with a per-slot insertion key.

The key is a counter that grows with every transition ever inserted; a slot's key
changes when the slot is overwritten, which is how a priority update computed for an
evicted transition is recognised and ignored (`live`).
"""

from __future__ import annotations

import numpy as np

from sguide.common.types import TransitionBatch

# Per-transition fields: name -> (dtype handed out, trailing shape; None stands for the
# obs dim). All are kept as float32 columns of one row per slot (controller indices are
# small integers, exact in float32), so a sampled transition is one contiguous row:
# one cache/TLB miss per sample instead of one per field.
FIELDS: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "obs": (np.float32, (None,)),
    "action": (np.float32, (2,)),
    "reward": (np.float32, ()),
    "next_obs": (np.float32, (None,)),
    "done": (np.float32, ()),
    "controller": (np.int8, ()),
}


def _columns(obs_dim: int) -> dict[str, slice]:
    """Where each field lives in a row."""
    d = obs_dim
    return {
        "obs": slice(0, d),
        "next_obs": slice(d, 2 * d),
        "action": slice(2 * d, 2 * d + 2),
        "reward": slice(2 * d + 2, 2 * d + 3),
        "done": slice(2 * d + 3, 2 * d + 4),
        "controller": slice(2 * d + 4, 2 * d + 5),
    }


class TransitionStore:
    """Ring buffer of transition rows; the obs dim is given or taken from the first insert."""

    def __init__(self, capacity: int, obs_dim: int | None = None) -> None:
        if int(capacity) <= 0:
            raise ValueError(f"replay capacity must be > 0, got {capacity!r}")
        if obs_dim is not None and int(obs_dim) <= 0:
            raise ValueError(f"replay obs_dim must be > 0, got {obs_dim!r}")
        self.capacity = int(capacity)
        self.obs_dim: int | None = None
        self.size = 0  # filled slots
        self.next_slot = 0  # where the next transition goes (oldest slot once full)
        self.next_key = 0  # key of the next transition inserted
        self.keys = np.full(self.capacity, -1, dtype=np.int64)  # -1: never filled
        self.rows = np.zeros((self.capacity, 0), dtype=np.float32)
        self.columns: dict[str, slice] = {}
        if obs_dim is not None:
            self._allocate(int(obs_dim))

    def _allocate(self, obs_dim: int) -> None:
        self.obs_dim = obs_dim
        self.columns = _columns(obs_dim)
        self.rows = np.zeros((self.capacity, 2 * obs_dim + 5), dtype=np.float32)

    def field(self, name: str, slots: np.ndarray | slice = slice(None)) -> np.ndarray:
        """One field of the given slots, as its own contiguous array of its dtype."""
        dtype, shape = FIELDS[name]
        values = self.rows[slots, self.columns[name]]
        return np.ascontiguousarray(values if shape else values[:, 0], dtype=dtype)

    def check(self, batch: TransitionBatch) -> int:
        """Validate shapes against the table; return the number of transitions."""
        if not isinstance(batch, TransitionBatch):
            raise TypeError(f"replay insert expects a TransitionBatch, got {type(batch).__name__}")
        n = int(np.shape(batch.reward)[0]) if np.ndim(batch.reward) == 1 else -1
        if n < 0:
            raise ValueError(
                f"replay insert: reward must be 1-D [N], got shape {np.shape(batch.reward)}"
            )
        obs_dim = self.obs_dim if self.obs_dim is not None else int(np.shape(batch.obs)[-1])
        for name, (_, shape) in FIELDS.items():
            want = (n, *(obs_dim if d is None else d for d in shape))
            got = np.shape(getattr(batch, name))
            if got != want:
                raise ValueError(f"replay insert: {name} has shape {got}, expected {want}")
        return n

    def write(self, batch: TransitionBatch) -> np.ndarray:
        """Append `batch` (already checked) FIFO; return the slots written (int64)."""
        n = batch.size
        if self.obs_dim is None:
            self._allocate(int(np.shape(batch.obs)[-1]))
        skip = max(
            0, n - self.capacity
        )  # more than capacity: the first ones would be evicted at once
        self.next_slot = (self.next_slot + skip) % self.capacity
        self.next_key += skip
        n -= skip
        slots = (self.next_slot + np.arange(n, dtype=np.int64)) % self.capacity
        rows = np.empty((n, self.rows.shape[1]), dtype=np.float32)
        for name, cols in self.columns.items():
            rows[:, cols] = np.asarray(getattr(batch, name))[skip:].reshape(n, -1)
        self.rows[slots] = rows
        self.keys[slots] = self.next_key + np.arange(n, dtype=np.int64)
        self.next_key += n
        self.next_slot = (self.next_slot + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        return slots

    def gather(self, slots: np.ndarray) -> TransitionBatch:
        rows = self.rows[slots]  # the only random access: one row per transition
        fields = {}
        for name, (dtype, shape) in FIELDS.items():
            values = rows[:, self.columns[name]]
            fields[name] = np.ascontiguousarray(values if shape else values[:, 0], dtype=dtype)
        return TransitionBatch(**fields)

    def live(self, indices: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Mask of (index, key) pairs whose slot still holds that transition."""
        if indices.shape != keys.shape or indices.ndim != 1:
            raise ValueError(
                f"update_priorities: indices {indices.shape} and keys {keys.shape} must be equal 1-D shapes"
            )
        if indices.size and (indices.min() < 0 or indices.max() >= self.capacity):
            raise ValueError(
                f"update_priorities: indices must be in [0, {self.capacity}), got {indices.min()}..{indices.max()}"
            )
        return self.keys[indices] == keys

    # ------------------------------------------------------------------ checkpoint

    def state_dict(self) -> dict[str, np.ndarray]:
        n = self.size
        state = {f"store.{name}": self.field(name, slice(0, n)) for name in self.columns}
        state["store.keys"] = self.keys[:n].copy()
        state["store.counters"] = np.array(
            [
                self.capacity,
                -1 if self.obs_dim is None else self.obs_dim,
                n,
                self.next_slot,
                self.next_key,
            ],
            dtype=np.int64,
        )
        return state

    def parse_state(self, state: dict[str, np.ndarray]) -> dict:
        """Check `state_dict()` output against this store; no side effects."""
        capacity, obs_dim, n, next_slot, next_key = (
            int(v) for v in np.asarray(state["store.counters"]).reshape(5)
        )
        if capacity != self.capacity:
            raise ValueError(f"replay state has capacity {capacity}, this table {self.capacity}")
        if obs_dim > 0 and self.obs_dim is not None and obs_dim != self.obs_dim:
            raise ValueError(f"replay state has obs_dim {obs_dim}, this table {self.obs_dim}")
        if (
            not 0 <= n <= capacity
            or not 0 <= next_slot < capacity
            or next_key < n
            or (obs_dim <= 0 and n)
        ):
            raise ValueError(
                f"replay state counters out of range: size {n}, next slot {next_slot}, next key {next_key}"
            )
        keys = np.asarray(state["store.keys"], dtype=np.int64)
        if keys.shape != (n,):
            raise ValueError(f"replay state: store.keys has shape {keys.shape}, expected ({n},)")
        fields = {}
        if obs_dim > 0:
            for name, (_, shape) in FIELDS.items():
                src = np.asarray(state[f"store.{name}"])
                want = (n, *(obs_dim if d is None else d for d in shape))
                if src.shape != want:
                    raise ValueError(
                        f"replay state: store.{name} has shape {src.shape}, expected {want}"
                    )
                fields[name] = src
        return {
            "obs_dim": obs_dim,
            "size": n,
            "next_slot": next_slot,
            "next_key": next_key,
            "keys": keys,
            "fields": fields,
        }

    def apply_state(self, parsed: dict) -> None:
        """Replace the contents with a `parse_state` result."""
        n = parsed["size"]
        if parsed["fields"]:
            if self.obs_dim is None:
                self._allocate(parsed["obs_dim"])
            self.rows[:] = 0
            for name, values in parsed["fields"].items():
                self.rows[:n, self.columns[name]] = values.reshape(n, -1)
        self.keys[:] = -1
        self.keys[:n] = parsed["keys"]
        self.size, self.next_slot, self.next_key = n, parsed["next_slot"], parsed["next_key"]
