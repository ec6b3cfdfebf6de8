"""Fixed-capacity FIFO ring of transitions, with a per-slot insertion key.

The key is a counter that grows with every transition ever inserted; a slot's key
changes when the slot is overwritten, which is how a priority update computed for an
evicted transition is recognised and ignored (`live`).
"""

from __future__ import annotations

import numpy as np

from sguide.common import tensorfile
from sguide.common.types import TransitionBatch

# Per-transition fields: name -> (dtype handed out, trailing shape; None stands for the
# obs dim). A slot is one packed record of all of them (`record_dtype`), so a sampled
# transition is one contiguous row: one cache/TLB miss per sample instead of one per field.
FIELDS: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "obs": (np.float32, (None,)),
    "action": (np.float32, (2,)),
    "reward": (np.float32, ()),
    "next_obs": (np.float32, (None,)),
    "done": (np.float32, ()),
    "discount": (np.float32, ()),
    "controller": (np.int8, ()),
}
OBS_FIELDS = ("obs", "next_obs")
# The precisions observations may be stored in (replay.obs_dtype). float16 halves a depth
# world's table (100k transitions of 3 x 60 x 80 frames: 11.5 GB in float32); its step is
# 2^-11 relative, ~1 mm of a 5 m depth range.
OBS_DTYPES = {"float32": np.dtype(np.float32), "float16": np.dtype(np.float16)}


def record_dtype(obs_dim: int, obs_dtype: np.dtype) -> np.dtype:
    """One slot: every field in its stored dtype, packed."""
    return np.dtype(
        [
            (
                name,
                obs_dtype if name in OBS_FIELDS else dtype,
                tuple(obs_dim if d is None else d for d in shape),
            )
            for name, (dtype, shape) in FIELDS.items()
        ]
    )


class TransitionStore:
    """Ring buffer of transition records; the obs dim is given or taken from the first
    insert; observations are stored in `obs_dtype` (float32 or float16)."""

    def __init__(
        self, capacity: int, obs_dim: int | None = None, obs_dtype: str = "float32"
    ) -> None:
        if int(capacity) <= 0:
            raise ValueError(f"replay capacity must be > 0, got {capacity!r}")
        if obs_dim is not None and int(obs_dim) <= 0:
            raise ValueError(f"replay obs_dim must be > 0, got {obs_dim!r}")
        if obs_dtype not in OBS_DTYPES:
            raise ValueError(
                f"replay obs_dtype must be one of {sorted(OBS_DTYPES)}, got {obs_dtype!r}"
            )
        self.capacity = int(capacity)
        self.obs_dtype = OBS_DTYPES[obs_dtype]
        self.obs_dim: int | None = None
        self.size = 0  # filled slots
        self.next_slot = 0  # where the next transition goes (oldest slot once full)
        self.next_key = 0  # key of the next transition inserted
        self.keys = np.full(self.capacity, -1, dtype=np.int64)  # -1: never filled
        self.rows = np.zeros(self.capacity, dtype=record_dtype(0, self.obs_dtype))
        if obs_dim is not None:
            self._allocate(int(obs_dim))

    def _allocate(self, obs_dim: int) -> None:
        self.obs_dim = obs_dim
        self.rows = np.zeros(self.capacity, dtype=record_dtype(obs_dim, self.obs_dtype))

    def field(self, name: str, slots: np.ndarray | slice = slice(None)) -> np.ndarray:
        """One field of the given slots, as its own contiguous array of its dtype."""
        return np.ascontiguousarray(self.rows[name][slots], dtype=FIELDS[name][0])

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
        for name in OBS_FIELDS:
            self._check_fits(np.asarray(getattr(batch, name)), f"replay insert: {name}")
        return n

    def _check_fits(self, values: np.ndarray, where: str) -> None:
        """Refuse finite values beyond what the stored obs dtype holds (float16: 65504)."""
        top = float(np.finfo(self.obs_dtype).max)
        if values.dtype.kind != "f" or np.finfo(values.dtype).max <= top:
            return
        step = max(1, tensorfile.CHUNK_BYTES // max(1, values[:1].nbytes))
        for i in range(0, values.shape[0], step):
            part = np.abs(values[i : i + step])
            if np.any(np.isfinite(part) & (part > top)):
                raise ValueError(
                    f"{where} holds |values| above {top:g}, which this table's "
                    f"{self.obs_dtype} observations (replay.obs_dtype) cannot keep"
                )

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
        rows = np.empty(n, dtype=self.rows.dtype)
        for name in FIELDS:
            rows[name] = np.asarray(getattr(batch, name))[skip:].reshape(rows[name].shape)
        self.rows[slots] = rows
        self.keys[slots] = self.next_key + np.arange(n, dtype=np.int64)
        self.next_key += n
        self.next_slot = (self.next_slot + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        return slots

    def gather(self, slots: np.ndarray) -> TransitionBatch:
        rows = self.rows[slots]  # the only random access: one record per transition
        return TransitionBatch(
            **{
                name: np.ascontiguousarray(rows[name], dtype=dtype)
                for name, (dtype, _) in FIELDS.items()
            }
        )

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
        """The filled slots per field, as views of the table (a checkpoint streams them out;
        observations in the stored dtype), plus the keys and counters."""
        n = self.size
        state = {f"store.{name}": self.rows[name][:n] for name in FIELDS}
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
                if name in OBS_FIELDS:
                    self._check_fits(src, f"replay state: store.{name}")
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
        """Replace the contents with a `parse_state` result (observations of either
        precision are converted to this table's)."""
        n = parsed["size"]
        if parsed["fields"]:
            self._allocate(parsed["obs_dim"])  # a zeroed table (parse_state checked the dim)
            step = max(1, tensorfile.CHUNK_BYTES // self.rows.dtype.itemsize)  # bounded temporaries
            for name, values in parsed["fields"].items():
                column = self.rows[name]
                for i in range(0, n, step):
                    end = min(i + step, n)
                    column[i:end] = values[i:end].reshape(column[i:end].shape)
        self.keys[:] = -1
        self.keys[:n] = parsed["keys"]
        self.size, self.next_slot, self.next_key = n, parsed["next_slot"], parsed["next_key"]
