"""A process's life: the stop signals a service honours, and spawned children.

- `install_shutdown`: an Event set on SIGTERM / SIGINT (from a watcher thread, never from
  the signal handler: `_StopSignals`); service loops check it, exit and close their Zenoh
  sessions. SIGUSR1 (`STACKS_SIGNAL`) dumps every thread's stack.
- `spawn_process`: a child in a fresh interpreter (``spawn``): forking a process that opened
  a Zenoh session hangs the child.
"""

from __future__ import annotations

import faulthandler
import multiprocessing
import multiprocessing.context
import os
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
# `kill -USR1 PID` prints every thread's Python stack to stderr (a stuck service tells where)
STACKS_SIGNAL = signal.SIGUSR1


class _StopSignals:
    """Sets the stop Events from a watcher thread, never from the signal handler itself.

    A Python signal handler runs in the main thread between two bytecodes, possibly while
    that thread is inside `stop.wait()` holding the Event's lock: `stop.set()` there
    deadlocks (seen: a robot actor hung on SIGINT). So the C-level handler writes the
    signal number into a pipe (`signal.set_wakeup_fd`, async-signal-safe), the Python
    handler does nothing, and a daemon thread reads the pipe and sets the Events."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: list[tuple[frozenset[int], threading.Event]] = []
        self._started = False

    def add(self, signals: Sequence[int], event: threading.Event) -> None:
        with self._lock:
            self._events.append((frozenset(int(s) for s in signals), event))
            if self._started:
                return
            read_fd, write_fd = os.pipe()
            os.set_blocking(write_fd, False)  # set_wakeup_fd's requirement
            signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
            threading.Thread(
                target=self._watch, args=(read_fd,), name="stop-signals", daemon=True
            ).start()
            self._started = True

    def _watch(self, read_fd: int) -> None:
        while data := os.read(read_fd, 64):
            got = set(data)
            with self._lock:
                events = [e for signals, e in self._events if signals & got]
            for event in events:
                event.set()


_STOP = _StopSignals()


def _ignore_here(_signum: int, _frame: Any) -> None:
    """The Python-level half of a stop signal: nothing (see _StopSignals)."""


def install_shutdown(signals: Sequence[int] = STOP_SIGNALS) -> threading.Event:
    """An Event set on SIGTERM / SIGINT; service loops check it, exit and close their
    sessions. SIGUSR1 dumps every thread's stack to stderr and goes on (faulthandler: it
    works even when the main thread is stuck in native code). Call from the main thread."""
    stop = threading.Event()
    faulthandler.register(STACKS_SIGNAL, all_threads=True, chain=False)
    _STOP.add(signals, stop)
    for s in signals:
        signal.signal(s, _ignore_here)
    return stop


def spawn_context() -> multiprocessing.context.SpawnContext:
    """The `spawn` multiprocessing context (never fork a process that opened a session)."""
    return multiprocessing.get_context("spawn")


def spawn_process(
    target: Callable[..., Any], *args: Any, name: str | None = None, daemon: bool = True
) -> multiprocessing.process.BaseProcess:
    """Start `target(*args)` in a fresh spawned interpreter; `target` must be importable."""
    proc = spawn_context().Process(target=target, args=args, name=name, daemon=daemon)
    proc.start()
    return proc
