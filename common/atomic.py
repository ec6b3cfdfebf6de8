"""Atomic file writes: a crash mid-write, or a write that fails (a full disk), leaves the
previous file intact; `write_or_keep` lets a service go on after such a failure."""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write_bytes(path: str | Path, data: bytes, fsync: bool = True) -> Path:
    """Write `data` to `path` via a temp file in the same folder, fsync, rename, fsync the folder.
    `fsync=False` skips both fsyncs: still never half a file after a killed process, but a
    machine crash may keep the previous one (for small, frequently rewritten files)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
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


def write_or_keep(write: Callable[[], object], what: str, logger: logging.Logger) -> bool:
    """Run `write` (atomic writes of `what`, e.g. a checkpoint); True if it succeeded. An
    OSError (a full disk, a quota, a file-size limit) is logged and gives False: the atomic
    write left the previous file valid and removed its temp file, and a service goes on
    (a later try may find space) rather than die for a file it can write again."""
    try:
        write()
    except OSError as e:
        logger.error(
            "could not write %s (%s: %s); the previous one stays valid, going on",
            what,
            type(e).__name__,
            e,
        )
        return False
    return True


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
