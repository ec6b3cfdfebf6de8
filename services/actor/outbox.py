"""The actor's outbox: sent chunks kept until the replay says they are durable.

Zero loss across restarts: a chunk leaves the outbox only when the replay's limiter
message lists it as durable (``durable["<actor>-<incarnation>"]`` = the seq below which
every chunk of this actor process is in the replay's synced log or a checkpoint). The
actor sends what is still in the outbox again

- when the replay's ``epoch`` changes (the replay restarted and restored its log, which
  may lack the newest chunks), and
- when a chunk is still unacknowledged `resend_after_s` after it was sent *and* the
  replay's durable point for this process has not moved for that long while the actor
  heard from the replay (acks come within a log sync, a fraction of a second: a router
  restart dropped it in flight, and the durable point waits at the gap it left). A
  durable point that moves means the chunks behind it are arriving: on a slow link after
  an outage they can take longer than `resend_after_s`, and sending them all again then
  would only queue copies ahead of them on the same link (a resend storm that never
  drains). Silence from the replay restarts that clock, and each round of resends with no
  progress after it doubles the wait (at most `MAX_BACKOFF` times), so a link that is
  slower than the rule assumes still carries each chunk a bounded number of times.

The replay drops repeats by (actor, incarnation, seq), so a chunk is stored once. A full
outbox pauses the actor (`full`): nothing is ever dropped.

On disk too (`OutboxFiles`), so that a SIGKILLed actor loses nothing it sent: each chunk is
appended to ``<run dir>/outbox/actor-<id>-<incarnation>/log-<g>.bin`` (the replay chunk
log's files and framing, services/chunklog.py) *before* it is published, written
through to the OS at once (a killed process loses nothing written) and fsynced every
`SYNC_S` (what a machine crash may lose). A new file is started every `ROTATE_CHUNKS`
chunks; a file is deleted once all its chunks are acknowledged, the folder when the actor
ends with an empty outbox. The next process of the same actor id reads what an earlier one
left (`load_leftovers`) and delivers it before sending chunks of its own (service.py).
A write that fails (a full disk) is logged and the outbox goes on in memory only, its
folder deleted (so no later process resends what this one goes on to deliver).

Pure logic and files, no bus: the sink (transport.py) does the sending.
"""

from __future__ import annotations

import logging
import shutil
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sguide.common.transport import messages as m
from sguide.services.chunklog import (
    ChunkLog,
    log_files,
    outbox_folders,
    read_records,
)

LOG = logging.getLogger(__name__)
ROTATE_CHUNKS = 64  # chunks per outbox file: acknowledged files are deleted whole
SYNC_S = 0.2  # seconds between fsyncs of the outbox file (as the replay's log_sync_s)
MAX_BACKOFF = 16  # resend rounds with no progress wait at most this many resend_after_s
NEVER_SENT = -float("inf")  # Sent.at of a chunk this process has not sent (a leftover)


@dataclass
class Sent:
    payload: bytes  # the encoded TransitionChunk, sent again as it was
    at: float  # monotonic time it was last sent


