"""systemd's readiness and watchdog protocol (sd_notify(3)), for units with ``Type=notify``
and ``WatchdogSec=``.

A service tells systemd ``READY=1`` once it serves, ``STOPPING=1`` when it leaves, and, while
its loop turns, ``WATCHDOG=1`` at least once per ``WatchdogSec``; a service whose loop stops
turning (frozen, deadlocked) is killed and restarted by systemd. The messages are datagrams to
the socket named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace);
``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``, when set, our pid) asks for the pings. Outside
systemd neither variable is set and every call does nothing.

Written out (some twenty lines) rather than taken from a library: the protocol is one datagram,
libsystemd's Python bindings need a C build against libsystemd-dev, and the pure-Python
packages are unmaintained. tests/test_systemd_boot.py checks it against systemd itself.
"""

from __future__ import annotations

import os
import socket
import time

# Pings go out at this fraction of the watchdog interval (sd_watchdog_enabled(3) advises
# half; a third leaves room for one late loop turn on a loaded machine).
PING_FRACTION = 1 / 3


class SystemdNotifier:
    def __init__(self, address: str | None, watchdog_s: float | None):
        self.address = address
        self.watchdog_s = watchdog_s
        self.ping_period_s = watchdog_s * PING_FRACTION if watchdog_s else None
        self._next_ping_s = 0.0
        self._sock: socket.socket | None = None
        if address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            # "@name" is the abstract namespace (a leading NUL byte on the wire).
            self._target = "\0" + address[1:] if address.startswith("@") else address

    @classmethod
    def from_environment(cls, environ=os.environ) -> "SystemdNotifier":
        address = environ.get("NOTIFY_SOCKET") or None
        watchdog_s = None
        usec = environ.get("WATCHDOG_USEC", "")
        pid = environ.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            watchdog_s = int(usec) * 1e-6
        return cls(address, watchdog_s)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, message: str) -> bool:
        """Send one notification (newline-separated VAR=value lines); False when not under
        systemd or the socket is gone (never raises: the service goes on either way)."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode(), self._target)
        except OSError:
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def keepalive(self) -> None:
        """Called on every turn of the service loop: a ``WATCHDOG=1`` when one is due."""
        if self.ping_period_s is None:
            return
        now_s = time.monotonic()
        if now_s >= self._next_ping_s:
            self._next_ping_s = now_s + self.ping_period_s
            self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
