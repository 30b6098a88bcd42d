"""The daemon's device links through the lock-step barrier: the simulator's :class:`Host`.

The flight code opens its device ports and runs its worker threads through the context's
:class:`quadd.component.Host`. In lock-step the simulator hands the daemon a
:class:`GatedHost`:

* ``open_port`` wraps each simulated device's pty in a :class:`GatedPort`: the driver reads
  only the bytes the barrier released (:class:`ByteGate`), so it gets each step's bytes as one
  chunk at one clock time however the host delivered them, and what it writes is held until
  the step's end;
* ``run_in_thread`` keeps every job it started until it completes; the clock's settle awaits
  them (:meth:`quadd.sim.eventclock.LockstepClock.add_hold`), so a scan job takes no
  simulated time.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from concurrent.futures import Executor
from typing import Any, TypeVar

from quadd.component import Host, Port
from quadd.drivers.transport import StreamPort, open_serial, open_url
from quadd.sim.eventclock import LockstepClock

T = TypeVar("T")


class ByteGate:
    """The bytes of one device link through the lock-step barrier (the daemon's side).

    The transport counts what arrives (``received``, every connection of the link together)
    and what the driver reads (``consumed``) and writes (``written``); a reader may take bytes
    only up to ``released``, which the barrier raises once per step. So the driver sees each
    step's bytes as one chunk at one clock time, however the host delivered them. What the
    driver writes is held (:meth:`queue`) until the barrier's :meth:`flush` at the step's end:
    the other process reads it only then anyway, and one write per step wakes it once.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.received = 0
        self.released = 0
        self.consumed = 0
        self.written = 0
        self.connections = 0
        self._changed = asyncio.Event()
        self._out = bytearray()
        self._writer: Callable[[bytes], object] | None = None
        self.passthrough = False  # the barrier has ended: bytes flow freely

    def _poke(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    def on_received(self, n: int) -> None:
        """The transport got ``n`` more bytes (call on the loop)."""
        self.received += n
        self._poke()

    def on_connected(self, write: Callable[[bytes], object] | None = None) -> None:
        """A new connection; ``write`` sends bytes on it (for :meth:`flush`)."""
        self.connections += 1
        self._writer = write
        self._out.clear()  # bytes held for the old connection are lost with it
        self._poke()

    def queue(self, data: bytes) -> None:
        """The driver wrote ``data``: counted now, sent at :meth:`flush`."""
        self.written += len(data)
        if self._writer is None:
            return
        if self.passthrough:
            self._writer(data)
            return
        self._out += data

    def flush(self) -> None:
        """Send what the driver wrote since the last flush (the barrier, at the step's end)."""
        if self._out and self._writer is not None:
            self._writer(bytes(self._out))
        self._out.clear()

    def on_lost(self) -> None:
        """The port closed: wake a gated reader so that it sees the end of the stream."""
        self._poke()

    def release(self, total: int) -> None:
        """Let readers take bytes up to ``total`` (cumulative, never lowered)."""
        if total > self.released:
            self.released = total
            self._poke()

    def open_up(self) -> None:
        """The barrier has ended: send what is held, and from now on gate nothing."""
        self.flush()
        self.passthrough = True
        self._poke()

    def readable(self) -> int:
        """Bytes released and not yet read."""
        return self.released - self.consumed

    async def wait_readable(self, at_eof: Callable[[], bool]) -> None:
        """Until bytes are released (or ``at_eof()``: the reader then sees the end)."""
        while self.readable() <= 0 and not at_eof() and not self.passthrough:
            await self._changed.wait()

    async def wait_received(self, total: int) -> None:
        """Until ``received >= total`` (real time: the bytes are on their way)."""
        while self.received < total:
            await self._changed.wait()

    async def wait_connected(self) -> None:
        while not self.connections:
            await self._changed.wait()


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
        return bool(r)

    def connection_lost(self, exc: Exception | None) -> None:
        super().connection_lost(exc)
        self._gate.on_lost()


class GatedPort(StreamPort):
    """A device port whose reads wait for the barrier and whose writes wait for the step's end
    (while the gate is closed; once it is open, a plain port)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                 gate: ByteGate) -> None:
        super().__init__(reader, writer)
        self.gate = gate

    async def read(self, n: int) -> bytes:
        gate = self.gate
        if not gate.passthrough:
            await gate.wait_readable(self.reader.at_eof)
            if not gate.passthrough:
                n = max(1, min(n, gate.readable()))
        data = await self.reader.read(n)
        gate.consumed += len(data)
        return data

    def write(self, data: bytes) -> None:
        self.gate.queue(data)


async def open_gated(url: str, baudrate: int, gate: ByteGate) -> GatedPort:
    """Open ``url`` with every arriving byte counted in ``gate``; the gate's writes go to it."""
    reader, writer = await open_url(
        url, baudrate, lambda r, loop: _CountingProtocol(r, gate, loop))
    gate.on_connected(writer.write)
    return GatedPort(reader, writer, gate)


class GatedHost:
    """The lock-step daemon's device ports and worker threads (see the module docstring).

    Args:
        clock: the daemon's clock; its settle waits for this host's thread jobs.
    """

    def __init__(self, clock: LockstepClock) -> None:
        self.clock = clock
        self._gates: dict[str, ByteGate] = {}
        self._jobs: list[asyncio.Future[Any]] = []
        clock.add_hold(self._busy)

    def add_gate(self, url: str, name: str) -> ByteGate:
        """Put the device link at ``url`` through the barrier under ``name``."""
        g = self._gates[url] = ByteGate(name)
        return g

    @property
    def gates(self) -> dict[str, ByteGate]:
        """By device name."""
        return {g.name: g for g in self._gates.values()}

    def host(self) -> Host:
        """The :class:`~quadd.component.Host` to give the daemon."""
        return Host(open_port=self.open_port, run_in_thread=self.run_in_thread)

    async def open_port(self, url: str, baudrate: int) -> Port:
        """A gated port for a gated URL while the barrier runs; else a plain serial port."""
        gate = None if self.clock.free_running else self._gates.get(url)
        if gate is None:
            return await open_serial(url, baudrate)
        return await open_gated(url, baudrate, gate)

    def run_in_thread(self, executor: Executor, fn: Callable[..., T], *args: object
                      ) -> asyncio.Future[T]:
        fut = asyncio.get_running_loop().run_in_executor(executor, fn, *args)
        self._jobs.append(fut)
        return fut

    def _busy(self) -> Coroutine[Any, Any, object] | None:
        """None when no thread job runs, else an awaitable that completes with the first
        running one, whatever its outcome (the clock's hold: a job's error is its owner's)."""
        jobs = self._jobs
        while jobs and jobs[0].done():
            jobs.pop(0)
        return asyncio.wait({jobs[0]}) if jobs else None

    def free_run(self) -> None:
        """The barrier has ended: every gate opens (held bytes are sent)."""
        for g in self._gates.values():
            g.open_up()
