"""Ports read at the control ticks (quadd.clock.TickHooks, Link.stream's ``at_ticks`` and
``wake_bytes``, FdPort.poll and set_wake_bytes) over real pseudo-terminals, and the IMU stamps
of samples read several at a time."""

from __future__ import annotations

import asyncio
import contextlib
import termios
import time

import numpy as np
import pytest

from quadd import cpu
from quadd.clock import SimClock, TickHooks
from quadd.drivers import mkproto as mk
from quadd.drivers.fdport import MAX_WAKE_BYTES, FdPort, open_fd_port
from quadd.drivers.transport import Backoff, Link, LinkLost
from quadd.drivers.xsens import StampSmoother
from quadd.sim.pty import PtyPort

T = 5.0  # every await's timeout [s]


def vmin(port: FdPort) -> int:
    return int(termios.tcgetattr(port._fd)[6][termios.VMIN])


async def until(pred, timeout_s: float = T) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.005)


async def test_wake_threshold_holds_readiness_back_and_a_poll_reads_below_it():
    async with PtyPort() as dev:
        port = await asyncio.wait_for(open_fd_port(dev.path, 115200), T)
        got: list[bytes] = []
        ended: list[BaseException | None] = []
        try:
            assert vmin(port) == 1  # not pyserial's 0, where an empty read looks like EOF
            port.attach(got.append, ended.append)
            with pytest.raises(ValueError):
                port.set_wake_bytes(0)
            with pytest.raises(ValueError):
                port.set_wake_bytes(MAX_WAKE_BYTES + 1)
            assert port.set_wake_bytes(100) and vmin(port) == 100
            dev.write(b"a" * 30)
            await asyncio.sleep(0.1)
            assert got == []                      # below the threshold: the loop never woke
            port.poll()
            assert got == [b"a" * 30]             # a poll takes what is there
            port.poll()                           # nothing there: nothing, and no end
            assert got == [b"a" * 30] and ended == []
            dev.write(b"b" * 150)                 # above it: one wake-up, every byte in one go
            await until(lambda: len(got) == 2)
            assert got[1] == b"b" * 150           # (past Linux's 64 bytes a read under VMIN)
            assert port.set_wake_bytes(1)
            dev.write(b"c")
            await until(lambda: len(got) == 3)
            assert port.set_wake_bytes(200)
            dev.unplug()                          # a hang-up is reported at once all the same
            await until(lambda: bool(ended))
        finally:
            port.close()


class FrameCollector:
    """A consumer that frames MikroKopter frames across chunks and burns CPU per chunk."""

    def __init__(self, burn_s: float = 0.0) -> None:
        self.parser = mk.FrameParser()
        self.frames: list[mk.Frame] = []
        self.chunks = 0
        self.burn_s = burn_s
        self.last = 0.0

    def __call__(self, data: bytes) -> bool:
        self.chunks += 1
        self.frames += self.parser.feed(data)
        self.last = time.monotonic()
        t0 = time.thread_time()
        while time.thread_time() - t0 < self.burn_s:
            pass
        return False


def test_a_stream_at_ticks_frames_across_reads_and_is_charged_to_its_driver():
    async def main() -> None:
        async with PtyPort() as dev:
            ticks = TickHooks()
            port = await asyncio.wait_for(open_fd_port(dev.path, 57600), T)
            link = Link(port, dev.path, SimClock(), Backoff(0.1, 1.0), ticks=ticks)
            frame = mk.build_frame(mk.ADDR_FC, "B", bytes((7,)))
            consume = FrameCollector(burn_s=0.03)

            async def driver() -> None:
                cpu.set_component("fc")
                await link.stream(consume, 5.0, lambda: consume.last or time.monotonic(),
                                  "valid frame", at_ticks=True, wake_bytes=MAX_WAKE_BYTES)

            task = asyncio.create_task(driver())
            try:
                await until(lambda: len(ticks) == 1)
                cpu.set_component("control")
                ticks.run()                       # the first tick raises the threshold
                assert vmin(port) == MAX_WAKE_BYTES
                acct = cpu.account()
                assert acct is not None
                fc0 = acct.snapshot()["loop"].get("fc", 0.0)
                dev.write(frame[:5])
                await asyncio.sleep(0.05)
                ticks.run()
                assert consume.frames == [] and consume.chunks == 1  # half a frame
                dev.write(frame[5:] + frame)
                await asyncio.sleep(0.05)
                assert consume.chunks == 1        # no wake-up below the threshold
                ticks.run()
                assert [f.cmd for f in consume.frames] == ["B", "B"]
                assert acct.current == "control"  # the tick goes back to its caller
                fc = acct.snapshot()["loop"].get("fc", 0.0) - fc0
                assert fc >= 2 * 0.03 * 0.9       # the two reads' consumers: the driver's
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await asyncio.wait_for(task, T)
                assert len(ticks) == 0 and vmin(port) == 1  # unregistered, threshold undone
                link.deadline.close()
                port.close()

    cpu.run(asyncio.wait_for(main(), timeout=30))


