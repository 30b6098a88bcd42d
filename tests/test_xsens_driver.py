"""The MTi-G driver against its emulator over a real pseudo-terminal, and the stamp smoother."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import signal
import statistics
import sys
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

import numpy as np
import pytest
import serial_asyncio

from quadd.bus import Bus
from quadd.clock import MonotonicClock
from quadd.component import Context
from quadd.config.devices import ImuConfig
from quadd.drivers import xbus
from quadd.drivers.xsens import StampSmoother, XsensDriver, euler_from_quaternion
from quadd.estimation.transforms import quaternion_zyx
from quadd.logsetup import get_logger
from quadd.msg.sensors import ImuSample
from quadd.sim.emulators import xsens as emulator
from quadd.sim.emulators.xsens import XsensEmulator, matrix_zyx
from quadd.sim.faults import FaultSchedule
from quadd.sim.pty import PtyPort
from quadd.sim.sources import GRAVITY_MPS2, LevelAtRest
from quadd.topics import TOPICS

YAW = 0.3
#: Generous waits: 2 cores shared by many processes.
WAIT_S = 30.0  # generous: a loaded host takes seconds to start a Python process


@dataclass
class Rig:
    port: PtyPort
    emu: XsensEmulator
    drv: XsensDriver
    ctx: Context
    bus: Bus
    samples: list[ImuSample]

    def c(self, key: str) -> float:
        return self.ctx.counters.get(key, 0)

    async def until(self, pred: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
        """Wait for ``pred()``, re-checked after every published sample."""
        latest = self.bus.latest("imu.sample")
        async with asyncio.timeout(timeout_s):
            while not pred():
                await latest.wait_newer(latest.generation)

    async def settle(self, pred: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
        """Wait for ``pred()`` on counters that change without a publish (polled: counters
        have no event)."""
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.01)


@contextlib.asynccontextmanager
async def rig(faults: FaultSchedule | None = None, **cfg: object) -> AsyncIterator[Rig]:
    clock = MonotonicClock()
    async with PtyPort(name="xsens") as port:
        emu = XsensEmulator(LevelAtRest(YAW), clock, faults)
        bus = Bus(TOPICS)
        ctx = Context("imu", bus, clock, get_logger("imu"))
        drv = XsensDriver(ImuConfig(url=port.path, **cfg))  # type: ignore[arg-type]
        samples: list[ImuSample] = []
        q = bus.queue("imu.sample", 10_000, ImuSample)
        tasks = [asyncio.create_task(emu.serve_pty(port), name="emu"),
                 asyncio.create_task(drv.run(ctx), name="drv")]

        async def collect() -> None:
            while True:
                samples.append(await q.get())

        tasks.append(asyncio.create_task(collect(), name="collect"))
        try:
            yield Rig(port, emu, drv, ctx, bus, samples)
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await t


async def stop_emulator(r: Rig) -> dict[str, int]:
    """Silence the device (a stall for ever), wait until the driver read everything; return
    the emulator's counters as they were when it fell silent."""
    sent = dict(r.emu.counters)
    r.emu.faults = FaultSchedule(stalls=((0.0, 1e9),))
    await r.settle(lambda: r.c("link_errors") >= 1)
    return sent


def assert_gaps(r: Rig, e: dict[str, int], expected: int) -> None:
    """The driver's counted gaps are ``expected`` plus at most the samples the emulator itself
    skipped because its clock fell behind (``late``: a loaded host descheduled the test's
    process for more than ``MAX_LAG_PERIODS`` periods), which are gaps too when they fall
    while the driver streams; ``late`` is 0 on an idle host."""
    assert expected <= r.c("counter_gaps") <= expected + e["late"], (
        r.c("counter_gaps"), expected, e["late"])


def delivered_frames(r: Rig, e: dict[str, int]) -> float:
    # every frame the driver accepted is a sample, an ack/error reply, a WakeUp or ignored
    return r.c("samples") + e["acks"] + e["errors"] \
        + r.c("ignored_frames") + r.c("wakeups") + r.c("device_restarts")


