"""Lock-step simulation (`quadd sim --lockstep`): the byte gate, the thread hold, and a run that
repeats itself."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import structlog

from quadd.drivers.transport import Backoff, Link
from quadd.logsetup import configure
from quadd.sim.eventclock import LockstepClock
from quadd.sim.gates import GatedHost
from quadd.sim.pty import PtyPort
from quadd.sim.report import load_messages
from quadd.sim.runner import SimError, SimOptions, run_sim

#: Simulated seconds of the repeated flight: take-off and the start of the hover.
SHORT_S = 12.0
#: Report sections that are wall-clock or CPU figures (they differ run to run by nature).
WALL_CLOCK = ("cpu", "realtime")
#: Topics compared message by message between two runs (health carries CPU-time counters).
COMPARED = ("imu.sample", "laser.scan", "laser.planar", "state.height", "state.odometry",
            "state.pose", "control.status", "fc.command", "fc.rc", "sim.truth")


@pytest.fixture(autouse=True)
def _quiet_logging():
    configure(level="warning", fmt="console", stream=sys.__stderr__)


async def test_gate_hands_a_driver_exactly_the_released_bytes():
    clock = LockstepClock()
    host = GatedHost(clock)
    port = PtyPort(name="dev")
    path = port.open()
    gate = host.add_gate(path, "dev")
    dev = await host.host().open_port(path, 115200)
    assert gate.connections == 1
    link = Link(dev, path, clock, Backoff(0.1, 1.0))
    try:
        port.write(b"x" * 100)
        async with asyncio.timeout(5):
            await gate.wait_received(100)  # in the transport's buffer ...
        read = asyncio.create_task(link.read(1.0))
        await clock.settle()
        assert not read.done()  # ... but not the driver's until the barrier releases it
        gate.release(60)
        async with asyncio.timeout(5):
            assert await read == b"x" * 60
            gate.release(100)
            assert await link.read(1.0) == b"x" * 40
        link.write(b"abc")
        assert gate.written == 3 and link.bytes_written == 3 and link.bytes_read == 100
        gate.flush()  # held until the step's end
        async with asyncio.timeout(5):
            waiter = asyncio.create_task(port.wait_read(3))
            assert await port.read() == b"abc"  # (the emulator's reader)
            await waiter
        assert port.bytes_written == 100 and port.bytes_read == 3
    finally:
        dev.close()
        port.close()


def _key(m) -> tuple:
    """A message's fields, comparable (arrays by bytes, NaN equal to NaN)."""
    out = []
    for f in dataclasses.fields(m):
        v = getattr(m, f.name)
        if isinstance(v, np.ndarray):
            v = (v.shape, v.tobytes())
        elif isinstance(v, float):
            v = repr(v)
        out.append(v)
    return tuple(out)


def _flight(log_path, until_s: float) -> dict[str, list[tuple]]:
    """The compared topics of a flight log up to ``until_s`` (the shutdown after the last
    step runs on a free clock)."""
    msgs, _ = load_messages(log_path)
    by: dict[str, list[tuple]] = {t: [] for t in COMPARED}
    for topic, m in msgs:
        if topic in by and m.stamp <= until_s:
            by[topic].append(_key(m))
    return by


def _figures(report: dict) -> dict:
    rep = {k: v for k, v in report.items() if k not in WALL_CLOCK}
    # the count of announced steps may differ: an idle step is skipped unless the daemon has a
    # deadline in it, and the flight log's flush deadlines follow its writer thread (output
    # only: skipping or not skipping an idle step changes nothing)
    rep["lockstep"] = {k: v for k, v in rep["lockstep"].items()
                       if k not in ("achieved_speed", "steps")}
    return rep