async def test_without_ticks_the_timeout_check_reads_and_lowers_the_threshold():
    async with PtyPort() as dev:
        ticks = TickHooks()
        clock = SimClock()
        port = await asyncio.wait_for(open_fd_port(dev.path, 57600), T)
        link = Link(port, dev.path, clock, Backoff(0.1, 1.0), ticks=ticks)
        consume = FrameCollector()
        frame = mk.build_frame(mk.ADDR_FC, "B", bytes((7,)))
        last = [clock.now()]

        def on_data(data: bytes) -> bool:
            before = len(consume.frames)
            consume(data)
            if len(consume.frames) > before:
                last[0] = clock.now()  # a valid frame is progress
            return False

        task = asyncio.create_task(link.stream(on_data, 0.2, lambda: last[0], "valid frame",
                                               at_ticks=True, wake_bytes=200))
        try:
            await until(lambda: len(ticks) == 1)
            ticks.run()
            assert vmin(port) == 200
            # the ticks stop; frames below the threshold are still read, by the timeout's
            # checks, and the first check that saw no tick lowers the threshold

            async def device() -> None:
                while True:
                    dev.write(frame)
                    await asyncio.sleep(0.05)

            sender = asyncio.create_task(device())
            try:
                await until(lambda: bool(consume.frames), 2.0)
                await until(lambda: vmin(port) == 1, 2.0)
                n = len(consume.frames)
                await asyncio.sleep(0.3)
                assert not task.done()                 # no false timeout on the way
                assert len(consume.frames) >= n + 3    # read as they come again
            finally:
                sender.cancel()
            with pytest.raises(LinkLost, match=r"no valid frame for 0\.2 s"):
                await asyncio.wait_for(task, T)        # a silent device: the watchdog fires
            assert clock.now() - last[0] >= 0.2 - 1e-3
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, LinkLost):
                await task
            link.deadline.close()
            port.close()


def test_tick_hooks_run_in_the_context_they_were_added_from():
    ticks = TickHooks()
    seen: list[str] = []

    async def main() -> None:
        async def adder(name: str) -> None:
            cpu.set_component(name)
            ticks.add(lambda: seen.append(cpu.COMPONENT.get()))

        await asyncio.gather(adder("imu"), adder("fc"))
        remove = ticks.add(lambda: seen.append("third"))
        remove()
        remove()  # twice: harmless
        ticks.run()

    cpu.run(asyncio.wait_for(main(), timeout=10))
    assert seen == ["imu", "fc"]


@pytest.mark.parametrize("phase_ms", [1.0, 5.0, 9.0])
def test_stamps_of_samples_read_in_pairs_and_at_ticks_stay_on_the_samples(phase_ms):
    """A 100 Hz device read as the port does beside a 50 Hz control loop: a read when the
    second of two samples arrives (the wake threshold), and a read at each tick of what came
    before it, every sample of a read stamped with the read's time. The smoother keeps the
    stamps within about a millisecond of the samples' times, and increasing."""
    period, latency = 0.01, 0.002
    rng = np.random.default_rng(int(phase_ms))
    n = 3000
    sampled = 10.0 + phase_ms * 1e-3 + period * np.arange(n)
    arrived = sampled + latency + rng.exponential(0.0003, n)
    ticks = 10.0 + 0.02 * np.arange(1, n // 2 + 2)
    reads: list[tuple[float, list[int]]] = []  # (read time, sample indices)
    waiting: list[int] = []
    ti = 0
    for i, a in enumerate(arrived):
        while ticks[ti] < a:                   # the ticks before this arrival
            if waiting:
                reads.append((ticks[ti], waiting))
                waiting = []
            ti += 1
        waiting.append(i)
        if len(waiting) == 2:                  # the threshold: the second's arrival
            reads.append((a, waiting))
            waiting = []
    if waiting:
        reads.append((ticks[ti], waiting))
    sm = StampSmoother(period, latency)
    stamps = np.empty(n)
    for t, idx in reads:
        for i in idx:
            stamps[i] = sm.update(t, i & 0xFFFF)
    assert np.all(np.diff(stamps) > 0)
    late = np.array([t - arrived[i] for t, idx in reads for i in idx])
    assert late.max() > 0.005                  # some samples were read well after arrival
    err = np.abs(stamps[500:] - sampled[500:])
    assert err.max() < 0.0015
