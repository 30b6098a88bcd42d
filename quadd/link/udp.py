"""What the UDP links share: the receive socket both inbound paths use (telemetry consumers,
the inbound channel), the kernel's drop counter, and a rate limit for their warning lines."""

from __future__ import annotations

import math
import socket
import struct
import sys
from collections.abc import Hashable

#: Receive buffer asked of the kernel, so a burst of scan chunks (or a flood of forged
#: datagrams) is not dropped by the kernel before we read and count it.
RCVBUF_BYTES = 1 << 20
#: ``SO_MEMINFO`` (Linux ≥ 4.6, ``asm-generic/socket.h``; Python has no name for it): the
#: socket's memory counters as 9 uint32, ``SK_MEMINFO_DROPS`` the last.
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_MEMINFO = struct.Struct("9I")


def bind_udp(host: str, port: int, rcvbuf: int = RCVBUF_BYTES) -> socket.socket:
    """A UDP socket bound to ``host:port`` (IPv6 if ``host`` has a colon), large receive buffer.

    Raises:
        OSError: the address cannot be bound (the socket is closed first).
    """
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped on ``sock`` since it was made (receive buffer full), the
    counter ``/proc/net/udp`` shows as ``drops``; None where the kernel cannot tell (not Linux).
    One ``getsockopt``: cheap enough to poll."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size)
    except OSError:
        return None
    if len(raw) < _MEMINFO.size:
        return None
    return int(_MEMINFO.unpack(raw)[8])


class LogLimiter:
    """At most one log line per key per ``period_s`` of clock time: a flood of bad datagrams or
    a dead peer must not flood the log too; what was held back is counted per key.

    ``due(key, now)`` is None while the key's last line is younger than ``period_s`` (the
    line is suppressed and counted), else the number of lines suppressed since the last one.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self._last: dict[Hashable, float] = {}
        self._suppressed: dict[Hashable, int] = {}

    def due(self, key: Hashable, now: float) -> int | None:
        if now - self._last.get(key, -math.inf) < self.period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._suppressed.pop(key, 0)
