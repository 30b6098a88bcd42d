"""The injected clocks."""

from __future__ import annotations

import asyncio
import time

import pytest

from quadd.clock import ManualClock, MonotonicClock, SimClock, run_timed


async def test_sim_clock_runs_k_times_faster():
    clock = SimClock(speed=20.0)
    t0_real, t0_sim = time.monotonic(), clock.now()
    await clock.sleep(1.0)  # one simulated second = 50 ms real
    real = time.monotonic() - t0_real
    assert clock.now() - t0_sim >= 1.0
    assert real < 0.5


async def test_sim_clocks_share_an_origin():
    a = SimClock(speed=4.0, start=100.0)
    b = SimClock(speed=4.0, start=100.0, origin=a.origin)
    assert abs(a.now() - b.now()) < 1e-3


async def test_sleep_until_absolute_deadline():
    clock = SimClock(speed=10.0)
    deadline = clock.now() + 0.5
    await clock.sleep_until(deadline)
    assert clock.now() >= deadline
    await clock.sleep_until(deadline - 1)  # in the past: returns at once


def test_bad_speed():
    with pytest.raises(ValueError):
        SimClock(speed=0)


async def test_manual_clock():
    clock = ManualClock()
    woke = asyncio.Event()

    async def sleeper():
        await clock.sleep_until(2.0)
        woke.set()

    t = asyncio.create_task(sleeper())
    await asyncio.sleep(0)
    clock.advance(1.0)
    await asyncio.sleep(0)
    assert not woke.is_set()
    clock.advance(1.0)
    async with asyncio.timeout(1):
        await woke.wait()
    await t


async def test_monotonic_clock():
    c = MonotonicClock()
    a = c.now()
    await c.sleep(0.01)
    assert c.now() > a


# -- timeouts on the clock ---------------------------------------------------------------------
async def test_sim_clock_timeout_is_in_simulated_time():
    clock = SimClock(speed=50.0)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError):
        async with clock.timeout(1.0):  # one simulated second = 20 ms real
            await asyncio.sleep(5)
    assert time.monotonic() - t0 < 2.0


async def test_manual_clock_timeout_fires_only_when_time_passes():
    clock = ManualClock()
    hit = asyncio.Event()

    async def guarded() -> None:
        try:
            async with clock.timeout(1.0):
                await asyncio.Event().wait()
        except TimeoutError:
            hit.set()

    task = asyncio.create_task(guarded())
    for _ in range(5):
        await asyncio.sleep(0)
    assert not hit.is_set()
    clock.advance(1.0)
    async with asyncio.timeout(1):
        await hit.wait()
    await task


# -- LockstepClock --------------------------------------------------------------------------------
async def test_lockstep_wakes_in_deadline_order_at_each_deadline():
    from quadd.sim.eventclock import LockstepClock

    clock = LockstepClock()
    seen: list[tuple[str, float]] = []

    async def sleeper(name: str, t: float) -> None:
        await clock.sleep_until(t)
        seen.append((name, clock.now()))

    tasks = [asyncio.create_task(sleeper(n, t)) for n, t in (("c", 0.03), ("a", 0.01),
                                                              ("b", 0.02), ("late", 1.0))]
    await clock.settle()
    async with asyncio.timeout(5):
        await clock.advance_to(0.025)
    assert seen == [("a", 0.01), ("b", 0.02)]  # each woke with now() = its own deadline
    assert clock.now() == 0.025
    assert clock.next_deadline() == 0.03
    async with asyncio.timeout(5):
        await clock.advance_to(0.5)
    assert seen[-1] == ("c", 0.03)
    assert not tasks[3].done()  # not due: time stands still between steps
    for _ in range(10):
        await asyncio.sleep(0)
    assert clock.now() == 0.5 and not tasks[3].done()
    tasks[3].cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def test_lockstep_timeout_expires_on_clock_time_only():
    from quadd.sim.eventclock import LockstepClock

    clock = LockstepClock()
    outcome: list[str] = []

    async def guarded() -> None:
        try:
            async with clock.timeout(0.5):
                await asyncio.Event().wait()
        except TimeoutError:
            outcome.append(f"timeout at {clock.now()}")

    task = asyncio.create_task(guarded())
    await asyncio.sleep(0.05)  # real time passes, clock time does not
    await clock.settle()
    assert outcome == []
    async with asyncio.timeout(5):
        await clock.advance_to(0.4)
        assert outcome == []
        await clock.advance_to(0.6)
        await task
    assert outcome == ["timeout at 0.5"]
    with pytest.raises(TimeoutError):  # zero: expired at once, as asyncio.timeout(0)
        async with clock.timeout(0):
            await asyncio.sleep(1)


