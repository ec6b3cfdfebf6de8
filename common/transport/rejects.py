"""`Rejects`: how a service drops a bad message -- counted by reason (MessageError's
``reason``) and logged, at most once per reason every few seconds. A bad message is never
fatal (common/transport/messages.py decodes and validates; this is the receiving side).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from sguide.common.transport.codec import MessageError

T = TypeVar("T")


class Rejects:
    """Counts dropped messages by reason and logs them, at most once per `log_every_s`
    per reason (with the number suppressed since). Thread-safe; never raises."""

    def __init__(
        self,
        name: str = "messages",
        log_every_s: float = 10.0,
        logger: logging.Logger | None = None,
    ) -> None:
        self.name = name
        self.log_every_s = log_every_s
        self.logger = logger or logging.getLogger("sguide.messages")
        self._counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, reason: str, sender: str = "?", detail: str = "") -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            last = self._last_log.get(reason)
            if last is not None and now - last < self.log_every_s:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                return
            self._last_log[reason] = now
            more = self._suppressed.pop(reason, 0)
        tail = f" (+{more} more since last report)" if more else ""
        self.logger.warning(
            "%s: dropped a message from %s: %s%s", self.name, sender, detail or reason, tail
        )

    def reject(self, error: MessageError, sender: str = "?") -> None:
        self.add(error.reason, sender, str(error))

    def decode(
        self, decoder: Callable[..., T], payload: Any, sender: str = "?", **kwargs: Any
    ) -> T | None:
        """``decoder(payload, **kwargs)``, or None after counting and logging a MessageError."""
        try:
            return decoder(payload, **kwargs)
        except MessageError as e:
            self.reject(e, sender)
            return None

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)