async def test_handshake_and_streaming():
    async with rig() as r:
        await r.until(lambda: len(r.samples) >= 50)
        assert r.ctx.ready_event.is_set()
        e = r.emu
        assert (e.mode, e.settings, e.period) == (0x0006, 0x0005, 1152)
        assert e.state == "measurement"
        s = r.samples[-1]
        assert s.acc_mps2 == pytest.approx((0.0, 0.0, GRAVITY_MPS2), abs=1e-5)
        assert s.gyro_radps == (0.0, 0.0, 0.0)
        assert s.mag == pytest.approx((math.cos(YAW), -math.sin(YAW), 0.0), abs=1e-6)
        assert (s.roll_rad, s.pitch_rad) == (0.0, 0.0)
        assert s.yaw_rad == pytest.approx(YAW, abs=1e-6)
        assert [m.seq for m in r.samples] == list(range(len(r.samples)))
        counters = [m.sample_counter for m in r.samples]
        assert counters == list(range(counters[0], counters[0] + len(counters)))
        stamps = [m.stamp for m in r.samples]
        steps = [b - a for a, b in itertools.pairwise(stamps)]
        assert all(d > 0 for d in steps)
        assert statistics.median(steps) == pytest.approx(0.01, rel=0.2)
        assert stamps[-1] <= r.ctx.clock.now()
        for key in ("checksum_errors", "device_errors", "reconnects"):
            assert r.c(key) == 0, key
        assert_gaps(r, r.emu.counters, 0)


async def test_quaternion_output_and_rate():
    async with rig(orientation="quaternion", rate_hz=50.0) as r:
        await r.until(lambda: len(r.samples) >= 10)
        assert (r.emu.settings, r.emu.period) == (0x0001, 2304)
        assert r.emu.layout.length == 36 + 16 + 2
        s = r.samples[-1]
        assert s.yaw_rad == pytest.approx(YAW, abs=1e-6)
        assert s.roll_rad == pytest.approx(0.0, abs=1e-6)


async def test_bad_checksum_counted_exactly():
    async with rig(FaultSchedule(bad_checksum_every=7)) as r:
        await r.until(lambda: len(r.samples) >= 60)
        e = await stop_emulator(r)
        tail = 1 if e["mtdata"] % 7 == 0 else 0  # a last bad frame is not yet followed
        assert r.c("samples") == e["mtdata"] - e["bad_checksum"]
        assert r.c("checksum_errors") == e["bad_checksum"]
        assert r.c("resyncs") == e["bad_checksum"] - tail
        assert_gaps(r, e, e["bad_checksum"] - tail)
        assert r.c("frames") == delivered_frames(r, e)
        assert e["bad_checksum"] >= 8


async def test_truncated_frames_counted_exactly():
    async with rig(FaultSchedule(truncate_every=5, seed=4)) as r:
        await r.until(lambda: len(r.samples) >= 60)
        e = await stop_emulator(r)
        tail = 1 if e["mtdata"] % 5 == 0 else 0
        assert r.c("samples") == e["mtdata"] - e["truncated"]
        assert r.c("resyncs") == e["truncated"] - tail
        assert_gaps(r, e, e["truncated"] - tail)
        assert r.c("frames") == delivered_frames(r, e)


async def test_garbage_bursts_cost_nothing():
    async with rig(FaultSchedule(garbage_every=3, seed=5)) as r:
        await r.until(lambda: len(r.samples) >= 60)
        e = await stop_emulator(r)
        assert r.c("samples") == e["mtdata"]  # the frame after a burst survives
        assert r.c("resyncs") == e["garbage"]
        assert_gaps(r, e, 0)
        assert r.c("discarded_bytes") == e["garbage"] * 37


async def test_short_stall_is_counted_as_missed_samples():
    async with rig(FaultSchedule(stalls=((0.8, 0.2),))) as r:
        await r.until(lambda: r.emu.counters["stalled"] > 0 and r.c("counter_gaps") > 0)
        e = await stop_emulator(r)
        assert e["stalled"] >= 15
        assert_gaps(r, e, e["stalled"])
        assert r.c("reconnects") == 0 and r.c("link_errors") == 1  # only stop_emulator's


async def test_long_stall_reconnects_and_streams_again():
    async with rig(FaultSchedule(stalls=((0.8, 1.0),))) as r:
        await r.until(lambda: r.c("reconnects") >= 1 and r.emu.counters["stalled"] > 0)
        n = len(r.samples)
        await r.until(lambda: len(r.samples) >= n + 20)
        assert r.c("link_errors") >= 1
        # the new session's first sample is not counted as a gap across sessions
        assert_gaps(r, r.emu.counters, 0)


async def test_unplug_replug_streams_again_within_1s():
    async with rig(FaultSchedule(unplugs=((0.8, 0.7),))) as r:
        await r.until(lambda: bool(r.emu.replug_times) and r.c("reconnects") >= 1
                      and r.samples[-1].stamp > r.emu.replug_times[0])
        replug = r.emu.replug_times[0]
        first = next(m for m in r.samples if m.stamp > replug)
        # stamp = arrival − latency (first sample of a session is not smoothed)
        arrival = first.stamp + r.drv.cfg.latency_s
        assert arrival - replug < 1.0
        assert r.c("reconnects") == 1 and r.emu.counters["unplugs"] == 1
        assert r.c("link_errors") == 1
        assert r.emu.counters["wakeups"] == 2