async def test_lockstep_settle_waits_for_a_hold():
    from quadd.sim.eventclock import LockstepClock

    clock = LockstepClock()
    done = asyncio.Event()
    clock.add_hold(lambda: None if done.is_set() else done.wait())
    loop = asyncio.get_running_loop()
    loop.call_later(0.05, done.set)  # work off the loop finishing in real time
    async with asyncio.timeout(5):
        await clock.settle()
    assert done.is_set()


async def test_lockstep_free_run_turns_pending_deadlines_into_real_timers():
    from quadd.sim.eventclock import LockstepClock

    clock = LockstepClock(start=10.0, speed=10.0)
    task = asyncio.create_task(clock.sleep_until(10.5))  # 50 ms of real time once free
    await clock.settle()
    clock.free_run()
    async with asyncio.timeout(5):
        await task
    assert clock.now() >= 10.5
    with pytest.raises(RuntimeError):
        await clock.advance_to(20.0)


def test_lockstep_bad_speed():
    from quadd.sim.eventclock import LockstepClock

    with pytest.raises(ValueError):
        LockstepClock(speed=0)


def test_a_tick_hook_that_raises_is_removed_and_the_others_still_run():
    from quadd.clock import TickHooks

    ticks, calls = TickHooks(), []

    def broken() -> None:
        calls.append("broken")
        raise RuntimeError("a driver's bug")

    ticks.add(broken)
    ticks.add(lambda: calls.append("ok"))
    ticks.run()
    ticks.run()
    assert calls == ["broken", "ok", "ok"]
    assert ticks.failures == 1 and len(ticks) == 1


async def test_run_timed_steps_at_the_deadlines_it_returns_and_raises_a_steps_error():
    from quadd.sim.eventclock import LockstepClock

    clock = LockstepClock(start=0.0)
    seen: list[float] = []

    def step() -> float:
        seen.append(clock.now())
        if len(seen) == 4:
            raise ValueError("step 4")
        return clock.now() + 0.02 * len(seen)

    job = asyncio.create_task(run_timed(clock, 0.01, step))
    await clock.settle()
    await asyncio.wait_for(clock.advance_to(0.05), 5.0)
    assert seen == pytest.approx([0.01, 0.03])
    await asyncio.wait_for(clock.advance_to(1.0), 5.0)
    assert seen == pytest.approx([0.01, 0.03, 0.07, 0.13])
    with pytest.raises(ValueError, match="step 4"):
        await asyncio.wait_for(job, 5.0)
    assert clock.next_deadline() == float("inf")  # no timer left behind


async def test_run_timed_cancelled_cancels_its_timer():
    clock = ManualClock()
    calls: list[float] = []

    def step() -> float:
        calls.append(clock.now())
        return clock.now() + 1.0

    job = asyncio.create_task(run_timed(clock, 1.0, step))
    await asyncio.sleep(0)
    clock.advance(1.0)
    await asyncio.sleep(0)
    job.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(job, 5.0)
    clock.advance(5.0)
    await asyncio.sleep(0)
    assert calls == [1.0]


async def test_run_timed_a_cancelled_error_from_its_step_fails_the_job():
    clock = ManualClock()

    def step() -> float:
        raise asyncio.CancelledError  # e.g. the result of a future that was cancelled

    job = asyncio.create_task(run_timed(clock, 1.0, step))
    await asyncio.sleep(0)
    clock.advance(1.0)
    with pytest.raises(RuntimeError, match="CancelledError"):
        await asyncio.wait_for(job, 5.0)


async def test_run_timed_a_steps_error_survives_a_cancel_in_the_same_iteration():
    clock = ManualClock()

    def step() -> float:
        raise ValueError("the tick's bug")

    job = asyncio.create_task(run_timed(clock, 1.0, step))
    await asyncio.sleep(0)
    clock.advance(1.0)
    loop = asyncio.get_running_loop()
    loop.call_soon(job.cancel)  # runs after the step failed, before the job resumes
    with pytest.raises(ValueError, match="the tick's bug"):
        await asyncio.wait_for(job, 5.0)


async def test_lockstep_free_run_keeps_each_timer_in_the_context_it_was_armed_from():
    import contextvars

    from quadd.sim.eventclock import LockstepClock

    who: contextvars.ContextVar[str] = contextvars.ContextVar("who", default="runner")
    clock = LockstepClock(start=0.0, speed=10.0)
    seen: list[str] = []

    def step() -> float:
        seen.append(who.get())
        return clock.now() + 0.1

    async def job() -> None:
        who.set("control")
        await run_timed(clock, 0.1, step)

    task = asyncio.create_task(job())
    await clock.settle()
    await asyncio.wait_for(clock.advance_to(0.1), 5.0)
    clock.free_run()  # called from the runner's context
    async with asyncio.timeout(5):
        while len(seen) < 3:
            await asyncio.sleep(0.005)
    task.cancel()
    assert seen[:3] == ["control"] * 3
