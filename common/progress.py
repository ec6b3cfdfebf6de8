"""Progress lines for long work: to stderr, at most every `every_s` seconds."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable


class Progress:
    """`start_done`: the count already done when this process began (a resumed run), so
    the rate and the ETA count only this process's work."""

    def __init__(
        self, total: int, label: str, every_s: float = 2.0, stream=None, start_done: int = 0
    ) -> None:
        self.total, self.label, self.every_s = total, label, every_s
        self.stream = stream or sys.stderr
        self.start_done = start_done
        self.start = self._last = time.monotonic()

    def update(self, done: int, extra: str | Callable[[], str] = "") -> None:
        """A line if one is due; `extra` may be a function, then called only for a line
        (a caller's figures are not worked out on every step for a line every few seconds)."""
        now = time.monotonic()
        if now - self._last < self.every_s and done < self.total:
            return
        self._last = now
        if callable(extra):
            extra = extra()
        rate = (done - self.start_done) / max(1e-9, now - self.start)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        pct = 100.0 * done / max(1, self.total)
        print(
            f"{self.label}: {done}/{self.total} ({pct:.0f}%) {rate:.1f}/s eta {eta:.0f}s {extra}".rstrip(),
            file=self.stream,
            flush=True,
        )