class OutboxFiles:
    """The on-disk copy of one outbox: append before sending, delete what is acknowledged."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.log = ChunkLog(self.folder, 0)
        self.firsts: dict[int, int] = {}  # generation -> the seq of its first chunk
        self.in_file = 0  # chunks in the current generation's file
        self.next_sync = 0.0

    def append(self, seq: int, payload: bytes, now: float) -> None:
        if self.in_file >= ROTATE_CHUNKS:
            self.log.rotate()
            self.in_file = 0
        if self.in_file == 0:
            self.firsts[self.log.generation] = seq
        self.log.append(payload, flush=True)
        self.in_file += 1
        self.tick(now)

    def tick(self, now: float) -> None:
        """fsync if SYNC_S has passed since the last one."""
        if now >= self.next_sync:
            self.log.sync()
            self.next_sync = now + SYNC_S

    def forget_before(self, seq: int) -> None:
        """Every chunk below `seq` is acknowledged: delete the files that hold only those."""
        done = [g for g, first in self.firsts.items() if first <= seq]
        if len(done) > 1:
            keep = max(done)
            self.log.drop_before(keep)
            self.firsts = {g: f for g, f in self.firsts.items() if g >= keep}

    def close(self, empty: bool) -> None:
        """Close the file; with an `empty` outbox the folder goes too (nothing to deliver)."""
        self.log.close()
        if empty:
            shutil.rmtree(self.folder, ignore_errors=True)

    def discard(self) -> None:
        """Close and delete, whatever fails (after a failed write)."""
        try:
            self.log.close()
        except OSError:
            pass
        shutil.rmtree(self.folder, ignore_errors=True)


class Outbox:
    """Chunks by seq, oldest first, with the resend decisions (and their files, if any)."""

    def __init__(
        self,
        actor_id: int,
        incarnation: int,
        capacity: int,
        resend_after_s: float,
        files: OutboxFiles | None = None,
    ):
        self.key = f"{actor_id}-{incarnation}"
        self.capacity, self.resend_after_s = int(capacity), float(resend_after_s)
        self.files = files
        self.chunks: OrderedDict[int, Sent] = OrderedDict()
        self.epoch: int | None = None  # of the replay that sent the newest limiter message
        self.resent = 0  # chunks sent again, in all
        self.durable: int | None = None  # the replay's durable point for this process, last heard
        self.heard_at: float | None = None  # when the last limiter message came
        self.still_since = 0.0  # since when the durable point has not moved (while heard)
        self.backoff = 1  # resend_after_s multiples to wait: doubled by a fruitless round

    def __len__(self) -> int:
        return len(self.chunks)

    @property
    def full(self) -> bool:
        return len(self.chunks) >= self.capacity

    def add(self, seq: int, payload: bytes, now: float) -> None:
        """Keep chunk `seq` (on disk first, when there are files): call before sending it."""
        self._on_disk(lambda files: files.append(seq, payload, now))
        self.chunks[seq] = Sent(payload, now)

    def take(self, msg: m.LimiterMessage, now: float) -> list[bytes]:
        """Apply a limiter message; returns the payloads to send again (oldest first)."""
        durable = msg.durable.get(self.key)
        if durable is not None:
            while self.chunks and next(iter(self.chunks)) < durable:
                self.chunks.popitem(last=False)
            oldest = next(iter(self.chunks), durable)
            self._on_disk(lambda files: files.forget_before(oldest))
        self._on_disk(lambda files: files.tick(now))
        restarted = self.epoch is not None and msg.epoch != self.epoch
        self.epoch = msg.epoch
        silent = self.heard_at is None or now - self.heard_at > self.resend_after_s
        moved = durable is not None and durable != self.durable
        self.heard_at, self.durable = now, durable
        if restarted or silent or moved or not self.chunks:
            self.still_since, self.backoff = now, 1
        stalled = now - self.still_since >= self.resend_after_s * self.backoff
        due = now - self.resend_after_s
        # Never sent by this process (an earlier one's leftovers): at once, whatever the clock.
        again = [
            s
            for s in self.chunks.values()
            if restarted or s.at == NEVER_SENT or (stalled and s.at <= due)
        ]
        if stalled and any(s.at != NEVER_SENT for s in again):  # (a restart reset the clock)
            self.still_since, self.backoff = now, min(2 * self.backoff, MAX_BACKOFF)
        for s in again:
            s.at = now
        self.resent += len(again)
        return [s.payload for s in again]

    def close(self) -> None:
        """Close its files (deleted if nothing is left to deliver)."""
        self._on_disk(lambda files: files.close(empty=not self.chunks))

    def _on_disk(self, action: Callable[[OutboxFiles], None]) -> None:
        """`action` on the files, if any; an OSError (a full disk) gives them up."""
        if self.files is None:
            return
        try:
            action(self.files)
        except OSError as e:
            LOG.error(
                "outbox %s: %s: %s; going on in memory only (a SIGKILL now loses its %d "
                "unacknowledged chunk(s)); deleting the folder",
                self.files.folder,
                type(e).__name__,
                e,
                len(self.chunks),
            )
            files, self.files = self.files, None
            files.discard()


@dataclass
class Leftover:
    """What an earlier process of this actor id left unacknowledged in its outbox folder."""

    folder: Path
    outbox: Outbox  # no files: the folder is deleted once the outbox is empty

    def discard(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def load_leftovers(
    root: Path,
    actor_id: int,
    obs_dim: int,
    resend_after_s: float,
    logger: logging.Logger | None = None,
    old_discount: float | None = None,
) -> list[Leftover]:
    """The outboxes earlier processes of `actor_id` left under `root`, oldest first (by the
    folder's last change), each chunk due to be sent at once. Records that are not a valid
    chunk of that process (a disk error) are skipped and logged: the replay would refuse
    them, and they would never be acknowledged. Empty folders are deleted. `old_discount`
    (gamma^n) reads chunks of a version from before per-transition discounts."""
    found = [
        (folder.stat().st_mtime, incarnation, folder)
        for actor, incarnation, folder in outbox_folders(root)
        if actor == actor_id
    ]
    out = []
    for _mtime, incarnation, folder in sorted(found):
        box = Outbox(actor_id, incarnation, capacity=1 << 62, resend_after_s=resend_after_s)
        bad = 0
        for _g, path in log_files(folder):
            for record in read_records(path):
                try:
                    chunk = m.decode_transition_chunk(
                        record, obs_dim=obs_dim, old_discount=old_discount
                    )
                except m.MessageError:
                    bad += 1
                    continue
                if chunk.actor != actor_id or chunk.incarnation != incarnation:
                    bad += 1
                    continue
                box.chunks[chunk.seq] = Sent(record, NEVER_SENT)
        if bad and logger is not None:
            logger.warning("%s: skipped %d record(s) that are not valid chunks", folder, bad)
        box.chunks = OrderedDict(sorted(box.chunks.items()))
        leftover = Leftover(folder, box)
        if len(box):
            out.append(leftover)
        else:
            leftover.discard()
    return out
