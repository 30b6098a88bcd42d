"""The async part every driver shares: open a pyserial URL, run a session, reconnect.

:func:`run_reconnecting` is the whole connection state machine of a driver:

    closed ──open ok──▶ session ──link lost / error──▶ closed (after a backoff delay)
       ▲                                                  │
       └──────────────open failed (backoff delay)─────────┘

The backoff doubles from ``min_s`` to ``max_s`` and resets once a session has delivered data
(the session calls ``link.healthy()``). Delays and read timeouts are on the injected clock.

Every link counts its bytes (``Link.bytes_read``, ``bytes_written``). Under a lock-step clock
(:class:`quadd.clock.LockstepClock`) a link whose URL the clock gates reads only the bytes the
barrier released (:class:`quadd.clock.ByteGate`): a driver then gets each simulation step's
bytes as one chunk, at one clock time, however the host delivered them.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import serial
import serial_asyncio

from quadd.clock import ByteGate, Clock
from quadd.component import Context

#: Exceptions that mean "the port is gone or unusable", not a bug: reconnect.
LINK_ERRORS: tuple[type[BaseException], ...] = (
    OSError, EOFError, serial.SerialException, asyncio.IncompleteReadError, ConnectionError,
)


class LinkLost(Exception):
    """The device stopped answering (timeout) or the port closed."""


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

    reader: asyncio.StreamReader
    writer: asyncio.StreamWriter
    url: str
    clock: Clock
    _backoff: Backoff
    gate: ByteGate | None = None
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
        gate = self.gate
        try:
            async with self.clock.timeout(timeout_s):
                if gate is not None and not gate.passthrough:
                    await gate.wait_readable(self.reader.at_eof)
                    if not gate.passthrough:
                        n = max(1, min(n, gate.readable()))
                data = await self.reader.read(n)
        except TimeoutError:
            raise LinkLost(f"no data for {timeout_s:.3g} s") from None
        if not data:
            raise LinkLost("port closed")
        self.bytes_read += len(data)
        if gate is not None:
            gate.consumed += len(data)
        return data

    def write(self, data: bytes) -> None:
        """Queue ``data`` for sending (never blocks the loop; under a lock-step gate it goes
        out at the step's end)."""
        self.bytes_written += len(data)
        if self.gate is not None:
            self.gate.queue(data)
        else:
            self.writer.write(data)


#: Bytes a reader buffers before pausing the port (asyncio's default StreamReader limit).
STREAM_LIMIT = 2**16


class _CountingProtocol(asyncio.StreamReaderProtocol):
    """A stream protocol that tells a :class:`ByteGate` what arrived and when the port closed."""

    def __init__(self, reader: asyncio.StreamReader, gate: ByteGate,
                 loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(reader, loop=loop)
        self._gate = gate

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._gate.on_received(len(data))

    def eof_received(self) -> bool:
        r = super().eof_received()
        self._gate.on_lost()
        return r

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        self._gate.on_lost()


async def open_url(url: str, baudrate: int, gate: ByteGate | None = None
                   ) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Open a pyserial URL (device, pty path, ``socket://host:port``) as asyncio streams;
    with a ``gate``, every byte that arrives is counted in it.

    The open itself runs on a thread: for ``socket://`` pyserial connects with a blocking
    ``create_connection`` (up to its 5 s timeout for an unreachable Ethernet Hokuyo), which on
    the loop would stall the control loop for that long on every reconnect attempt.
    """
    loop = asyncio.get_running_loop()
    ser = await loop.run_in_executor(
        None, functools.partial(serial.serial_for_url, url, baudrate=baudrate, timeout=0))
    reader = asyncio.StreamReader(limit=STREAM_LIMIT, loop=loop)
    protocol = (asyncio.StreamReaderProtocol(reader, loop=loop) if gate is None
                else _CountingProtocol(reader, gate, loop))
    transport, _ = await serial_asyncio.connection_for_serial(loop, lambda: protocol, ser)
    writer = asyncio.StreamWriter(transport, protocol, reader, loop)
    return reader, writer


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
    gate_of = getattr(ctx.clock, "gate", None)  # a lock-step clock gates its device links
    while True:
        gate = gate_of(url) if gate_of is not None else None
        try:
            reader, writer = await open_url(url, baudrate, gate)
        except LINK_ERRORS as exc:
            delay = backoff.next()
            ctx.count("connect_failures")
            log.warning("link.connect_failed", url=url, error=str(exc), retry_in_s=delay)  # type: ignore[attr-defined]
            ctx.alarm("link_lost")
            await ctx.clock.sleep(delay)
            continue
        if sessions:
            ctx.count("reconnects")
        sessions += 1
        log.info("link.connected", url=url)  # type: ignore[attr-defined]
        link = Link(reader, writer, url, ctx.clock, backoff, gate)
        if gate is not None:
            gate.on_connected(writer.write)
        try:
            await session(link)
        except (LinkLost, *LINK_ERRORS) as exc:
            ctx.count("link_errors")
            ctx.alarm("link_lost")
            delay = backoff.next()
            log.warning("link.lost", url=url, error=str(exc) or type(exc).__name__,  # type: ignore[attr-defined]
                        retry_in_s=delay)
            _close(writer)
            await ctx.clock.sleep(delay)
            continue
        except BaseException:
            _close(writer)
            raise
        _close(writer)


def _close(writer: asyncio.StreamWriter) -> None:
    # closing a dead port must never mask the error that brought us here
    with contextlib.suppress(Exception):
        writer.close()
