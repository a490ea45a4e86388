"""The systemd notification protocol (sd_notify), written by hand.

One AF_UNIX datagram per notification to the socket named by ``$NOTIFY_SOCKET``
(a path, or ``@name`` for the Linux abstract namespace), holding newline-separated
``KEY=VALUE`` lines: ``READY=1``, ``STOPPING=1``, ``WATCHDOG=1``, ``STATUS=...``.
When ``$NOTIFY_SOCKET`` is unset (not started by systemd) every call is a no-op.

The watchdog interval comes from ``$WATCHDOG_USEC`` (set by ``WatchdogSec=``;
ignored when ``$WATCHDOG_PID`` names another process).  :meth:`Notifier.watchdog`
takes the time it is called at and sends ``WATCHDOG=1`` at most once per half
interval, so the daemon can call it from the tick path.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends sd_notify messages; no-op without ``$NOTIFY_SOCKET``.

    Parameters
    ----------
    env : mapping, optional
        Environment to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC``, ``WATCHDOG_PID`` from
        (default ``os.environ``).

    Attributes
    ----------
    address : str or bytes or None
        The socket address (bytes with a leading NUL for the abstract namespace).
    watchdog_us : int
        Watchdog timeout, microseconds (0: no watchdog).
    ping_every_us : int
        ``watchdog_us // 2``: the daemon pings at half of ``WatchdogSec``.
    errors : int
        Notifications that could not be sent (systemd gone); never raised.
    """

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        if path.startswith("@"):
            self.address: str | bytes | None = b"\0" + path[1:].encode()  # abstract namespace
        elif path.startswith("/"):
            self.address = path
        else:
            self.address = None
        wd = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_us = int(wd) if wd.isdigit() else 0
        if pid and pid.isdigit() and int(pid) != os.getpid():
            self.watchdog_us = 0  # the watchdog is meant for another process
        self.ping_every_us = self.watchdog_us // 2
        self._last_ping_us = -(2**62)
        self.errors = 0
        self._sock: socket.socket | None = None
        if self.address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        """True when started under systemd with a notification socket."""
        return self._sock is not None

    def notify(self, *lines: str) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines; returns True when sent."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(lines).encode(), self.address)
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (with a ``STATUS=`` line when given)."""
        return self.notify("READY=1", *(() if status is None else (f"STATUS={status}",)))

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1`` (with a ``STATUS=`` line when given)."""
        return self.notify("STOPPING=1", *(() if status is None else (f"STATUS={status}",)))

    def status(self, text: str) -> bool:
        """``STATUS=text`` (one line; newlines are replaced by spaces)."""
        return self.notify("STATUS=" + text.replace("\n", " "))

    def watchdog(self, now_us: int) -> bool:
        """``WATCHDOG=1`` if half the watchdog interval has passed since the last ping.

        Parameters
        ----------
        now_us : int
            The caller's current time, microseconds (any monotonic-enough clock).

        Returns
        -------
        bool
            True when a ping was sent.
        """
        if self.ping_every_us <= 0 or now_us - self._last_ping_us < self.ping_every_us:
            return False
        self._last_ping_us = now_us
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        """Close the socket (further calls are no-ops)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
