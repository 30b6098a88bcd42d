"""The one injectable clock (DESIGN rule 6): nothing else in quadd reads time.

Clocks with the same methods (``now``, ``sleep_until``, ``sleep``, ``timeout``):

* :class:`MonotonicClock` — the host's monotonic clock, for the vehicle.
* :class:`SimClock` — simulated time that runs ``speed`` times faster than real time, for the
  simulator and tests. Simulated time is derived from the real monotonic clock, so every
  ``sleep_until`` is a real ``asyncio.sleep`` of ``(deadline - now) / speed`` seconds: the event
  loop, sockets and pseudo-terminals keep working unchanged at any speed.
* :class:`ManualClock` — moves only when a test says so.
* :class:`LockstepClock` — a discrete-event clock moved by a barrier
  (:mod:`quadd.sim.lockstep`): time stands still while the process computes, so a run does not
  depend on how the host schedules it.

``timeout(duration)`` is ``asyncio.timeout`` on the clock's time: a read timeout or watchdog
written with it never fires because the host was slow, only because clock time passed.

All times are seconds (float). ``now()`` is the clock's own time base; it is what every message
``stamp`` holds.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Protocol


class Clock(Protocol):
    """What the daemon needs from a clock."""

    speed: float

    def now(self) -> float:
        """Current time [s] on this clock's time base."""
        ...

    async def sleep_until(self, deadline: float) -> None:
        """Sleep until ``now() >= deadline`` [s]; returns at once if already past."""
        ...

    async def sleep(self, duration: float) -> None:
        """Sleep ``duration`` seconds of this clock's time."""
        ...

    def timeout(self, duration: float) -> contextlib.AbstractAsyncContextManager:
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

    def timeout(self, duration: float) -> contextlib.AbstractAsyncContextManager:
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

    def timeout(self, duration: float) -> contextlib.AbstractAsyncContextManager:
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


#: Rounds of ``asyncio.sleep(0)`` after which a loop that still has ready callbacks is a loop
#: that never settles (a task yielding in a busy loop): a bug, reported instead of hanging.
SETTLE_MAX_ROUNDS = 100_000
#: Without the loop's ready queue to look at (not CPython's asyncio), yield this many rounds.
SETTLE_FALLBACK_ROUNDS = 50


class _Entry:
    """One scheduled callback of a :class:`LockstepClock` (cancellable)."""

    __slots__ = ("callback", "deadline", "seq", "timer")

    def __init__(self, deadline: float, seq: int, callback: Callable[[], object]) -> None:
        self.deadline, self.seq, self.callback = deadline, seq, callback
        self.timer: asyncio.TimerHandle | None = None

    def __lt__(self, other: _Entry) -> bool:
        return (self.deadline, self.seq) < (other.deadline, other.seq)

    def cancel(self) -> None:
        self.callback = None  # type: ignore[assignment]
        if self.timer is not None:
            self.timer.cancel()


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


