"""The actor's outbox: sent chunks kept until the replay says they are durable.

Zero loss across restarts: a chunk leaves the outbox only when the replay's limiter
message lists it as durable (``durable["<actor>-<incarnation>"]`` = the seq below which
every chunk of this actor process is in the replay's synced log or a checkpoint). The
actor sends what is still in the outbox again

- when the replay's ``epoch`` changes (the replay restarted and restored its log, which
  may lack the newest chunks), and
- when a chunk is still unacknowledged `resend_after_s` after it was sent (acks come
  within a log sync, a fraction of a second: a router restart dropped it in flight, and
  the replay's durable point waits at the gap it left).

The replay drops repeats by (actor, incarnation, seq), so a chunk is stored once. A full
outbox pauses the actor (`full`): nothing is ever dropped. Pure logic, no bus: the sink
(transport.py) does the sending.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

from sguide.common.transport import messages as m


@dataclass
class Sent:
    payload: bytes  # the encoded TransitionChunk, sent again as it was
    at: float  # monotonic time it was last sent


class Outbox:
    """Chunks by seq, oldest first, with the resend decisions."""

    def __init__(self, actor_id: int, incarnation: int, capacity: int, resend_after_s: float):
        self.key = f"{actor_id}-{incarnation}"
        self.capacity, self.resend_after_s = int(capacity), float(resend_after_s)
        self.chunks: OrderedDict[int, Sent] = OrderedDict()
        self.epoch: int | None = None  # of the replay that sent the newest limiter message
        self.resent = 0  # chunks sent again, in all

    def __len__(self) -> int:
        return len(self.chunks)

    @property
    def full(self) -> bool:
        return len(self.chunks) >= self.capacity

    def add(self, seq: int, payload: bytes, now: float) -> None:
        self.chunks[seq] = Sent(payload, now)

    def take(self, msg: m.LimiterMessage, now: float) -> list[bytes]:
        """Apply a limiter message; returns the payloads to send again (oldest first)."""
        durable = msg.durable.get(self.key)
        if durable is not None:
            while self.chunks and next(iter(self.chunks)) < durable:
                self.chunks.popitem(last=False)
        restarted = self.epoch is not None and msg.epoch != self.epoch
        self.epoch = msg.epoch
        due = now - self.resend_after_s
        again = [s for s in self.chunks.values() if restarted or s.at <= due]
        for s in again:
            s.at = now
        self.resent += len(again)
        return [s.payload for s in again]
