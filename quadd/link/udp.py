"""The UDP receive socket both inbound paths use (telemetry consumers, the inbound channel)."""

from __future__ import annotations

import socket

#: Receive buffer asked of the kernel, so a burst of scan chunks (or a flood of forged
#: datagrams) is not dropped by the kernel before we read and count it.
RCVBUF_BYTES = 1 << 20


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