@pytest.mark.slow
async def test_same_seed_same_flight_other_seed_other_flight(tmp_path):
    def opts(name: str, seed: int) -> SimOptions:
        return SimOptions(scenario="takeoff_hover", out_dir=tmp_path / name,
                          duration_s=SHORT_S, speed=0.0, seed=seed, handle_signals=False,
                          lockstep=True)

    # one after the other: a lock-step daemon settles its whole event loop
    async with asyncio.timeout(240):
        a = await run_sim(opts("a", 0))
        b = await run_sim(opts("a", 0))  # the same run directory again: a log of its own
        c = await run_sim(opts("c", 1))
    assert a.log_path != b.log_path and a.log_path.parent == b.log_path.parent
    for r in (a, b, c):
        assert r.exit_code == 0
        assert r.report["mode"] == "lockstep" and r.report["lockstep"]["error"] is None
    ra = a.report
    # simulated-time figures: the control period is exactly one period
    assert ra["control"]["period_p50_ms"] == ra["control"]["period_max_ms"] == 20.0
    assert ra["control"]["overruns"] == 0
    assert ra["rates"]["imu_hz"] == pytest.approx(100.0, rel=1e-3)
    assert ra["lockstep"]["achieved_speed"] > 0
    assert _figures(ra) == _figures(b.report)
    fa, fb, fc = (_flight(r.log_path, SHORT_S) for r in (a, b, c))
    for topic in COMPARED:
        assert len(fa[topic]) > 5, topic
        assert fa[topic] == fb[topic], f"{topic} differs between two seed-0 runs"
    # another seed: other sensor noise, another flight, another report
    assert fa["imu.sample"] != fc["imu.sample"]
    assert fa["fc.command"] != fc["fc.command"]
    assert _figures(ra) != _figures(c.report)
    assert math.isfinite(ra["lockstep"]["achieved_speed"])


async def test_lockstep_refuses_the_offboard_peer(tmp_path):
    opts = SimOptions(scenario="paper_offboard", out_dir=tmp_path / "o", duration_s=1.0,
                      speed=0.0, handle_signals=False, lockstep=True)
    with pytest.raises(SimError, match="not in the lock-step barrier"):
        await run_sim(opts)


async def test_flat_out_is_lockstep_only(tmp_path):
    with pytest.raises(SimError, match="speed"):
        await run_sim(SimOptions(scenario="takeoff_hover", out_dir=tmp_path / "x",
                                 duration_s=1.0, speed=0.0, handle_signals=False,
                                 lockstep=False))
    with pytest.raises(SimError, match="flat out"):  # off board: real time by default
        await run_sim(SimOptions(scenario="paper_offboard", out_dir=tmp_path / "y",
                                 duration_s=1.0, speed=0.0, handle_signals=False))


class _SlowCore:
    """A scan job that takes 50 ms of real time in the worker thread."""

    projector = SimpleNamespace(mirror_beams=None)  # the attribute the worker logs
    localizer_cpu_s = 0.0  # and the counter it reads

    def __init__(self) -> None:
        self.processed = 0

    def snapshot(self, scan):
        return SimpleNamespace(attitude_valid=True, scan=scan)

    def process(self, job):
        time.sleep(0.05)
        self.processed += 1
        return []


async def test_settle_holds_until_the_scan_job_is_done():
    from quadd.bus import Bus
    from quadd.component import Context
    from quadd.config.estimation import EstimationConfig
    from quadd.estimation.worker import EstimationWorker
    from quadd.msg.sensors import LaserScan
    from quadd.topics import TOPICS

    clock = LockstepClock()
    host = GatedHost(clock)
    core = _SlowCore()
    worker = EstimationWorker(EstimationConfig(), core_factory=lambda: core)
    bus = Bus(TOPICS)
    bus.bind_loop(asyncio.get_running_loop())
    ctx = Context("estimation", bus, clock, structlog.get_logger(), host=host.host())
    task = asyncio.create_task(worker.run(ctx))
    try:
        async with asyncio.timeout(5):
            await ctx.ready_event.wait()
            await clock.settle()
            assert host._busy() is None  # nothing to do: holds nothing up
            angles = np.linspace(-1.0, 1.0, 5)
            bus.publish("laser.scan", LaserScan(stamp=0.0, seq=0,
                                                ranges_m=np.ones(5, np.float32),
                                                angles_rad=angles))
            await clock.settle()  # returns only once the thread's job is done
        assert core.processed == 1 and host._busy() is None
        assert clock.now() == 0.0  # and it took no clock time
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def test_cli_refuses_lockstep_with_the_offboard_peer(capsys, tmp_path):
    from quadd.cli import main

    try:
        assert main(["sim", "--lockstep", "--scenario", "paper_offboard",
                     "--out", str(tmp_path / "o"), "--no-status"]) == 2
        assert "not in the lock-step barrier" in capsys.readouterr().err
        assert main(["sim", "--realtime", "--speed", "0", "--out", str(tmp_path / "o"),
                     "--no-status"]) == 2
        with pytest.raises(SystemExit):  # one mode or the other
            main(["sim", "--lockstep", "--realtime", "--out", str(tmp_path / "o")])
    finally:
        configure(level="warning", fmt="console", stream=sys.__stderr__)
