"""What every long-lived part of the daemon is: a :class:`Component` run under supervision.

A component is an object with a ``name``, two flags and one coroutine, ``run(ctx)``. It gets
everything from its :class:`Context`: the bus, the clock, a bound logger, its counters, the
:class:`Host` (how it reaches device ports and worker threads), and ``ready()`` to tell the
daemon it is up (a driver after its handshake). ``run`` should run until cancelled; an
exception is a failure that the supervisor logs, counts and restarts with backoff.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import structlog

from quadd.bus import Bus
from quadd.clock import Clock, TickHooks

T = TypeVar("T")


class Component(Protocol):
    """The contract of a supervised task.

    Attributes:
        name: short unique name (``laser``, ``imu``, ``fc``, ``estimation``, ``control`` …).
        critical: flight-critical — a restart storm stops the daemon (neutral command first).
        required: the daemon waits for its ``ready()`` before starting the control stage.
        stage: ``"main"`` (started first) or ``"control"`` (started once required components
            are ready, or their ready timeout passed).
    """

    name: str
    critical: bool
    required: bool
    stage: str

    async def run(self, ctx: Context) -> None: ...


class Port(Protocol):
    """An open byte stream to a device (a serial line, a pty, a TCP socket)."""

    async def read(self, n: int) -> bytes:
        """Up to ``n`` bytes as soon as some are there; ``b""`` at the end of the stream."""
        ...

    def write(self, data: bytes) -> None:
        """Queue ``data`` for sending; never blocks."""
        ...

    async def drain(self) -> None:
        """Until what was written has been handed to the operating system."""
        ...

    def at_eof(self) -> bool:
        """The stream has ended and every byte of it was read."""
        ...

    def close(self) -> None: ...


class PortOpener(Protocol):
    """Opens a device URL (a pyserial URL: a device, a pty path, ``socket://host:port``)."""

    def __call__(self, url: str, baudrate: int) -> Awaitable[Port]: ...


class ThreadRunner(Protocol):
    """Runs ``fn(*args)`` on one of ``executor``'s threads; the result as an asyncio future."""

    def __call__(self, executor: Executor, fn: Callable[..., T], *args: object
                 ) -> asyncio.Future[T]: ...


def run_in_executor(executor: Executor, fn: Callable[..., T], *args: object
                    ) -> asyncio.Future[T]:
    """The vehicle's :class:`ThreadRunner`: the running loop's ``run_in_executor``."""
    return asyncio.get_running_loop().run_in_executor(executor, fn, *args)


@dataclass(frozen=True)
class Host:
    """How components reach the machine beyond the bus and the clock.

    On the vehicle device ports are pyserial ports (``open_port`` None:
    :func:`quadd.drivers.transport.open_serial`) and work off the loop goes to
    ``loop.run_in_executor``. The simulator substitutes both, to hand each simulated time
    step's bytes to the drivers at once and to let no clock time pass while a worker thread
    computes (see docs/design.md, "the simulator's seams"). ``ticks`` are run by the control
    loop at the start of each tick (the device ports read on its schedule); one daemon's
    components share them.
    """

    open_port: PortOpener | None = None
    run_in_thread: ThreadRunner = run_in_executor
    ticks: TickHooks = field(default_factory=TickHooks)


@dataclass
class Context:
    """What a component may use. Counters survive restarts (they belong to the supervisor)."""

    name: str
    bus: Bus
    clock: Clock
    log: structlog.typing.FilteringBoundLogger
    counters: dict[str, float] = field(default_factory=dict)
    ready_event: asyncio.Event = field(default_factory=asyncio.Event)
    alarms: set[str] = field(default_factory=set)
    watchdog: Callable[[], object] = lambda: None
    host: Host = field(default_factory=Host)

    def ready(self) -> None:
        """Tell the daemon this component is up (idempotent)."""
        self.ready_event.set()

    def count(self, key: str, n: float = 1) -> None:
        """Add ``n`` to counter ``key`` (published in ``health``)."""
        self.counters[key] = self.counters.get(key, 0) + n

    def alarm(self, name: str, active: bool = True) -> None:
        """Raise or clear alarm ``name`` (published in ``health``)."""
        (self.alarms.add if active else self.alarms.discard)(name)
