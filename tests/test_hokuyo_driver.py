"""HokuyoDriver against HokuyoEmulator over a real pty: handshake, streaming, every fault."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os

import numpy as np
import pytest
import structlog

from quadd.bus import Bus
from quadd.clock import MonotonicClock, SimClock
from quadd.component import Context
from quadd.config.devices import LaserConfig
from quadd.drivers.hokuyo import HokuyoDriver
from quadd.drivers.transport import open_url
from quadd.msg.sensors import LaserScan
from quadd.sim.emulators.hokuyo import HokuyoEmulator
from quadd.sim.faults import FaultSchedule
from quadd.sim.pty import PtyPort
from quadd.sim.sources import RectangularRoom
from quadd.topics import TOPICS

ROOM = RectangularRoom(width_m=8.0, depth_m=5.0, x_m=3.0, y_m=2.0)


@contextlib.asynccontextmanager
async def rig(model: str = "URG-04LX", faults: FaultSchedule | None = None,
              before_driver=None, time_offset_ms: int = 5_000_000, clock=None, **cfg):
    """Emulator on a pty + driver on the same clock; yields (driver, ctx, emulator, port, q).

    ``before_driver(path)`` (a coroutine function) runs once the emulator serves, before the
    driver starts."""
    clock = clock or MonotonicClock()
    port = PtyPort(name="laser")
    path = port.open()
    emu = HokuyoEmulator(ROOM, clock, model=model, faults=faults,
                         time_offset_ms=time_offset_ms)
    bus = Bus(TOPICS)
    ctx = Context("laser", bus, clock, structlog.get_logger().bind(component="laser"))
    q = bus.queue("laser.scan", 1000, LaserScan)
    drv = HokuyoDriver(LaserConfig(url=path, **cfg))
    tasks = [asyncio.create_task(emu.serve_pty(port))]
    if before_driver is not None:
        async with asyncio.timeout(5):
            await before_driver(path)
    tasks.append(asyncio.create_task(drv.run(ctx)))
    try:
        yield drv, ctx, emu, port, q
    finally:
        # driver first (it sends QT on its way out), then the emulator once QT arrived
        tasks[1].cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await tasks[1]
        if port.plugged and ctx.ready_event.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1):
                    await wait_until(lambda: emu.recent_commands[-1] == b"QT")
        tasks[0].cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await tasks[0]
        port.close()


async def scans(q, n: int) -> list[LaserScan]:
    return [await q.get() for _ in range(n)]


def assert_on_scan_grid(stamps: list[float], period_s: float) -> None:
    """Consecutive stamps [s] are whole scan periods apart (within 3 ms), most of them one: a
    host stall can make the emulator skip a revolution, as a real sensor's unread scans are
    gone, and the stamps must still name the revolutions sent."""
    k = np.diff(stamps) / period_s
    assert np.all(np.abs(k - np.round(k)) * period_s < 0.003), k
    assert np.all(np.round(k) >= 1) and np.count_nonzero(np.round(k) == 1) >= k.size / 2, k


async def test_handshake_and_streaming_urg():
    async with rig() as (drv, ctx, emu, _port, q), asyncio.timeout(10):
        await ctx.ready_event.wait()
        got = await scans(q, 5)
        assert drv.geometry is not None and drv.geometry.amin == 44
        for s in got:
            assert s.ranges_m.shape == (682,) and s.angles_rad.shape == (682,)
            assert s.model == "URG-04LX"
        # the scene: beam at 0 rad hits the wall at x = 8 from x = 3 → 5 m (mm resolution)
        s = got[-1]
        expect = ROOM.ranges(0.0, s.angles_rad)
        ok = np.isfinite(s.ranges_m)
        assert ok.sum() > 600
        np.testing.assert_allclose(s.ranges_m[ok], expect[ok], atol=0.0006)
        assert s.angles_rad[0] == pytest.approx((44 - 384) * 2 * math.pi / 1024)
        # seq counts up, stamps are whole revolutions (100 ms) apart, and match host time of
        # the first beam
        assert [m.seq for m in got] == list(range(got[0].seq, got[0].seq + 5))
        assert_on_scan_grid([m.stamp for m in got], 0.1)
        # emulator's step-0 time of scan k is boot + k·period; first beam 44 steps later
        g = emu.model.geometry
        k = round((s.stamp - emu.boot_t) / g.scan_period_s)
        true_stamp = emu.boot_t + k * g.scan_period_s + 44 * g.step_time_s
        assert abs(s.stamp - true_stamp) < 0.005  # TM sync over a pty: a few ms at worst
        assert ctx.counters["frames"] >= 5
        assert ctx.counters["checksum_errors"] == 0 and ctx.counters["resyncs"] == 0
    # QT on exit: the driver's last command
    assert emu.recent_commands[-1] == b"QT"
    assert [c for c in emu.recent_commands][:5] == [b"SCIP2.0", b"QT", b"PP", b"VV", b"II"]


async def test_utm_with_intensity_and_cluster():
    async with rig("UTM-30LX", intensity=True, cluster=3) as (_drv, _ctx, emu, _port, q), \
            asyncio.timeout(10):
        got = await scans(q, 3)
        s = got[-1]
        assert s.ranges_m.shape == (361,) and s.intensity is not None
        assert s.intensity.shape == (361,) and float(s.intensity.max()) > 0
        assert_on_scan_grid([m.stamp for m in got], 0.025)
        # a cluster of 3 steps reports the smallest range of its steps
        g = emu.model.geometry
        per_step = ROOM.ranges(0.0, g.step_angle_rad(np.arange(0, 1081)))
        expect = np.minimum.reduceat(per_step, np.arange(0, 1081, 3))  # last cluster: 1 step
        np.testing.assert_allclose(s.ranges_m, expect, atol=0.0006)


async def wait_until(pred, step_s: float = 0.01) -> None:
    while not pred():
        await asyncio.sleep(step_s)


@pytest.mark.parametrize("fault", ["bad_checksum", "truncate", "garbage"])
async def test_frame_faults_cost_one_frame_each(fault):
    every = 3
    name = {"truncate": "truncated"}.get(fault, fault)
    faults = FaultSchedule(**{f"{fault}_every": every}, seed=7)
    # a bad sum or a cut costs its frame; a garbage burst before a frame costs no frame
    lost_per_fault = 0 if fault == "garbage" else 1
    async with rig(faults=faults) as (_drv, ctx, emu, _port, _q), asyncio.timeout(15):
        snap = {}

        def settled() -> bool:
            # emulator and driver share the loop: this reads both at one instant
            spoiled = emu.counters[name]
            ok = (spoiled >= 4 and emu.counters["frames"] % every != 0
                  and ctx.counters["frames"] == emu.counters["frames"] - lost_per_fault * spoiled
                  and ctx.counters["resyncs"] == spoiled)
            if ok:
                snap.update(ctx.counters, spoiled=spoiled, sent=emu.counters["frames"])
            return ok

        await wait_until(settled, 0.002)
    assert snap["frames"] == snap["sent"] - lost_per_fault * snap["spoiled"]
    assert snap["resyncs"] == snap["spoiled"]
    if fault == "bad_checksum":
        assert snap["checksum_errors"] == snap["spoiled"]
    assert snap["bad_frames"] == 0
    assert snap["reconnects"] == 0
    assert emu.counters["frames"] < 40  # settled well before the timeout


async def test_stall_then_recovers():
    clock = MonotonicClock()
    t0 = clock.now()
    faults = FaultSchedule(stalls=((t0 + 0.6, 1.5),))
    async with rig(faults=faults, timeout_s=0.5) as (_drv, ctx, emu, _port, q), \
            asyncio.timeout(15):
        await ctx.ready_event.wait()
        await wait_until(lambda: clock.now() > t0 + 2.1)
        n = ctx.counters["frames"]
        await wait_until(lambda: ctx.counters["frames"] >= n + 3)
        assert ctx.counters["link_errors"] >= 1 and ctx.counters["reconnects"] >= 1
        assert emu.counters["silenced_frames"] >= 10
        last = q.drain()[-1]
        assert abs(last.stamp - clock.now()) < 0.2


async def test_unplug_replug_streams_again_within_1s():
    clock = MonotonicClock()
    t0 = clock.now()
    replug_at = t0 + 1.0 + 1.2
    faults = FaultSchedule(unplugs=((t0 + 1.0, 1.2),))
    async with rig(faults=faults) as (_drv, ctx, emu, port, _q), asyncio.timeout(15):
        await ctx.ready_event.wait()
        await wait_until(lambda: emu.counters["unplugs"] == 1)
        await wait_until(lambda: port.plugged)
        n = ctx.counters["frames"]
        await wait_until(lambda: ctx.counters["frames"] > n, 0.002)
        back = clock.now() - replug_at
        assert back < 1.0, f"streaming again {back:.3f} s after the replug"
        assert ctx.counters["reconnects"] == 1
        assert ctx.counters["connect_failures"] >= 1
        assert ctx.counters["checksum_errors"] == 0
        assert not os.path.exists(port.path) or port.plugged


async def test_refused_request_is_a_clear_error():
    from quadd.drivers.scip2 import ScipError

    clock = MonotonicClock()
    port = PtyPort(name="laser")
    path = port.open()
    emu = HokuyoEmulator(ROOM, clock)
    ctx = Context("laser", Bus(TOPICS), clock, structlog.get_logger())
    drv = HokuyoDriver(LaserConfig(url=path, end_step=900))  # beyond AMAX = 725
    serve = asyncio.create_task(emu.serve_pty(port))
    try:
        async with asyncio.timeout(5):
            with pytest.raises(ScipError, match="status 04"):
                await drv.run(ctx)
    finally:
        serve.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await serve
        port.close()


async def test_driver_over_tcp_socket_url():
    clock = MonotonicClock()
    emu = HokuyoEmulator(ROOM, clock, model="UTM-30LX")
    serve = asyncio.create_task(emu.serve_tcp("127.0.0.1", 0))
    bus = Bus(TOPICS)
    q = bus.queue("laser.scan", 100, LaserScan)
    ctx = Context("laser", bus, clock, structlog.get_logger())
    try:
        async with asyncio.timeout(10):
            await emu.listening.wait()
            host, port = emu.tcp_address
            drv = HokuyoDriver(LaserConfig(url=f"socket://{host}:{port}"))
            run = asyncio.create_task(drv.run(ctx))
            try:
                got = await scans(q, 4)
            finally:
                run.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await run
        assert got[-1].ranges_m.shape == (1081,)
        assert_on_scan_grid([m.stamp for m in got], 0.025)
        assert emu.counters["connections"] == 1
    finally:
        serve.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await serve


async def test_device_clock_wrap_keeps_stamps_continuous():
    # the device's 24-bit ms counter wraps 0.35 s after power-up
    async with rig(time_offset_ms=2**24 - 350) as (_drv, _ctx, _emu, _port, q), \
            asyncio.timeout(10):
        got = await scans(q, 8)
    dev = [m.device_stamp_ms for m in got]
    assert min(dev) < 1000 < 2**24 - 1000 < max(dev)  # both sides of the wrap
    np.testing.assert_allclose(np.diff([m.stamp for m in got]), 0.1, atol=0.003)


async def test_sensor_left_in_time_adjust_mode_is_recovered():
    async def leave_in_tm_mode(path: str) -> None:
        reader, writer = await open_url(path, 115200)
        writer.write(b"TM0\n")
        assert await reader.readuntil(b"\n\n") == b"TM0\n00P\n\n"
        writer.close()

    async with rig(before_driver=leave_in_tm_mode) as (_drv, ctx, emu, _port, q), \
            asyncio.timeout(10):
        await scans(q, 2)
        seen = list(emu.recent_commands)
    # QT refused with 0E in adjust mode → TM2 → QT again (urg_c's recovery)
    assert seen[:5] == [b"TM0", b"SCIP2.0", b"QT", b"TM2", b"QT"]
    assert ctx.counters["frames"] >= 2


async def test_faster_than_real_time_on_a_sim_clock():
    clock = SimClock(speed=4.0, start=100.0)
    async with rig(clock=clock) as (_drv, _ctx, emu, _port, q), asyncio.timeout(10):
        got = await scans(q, 10)
    # 10 scans of 0.1 s of simulated time each; stamps on the simulated time base
    # one scan per 100 ms of simulated time: every gap is a whole number of periods (a
    # loaded host may drop a scan at 4×), and most are exactly one
    gaps = np.diff([m.stamp for m in got]) / 0.1
    np.testing.assert_allclose(gaps, np.round(gaps), atol=0.1)
    assert (np.round(gaps) >= 1).all() and np.median(gaps) == pytest.approx(1.0, abs=0.1)
    g = emu.model.geometry
    s = got[-1]
    k = round((s.stamp - emu.boot_t) / g.scan_period_s)
    assert abs(s.stamp - (emu.boot_t + k * g.scan_period_s + 44 * g.step_time_s)) < 0.02


async def test_world_is_sampled_at_the_scan_stamp():
    """The emulator asks its source for the ranges when the first requested beam is measured —
    the instant the driver's stamp names — not after the revolution (a source cannot go back
    in time: sampled late, the ranges were ≈ 66 ms newer than their stamp)."""
    clock = MonotonicClock()
    calls: list[tuple[float, float]] = []  # (time asked for, clock at the call)

    class Recording:
        def ranges(self, t: float, angles_rad: np.ndarray) -> np.ndarray:
            calls.append((t, clock.now()))
            return ROOM.ranges(t, angles_rad)

    async with rig(clock=clock) as (_drv, _ctx, emu, _port, q), asyncio.timeout(10):
        emu.source = Recording()
        got = await scans(q, 6)
    streamed = [c for c in calls if any(abs(c[0] - s.stamp) < 0.01 for s in got[1:])]
    assert len(streamed) >= 4  # each scan's stamp is the time its ranges were asked for
    g = emu.model.geometry
    scan_duration = (725 - 44) * g.step_time_s  # ≈ 66 ms
    lags = sorted(now - t for t, now in streamed)
    assert lags[0] >= -1e-3  # never asked ahead of time
    # measured at the first beam, not at the end (the old bug: every lag ≈ 66 ms); the median,
    # because a loaded host can wake the emulator late for one scan
    assert lags[len(lags) // 2] < 0.5 * scan_duration
