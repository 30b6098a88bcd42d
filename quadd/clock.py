"""The one injectable clock: nothing else in quadd reads time (docs/design.md, rule 6).

Clocks with the same methods (``now``, ``sleep_until``, ``sleep``, ``timeout``, ``call_at``):

* :class:`MonotonicClock` — the host's monotonic clock, for the vehicle.
* :class:`SimClock` — simulated time that runs ``speed`` times faster than real time, for the
  simulator and tests. Simulated time is derived from the real monotonic clock, so every
  ``sleep_until`` is a real ``asyncio.sleep`` of ``(deadline - now) / speed`` seconds: the event
  loop, sockets and pseudo-terminals keep working unchanged at any speed.
* :class:`ManualClock` — moves only when a test says so.

The simulator brings a discrete-event clock of its own (:mod:`quadd.sim.eventclock`).

``timeout(duration)`` is ``asyncio.timeout`` on the clock's time: a read timeout or watchdog
written with it never fires because the host was slow, only because clock time passed.
``call_at(deadline, callback)`` runs a plain callback at a clock time (a deadline kept armed
across many reads, :class:`Deadline`, instead of one timer per read; a periodic job,
:func:`run_timed`, instead of a task sleeping until each deadline).

All times are seconds (float). ``now()`` is the clock's own time base; it is what every message
``stamp`` holds.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import heapq
import itertools
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Protocol, TypeVar

import structlog

from quadd.cpu import account, run_in

T = TypeVar("T")

_log = structlog.get_logger().bind(component="clock")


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

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Cancellable:
        """Run ``callback()`` on the loop once clock time reaches ``deadline`` [s] (at once,
        from the loop, if it already has)."""
        ...


class Cancellable(Protocol):
    """A scheduled callback (``asyncio.TimerHandle`` and the like)."""

    def cancel(self) -> None: ...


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

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Cancellable:
        # the loop's time is time.monotonic (asyncio's BaseEventLoop.time)
        return asyncio.get_running_loop().call_later(deadline - time.monotonic(), callback)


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

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Cancellable:
        return asyncio.get_running_loop().call_later(self.real_delay(deadline - self.now()),
                                                     callback)


class ManualClock:
    """A clock that moves only when told to (``advance``); for pure unit tests.

    ``sleep_until`` yields to the loop until another task advanced the time past the deadline.
    """

    speed = 1.0

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._changed = asyncio.Event()
        self._timers: list[tuple[float, int, _ManualTimer]] = []
        self._seq = itertools.count()

    def now(self) -> float:
        return self._now

    def advance(self, duration: float) -> None:
        """Move time forward by ``duration`` seconds and wake sleepers."""
        self._now += max(0.0, duration)
        self._changed.set()
        self._changed = asyncio.Event()
        while self._timers and self._timers[0][0] <= self._now:
            heapq.heappop(self._timers)[2].fire()

    def call_at(self, deadline: float, callback: Callable[[], object]) -> Cancellable:
        timer = _ManualTimer(callback, asyncio.get_running_loop())
        if deadline <= self._now:
            timer.fire()
        else:
            heapq.heappush(self._timers, (deadline, next(self._seq), timer))
        return timer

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


class Deadline:
    """Waits that each end at their own clock deadline, with one timer armed across them.

    ``await deadline.wait(aw, timeout_s)`` is ``async with clock.timeout(timeout_s): await aw``
    (the same cancellation and ``TimeoutError`` semantics as ``asyncio.timeout``), for a stream
    of waits in one task — a driver's reads. ``clock.timeout`` arms a timer per wait and cancels
    it when the wait ends early, which is every wait of a healthy device. Here the timer stays
    armed: a wait with a later deadline leaves it as it is; when it fires it only checks whether
    the wait in progress has reached *its* deadline, and re-arms at that deadline if not. A
    device streaming every few ms under a timeout of ``T`` costs one timer every ``T``.

    One wait at a time; :meth:`close` cancels the timer (when the stream ends).
    """

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._at = math.inf  # deadline of the wait in progress [clock s]
        self._timer: Cancellable | None = None
        self._timer_at = math.inf
        self._task: asyncio.Task[object] | None = None
        self._expired = False

    async def wait(self, aw: Awaitable[T], timeout_s: float) -> T:
        """``await aw``, cancelled and turned into ``TimeoutError`` once ``timeout_s`` [s] of
        clock time have passed.

        Raises:
            TimeoutError: the deadline passed first.
            RuntimeError: a wait is already in progress.
        """
        if self._task is not None:
            raise RuntimeError("Deadline.wait: a wait is already in progress")
        task = asyncio.current_task()
        if task is None:
            raise RuntimeError("Deadline.wait needs a task")
        at = self.clock.now() + max(0.0, timeout_s)
        self._at, self._task, self._expired = at, task, False
        if at < self._timer_at:
            if self._timer is not None:
                self._timer.cancel()
            self._arm(at)
        cancelling = task.cancelling()
        try:
            result = await aw
        except asyncio.CancelledError:
            if self._expired and task.uncancel() <= cancelling:
                raise TimeoutError from None
            raise
        finally:
            self._task = None
        if self._expired:  # the awaitable swallowed our cancellation: take it back
            task.uncancel()
        return result

    def close(self) -> None:
        """Cancel the timer (a wait in progress then never times out)."""
        if self._timer is not None:
            self._timer.cancel()
        self._timer, self._timer_at = None, math.inf

    def _arm(self, at: float) -> None:
        self._timer_at = at
        self._timer = self.clock.call_at(at, self._fire)

    def _fire(self) -> None:
        self._timer, self._timer_at = None, math.inf
        task = self._task
        if task is None:  # between waits: the next wait arms again
            return
        if self.clock.now() >= self._at:
            self._expired = True
            task.cancel()
        else:
            self._arm(self._at)


async def run_timed(clock: Clock, deadline: float, step: Callable[[], float]) -> None:
    """Run ``step()`` at clock time ``deadline`` [s], then at the deadline it returns, and so
    on, until the awaiting task is cancelled or ``step`` raises (raised here, even when the
    task is cancelled in the same loop iteration).

    Each call is a clock timer's own callback (``clock.call_at``), in the awaiting task's
    context: a periodic job costs the loop one timer and one callback a period, where a task
    sleeping until each deadline costs a timer, a future and a task step (two loop
    iterations). ``step`` must not await; it runs on the loop's thread.
    """
    failed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
    timer: Cancellable | None = None

    def fire() -> None:
        nonlocal timer
        timer = None
        if failed.done():
            return
        try:
            at = step()
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # raised from the awaiting task; a CancelledError the
            # step caught from a future it read would end the job silently: a failure too
            failed.set_exception(exc if isinstance(exc, Exception)
                                 else RuntimeError(f"periodic step raised {exc!r}"))
            return
        timer = clock.call_at(at, fire)

    timer = clock.call_at(deadline, fire)
    try:
        await failed
    finally:
        if timer is not None:
            timer.cancel()
        error = failed.exception() if failed.done() and not failed.cancelled() else None
        if error is not None:  # also when the task was cancelled before it saw the error
            raise error


class TickHooks:
    """Functions run at the start of every control tick, before the tick reads its inputs.

    The device ports read on the control loop's schedule register here (a driver's streaming
    phase, :meth:`quadd.drivers.transport.Link.stream` with ``at_ticks``): the loop wakes
    once for the tick and the reads, and the tick still sees every sample that arrived before
    it. Each function runs in the context it was added from (a copy taken then), so its CPU
    time is charged to the component that added it, not to the control loop (with an
    :class:`~quadd.cpu.AccountingLoop` running). A function that raises is logged, counted in
    :attr:`failures` and removed (a port it read falls back to waking the loop by itself, see
    :meth:`~quadd.drivers.transport.Link.stream`): it never stops the tick nor the others.
    """

    def __init__(self) -> None:
        self._hooks: list[tuple[contextvars.Context, Callable[[], None]]] = []
        self.failures = 0

    def add(self, fn: Callable[[], None]) -> Callable[[], None]:
        """Run ``fn()`` at every tick from now on; returns the function that removes it."""
        entry = (contextvars.copy_context(), fn)
        self._hooks.append(entry)

        def remove() -> None:
            with contextlib.suppress(ValueError):
                self._hooks.remove(entry)
        return remove

    def __len__(self) -> int:
        return len(self._hooks)

    def run(self) -> None:
        """Call every function once (on the loop's thread), each charged to its component."""
        if not self._hooks:
            return
        acct = account()
        prev = acct.current if acct is not None else ""
        try:
            for entry in tuple(self._hooks):
                context, fn = entry
                try:
                    run_in(context, fn, acct)
                except Exception:
                    self.failures += 1
                    with contextlib.suppress(ValueError):
                        self._hooks.remove(entry)
                    _log.exception("clock.tick_hook_failed",
                                   hook=getattr(fn, "__qualname__", repr(fn)))
        finally:
            if acct is not None:
                acct.switch(prev)


class _ManualTimer:
    """A :meth:`ManualClock.call_at` callback: run from the loop when its time has come."""

    def __init__(self, callback: Callable[[], object], loop: asyncio.AbstractEventLoop) -> None:
        self._callback: Callable[[], object] | None = callback
        self._loop = loop

    def fire(self) -> None:
        if self._callback is not None:
            self._loop.call_soon(self._run)

    def _run(self) -> None:
        cb, self._callback = self._callback, None
        if cb is not None:
            cb()

    def cancel(self) -> None:
        self._callback = None