async def test_device_error_while_streaming_is_surfaced():
    async with rig() as r:
        await r.until(lambda: len(r.samples) >= 10)
        r.port.write(xbus.encode_frame(xbus.MID.ERROR, b"\x1e"))
        n = len(r.samples)
        await r.until(lambda: len(r.samples) >= n + 10 and r.c("device_errors") == 1)
        assert r.c("reconnects") == 0


async def test_wakeup_while_streaming_redoes_the_handshake():
    async with rig() as r:
        await r.until(lambda: len(r.samples) >= 10)
        acks = r.emu.counters["acks"]
        r.port.write(xbus.encode_frame(xbus.MID.WAKEUP))  # as if the device had restarted
        n = len(r.samples)
        await r.until(lambda: len(r.samples) >= n + 10 and r.c("device_restarts") == 1)
        assert r.emu.counters["acks"] == acks + 6  # the whole configuration again
        assert r.c("reconnects") == 0


async def test_refused_configuration_is_counted_and_retried(monkeypatch):
    monkeypatch.setattr(emulator, "MIN_PERIOD_TICKS", 2000)  # the device refuses 100 Hz
    async with rig() as r:
        await r.settle(lambda: r.c("device_errors") >= 2)
        assert r.emu.counters["errors"] >= 2
        assert not r.ctx.ready_event.is_set() and r.samples == []
        assert r.emu.state == "config"


async def test_emulator_answers_requests():
    """The emulator's replies to requests the driver does not use, raw over the pty."""
    clock = MonotonicClock()
    async with PtyPort(name="xsens") as port:
        emu = XsensEmulator(LevelAtRest(), clock)
        task = asyncio.create_task(emu.serve_pty(port))
        reader, writer = await serial_asyncio.open_serial_connection(url=port.path,
                                                                     baudrate=115200)
        parser = xbus.XbusParser()
        got: list[xbus.Frame] = []

        async def ask(raw: bytes, mid: int) -> bytes:
            writer.write(raw)
            async with asyncio.timeout(WAIT_S):
                while True:
                    for f in parser.feed(await reader.read(4096)):
                        got.append(f)
                        if f.mid == mid:
                            return f.data

        try:
            assert await ask(bytes.fromhex("FA FF 00 00 01"), 0x01) == bytes.fromhex("00500322")
            assert await ask(bytes.fromhex("FA FF 12 00 EF"), 0x13) == b"\x02\x05\x00"
            assert await ask(bytes.fromhex("FA FF 04 00 FD"), 0x05) == b"\x04\x80"
            assert await ask(bytes.fromhex("FA FF D0 00 31"), 0xD1) == b"\x00\x04"
            assert await ask(xbus.set_period(10), 0x42) == b"\x03"       # period invalid
            assert await ask(xbus.set_output_mode(0x4002), 0x42) == b"\x21"
            assert await ask(bytes.fromhex("FA FF 34 00 CD"), 0x42) == b"\x04"
            assert await ask(bytes.fromhex("FA FF 10 00 F1"), 0x11) == b""
            assert await ask(bytes.fromhex("FA FF 04 02 04 80 77"), 0x42) == b"\x04"
            assert await ask(b"", 0x32) is not None                     # measuring
            assert await ask(bytes.fromhex("FA FF 30 00 D1"), 0x31) == b""
        finally:
            writer.close()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


async def test_emulator_measures_without_wakeup_ack():
    """No host answer within 500 ms: the device reports its Configuration and measures."""
    clock = MonotonicClock()
    async with PtyPort(name="xsens") as port:
        emu = XsensEmulator(LevelAtRest(), clock)
        task = asyncio.create_task(emu.serve_pty(port))
        try:
            async with asyncio.timeout(WAIT_S):
                while emu.counters["mtdata"] < 3:
                    await asyncio.sleep(0.02)
            assert emu.state == "measurement"
            assert emu.counters["frames"] == 1 + 1 + emu.counters["mtdata"]
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


