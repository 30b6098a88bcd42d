"""systemd notification protocol (sd_notify) over ``$NOTIFY_SOCKET``, standard library only.

``READY=1`` once the daemon is ready, ``WATCHDOG=1`` while the control loop meets its deadlines
(rate-limited to half of ``$WATCHDOG_USEC``), ``STOPPING=1`` on the way out, ``STATUS=…`` for
``systemctl status``. Without ``$NOTIFY_SOCKET`` (not under systemd) every call is a no-op.
"""

from __future__ import annotations

import os
import socket

from quadd.clock import Clock


class Notifier:
    """A datagram client of systemd's notify socket.

    Args:
        clock: the injected clock (for watchdog rate limiting).
        env: the environment to read ``NOTIFY_SOCKET`` / ``WATCHDOG_USEC`` from.
    """

    def __init__(self, clock: Clock, env: dict[str, str] | None = None) -> None:
        env = dict(os.environ) if env is None else env
        self._clock = clock
        self._addr = env.get("NOTIFY_SOCKET", "")
        if self._addr.startswith("@"):  # abstract namespace socket
            self._addr = "\0" + self._addr[1:]
        self._sock: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        enabled = usec.isdigit() and (not pid or pid == str(os.getpid()))
        self.watchdog_interval_s = int(usec) / 2e6 if enabled else None
        self._last_ping = -float("inf")
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return bool(self._addr)

    def notify(self, state: str) -> bool:
        """Send ``state`` (e.g. ``"READY=1"``); False if not under systemd or on error."""
        if not self._addr:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(state.encode(), self._addr)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, status: str) -> bool:
        return self.notify(f"STATUS={status}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def watchdog(self) -> bool:
        """Ping the watchdog, at most every half ``WATCHDOG_USEC``; True if a ping was sent."""
        if self.watchdog_interval_s is None:
            return False
        now = self._clock.now()
        # the interval is real time; the clock may run faster than real time
        if now - self._last_ping < self.watchdog_interval_s * self._clock.speed:
            return False
        self._last_ping = now
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
