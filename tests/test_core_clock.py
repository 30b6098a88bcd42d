"""The injected clocks."""

from __future__ import annotations

import asyncio
import time

import pytest

from quadd.clock import ManualClock, MonotonicClock, SimClock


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
