"""Shared link test components (no tests here): a fake vehicle publishing like the real one."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import AsyncIterator

import numpy as np

from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.state import Height

BEAMS = 1081  # a UTM-30LX scan: the largest message, chunked


@contextlib.asynccontextmanager
async def reaped(proc: asyncio.subprocess.Process, *tasks: asyncio.Task) -> AsyncIterator[None]:
    """On leaving (normally or not): cancel ``tasks`` and await them, then kill ``proc`` if it
    is still running and reap it, so no subprocess or task outlives the test."""
    try:
        yield
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeVehicle:
    """Publishes state.height and imu.sample at 100 Hz and a 1081-beam laser.scan at 10 Hz.

    ``ticks`` counts its 100 Hz ticks and ``ticked`` is set on each, so a test can see that
    the loop is never stalled.
    """

    name, critical, required, stage = "vehicle", False, False, "main"

    def __init__(self, rate_hz: float = 100.0) -> None:
        self.period = 1.0 / rate_hz
        self.ticks = 0
        self.ticked = asyncio.Event()

    async def run(self, ctx) -> None:
        angles = np.linspace(-2.356, 2.356, BEAMS)
        t0 = ctx.clock.now()
        k = 0
        while True:
            await ctx.clock.sleep_until(t0 + k * self.period)
            now = ctx.clock.now()
            ctx.bus.publish("state.height", Height(stamp=now, seq=k, z_m=0.5 + 0.001 * k,
                                                   vz_mps=0.1, variance_m2=1e-4))
            ctx.bus.publish("imu.sample", ImuSample(
                stamp=now, seq=k, acc_mps2=(0.0, 0.0, 9.81), gyro_radps=(0.0, 0.0, 0.1),
                mag=(1.0, 0.0, 0.0), roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.01 * k))
            if k % 10 == 0:
                ctx.bus.publish("laser.scan", LaserScan(
                    stamp=now, seq=k // 10, ranges_m=np.full(BEAMS, 2.5, np.float32),
                    angles_rad=angles, model="UTM-30LX"))
            k += 1
            self.ticks = k
            self.ticked.set()
            self.ticked = asyncio.Event()


def test_log_limiter_lets_one_line_per_key_and_period_through_and_counts_the_rest():
    from quadd.link.udp import LogLimiter

    lim = LogLimiter(5.0)
    assert lim.due("bad_mac", 0.0) == 0  # the first line of a key always goes out
    assert lim.due("bad_mac", 1.0) is None and lim.due("bad_mac", 4.9) is None
    assert lim.due("stale", 2.0) == 0  # keys are independent
    assert lim.due("bad_mac", 5.0) == 2  # the next line says what was held back
    assert lim.due("bad_mac", 6.0) is None
    assert lim.due("bad_mac", 10.0) == 1
