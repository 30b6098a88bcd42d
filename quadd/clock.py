"""The one injectable clock: nothing else in quadd reads time (docs/design.md, rule 6).

Clocks with the same methods (``now``, ``sleep_until``, ``sleep``, ``timeout``):

* :class:`MonotonicClock` — the host's monotonic clock, for the vehicle.
* :class:`SimClock` — simulated time that runs ``speed`` times faster than real time, for the
  simulator and tests. Simulated time is derived from the real monotonic clock, so every
  ``sleep_until`` is a real ``asyncio.sleep`` of ``(deadline - now) / speed`` seconds: the event
  loop, sockets and pseudo-terminals keep working unchanged at any speed.
* :class:`ManualClock` — moves only when a test says so.

The simulator brings a discrete-event clock of its own (:mod:`quadd.sim.eventclock`).

``timeout(duration)`` is ``asyncio.timeout`` on the clock's time: a read timeout or watchdog
written with it never fires because the host was slow, only because clock time passed.

All times are seconds (float). ``now()`` is the clock's own time base; it is what every message
``stamp`` holds.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from typing import Protocol


class TimeSource(Protocol):
    """Something that tells the time [s] on some time base."""

    def now(self) -> float:
        """Current time [s] on this clock's time base."""
        ...


class Clock(TimeSource, Protocol):
    """What the daemon needs from a clock."""

    speed: float

    async def sleep_until(self, deadline: float) -> None:
        """Sleep until ``now() >= deadline`` [s]; returns at once if already past."""
        ...

    async def sleep(self, duration: float) -> None:
        """Sleep ``duration`` seconds of this clock's time."""
        ...

    def timeout(self, duration: float) -> contextlib.AbstractAsyncContextManager[asyncio.Timeout]:
        """``async with clock.timeout(d):`` raises ``TimeoutError`` once ``d`` seconds of this
        clock's time passed inside the block (``asyncio.timeout`` semantics)."""
        ...


class MonotonicClock:
    """The real monotonic clock (``time.monotonic``), speed 1."""

    speed = 1.0

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)

    async def sleep(self, duration: float) -> None:
        await asyncio.sleep(max(0.0, duration))

    def timeout(self, duration: float) -> contextlib.AbstractAsyncContextManager[asyncio.Timeout]:
        return asyncio.timeout(max(0.0, duration))


class SimClock:
    """Simulated time running ``speed`` × real time from ``start`` [s].

    ``now() = start + speed · (monotonic() − t0)``. Deterministic code paths must take time from
    message stamps, not from ``now()``, to be bit-repeatable; ``now()`` only paces the run.
    """

    def __init__(self, speed: float = 1.0, start: float = 0.0,
                 origin: float | None = None) -> None:
        """``origin`` is the ``time.monotonic()`` at which simulated time was ``start``;
        pass the same origin to clocks in several processes to share one simulated time."""
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self._start = float(start)
        self._t0 = time.monotonic() if origin is None else float(origin)

    @property
    def origin(self) -> float:
        """``time.monotonic()`` at simulated time ``start``."""
        return self._t0

    def now(self) -> float:
        return self._start + self.speed * (time.monotonic() - self._t0)

    def real_delay(self, duration: float) -> float:
        """Real seconds that ``duration`` simulated seconds take."""
        return max(0.0, duration) / self.speed

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - self.now()
        if delay > 0:
            await asyncio.sleep(delay / self.speed)

    async def sleep(self, duration: float) -> None:
        await asyncio.sleep(self.real_delay(duration))

    def timeout(self, duration: float) -> contextlib.AbstractAsyncContextManager[asyncio.Timeout]:
        return asyncio.timeout(self.real_delay(duration))


class ManualClock:
    """A clock that moves only when told to (``advance``); for pure unit tests.

    ``sleep_until`` yields to the loop until another task advanced the time past the deadline.
    """

    speed = 1.0

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._changed = asyncio.Event()

    def now(self) -> float:
        return self._now

    def advance(self, duration: float) -> None:
        """Move time forward by ``duration`` seconds and wake sleepers."""
        self._now += max(0.0, duration)
        self._changed.set()
        self._changed = asyncio.Event()

    async def sleep_until(self, deadline: float) -> None:
        while self._now < deadline:
            await self._changed.wait()

    async def sleep(self, duration: float) -> None:
        await self.sleep_until(self._now + duration)

    @contextlib.asynccontextmanager
    async def timeout(self, duration: float) -> AsyncIterator[asyncio.Timeout]:
        deadline = self._now + max(0.0, duration)
        async with asyncio.timeout(None) as cm:
            async def expire() -> None:
                await self.sleep_until(deadline)
                cm.reschedule(asyncio.get_running_loop().time())

            watcher = asyncio.create_task(expire())
            try:
                yield cm
            finally:
                watcher.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await watcher
