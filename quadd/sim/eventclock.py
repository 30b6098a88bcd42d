"""The lock-step simulation's clock: discrete-event time that the barrier moves.

:class:`LockstepClock` has the :class:`quadd.clock.Clock` methods, so the daemon runs on it
unchanged; only :mod:`quadd.sim.lockstep`'s barrier calls :meth:`LockstepClock.advance_to`.
Time stands still while the process computes, so a run does not depend on how the host
schedules it.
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

from quadd.cpu import account, run_in

#: Rounds of ``asyncio.sleep(0)`` after which a loop that still has ready callbacks is a loop
#: that never settles (a task yielding in a busy loop): a bug, reported instead of hanging.
SETTLE_MAX_ROUNDS = 100_000
#: Without the loop's ready queue to look at (not CPython's asyncio), yield this many rounds.
SETTLE_FALLBACK_ROUNDS = 50


class _Entry:
    """One scheduled callback of a :class:`LockstepClock` (cancellable)."""

    __slots__ = ("callback", "context", "deadline", "seq", "timer")

    def __init__(self, deadline: float, seq: int, callback: Callable[[], object]) -> None:
        self.deadline, self.seq = deadline, seq
        self.callback: Callable[[], object] | None = callback
        # run in the context it was scheduled from, as the loop's own timers are (the CPU
        # accounting charges it to that component)
        self.context = contextvars.copy_context()
        self.timer: asyncio.TimerHandle | None = None

    def __lt__(self, other: _Entry) -> bool:
        return (self.deadline, self.seq) < (other.deadline, other.seq)

    def cancel(self) -> None:
        self.callback = None
        if self.timer is not None:
            self.timer.cancel()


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
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        def wake() -> None:
            if not fut.done():
                fut.set_result(None)

        e = self.call_at(deadline, wake)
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
            def expire() -> None:
                if not cm.expired():
                    cm.reschedule(loop.time())

            e = self.call_at(self.now() + max(0.0, duration), expire)
            try:
                yield cm
            finally:
                e.cancel()

    # -- the barrier's side ----------------------------------------------------------------------
    @property
    def free_running(self) -> bool:
        """True once :meth:`free_run` was called."""
        return self._free is not None

    def next_deadline(self) -> float:
        """The earliest pending deadline [s] (inf if none)."""
        while self._heap and self._heap[0].callback is None:
            heapq.heappop(self._heap)
        return self._heap[0].deadline if self._heap else math.inf

    def add_hold(self, hold: Callable[[], Awaitable[object] | None]) -> None:
        """``hold()`` returns an awaitable while some work off the loop is running (a worker
        thread), None when idle; :meth:`settle` awaits it, so that work takes no clock time."""
        self._holds.append(hold)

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
        acct = account()
        while self.next_deadline() <= t:
            d = heap[0].deadline
            self._now = max(self._now, d)
            prev = acct.current if acct is not None else ""
            while heap and heap[0].deadline <= d:
                e = heapq.heappop(heap)
                cb = e.callback
                if cb is not None:
                    e.callback = None
                    run_in(e.context, cb, acct)
            if acct is not None:
                acct.switch(prev)
            await self.settle()
        self._now = max(self._now, float(t))

    def free_run(self) -> None:
        """From now on time runs at ``speed`` × real time and pending deadlines become real
        timers (the barrier has ended; a shutdown must not wait for a step). The device
        links' gates are opened by their :class:`quadd.sim.gates.GatedHost`."""
        if self._free is not None:
            return
        self._free = (time.monotonic(), self._now)
        loop = asyncio.get_running_loop()
        for e in self._heap:
            if e.callback is not None:
                e.timer = loop.call_later(max(0.0, e.deadline - self._now) / self.speed,
                                          e.callback, context=e.context)
        self._heap.clear()
