"""The async part every driver shares: open a pyserial URL, run a session, reconnect.

:func:`run_reconnecting` is the whole connection state machine of a driver:

    closed ──open ok──▶ session ──link lost / error──▶ closed (after a backoff delay)
       ▲                                                  │
       └──────────────open failed (backoff delay)─────────┘

The backoff doubles from ``min_s`` to ``max_s`` and resets once a session has delivered data
(the session calls ``link.healthy()``). Delays and read timeouts are on the injected clock.

Every link counts its bytes (``Link.bytes_read``, ``bytes_written``). Ports are opened through
the context's :class:`~quadd.component.Host` (``ctx.host.open_port``), by default
:func:`open_serial` (a :class:`~quadd.drivers.fdport.FdPort` on the device pyserial opened); a
driver only ever sees the :class:`~quadd.component.Port` protocol. A session asks and waits
with :meth:`Link.read` (handshakes: one :class:`~quadd.clock.Deadline` timer across its reads)
and hands its streaming phase to :meth:`Link.stream` (the bytes go to the driver's parser from
the port's own reader callback where the port allows it).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import operator
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import serial
import serial_asyncio

from quadd.clock import Cancellable, Clock, Deadline, TickHooks
from quadd.component import Context, Port
from quadd.drivers.fdport import check_wake_bytes, open_fd_port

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
    #: the control ticks a stream ``at_ticks`` is read at (the daemon's, ``ctx.host.ticks``)
    ticks: TickHooks | None = None
    #: the read timeouts' one timer (see :class:`~quadd.clock.Deadline`)
    deadline: Deadline = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.deadline = Deadline(self.clock)

    def healthy(self) -> None:
        """The device delivers data: the next reconnect starts from the shortest delay."""
        self._backoff.reset()

    async def read(self, timeout_s: float, n: int = 4096) -> bytes:
        """Read up to ``n`` bytes, waiting at most ``timeout_s`` of clock time.

        Raises:
            LinkLost: on timeout or end of stream.
        """
        # a timeout with asyncio.timeout's semantics, not wait_for: Python 3.11's wait_for
        # swallows a cancellation that arrives just as the read completes, and the driver then
        # never stops
        try:
            data = await self.deadline.wait(self.port.read(n), timeout_s)
        except TimeoutError:
            raise LinkLost(f"no data for {timeout_s:.3g} s") from None
        if not data:
            raise LinkLost("port closed")
        self.bytes_read += len(data)
        return data

    async def stream(self, consume: Callable[[bytes], bool], timeout_s: float,
                     last_progress: Callable[[], float], what: str, *,
                     at_ticks: bool = False, wake_bytes: int = 1) -> None:
        """Hand every chunk that arrives to ``consume(data)`` until it returns True (then
        return), raises (that propagates), or ``timeout_s`` of clock time pass after
        ``last_progress()`` (the clock time the driver last saw something useful: a sample, a
        valid frame).

        On a port that can hand its bytes over directly (``attach``: the vehicle's
        :class:`~quadd.drivers.fdport.FdPort`) ``consume`` runs in the port's own reader
        callback and the timeout is one re-armed timer, so a chunk costs one loop callback
        and no task wake-up; on any other port it is a loop of :meth:`read`. There, too:

        * ``at_ticks``: the port is also read at the start of every control tick
          (:attr:`ticks`), so what arrived before a tick is consumed before it, in the same
          wake-up of the loop;
        * ``wake_bytes``: while the ticks read the port, it wakes the loop by itself only once
          that many bytes wait (``FdPort.set_wake_bytes``); what waits below that is read at
          the next tick. Raised at the first tick; back to 1 at the first timeout check
          (every ``timeout_s`` at most) that saw no tick since the one before, and when the
          stream ends (the next handshake's reads). The timeout check reads the port before
          it decides.

        Raises:
            LinkLost: ``no {what} for {timeout_s} s``, or the port closed.
            ValueError: ``wake_bytes`` outside 1 … ``MAX_WAKE_BYTES`` (a terminal's ``VMIN``).
        """
        check_wake_bytes(wake_bytes)  # now: the ticks raise the threshold later
        if getattr(self.port, "attach", None) is None:
            await self._read_loop(consume, timeout_s, last_progress, what)
            return
        phase = _AttachedStream(self, consume, timeout_s, last_progress, what, wake_bytes)
        await phase.run(self.ticks if at_ticks else None)

    async def _read_loop(self, consume: Callable[[bytes], bool], timeout_s: float,
                         last_progress: Callable[[], float], what: str) -> None:
        while True:
            left = last_progress() + timeout_s - self.clock.now()
            if left <= 0:
                raise LinkLost(f"no {what} for {timeout_s:.3g} s")
            try:
                data = await self.read(left)
            except LinkLost:
                if self.port.at_eof():
                    raise
                continue  # a read timeout: the deadline above decides
            if consume(data):
                return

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


class _AttachedStream:
    """One :meth:`Link.stream` phase on a port that hands its bytes over (``attach``: an
    :class:`~quadd.drivers.fdport.FdPort`): the state its three callbacks share — the port's
    reader (:meth:`on_data`, :meth:`on_end`), the timeout timer (:meth:`check`) and the
    control ticks (:meth:`tick`).

    The wake threshold holds only while the ticks read the port: raised at a tick, lowered
    again by a timeout check that saw no tick since the one before, and when the phase ends.
    """

    def __init__(self, link: Link, consume: Callable[[bytes], bool], timeout_s: float,
                 last_progress: Callable[[], float], what: str, wake_bytes: int) -> None:
        self.link = link
        self.port: Any = link.port
        self.consume = consume
        self.timeout_s = timeout_s
        self.last_progress = last_progress
        self.what = what
        self.wake_bytes = wake_bytes
        self.done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.poll: Callable[[], None] | None = getattr(self.port, "poll", None)
        self.can_wake = wake_bytes > 1 and hasattr(self.port, "set_wake_bytes")
        self.raised = False  # the threshold is above 1 byte now
        self.ticked = False  # a tick read the port since the last timeout check
        self.timer: Cancellable | None = None

    async def run(self, ticks: TickHooks | None) -> None:
        """Until :meth:`finish`: the result, or the error it was given."""
        untick = ticks.add(self.tick) if ticks is not None and self.poll is not None else None
        self.timer = self.link.clock.call_at(self.last_progress() + self.timeout_s, self.check)
        try:
            self.port.attach(self.on_data, self.on_end)
            await self.done
        finally:
            self.port.detach()
            if self.timer is not None:
                self.timer.cancel()
            if untick is not None:
                untick()
            if self.raised:
                self.port.set_wake_bytes(1)

    def finish(self, exc: BaseException | None) -> None:
        if not self.done.done():
            if exc is None:
                self.done.set_result(None)
            else:
                self.done.set_exception(exc)

    def on_data(self, data: bytes) -> None:
        self.link.bytes_read += len(data)
        try:
            if self.consume(data):
                self.finish(None)
        except Exception as exc:  # the driver's error: raised from its task
            self.finish(exc)
        if self.done.done():
            self.port.detach()

    def on_end(self, exc: BaseException | None) -> None:
        self.finish(exc if exc is not None else LinkLost("port closed"))

    def check(self) -> None:
        """The timeout timer: read what waits below the threshold, then decide."""
        if self.raised and not self.ticked:
            self.raised = False
            self.port.set_wake_bytes(1)
        self.ticked = False
        if self.poll is not None and not self.done.done():
            self.poll()
        due = self.last_progress() + self.timeout_s
        if self.link.clock.now() >= due:
            self.finish(LinkLost(f"no {self.what} for {self.timeout_s:.3g} s"))
        elif not self.done.done():
            self.timer = self.link.clock.call_at(due, self.check)

    def tick(self) -> None:
        if self.done.done():
            return
        self.ticked = True
        if self.can_wake and not self.raised:
            self.raised = self.port.set_wake_bytes(self.wake_bytes)
            self.can_wake = self.raised  # no terminal (a socket) takes a threshold: ask once
        self.port.poll()


class ParserCounts:
    """A device parser's counters (``frames`` and the error counters named), counted into the
    context (``ctx.count(name, growth)``) after each chunk the parser was fed. A session's
    parser starts at zero, as this does. ``frames`` grows with nearly every chunk and the
    errors almost never, so the errors are read and compared as one tuple."""

    def __init__(self, ctx: Context, errors: tuple[str, ...]) -> None:
        if len(errors) < 2:
            raise ValueError("ParserCounts needs two or more error counters")
        self._ctx = ctx
        self._names = errors
        self._read_errors = operator.attrgetter(*errors)  # a tuple for two or more names
        self._frames = 0
        self._errors: tuple[int, ...] = (0,) * len(errors)

    def update(self, parser: Any) -> None:
        """Count what ``parser``'s counters grew by since the last call."""
        frames = parser.frames
        if frames != self._frames:
            self._ctx.count("frames", frames - self._frames)
            self._frames = frames
        now = self._read_errors(parser)
        if now != self._errors:
            for key, new, old in zip(self._names, now, self._errors, strict=True):
                if new != old:
                    self._ctx.count(key, new - old)
            self._errors = now


#: Bytes a reader buffers before pausing the port (asyncio's default StreamReader limit).
STREAM_LIMIT = 2**16


class StreamPort:
    """A :class:`~quadd.component.Port` on an asyncio stream pair (the lock-step simulator's
    gated ports build on it)."""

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
    """The vehicle's :class:`~quadd.component.PortOpener`: a pyserial URL as a port
    (:class:`~quadd.drivers.fdport.FdPort`)."""
    return await open_fd_port(url, baudrate)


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
        link = Link(port, url, ctx.clock, backoff, ticks=ctx.host.ticks)
        try:
            await session(link)
        except SESSION_ENDS as exc:
            ctx.count("link_errors")
            ctx.alarm("link_lost")
            delay = backoff.next()
            log.warning("link.lost", url=url, error=str(exc) or type(exc).__name__,
                        retry_in_s=delay)
            _close(link)
            await ctx.clock.sleep(delay)
            continue
        except BaseException:
            _close(link)
            raise
        _close(link)


def _close(link: Link) -> None:
    link.deadline.close()
    # closing a dead port must never mask the error that brought us here
    with contextlib.suppress(Exception):
        link.port.close()
