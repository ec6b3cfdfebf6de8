"""The replay's chunk log: every accepted chunk since the last checkpoint, on disk.

A checkpoint is too big to write often (the whole table), so between checkpoints the
replay appends each chunk it accepts to ``<run dir>/replay/log-<generation>.bin`` —
records of an 8-byte little-endian length and the chunk's message bytes exactly as
received (already validated; they are decoded and validated again when read back) —
and fsyncs the file every `replay_service.log_sync_s`. Once synced, a chunk is durable:
the replay tells its actor so (LimiterMessage.durable) and the actor forgets it.

Each checkpoint starts a new generation: the replay opens the next log file, writes the
checkpoint (which records the generation to read from), then deletes the older files.
After a crash, the replay restores its checkpoint and re-inserts the chunks of every log
file from that generation on; a torn last record (killed mid-write) is ignored.

The actor's outbox (services/actor/outbox.py) keeps its sent, unacknowledged chunks in the
same files and framing, one folder per actor process
(``<run dir>/outbox/actor-<id>-<incarnation>/``: `outbox_folder`, `outbox_folders`).

`ActorSeqs` is what the replay knows of one actor's chunk sequence (checkpointed as a dict):
the replay's SeqTracker keeps it, and the books read it back to tell what is stored.
"""

from __future__ import annotations

import bisect
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

_NAME = re.compile(r"log-(\d+)\.bin")
_OUTBOX = re.compile(r"actor-(\d+)-(\d+)")
_LEN = 8
MAX_RECORD = 1 << 31  # far above any chunk the message limits allow


def log_files(folder: Path, from_generation: int = 0) -> list[tuple[int, Path]]:
    """(generation, path) of the log files in `folder` from `from_generation` on, in order."""
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _NAME.fullmatch(p.name)
        if m and int(m.group(1)) >= from_generation:
            found.append((int(m.group(1)), p))
    return sorted(found)


def outbox_folder(root: Path, actor_id: int, incarnation: int) -> Path:
    """The folder of one actor process's outbox under `root` (RunDir.outbox)."""
    return Path(root) / f"actor-{actor_id}-{incarnation}"


def outbox_folders(root: Path) -> list[tuple[int, int, Path]]:
    """(actor id, incarnation, folder) of every actor process's outbox under `root`."""
    if not Path(root).is_dir():
        return []
    found = []
    for folder in sorted(Path(root).iterdir()):
        match = _OUTBOX.fullmatch(folder.name)
        if match and folder.is_dir():
            found.append((int(match.group(1)), int(match.group(2)), folder))
    return found


def read_records(path: Path) -> Iterator[bytes]:
    """The complete records of one log file (a torn tail is skipped)."""
    for body, _end in _records(path):
        yield body


def _records(path: Path) -> Iterator[tuple[bytes, int]]:
    """(record, file offset after it) for each complete record."""
    with path.open("rb") as f:
        while True:
            head = f.read(_LEN)
            if len(head) < _LEN:
                return
            n = int.from_bytes(head, "little")
            if n > MAX_RECORD:
                return  # garbage after a torn write
            body = f.read(n)
            if len(body) < n:
                return
            yield body, f.tell()


class ChunkLog:
    """Appends records to the current generation's file; `sync` makes them durable."""

    def __init__(self, folder: Path, generation: int) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.generation = -1
        self._file = None
        self.dirty = False
        self.records = 0  # appended by this process
        self.open(generation)

    def path(self, generation: int) -> Path:
        return self.folder / f"log-{generation}.bin"

    def open(self, generation: int) -> None:
        """Continue appending in `generation`'s file (after what a crash left of it)."""
        self.close()
        self.generation = generation
        path = self.path(generation)
        if path.exists():  # cut a torn tail, or new records would follow garbage
            ends = [end for _body, end in _records(path)]
            os.truncate(path, ends[-1] if ends else 0)
        self._file = path.open("ab")

    def append(self, record: bytes, flush: bool = False) -> None:
        """Append one record; `flush` hands it to the OS at once (then a killed process
        loses nothing; only `sync` guards against a machine crash)."""
        self._file.write(len(record).to_bytes(_LEN, "little"))
        self._file.write(record)
        if flush:
            self._file.flush()
        self.dirty = True
        self.records += 1

    def sync(self) -> bool:
        """Flush and fsync what was appended; True if there was anything."""
        if not self.dirty:
            return False
        self._file.flush()
        os.fsync(self._file.fileno())
        self.dirty = False
        return True

    def rotate(self) -> int:
        """Start the next generation (before a checkpoint); returns its number."""
        self.sync()
        self.open(self.generation + 1)
        return self.generation

    def drop_before(self, generation: int) -> None:
        """Delete the files of older generations (after a checkpoint that holds them)."""
        for g, p in log_files(self.folder):
            if g < generation:
                p.unlink(missing_ok=True)

    def close(self) -> None:
        if self._file is not None:
            self.sync()
            self._file.close()
            self._file = None


@dataclass
class ActorSeqs:
    """What the replay knows of one actor's chunk sequence."""

    next_seq: int = 0  # one past the highest chunk seq seen
    missing: list[int] = field(default_factory=list)  # seqs below next_seq never seen (sorted)
    chunks: int = 0  # chunks inserted
    transitions: int = 0  # transitions inserted
    duplicates: int = 0  # chunks seen again (not inserted)
    lost: int = 0  # gaps forgotten (MAX_MISSING or a restart of the actor)
    restarts: int = 0
    through: int = (
        0  # transitions of the actor's current run through its newest chunk (first + len)
    )
    incarnation: int = 0  # of the actor process these seqs belong to
    durable: int = 0  # chunks below this seq are in the log or a checkpoint (acknowledged)

    @property
    def gaps(self) -> int:
        return len(self.missing) + self.lost

    def holds(self, seq: int, incarnation: int) -> bool:
        """True when chunk `seq` of actor process `incarnation` is in: below next_seq and
        not a gap. The replay's duplicate rule and the books' stored rule, one place."""
        if incarnation != self.incarnation or seq >= self.next_seq:
            return False
        i = bisect.bisect_left(self.missing, seq)
        return i == len(self.missing) or self.missing[i] != seq
