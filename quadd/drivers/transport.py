"""The async part every driver shares: open a pyserial URL, run a session, reconnect.

:func:`run_reconnecting` is the whole connection state machine of a driver:

    closed ──open ok──▶ session ──link lost / error──▶ closed (after a backoff delay)
       ▲                                                  │
       └──────────────open failed (backoff delay)─────────┘

The backoff doubles from ``min_s`` to ``max_s`` and resets once a session has delivered data
(the session calls ``link.healthy()``). Delays and read timeouts are on the injected clock.

Every link counts its bytes (``Link.bytes_read``, ``bytes_written``). Ports are opened through
the context's :class:`~quadd.component.Host` (``ctx.host.open_port``), pyserial's by default
(:func:`open_serial`); a driver only ever sees the :class:`~quadd.component.Port` protocol.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import serial
import serial_asyncio

from quadd.clock import Clock
from quadd.component import Context, Port

#: Exceptions that mean "the port is gone or unusable", not a bug: reconnect.
LINK_ERRORS: tuple[type[BaseException], ...] = (
    OSError, EOFError, serial.SerialException, asyncio.IncompleteReadError, ConnectionError,
)


class LinkLost(Exception):
    """The device stopped answering (timeout) or the port closed."""


#: What ends a session and starts a reconnect.
SESSION_ENDS: tuple[type[BaseException], ...] = (LinkLost, *LINK_ERRORS)


class Backoff:
    """Bounded, growing reconnect delay [s]: min_s, 2·min_s, 4·min_s, … ≤ max_s."""

    def __init__(self, min_s: float, max_s: float, factor: float = 2.0) -> None:
        if not 0 < min_s <= max_s:
            raise ValueError("need 0 < min_s <= max_s")
        self.min_s, self.max_s, self.factor = min_s, max_s, factor
        self._next = min_s

    def next(self) -> float:
        """The delay to wait now; the following one grows."""
        d = self._next
        self._next = min(self._next * self.factor, self.max_s)
        return d

    def reset(self) -> None:
        self._next = self.min_s


@dataclass
class Link:
    """An open connection handed to a session."""

    port: Port
    url: str
    clock: Clock
    _backoff: Backoff
    bytes_read: int = 0
    bytes_written: int = 0

    def healthy(self) -> None:
        """The device delivers data: the next reconnect starts from the shortest delay."""
        self._backoff.reset()

    async def read(self, timeout_s: float, n: int = 4096) -> bytes:
        """Read up to ``n`` bytes, waiting at most ``timeout_s`` of clock time.

        Raises:
            LinkLost: on timeout or end of stream.
        """
        # a timeout context, not wait_for: Python 3.11's wait_for swallows a cancellation that
        # arrives just as the read completes, and the driver then never stops
        try:
            async with self.clock.timeout(timeout_s):
                data = await self.port.read(n)
        except TimeoutError:
            raise LinkLost(f"no data for {timeout_s:.3g} s") from None
        if not data:
            raise LinkLost("port closed")
        self.bytes_read += len(data)
        return data

    def write(self, data: bytes) -> None:
        """Queue ``data`` for sending (never blocks the loop)."""
        self.bytes_written += len(data)
        self.port.write(data)

    async def drain(self) -> None:
        """Until what was written has left for the operating system."""
        await self.port.drain()

    def at_eof(self) -> bool:
        """The port has closed and every byte was read."""
        return self.port.at_eof()


#: Bytes a reader buffers before pausing the port (asyncio's default StreamReader limit).
STREAM_LIMIT = 2**16


class StreamPort:
    """A :class:`~quadd.component.Port` on an asyncio stream pair."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    async def read(self, n: int) -> bytes:
        return await self.reader.read(n)

    def write(self, data: bytes) -> None:
        self.writer.write(data)

    async def drain(self) -> None:
        await self.writer.drain()

    def at_eof(self) -> bool:
        return self.reader.at_eof()

    def close(self) -> None:
        self.writer.close()


ProtocolFactory = Callable[[asyncio.StreamReader, asyncio.AbstractEventLoop],
                           asyncio.StreamReaderProtocol]


async def open_url(url: str, baudrate: int, protocol_factory: ProtocolFactory | None = None
                   ) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Open a pyserial URL (device, pty path, ``socket://host:port``) as asyncio streams;
    ``protocol_factory`` builds the stream protocol (default: asyncio's own).

    The open itself runs on a thread: for ``socket://`` pyserial connects with a blocking
    ``create_connection`` (up to its 5 s timeout for an unreachable Ethernet Hokuyo), which on
    the loop would stall the control loop for that long on every reconnect attempt.
    """
    loop = asyncio.get_running_loop()
    ser = await loop.run_in_executor(
        None, functools.partial(serial.serial_for_url, url, baudrate=baudrate, timeout=0))
    reader = asyncio.StreamReader(limit=STREAM_LIMIT, loop=loop)
    protocol = (asyncio.StreamReaderProtocol(reader, loop=loop) if protocol_factory is None
                else protocol_factory(reader, loop))
    transport, _ = await serial_asyncio.connection_for_serial(loop, lambda: protocol, ser)
    writer = asyncio.StreamWriter(transport, protocol, reader, loop)
    return reader, writer


async def open_serial(url: str, baudrate: int) -> Port:
    """The vehicle's :class:`~quadd.component.PortOpener`: a pyserial URL as a port."""
    return StreamPort(*await open_url(url, baudrate))


async def run_reconnecting(
    ctx: Context,
    url: str,
    baudrate: int,
    session: Callable[[Link], Awaitable[None]],
    backoff: Backoff,
) -> None:
    """Connect to ``url`` and run ``session`` forever, reconnecting with ``backoff``.

    Counts ``connect_failures``, ``reconnects`` (sessions after the first) and ``link_errors``
    in ``ctx``; logs ``link.connect_failed``, ``link.connected``, ``link.lost``. Returns only by
    cancellation; a bug in ``session`` (an exception outside :data:`LINK_ERRORS` and
    :class:`LinkLost`) propagates to the supervisor.
    """
    log = ctx.log
    sessions = 0
    open_port = ctx.host.open_port or open_serial
    while True:
        try:
            port = await open_port(url, baudrate)
        except LINK_ERRORS as exc:
            delay = backoff.next()
            ctx.count("connect_failures")
            log.warning("link.connect_failed", url=url, error=str(exc), retry_in_s=delay)
            ctx.alarm("link_lost")
            await ctx.clock.sleep(delay)
            continue
        if sessions:
            ctx.count("reconnects")
        sessions += 1
        log.info("link.connected", url=url)
        link = Link(port, url, ctx.clock, backoff)
        try:
            await session(link)
        except SESSION_ENDS as exc:
            ctx.count("link_errors")
            ctx.alarm("link_lost")
            delay = backoff.next()
            log.warning("link.lost", url=url, error=str(exc) or type(exc).__name__,
                        retry_in_s=delay)
            _close(port)
            await ctx.clock.sleep(delay)
            continue
        except BaseException:
            _close(port)
            raise
        _close(port)


def _close(port: Port) -> None:
    # closing a dead port must never mask the error that brought us here
    with contextlib.suppress(Exception):
        port.close()
