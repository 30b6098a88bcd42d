"""The link: msgpack records over UDP telemetry, the authenticated inbound channel, the flight log.

For users' own consumers: :func:`subscribe` binds a UDP port, reassembles chunked records and
yields ``(topic, message)``; bad datagrams are counted in ``stats`` and skipped::

    async with quadd.link.subscribe(port=9870) as sub:
        async for topic, msg in sub:
            ...

The wire format is documented in ``docs/telemetry.md`` (plain msgpack is enough to read it).
"""

from __future__ import annotations

import asyncio
import collections
import socket
from dataclasses import dataclass
from typing import Any

from quadd.clock import Clock, MonotonicClock
from quadd.link.chunks import Reassembler
from quadd.link.codec import CodecError, decode
from quadd.link.udp import bind_udp
from quadd.msg.base import Message

__all__ = ["DEFAULT_PORT", "Subscription", "SubscriptionStats", "subscribe"]

#: The telemetry port `quadd listen` binds by default (an unassigned port; any will do).
DEFAULT_PORT = 9870
#: Datagrams waiting for the consumer: ~1 s of telemetry with chunked scans; past it the oldest
#: is dropped, so a slow consumer sees fresh data instead of growing memory.
BACKLOG_MAX = 2048
#: Datagrams read per readiness callback at most (the rest in the next one), so a flood cannot
#: hold the consumer's loop.
READ_BURST = 64
#: Receive size: larger than any UDP payload, so no datagram is cut.
RECV_BYTES = 65536


@dataclass
class SubscriptionStats:
    """Counters of one subscription."""

    datagrams: int = 0
    messages: int = 0
    backlog_drops: int = 0
    bad_records: int = 0
    reassembler: Reassembler | None = None

    @property
    def bad_chunks(self) -> int:
        r = self.reassembler
        return r.bad + r.crc_errors if r else 0

    @property
    def lost_chunked(self) -> int:
        """Chunked records that never completed (a chunk was lost or came too late)."""
        return self.reassembler.expired if self.reassembler else 0


class Subscription:
    """An async iterator of ``(topic, Message)`` from the telemetry stream on a UDP port.

    Use as an async context manager (binds on enter, closes on exit), or call
    :meth:`start` and :meth:`close` yourself.
    """

    def __init__(self, host: str, port: int, clock: Clock | None = None,
                 expiry_s: float = 1.0) -> None:
        self.host, self.port = host, port
        self.clock = clock or MonotonicClock()
        self.stats = SubscriptionStats(reassembler=Reassembler(expiry_s=expiry_s))
        self._backlog: collections.deque[tuple[bytes, Any]] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False

    async def start(self) -> int:
        """Bind the socket (idempotent); returns the bound port."""
        if self._sock is None and not self._closed:
            sock = bind_udp(self.host, self.port)
            sock.setblocking(False)
            self._loop = asyncio.get_running_loop()
            self._loop.add_reader(sock.fileno(), self._read_ready)
            self._sock = sock
            self.port = sock.getsockname()[1]
        return self.port

    def close(self) -> None:
        """Close the socket; a waiting ``__anext__`` ends the iteration."""
        self._closed = True
        sock, self._sock = self._sock, None
        if sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(sock.fileno())
            sock.close()
        self._wake()

    def _read_ready(self) -> None:
        """Read every datagram waiting (up to :data:`READ_BURST`): a chunked record arrives as
        several back to back, and one loop callback for all of them is far cheaper than one
        each (what an asyncio datagram transport makes)."""
        sock = self._sock
        if sock is None:
            return
        for _ in range(READ_BURST):
            try:
                data, addr = sock.recvfrom(RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error reported on the UDP socket: nothing to read
                continue
            self._on_datagram(data, addr)

    async def aclose(self) -> None:
        self.close()

    async def __aenter__(self) -> Subscription:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def __aiter__(self) -> Subscription:
        return self

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        self.stats.datagrams += 1
        if len(self._backlog) >= BACKLOG_MAX:
            self._backlog.popleft()
            self.stats.backlog_drops += 1
        self._backlog.append((data, addr))
        self._wake()

    async def __anext__(self) -> tuple[str, Message]:
        await self.start()
        reasm = self.stats.reassembler
        assert reasm is not None
        while True:
            while self._backlog:
                data, addr = self._backlog.popleft()
                record = reasm.feed(data, self.clock.now(), addr)
                if record is None:
                    continue
                try:
                    topic, msg = decode(record)
                except CodecError:
                    self.stats.bad_records += 1
                    continue
                self.stats.messages += 1
                return topic, msg
            if self._closed:
                raise StopAsyncIteration
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None


def subscribe(host: str = "0.0.0.0", port: int = DEFAULT_PORT,
              clock: Clock | None = None) -> Subscription:
    """The telemetry arriving on UDP ``host:port`` as ``(topic, Message)`` pairs.

    Args:
        host: local address to bind; port: UDP port (0 = any free port, see ``.port`` after
            :meth:`Subscription.start`); clock: time base of the reassembly expiry.

    Raises (on start):
        OSError: the port cannot be bound.
    """
    return Subscription(host, port, clock)