class LockstepClock:
    """Discrete-event time moved only by :meth:`advance_to` (the lock-step barrier's side).

    Sleepers and :meth:`timeout` deadlines sit in one heap; ``advance_to(t)`` wakes them in
    deadline order, ``now()`` being each deadline in turn, and lets the loop settle after each
    (:meth:`settle`: no callback ready and no *hold* busy, e.g. the estimation thread), then
    stands at ``t``. Computing takes no clock time: a control tick at 20 ms sees ``now()`` = 20 ms
    exactly, however long the host took. :meth:`free_run` turns it into a real-time clock from
    where it stands (for shutdown, when no barrier moves it any more).

    Args:
        start: the first ``now()`` [s].
        speed: the pacing bound of the run (simulated s per real s; the barrier enforces it,
            the daemon scales its GIL switch interval with it); ``free_run`` uses it too.
    """

    def __init__(self, start: float = 0.0, speed: float = 1.0) -> None:
        if not speed > 0 or not math.isfinite(speed):
            raise ValueError(f"speed must be finite and > 0, got {speed!r}")
        self.speed = float(speed)
        self._now = float(start)
        self._heap: list[_Entry] = []
        self._seq = itertools.count()
        self._free: tuple[float, float] | None = None  # (monotonic, now) at free_run
        self._gates: dict[str, ByteGate] = {}
        self._holds: list[Callable[[], Awaitable[object] | None]] = []
        self.settle_rounds = 0  # asyncio.sleep(0) rounds spent settling (a cost figure)

    # -- the Clock protocol ----------------------------------------------------------------------
    def now(self) -> float:
        if self._free is not None:
            m0, t0 = self._free
            return t0 + self.speed * (time.monotonic() - m0)
        return self._now

    def call_at(self, deadline: float, callback: Callable[[], object]) -> _Entry:
        """Run ``callback`` (on the loop) when clock time reaches ``deadline`` [s]."""
        e = _Entry(float(deadline), next(self._seq), callback)
        if self._free is not None:
            e.timer = asyncio.get_running_loop().call_later(
                max(0.0, deadline - self.now()) / self.speed, callback)
        else:
            heapq.heappush(self._heap, e)
        return e

    async def sleep_until(self, deadline: float) -> None:
        if deadline <= self.now():
            return
        fut = asyncio.get_running_loop().create_future()
        e = self.call_at(deadline, lambda: fut.done() or fut.set_result(None))
        try:
            await fut
        finally:
            e.cancel()

    async def sleep(self, duration: float) -> None:
        await self.sleep_until(self.now() + duration)

    @contextlib.asynccontextmanager
    async def timeout(self, duration: float) -> AsyncIterator[asyncio.Timeout]:
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(None) as cm:
            # at the clock deadline, asyncio's own timeout fires at once: same cancellation
            # and TimeoutError semantics as asyncio.timeout
            if duration <= 0:  # as asyncio.timeout(0): expired at once, not at the next step
                cm.reschedule(loop.time())
            e = self.call_at(self.now() + max(0.0, duration),
                             lambda: cm.expired() or cm.reschedule(loop.time()))
            try:
                yield cm
            finally:
                e.cancel()

    # -- the barrier's side ----------------------------------------------------------------------
    def next_deadline(self) -> float:
        """The earliest pending deadline [s] (inf if none)."""
        while self._heap and self._heap[0].callback is None:
            heapq.heappop(self._heap)
        return self._heap[0].deadline if self._heap else math.inf

    def add_hold(self, hold: Callable[[], Awaitable[object] | None]) -> None:
        """``hold()`` returns an awaitable while some work off the loop is running (a worker
        thread), None when idle; :meth:`settle` awaits it, so that work takes no clock time."""
        self._holds.append(hold)

    def add_gate(self, url: str, name: str) -> ByteGate:
        """Put the device link at ``url`` through the barrier under ``name``."""
        g = self._gates[url] = ByteGate(name)
        return g

    def gate(self, url: str) -> ByteGate | None:
        """The barrier's gate of ``url`` (the transport asks on connect), or None."""
        return None if self._free is not None else self._gates.get(url)

    @property
    def gates(self) -> dict[str, ByteGate]:
        """By device name."""
        return {g.name: g for g in self._gates.values()}

    async def settle(self) -> None:
        """Return when the loop is quiescent: no callback ready, every hold idle.

        Raises:
            RuntimeError: the loop is still busy after :data:`SETTLE_MAX_ROUNDS` rounds.
        """
        loop = asyncio.get_running_loop()
        ready = getattr(loop, "_ready", None)  # CPython's queue of runnable callbacks
        while True:
            rounds = 0
            while True:
                await asyncio.sleep(0)
                rounds += 1
                if (not ready) if ready is not None else rounds >= SETTLE_FALLBACK_ROUNDS:
                    break
                if rounds >= SETTLE_MAX_ROUNDS:
                    raise RuntimeError("the event loop does not settle (a busy-yielding task?)")
            self.settle_rounds += rounds
            for hold in self._holds:
                aw = hold()
                if aw is not None:
                    await aw
                    break
            else:
                return

    async def advance_to(self, t: float) -> None:
        """Wake every sleeper with a deadline ≤ ``t`` in deadline order (``now()`` = its
        deadline; settled after each), then stand at ``t``. Never goes backwards."""
        if self._free is not None:
            raise RuntimeError("a free-running lock-step clock is not advanced")
        heap = self._heap
        while self.next_deadline() <= t:
            d = heap[0].deadline
            self._now = max(self._now, d)
            while heap and heap[0].deadline <= d:
                e = heapq.heappop(heap)
                cb = e.callback
                if cb is not None:
                    e.callback = None  # type: ignore[assignment]
                    cb()
            await self.settle()
        self._now = max(self._now, float(t))

    def free_run(self) -> None:
        """From now on time runs at ``speed`` × real time and pending deadlines become real
        timers (the barrier has ended; a shutdown must not wait for a step)."""
        if self._free is not None:
            return
        self._free = (time.monotonic(), self._now)
        loop = asyncio.get_running_loop()
        for e in self._heap:
            if e.callback is not None:
                e.timer = loop.call_later(max(0.0, e.deadline - self._now) / self.speed,
                                          e.callback)
        self._heap.clear()
        for g in self._gates.values():
            g.open_up()