# -- pure parts ---------------------------------------------------------------------------------
def test_orientation_conversions_agree():
    for roll, pitch, yaw in ((0.1, -0.2, 0.3), (-2.5, 1.2, -3.0), (0.0, 0.0, math.pi / 2)):
        q = quaternion_zyx(roll, pitch, yaw)
        assert euler_from_quaternion(*q) == pytest.approx((roll, pitch, yaw), abs=1e-9)
        # R_GS = [[a, d, g], [b, e, h], [c, f, i]]: elements sent column by column (§6)
        r_gs = np.array(matrix_zyx(roll, pitch, yaw)).reshape(3, 3).T
        assert r_gs @ r_gs.T == pytest.approx(np.eye(3), abs=1e-12)
        assert np.linalg.det(r_gs) == pytest.approx(1.0)
        # its x column is the body x axis in G: heading yaw, climbing by −pitch
        assert r_gs[:, 0] == pytest.approx((math.cos(yaw) * math.cos(pitch),
                                            math.sin(yaw) * math.cos(pitch), -math.sin(pitch)))
        w, x, y, z = q  # and it is the quaternion's rotation
        assert r_gs[2, 1] == pytest.approx(2 * (y * z + w * x))


def test_stamp_smoother_regularises_jittery_arrivals():
    rng = np.random.default_rng(0)
    period = 0.01
    sm = StampSmoother(period, latency_s=0.002)
    true = 100.0 + period * np.arange(2000)
    delay = rng.exponential(0.003, true.size)  # the line only adds delay
    stamps = [sm.update(t + 0.002 + d, k & 0xFFFF) for k, (t, d) in enumerate(zip(
        true, delay, strict=True))]
    err = np.array(stamps[200:]) - true[200:]
    raw_err = delay[200:]
    assert np.all(err >= -1e-9)                          # never before the sample
    assert np.std(np.diff(stamps[200:])) < 0.2 * np.std(np.diff(raw_err))
    assert np.mean(err) < np.mean(raw_err)


def test_stamp_smoother_bridges_gaps_and_resets():
    sm = StampSmoother(0.01, latency_s=0.0, reset_run=3)
    assert sm.update(1.0, 10) == 1.0
    assert sm.update(1.0305, 13) == pytest.approx(1.03 + 0.02 * 0.0005)  # 2 missed samples
    t = sm.update(1.0305, 14)                            # same chunk: earlier than predicted
    assert t >= 1.03001 + 0.005                          # ≥ half a period later: increasing
    # a busy host delays a few samples: taken in only by follow · reset_s each
    late = [sm.update(1.5 + 0.01 * k, 15 + k) for k in range(2)]
    assert late[1] - late[0] == pytest.approx(0.01 + 0.02 * 0.05, abs=1e-3)
    # a third late arrival in a row is a discontinuity: restart from the arrival
    assert sm.update(1.52, 17) == 1.52
    assert sm.update(1.52, 17) == 1.52                   # a repeated counter: raw
    with pytest.raises(ValueError):
        StampSmoother(0.0, 0.0)


def test_stamp_smoother_survives_a_busy_host():
    """A 80 ms hiccup, then a burst of the queued samples: stamps stay regular."""
    sm = StampSmoother(0.01, latency_s=0.0)
    arrivals = [0.01 * k + 0.001 for k in range(50)]
    arrivals += [0.58 + 0.0001 * k for k in range(8)]    # samples 50–57 held back, then burst
    arrivals += [0.01 * k + 0.001 for k in range(58, 100)]
    stamps = [sm.update(a, k) for k, a in enumerate(arrivals)]
    steps = np.diff(stamps)
    assert np.all(steps >= 0.005)
    true = np.array([0.01 * k + 0.001 for k in range(100)])
    assert np.max(np.abs(np.array(arrivals) - true)) > 0.07      # arrivals were 80 ms late
    assert np.max(np.abs(np.array(stamps) - true)) < 0.006       # stamps at most ~5 ms
    assert np.abs(np.array(stamps[60:]) - true[60:]).max() < 1e-9  # and recovered


async def test_cli_emulator_prints_its_path_and_stops_on_sigterm():
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "quadd", "emulate", "xsens", "--pty",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL)
    try:
        async with asyncio.timeout(WAIT_S):
            assert proc.stdout is not None
            path = (await proc.stdout.readline()).decode().strip()
            reader, writer = await serial_asyncio.open_serial_connection(url=path,
                                                                         baudrate=115200)
            writer.write(bytes.fromhex("FA FF 30 00 D1"))  # GoToConfig
            parser = xbus.XbusParser()
            mids: list[int] = []
            while xbus.MID.GOTO_CONFIG_ACK not in mids:
                mids += [f.mid for f in parser.feed(await reader.read(4096))]
            writer.close()
            proc.send_signal(signal.SIGTERM)
            assert await proc.wait() == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
