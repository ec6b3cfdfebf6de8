"""The replay's bookkeeping: the sample-to-insert rate limiter and per-actor chunk sequences.

`RateLimiter` counts in learner updates (after Reverb's SampleToInsertRatio; the rule is in
services/replay/service.py's module doc); `SeqTracker` decides, per actor, whether a chunk is
new and counts gaps, duplicates and restarts. Both are plain state, checkpointed by the service.
"""

from __future__ import annotations

import time
from dataclasses import asdict

from sguide.common.transport import messages as m
from sguide.services.chunklog import ActorSeqs

MAX_MISSING = 10_000  # per actor: gaps remembered (a late chunk may still fill them)


class RateLimiter:
    """Sample-to-insert ratio with an error buffer, counted in updates (see module doc)."""

    def __init__(self, ratio: float, min_size: int, error_buffer: float) -> None:
        self.ratio, self.min_size, self.error_buffer = (
            float(ratio),
            int(min_size),
            float(error_buffer),
        )
        self.inserted = 0  # transitions ever inserted
        self.sampled = 0.0  # updates ever served

    def ready(self) -> bool:
        return self.inserted >= max(1, self.min_size)

    def budget(self) -> float:
        """The most updates that may have been served by now."""
        return self.ratio * (self.inserted - self.min_size) + self.error_buffer

    def can_sample(self, updates: float) -> bool:
        return self.ready() and self.sampled + updates <= self.budget()

    def batches_allowed(self, updates: float, most: int) -> int:
        """How many batches of `updates` each (at most `most`) may be served now."""
        n = 0
        while n < most and self.can_sample((n + 1) * updates):
            n += 1
        return n

    def behind(self) -> float:
        """Updates the learner is behind the exact ratio (negative: ahead, within the buffer)."""
        return self.ratio * max(0, self.inserted - self.min_size) - self.sampled

    def insert_allowance(self) -> float:
        """Transitions that may still be inserted before the data is more than the error
        buffer ahead of the learner (R*(inserted - min_size) - sampled <= error_buffer);
        negative once overshot."""
        return self.min_size + (self.sampled + self.error_buffer) / self.ratio - self.inserted

    def message(self, seq: int, actors: int, counted: dict[str, int]) -> m.LimiterMessage:
        """The state the actors pace themselves by (`counted`: see LimiterMessage)."""
        return m.LimiterMessage(
            seq=seq,
            time=time.time(),
            inserted=self.inserted,
            sampled=self.sampled,
            samples_per_insert=self.ratio,
            error_buffer=self.error_buffer,
            min_size=self.min_size,
            actors=max(1, actors),
            allowance=self.insert_allowance(),
            counted=counted,
        )


class SeqTracker:
    """Per-actor chunk sequence numbers: decides whether a chunk is new, counts gaps and
    duplicates."""

    def __init__(self) -> None:
        self.actors: dict[int, ActorSeqs] = {}

    def accept(self, actor: int, seq: int, incarnation: int = 0) -> bool:
        """True if chunk `seq` of `actor` is new (insert it), False for a duplicate.
        A new `incarnation` means the actor process restarted (seqs from 0 again); without
        one (0), a seq 0 after later ones is taken as a restart."""
        s = self.actors.setdefault(actor, ActorSeqs(incarnation=incarnation))
        if incarnation != s.incarnation or (
            incarnation == 0
            and seq == 0
            and s.next_seq > 0
            and (not s.missing or s.missing[0] != 0)
        ):
            s.lost += len(s.missing)  # the actor restarted: its old gaps will never fill
            s.missing, s.next_seq, s.through, s.durable = [], 0, 0, 0
            s.incarnation = incarnation
            s.restarts += 1
        if s.holds(seq, incarnation):
            s.duplicates += 1
            return False
        if seq >= s.next_seq:
            s.missing.extend(range(s.next_seq, seq))
            if len(s.missing) > MAX_MISSING:
                s.lost += len(s.missing) - MAX_MISSING
                del s.missing[: len(s.missing) - MAX_MISSING]
            s.next_seq = seq + 1
            return True
        s.missing.remove(seq)  # a late chunk fills its gap (holds() found it there)
        return True

    def inserted(self, actor: int, n: int, through: int) -> None:
        """A chunk of `n` transitions of `actor` went in; `through` = its first + n."""
        s = self.actors[actor]
        s.chunks += 1
        s.transitions += n
        s.through = max(s.through, through)

    def counted(self, first: set[str], limit: int) -> dict[str, int]:
        """{actor id: through} for at most `limit` actors, those in `first` first."""
        ids = sorted(self.actors, key=lambda a: (str(a) not in first, a))[:limit]
        return {str(a): self.actors[a].through for a in ids}

    def mark_durable(self) -> None:
        """Everything accepted so far is durable (logged and synced, or checkpointed)."""
        for s in self.actors.values():
            s.durable = s.missing[0] if s.missing else s.next_seq

    def durable_map(self, first: set[str], limit: int) -> dict[str, int]:
        """{"<actor>-<incarnation>": durable seq} for at most `limit` actors, `first` first."""
        ids = sorted(self.actors, key=lambda a: (str(a) not in first, a))[:limit]
        return {f"{a}-{self.actors[a].incarnation}": self.actors[a].durable for a in ids}

    def state(self) -> dict:
        return {str(a): asdict(s) for a, s in self.actors.items()}

    def load_state(self, state: dict) -> None:
        self.actors = {int(a): ActorSeqs(**s) for a, s in state.items()}
