"""systemd's service notification protocol (sd_notify(3)), the documented datagram.

A unit with ``Type=notify`` hands its service a unix datagram socket in ``$NOTIFY_SOCKET``
(a path, or an abstract name written with a leading ``@``); the service sends newline-
separated ``KEY=VALUE`` lines to it: ``READY=1`` once it serves, ``STOPPING=1`` when it
begins to stop, and with ``WatchdogSec=`` set (systemd then passes ``$WATCHDOG_USEC``, and
``$WATCHDOG_PID`` naming the process meant) ``WATCHDOG=1`` at least that often, or systemd
kills and restarts it. Services ping from their main loop (service_common.Presence.tick),
so a loop that hangs stops the pings.

Without ``$NOTIFY_SOCKET`` (not under systemd) every call does nothing. A send that fails is
logged once and never raises: the service goes on.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Mapping

LOG = logging.getLogger("sguide.sdnotify")
PINGS_PER_WATCHDOG = 4  # pings within each watchdog interval (systemd asks for at least 2)


class Notifier:
    """Sends notifications to the socket `address` (None: nowhere); pings the watchdog every
    `watchdog_s` / PINGS_PER_WATCHDOG when `watchdog_s` is given."""

    def __init__(self, address: str | None, watchdog_s: float | None = None) -> None:
        self.address = address
        self.watchdog_s = watchdog_s
        self.sent: list[str] = []  # what was sent, newest last (a few kept, for logs and tests)
        self._lock = threading.Lock()
        self._socket: socket.socket | None = None
        self._last_ping = -float("inf")
        self._failed = False

    @classmethod
    def from_environment(cls, env: Mapping[str, str] | None = None) -> Notifier:
        """The notifier systemd's environment describes (`os.environ` by default)."""
        env = os.environ if env is None else env
        address = env.get("NOTIFY_SOCKET") or None
        watchdog_s = None
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                watchdog_s = int(usec) / 1e6 if int(usec) > 0 else None
            except ValueError:
                LOG.warning("ignoring WATCHDOG_USEC=%r: not a number of microseconds", usec)
        return cls(address, watchdog_s)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def _target(self) -> str:
        assert self.address is not None
        return "\0" + self.address[1:] if self.address.startswith("@") else self.address

    def send(self, *lines: str) -> bool:
        """Send one notification of `lines`; True if it went out."""
        if self.address is None:
            return False
        text = "\n".join(lines)
        with self._lock:
            try:
                if self._socket is None:
                    self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    self._socket.connect(self._target())
                self._socket.send(text.encode())
            except OSError as e:
                if not self._failed:
                    LOG.warning("cannot notify systemd at %s: %s", self.address, e)
                    self._failed = True
                self._close()
                return False
            self.sent = [*self.sent[-15:], text]
        return True

    def ready(self) -> bool:
        """The service serves (after connecting)."""
        return self.send("READY=1")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def ping(self, now: float | None = None) -> bool:
        """A watchdog ping if one is due (cheap otherwise: call it from the loop)."""
        if self.watchdog_s is None:
            return False
        now = time.monotonic() if now is None else now
        if now - self._last_ping < self.watchdog_s / PINGS_PER_WATCHDOG:
            return False
        self._last_ping = now
        return self.send("WATCHDOG=1")

    def _close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def close(self) -> None:
        with self._lock:
            self._close()


_notifier: Notifier | None = None


def notifier() -> Notifier:
    """This process's notifier, from its environment (made at the first call)."""
    global _notifier
    if _notifier is None:
        _notifier = Notifier.from_environment()
    return _notifier
