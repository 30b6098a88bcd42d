"""The 50 Hz loop against a ManualClock and a test bus: deadlines, watchdog, failsafes."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math

import numpy as np
import pytest

from quadd.bus import Bus
from quadd.clock import ManualClock, SimClock
from quadd.component import Context
from quadd.config.control import AltitudeControlConfig, ControlConfig
from quadd.control.loop import ControlLoop, TimingStats
from quadd.logsetup import get_logger
from quadd.msg.control import ControlStatus, Setpoint
from quadd.msg.fc import FcCommand, FcRc, FcStatus
from quadd.msg.state import Height, Odometry, Pose
from quadd.topics import TOPICS

PERIOD = 0.02
TIMEOUT = 5.0  # [s] real time: generous on a shared 2-core machine


class Rig:
    """A ControlLoop on a ManualClock with a test bus; the test plays the other components."""

    def __init__(self, config: ControlConfig | None = None, gas_mode: str = "limit") -> None:
        self.clock = ManualClock(0.0)
        self.bus = Bus(TOPICS)
        self.feeds = 0
        self.ctx = Context(name="control", bus=self.bus, clock=self.clock,
                           log=get_logger("control"), watchdog=self._feed)
        self.loop = ControlLoop(config or ControlConfig(), gas_mode)
        self.status = self.bus.latest("control.status", ControlStatus)
        self.command = self.bus.latest("fc.command", FcCommand)
        self.records = self.bus.queue("control.status", 10_000, ControlStatus)
        self.commands = self.bus.queue("fc.command", 10_000, FcCommand)
        self.k = 0
        self.task: asyncio.Task | None = None
        self._seq = 0

    def _feed(self) -> None:
        self.feeds += 1

    async def __aenter__(self) -> Rig:
        self.task = asyncio.create_task(self.loop.run(self.ctx), name="control")
        async with asyncio.timeout(TIMEOUT):
            await self.ctx.ready_event.wait()
        return self

    async def __aexit__(self, *exc) -> None:
        assert self.task is not None
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            async with asyncio.timeout(TIMEOUT):
                await self.task

    async def tick(self, late_s: float = 0.0) -> ControlStatus:
        """Advance to the next deadline (+ ``late_s``) and wait for that tick's status."""
        gen = self.status.generation
        self.k += 1
        target = self.k * PERIOD + late_s + 1e-9
        missed = int(late_s // PERIOD)
        self.k += missed
        self.clock.advance(target - self.clock.now())
        async with asyncio.timeout(TIMEOUT):
            return await self.status.wait_newer(gen)

    def publish_inputs(self, *, z: float | None = 0.4, vz: float = 0.0, yaw: float | None = 0.0,
                       gas: float = 0.6, autonomy: bool = True, link_ok: bool = True,
                       pose_yaw: float | None = None) -> None:
        now, s = self.clock.now(), self._seq
        self._seq += 1
        self.bus.publish("fc.rc", FcRc(stamp=now, seq=s, nick=0.0, roll=0.0, yaw=0.0, gas=gas,
                                       autonomy=autonomy))
        self.bus.publish("fc.status", FcStatus(stamp=now, seq=s, link_ok=link_ok))
        if z is not None:
            self.bus.publish("state.height", Height(stamp=now, seq=s, z_m=z, vz_mps=vz,
                                                    variance_m2=1e-4))
        if yaw is not None:
            self.bus.publish("state.odometry", Odometry(
                stamp=now, seq=s, x_m=0, y_m=0, yaw_rad=yaw, dx_m=0, dy_m=0, dyaw_rad=0,
                covariance=np.eye(3) * 1e-4, degenerate=False, n_points=300, iterations=5,
                score=1.0, scan_seq=s))
        if pose_yaw is not None:
            self.bus.publish("state.pose", Pose(stamp=now, seq=s, x_m=0, y_m=0,
                                                yaw_rad=pose_yaw, covariance=np.eye(3) * 1e-3,
                                                converged=True, n_particles=500))


async def test_ticks_on_time_feed_the_watchdog_and_publish_every_tick():
    async with Rig() as rig:
        for _ in range(20):
            st = await rig.tick()
        assert rig.ctx.counters["ticks"] == 20
        assert rig.feeds == 20
        assert st.period_s == pytest.approx(PERIOD)
        assert rig.command.generation == rig.status.generation == 20
        assert not st.engaged and not rig.command.value.active  # no inputs: neutral
        assert set(st.stale) == {"rc", "height", "yaw"}
        assert {"fc_link", "stale_height", "stale_yaw"} <= rig.ctx.alarms


async def test_late_and_overrun_ticks_do_not_feed_the_watchdog():
    async with Rig() as rig:
        await rig.tick()
        assert rig.feeds == 1
        st = await rig.tick(late_s=0.005)  # 5 ms late > 2 ms tolerance
        assert rig.feeds == 1 and rig.ctx.counters["late_ticks"] == 1
        assert st.lateness_s == pytest.approx(0.005, abs=1e-6)
        st = await rig.tick(late_s=0.045)  # two whole deadlines missed: skipped, not bursted
        assert rig.feeds == 1
        assert rig.ctx.counters["overruns"] == 2 and st.overruns == 2
        gen = rig.status.generation
        st = await rig.tick()  # back on the absolute grid
        assert rig.status.generation == gen + 1
        assert rig.feeds == 2
        assert st.period_s == pytest.approx(PERIOD - 0.005, abs=1e-6)
        assert rig.clock.now() == pytest.approx(rig.k * PERIOD, abs=1e-6)


async def test_engages_and_controls_both_axes_with_correct_signs():
    async with Rig(gas_mode="limit") as rig:
        for _ in range(50):  # 1 s: past the 0.5 s engage ramp
            rig.publish_inputs(z=0.4, yaw=0.1, gas=0.7)  # below target, left of target
            st = await rig.tick()
        cmd = rig.command.value
        assert cmd.active and st.engaged and st.stale == ()
        assert cmd.yaw < 0  # turn back clockwise
        assert st.program_yaw == pytest.approx(cmd.yaw)
        assert cmd.gas <= 0.7 and st.program_gas <= 0  # limit mode only takes gas off
        assert st.height_error_m == pytest.approx(-0.2)
        assert st.yaw_error_rad == pytest.approx(0.1)
        assert st.program_fraction <= 0.2
        assert not rig.ctx.alarms


async def test_direct_mode_adds_gas_when_low():
    async with Rig(gas_mode="direct") as rig:
        for _ in range(50):
            rig.publish_inputs(z=0.3, gas=0.5)
            st = await rig.tick()
        assert st.program_gas > 0.0 and rig.command.value.gas > 0.5


async def test_stale_height_zeroes_gas_and_raises_alarm():
    async with Rig(gas_mode="direct") as rig:
        for _ in range(30):
            rig.publish_inputs(z=0.3, gas=0.5)
            await rig.tick()
        assert rig.status.value.program_gas > 0
        for _ in range(20):  # height stops; RC and yaw go on (0.4 s > 0.3 s max age)
            rig.publish_inputs(z=None, gas=0.5)
            st = await rig.tick()
        assert st.program_gas == 0.0 and "height" in st.stale
        assert "stale_height" in rig.ctx.alarms
        assert rig.command.value.gas == pytest.approx(0.5)  # direct mode: the pilot's gas
        rig.publish_inputs(z=0.3, gas=0.5)
        await rig.tick()
        assert "stale_height" not in rig.ctx.alarms


async def test_switch_off_and_lost_link():
    async with Rig() as rig:
        for _ in range(30):
            rig.publish_inputs(autonomy=False)
            st = await rig.tick()
        assert not st.engaged and not rig.command.value.active
        rig.publish_inputs(link_ok=False)
        await rig.tick()
        assert "fc_link" in rig.ctx.alarms
        for _ in range(15):  # RC stops arriving: 0.3 s > 0.2 s
            st = await rig.tick()
        assert not rig.command.value.active and "rc" in st.stale


async def test_overrun_storm_zeroes_program_and_clears():
    cfg = ControlConfig(overrun_storm=3)
    async with Rig(cfg) as rig:
        for _ in range(30):
            rig.publish_inputs()
            await rig.tick()
        assert rig.command.value.active
        for _ in range(3):  # three overruns within a second
            rig.publish_inputs()
            st = await rig.tick(late_s=0.025)
        assert st.storm and "overrun_storm" in rig.ctx.alarms
        assert not rig.command.value.active and st.program_fraction == 0
        for _ in range(60):  # a clean 1.2 s
            rig.publish_inputs()
            st = await rig.tick()
        assert not st.storm and "overrun_storm" not in rig.ctx.alarms
        assert rig.command.value.active


async def test_cancellation_publishes_neutral_command_first():
    rig = Rig()
    async with rig:
        for _ in range(30):
            rig.publish_inputs()
            await rig.tick()
        assert rig.command.value.active
    last = rig.command.value
    assert not last.active and last.nick == last.roll == last.yaw == 0.0
    assert last.seq == rig.commands.drain()[-1].seq == 30


async def test_setpoints_from_peer_and_refusal_of_bad_ones():
    async with Rig() as rig:
        rig.bus.publish("control.setpoint", Setpoint(stamp=0.0, seq=0, height_m=1.2,
                                                     yaw_rad=0.5))
        rig.publish_inputs()
        st = await rig.tick()
        assert st.height_target_m == 1.2 and st.yaw_target_rad == pytest.approx(0.5)
        rig.bus.publish("control.setpoint", Setpoint(stamp=0.0, seq=1, height_m=math.nan))
        rig.publish_inputs()
        st = await rig.tick()
        assert st.height_target_m == 1.2 and rig.ctx.counters["bad_setpoints"] == 1
        rig.bus.publish("control.setpoint", Setpoint(stamp=0.0, seq=2, yaw_rad=-0.2))
        rig.publish_inputs()
        st = await rig.tick()
        assert st.height_target_m == 1.2 and st.yaw_target_rad == pytest.approx(-0.2)


async def test_pose_frame_switch_without_command_jump():
    async with Rig() as rig:
        for _ in range(40):
            rig.publish_inputs(yaw=0.1)
            st = await rig.tick()
        before = rig.command.value.yaw
        assert st.yaw_frame == "odom"
        rig.publish_inputs(yaw=0.1, pose_yaw=2.1)  # MCL converges, map = odom + 2 rad
        st = await rig.tick()
        assert st.yaw_frame == "map"
        assert rig.command.value.yaw == pytest.approx(before)
        assert st.yaw_target_rad == pytest.approx(2.0)


async def test_timing_stats_recomputed_from_status_records():
    async with Rig() as rig:
        for i in range(100):
            await rig.tick(late_s=0.001 if i % 10 == 0 else 0.0)
        await rig.tick(late_s=0.03)
    stats = TimingStats.from_status(rig.records.drain())
    assert stats.ticks == 101
    assert stats.period_p50_ms == pytest.approx(20.0, abs=1e-3)
    assert stats.period_max_ms == pytest.approx(50.0, abs=1e-3)
    assert stats.overruns == 1 and stats.late_ticks == 1
    assert stats.lateness_max_ms == pytest.approx(30.0, abs=1e-3)


async def test_real_time_run_on_sim_clock():
    """A short run on the real clock (SimClock speed 1); no timing is asserted (shared CPU),
    only that ticks come in order and every one is published."""
    clock = SimClock(speed=1.0)
    bus = Bus(TOPICS)
    ctx = Context(name="control", bus=bus, clock=clock, log=get_logger("control"))
    records = bus.queue("control.status", 1000, ControlStatus)
    latest = bus.latest("control.status", ControlStatus)
    task = asyncio.create_task(ControlLoop(ControlConfig()).run(ctx))
    try:
        async with asyncio.timeout(TIMEOUT):
            while latest.generation < 10:
                await latest.wait_newer(latest.generation)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            async with asyncio.timeout(TIMEOUT):
                await task
    recs = records.drain()
    assert [r.seq for r in recs] == list(range(len(recs))) and len(recs) >= 10
    assert all(r.stamp > q.stamp for q, r in itertools.pairwise(recs))
    assert ctx.counters["ticks"] == len(recs)


async def test_one_long_stall_counts_as_many_overruns_and_storms():
    async with Rig(ControlConfig(overrun_storm=5)) as rig:
        rig.publish_inputs()
        await rig.tick()
        st = await rig.tick(late_s=0.2)  # a 200 ms stall: 10 deadlines missed
        assert st.overruns == 10 and st.storm


def test_control_imports_neither_estimation_nor_drivers():
    """STYLE principle 2: control meets estimation and drivers only on the bus."""
    import ast
    import pathlib

    import quadd.control
    root = pathlib.Path(quadd.control.__file__).parent
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for n in names:
                assert not n.startswith(("quadd.estimation", "quadd.drivers", "quadd.link")), (
                    path.name, n)


async def test_under_the_daemon_the_last_command_is_neutral():
    """ControlLoop under the real Daemon/Supervisor: stop → neutral command published."""
    from quadd.daemon import Daemon
    from quadd.sdnotify import Notifier

    clock = SimClock(speed=1.0)
    bus = Bus(TOPICS)
    cmds = bus.latest("fc.command", FcCommand)
    daemon = Daemon([ControlLoop(ControlConfig())], bus, clock,
                    notifier=Notifier(clock, env={}), handle_signals=False)
    run = asyncio.create_task(daemon.run())
    async with asyncio.timeout(TIMEOUT):
        await daemon.ready.wait()
        while cmds.value is None or not cmds.value.active:  # fresh sticks → active command
            now = clock.now()
            bus.publish("fc.rc", FcRc(stamp=now, seq=0, nick=0.0, roll=0.0, yaw=0.0, gas=0.6,
                                      autonomy=True))
            await cmds.wait_newer(cmds.generation)
        daemon.request_stop(0, "test")
        assert await run == 0
    assert not cmds.value.active
    assert daemon.contexts["control"].counters["ticks"] >= 1


async def test_closed_loop_through_the_bus_holds_height_and_yaw():
    """The loop flies a simple plant through the bus: stock gas limit, pilot stick at 0.6,
    vehicle hover at 0.5, engaged at 0.3 m with a 20° yaw error; after 6 s the height is
    within 1 cm of 0.60 m and the yaw within 0.5° of 0."""
    g, hover, lag = 9.81, 0.5, 0.05
    z, vz, thrust, psi, rate = 0.3, 0.0, hover, math.radians(20), 0.0
    cfg = ControlConfig(altitude=AltitudeControlConfig(hover_from_pilot=False))
    async with Rig(cfg, gas_mode="limit") as rig:
        for _ in range(int(6.0 / PERIOD)):
            rig.publish_inputs(z=z, vz=vz, yaw=math.remainder(psi, 2 * math.pi), gas=0.6)
            st = await rig.tick()
            cmd = rig.command.value
            gas = min(0.6, cmd.gas) if cmd.active else 0.6
            yaw_stick = cmd.yaw if cmd.active else 0.0
            for _ in range(10):
                h = PERIOD / 10
                thrust += (gas - thrust) * h / lag
                vz += g * (thrust / hover - 1.0) * h
                z += vz * h
                rate += (3.0 * yaw_stick - rate) * h / 0.1
                psi += rate * h
        assert st.engaged and st.program_fraction <= 0.2
        assert abs(z - 0.6) < 0.01
        assert abs(math.degrees(psi)) < 0.5


async def test_yaw_is_carried_to_the_tick_by_the_imu_rate():
    """Odometry stamped 0.1 s before the tick while the IMU says 0.5 rad/s: the error steered on
    is the predicted 0.05 rad more; with prediction off it is the stamped yaw's."""
    from quadd.config.control import YawControlConfig
    from quadd.msg.sensors import ImuSample

    for predict, expect in ((True, 0.15), (False, 0.1)):
        cfg = ControlConfig(yaw=YawControlConfig(predict_with_gyro=predict))
        async with Rig(cfg) as rig:
            for _ in range(5):
                rig.publish_inputs(yaw=0.1)
                await rig.tick()
            now = rig.clock.now()
            rig.bus.publish("state.odometry", Odometry(
                stamp=now - 0.08, seq=99, x_m=0, y_m=0, yaw_rad=0.1, dx_m=0, dy_m=0,
                dyaw_rad=0, covariance=np.eye(3) * 1e-4, degenerate=False, n_points=300,
                iterations=5, score=1.0, scan_seq=99))
            rig.bus.publish("imu.sample", ImuSample(
                stamp=now + 0.01, seq=0, acc_mps2=(0.0, 0.0, 9.81), gyro_radps=(0.0, 0.0, 0.5),
                mag=(1.0, 0.0, 0.0), roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
            st = await rig.tick()  # now + 0.02: the odometry is 0.1 s old
            assert st.yaw_error_rad == pytest.approx(expect, abs=1e-6)


async def test_map_yaw_is_the_fused_one():
    """MCL jitters ±1° around odometry + 2 rad; the map error steered on moves by far less."""
    async with Rig() as rig:
        errs = []
        for k in range(100):
            rig.publish_inputs(yaw=0.1, pose_yaw=2.1 + math.radians(1.0) * (-1) ** k)
            st = await rig.tick()
            if k > 50:
                errs.append(st.yaw_error_rad)
        assert st.yaw_frame == "map"
        assert max(errs) - min(errs) < math.radians(0.2)
