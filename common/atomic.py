"""Atomic file writes: a crash mid-write, or a write that fails (a full disk), leaves the
previous file intact; `write_or_keep` lets a service go on after such a failure,
`RepeatedWrite` does so for a file written again and again without flooding the log, and
`CsvAppender` appends csv rows whole (never a torn line), keeping the rows a full disk
refused until they fit."""

from __future__ import annotations

import csv
import io
import logging
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import BinaryIO


def atomic_write_bytes(path: str | Path, data: bytes, fsync: bool = True) -> Path:
    """Write `data` to `path` via a temp file in the same folder, fsync, rename, fsync the folder.
    `fsync=False` skips both fsyncs: still never half a file after a killed process, but a
    machine crash may keep the previous one (for small, frequently rewritten files)."""
    return atomic_write(path, lambda f: f.write(data), fsync)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], fsync: bool = True) -> Path:
    """`atomic_write_bytes` for content that `write(file)` streams into the temp file (a
    file of several GB need not be held in memory whole)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    if fsync:
        _fsync_dir(path.parent)
    return path


def append_whole(path: str | Path, data: bytes) -> None:
    """Append `data` to `path` (created if missing) whole or not at all: a write that fails
    part-way (a full disk) is cut back off before the error goes on, so the file never ends
    in a torn line."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        start = os.lseek(fd, 0, os.SEEK_END)
        try:
            left = memoryview(data)
            while left:
                left = left[os.write(fd, left) :]
        except BaseException:
            os.ftruncate(fd, start)  # shrinking needs no space
            raise
    finally:
        os.close(fd)


def write_or_keep(
    write: Callable[[], object], what: str, logger: logging.Logger, log: bool = True
) -> bool:
    """Run `write` (atomic writes of `what`, e.g. a checkpoint); True if it succeeded. An
    OSError (a full disk, a quota, a file-size limit) is logged (unless `log` is False) and
    gives False: the atomic write left the previous file valid and removed its temp file,
    and a service goes on (a later try may find space) rather than die for a file it can
    write again."""
    try:
        write()
    except OSError as e:
        if log:
            logger.error(
                "could not write %s (%s: %s); the previous one stays valid, going on",
                what,
                type(e).__name__,
                e,
            )
        return False
    return True


class RepeatedWrite:
    """`write_or_keep` for a file written again and again (every second, every row): only
    the first failure of a streak is logged, and the first success after it, so a disk
    that stays full does not flood the log."""

    def __init__(self, what: str, logger: logging.Logger) -> None:
        self.what, self.logger = what, logger
        self.failing = False

    def __call__(self, write: Callable[[], object]) -> bool:
        written = write_or_keep(write, self.what, self.logger, log=not self.failing)
        if written and self.failing:
            self.logger.info("wrote %s again", self.what)
        self.failing = not written
        return written


class CsvAppender:
    """Rows appended to a csv file (a header first if the file is new or empty), each write
    whole (`append_whole`): rows a full disk refused wait in memory, the failure logged
    once, and the next `append` or `flush` writes them all, in order."""

    def __init__(self, path: str | Path, fields: Sequence[str], logger: logging.Logger) -> None:
        self.path, self.fields, self.logger = Path(path), list(fields), logger
        self.pending: list[Mapping[str, object]] = []
        self.write = RepeatedWrite(f"rows of {self.path} (kept until they fit)", logger)

    def append(self, row: Mapping[str, object]) -> bool:
        """Add `row` (keys beyond the fields ignored); True if no row is left unwritten."""
        self.pending.append(row)
        return self.flush()

    def flush(self) -> bool:
        """Try to write the rows waiting; True if none is left."""
        if self.pending and self.write(self._write_pending):
            self.pending.clear()
        return not self.pending

    def close(self) -> None:
        """A last try; the rows still refused are lost, and logged as such."""
        if not self.flush():
            self.logger.error(
                "%d row(s) of %s were never written: no space for them",
                len(self.pending),
                self.path,
            )
            self.pending.clear()

    def _write_pending(self) -> None:
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=self.fields, extrasaction="ignore")
        if not self.path.exists() or self.path.stat().st_size == 0:
            writer.writeheader()
        writer.writerows(self.pending)
        append_whole(self.path, text.getvalue().encode())


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)
