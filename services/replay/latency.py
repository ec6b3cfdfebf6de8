"""How long a transition waits in the replay before the learner first samples it.

The table gives every inserted transition a key (an insertion id: consecutive, 0, 1, 2, ...
in the order of insertion) and hands the keys out with each sampled batch. A transition
with key k lives in the table only while it is among the last `capacity` inserted, so
per ``k % capacity`` one insertion time and one "sampled yet" flag are enough. The replay
service reports the p50 / p99 of the first samples of the last `WINDOW_S` seconds in its
stats (``insert_to_sample_p50_ms``, ``..._p99_ms``; `sguide bench scale` reads them).
"""

from __future__ import annotations

import numpy as np

from sguide.services.service_common import RecentDelays

WINDOW_S = 10.0  # seconds of first samples the percentiles are taken over


class FirstSampleClock:
    """Insertion times by key, and the delays of first samples."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self.inserted_at = np.zeros(self.capacity, dtype=np.float64)
        self.sampled = np.ones(self.capacity, dtype=bool)  # nothing inserted: nothing to time
        self.delays = RecentDelays(WINDOW_S)

    def inserted(self, end_key: int, n: int, now: float) -> None:
        """Keys end_key - n .. end_key - 1 were inserted at `now` (monotonic seconds)."""
        slots = np.arange(end_key - n, end_key) % self.capacity
        self.inserted_at[slots] = now
        self.sampled[slots] = False

    def sampled_keys(self, keys: np.ndarray, now: float) -> None:
        """A batch with these keys was sampled at `now`: time the ones sampled first now."""
        slots = np.asarray(keys, dtype=np.int64) % self.capacity
        first = np.unique(slots[~self.sampled[slots]])
        self.delays.add(now, (now - self.inserted_at[first]).tolist())
        self.sampled[first] = True

    def percentiles_ms(self, now: float) -> dict[str, float]:
        """{"insert_to_sample_p50_ms", "insert_to_sample_p99_ms"} (empty before any)."""
        return self.delays.percentiles_ms("insert_to_sample", now)
