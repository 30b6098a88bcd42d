"""The daemon's real-time habits: GIL switch interval and a frozen start-up heap while flying,
both undone after the run."""

from __future__ import annotations

import asyncio
import gc
import sys

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.component import Context
from quadd.config.daemon import DaemonConfig
from quadd.daemon import GC_THRESHOLDS, GIL_SWITCH_S, Daemon
from quadd.topics import TOPICS

FAST = DaemonConfig(ready_timeout_s=2.0, stop_timeout_s=0.5, health_rate_hz=10.0)


class Probe:
    """Records the interpreter's settings once the daemon says it is flying."""

    def __init__(self) -> None:
        self.name, self.stage, self.required, self.critical = "probe", "control", False, False
        self.seen: dict[str, object] = {}
        self.done = asyncio.Event()

    async def run(self, ctx: Context) -> None:
        ctx.ready()
        await asyncio.sleep(0)
        self.seen = {"switch": sys.getswitchinterval(), "frozen": gc.get_freeze_count(),
                     "threshold": gc.get_threshold()}
        self.done.set()
        await asyncio.Event().wait()


async def _fly(speed: float) -> tuple[Probe, float, tuple[int, int, int]]:
    switch0, thr0 = sys.getswitchinterval(), gc.get_threshold()
    probe = Probe()
    clock = SimClock(speed)
    d = Daemon([probe], Bus(TOPICS), clock, FAST, handle_signals=False)
    run = asyncio.create_task(d.run())
    async with asyncio.timeout(10):
        await probe.done.wait()
        d.request_stop()
        assert await run == 0
    assert sys.getswitchinterval() == switch0
    assert gc.get_threshold() == thr0
    assert gc.get_freeze_count() == 0
    return probe, switch0, thr0


async def test_switch_interval_and_frozen_heap_while_flying():
    probe, switch0, _ = await _fly(1.0)
    assert probe.seen["switch"] == min(switch0, GIL_SWITCH_S)
    assert probe.seen["frozen"] > 0  # start-up's objects are out of the collector's walk
    assert probe.seen["threshold"] == GC_THRESHOLDS


async def test_switch_interval_scales_with_the_clock_speed():
    probe, switch0, _ = await _fly(4.0)
    assert abs(probe.seen["switch"] - min(switch0, GIL_SWITCH_S / 4.0)) < 1e-9
