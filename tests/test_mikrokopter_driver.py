"""MikroKopter driver against its emulator over a real pty; the emulator's mixing and timeout."""

from __future__ import annotations

import asyncio
import contextlib
import math
from dataclasses import dataclass, field

import pytest
import serial_asyncio

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.component import Context
from quadd.config.devices import FcConfig
from quadd.drivers import mkproto as mk
from quadd.drivers.mikrokopter import (
    COMMAND_MAX_AGE_S,
    MikroKopterDriver,
    UnsupportedFirmware,
)
from quadd.drivers.mkcommand import extern_payload
from quadd.msg.fc import FcCommand
from quadd.sim.emulators.mikrokopter import (
    EXTERN_TIMEOUT_210_S,
    PC_ACCESS_TIMEOUT_S,
    MikroKopterEmulator,
)
from quadd.sim.faults import FaultSchedule
from quadd.sim.pty import PtyPort
from quadd.sim.sources import StaticPilot
from quadd.topics import TOPICS

#: A pilot with every stick off neutral: nick 10, roll −20, gas 60 (StickGas 180), yaw 5,
#: autonomy switch on.
PILOT = (0, 10, -20, 60, 5, 120, 0, 0, 0)


class RecLog:
    """A structlog-like logger that records (level, event, fields)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict]] = []

    def __getattr__(self, level: str):
        def log(event: str, **kw: object) -> None:
            self.events.append((level, event, kw))
        return log


@dataclass
class Rig:
    emu: MikroKopterEmulator
    pilot: StaticPilot
    drv: MikroKopterDriver
    ctx: Context
    clock: SimClock
    port: PtyPort
    log: RecLog
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def c(self, key: str) -> float:
        return self.ctx.counters.get(key, 0)

    async def until(self, pred, timeout: float = 5.0) -> None:
        """Wait until ``pred()`` holds, re-checked on every bus message and every 10 ms."""
        async with asyncio.timeout(timeout):
            while not pred():
                self.changed.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.changed.wait(), 0.01)


@contextlib.asynccontextmanager
async def rig(faults: FaultSchedule | None = None, layout: str = "0.7x",
              version: tuple = (0, 70, 10, 0, 3), channels: tuple = PILOT, speed: float = 1.0,
              driver_layout: str | None = None, **cfg_kw):
    clock = SimClock(speed=speed, start=0.0)
    port = PtyPort(name="fc")
    path = port.open()
    pilot = StaticPilot(channels)
    emu = MikroKopterEmulator(pilot, clock, layout=layout, faults=faults, version=version)
    bus = Bus(TOPICS)
    bus.bind_loop()
    log = RecLog()
    ctx = Context(name="fc", bus=bus, clock=clock, log=log)
    drv = MikroKopterDriver(FcConfig(url=path, extern_layout=driver_layout or layout, **cfg_kw))
    r = Rig(emu, pilot, drv, ctx, clock, port, log)
    bus.tap(lambda topic, msg: r.changed.set())
    emu_task = asyncio.create_task(emu.serve_pty(port))
    drv_task = asyncio.create_task(drv.run(ctx))
    r.drv_task = drv_task  # type: ignore[attr-defined]
    try:
        yield r
    finally:
        for t in (drv_task, emu_task):
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                async with asyncio.timeout(2):
                    await t
        port.close()


@contextlib.asynccontextmanager
async def commander(r: Rig, cmd: dict, period_s: float = 0.02):
    """Publish ``FcCommand(**cmd)`` at 50 Hz like the control loop, until the block ends."""
    async def loop() -> None:
        seq = 0
        while True:
            r.ctx.bus.publish("fc.command", FcCommand(stamp=r.clock.now(), seq=seq, **cmd))
            seq += 1
            await r.clock.sleep(period_s)

    task = asyncio.create_task(loop())
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


ACTIVE = dict(nick=0.1, roll=-0.05, yaw=0.025, gas=0.5, active=True)


# -- pure mapping ------------------------------------------------------------------------------
def test_extern_payload_conventions():
    cmd = FcCommand(stamp=0.0, seq=0, **ACTIVE)
    e = mk.ExternControl.unpack(extern_payload(cmd, "0.7x", "limit", 120, 9))
    assert (e.nick, e.roll, e.gier, e.gas, e.frame, e.config) == (12, -6, 3, 120, 9, 1)
    full = FcCommand(stamp=0.0, seq=0, nick=3.0, roll=-3.0, yaw=0.0, gas=2.0, active=True)
    e = mk.ExternControl.unpack(extern_payload(full, "0.7x", "limit", 120, 1))
    assert (e.nick, e.roll, e.gas) == (127, -128, 255)  # limit mode: 1.0 = no limit
    e = mk.ExternControl.unpack(extern_payload(full, "0.7x", "direct", 120, 1))
    assert e.gas == 240  # direct mode: full throttle is full scale
    assert extern_payload(None, "0.7x", "limit", 120, 0) == bytes(11)
    off = FcCommand(stamp=0.0, seq=0, nick=0.5, active=False)
    assert mk.ExternControl.unpack(extern_payload(off, "0.7x", "limit", 120, 4)).config == 0
    n = mk.ExternControl210.unpack(extern_payload(cmd, "2.10a", "limit", 120, 9))
    assert (n.nick, n.roll, n.gier, n.gas, n.frame, n.config) == (12, -6, 3, 0, 9, 1)
    n = mk.ExternControl210.unpack(extern_payload(cmd, "2.10a", "direct", 120, 9, 60))
    assert (n.gas, n.config) == (120 - 180, mk.CONFIG_VALID | mk.CONFIG_GAS_ADD)


# -- driver ↔ emulator over a pty ------------------------------------------------------------
async def test_handshake_streaming_mixing_and_neutral_on_stop():
    async with rig() as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        assert "link_lost" not in r.ctx.alarms
        rc = r.ctx.bus.latest("fc.rc")
        st = r.ctx.bus.latest("fc.status")
        await r.until(lambda: rc.value is not None and st.value is not None)
        assert (rc.value.nick, rc.value.roll, rc.value.yaw) == pytest.approx(
            (10 / 120, -20 / 120, 5 / 120))
        assert rc.value.gas == pytest.approx(180 / 240)
        assert rc.value.autonomy and rc.value.signal_ok
        assert rc.value.channels[:6] == PILOT[:6]
        async with commander(r, ACTIVE):
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active
                          and r.c("confirms") >= 20 and st.value.link_ok)
            m = r.pilot.last
            # §6.1: sticks + offsets (12, −6, 3); gas = min(pilot 180, program 120)
            assert (m.nick, m.roll, m.yaw, m.gas) == (22, -26, 8, 120)
            s = st.value
            assert s.firmware == "0.70d"
            assert s.battery_v == pytest.approx(11.5) and s.receiver_level == 190
            assert s.analog["Receiver Level"] == 190 and len(s.analog) == 32
            assert 0 < s.confirm_latency_s < 1.0
            assert r.c("checksum_errors") == r.c("resyncs") == r.c("reconnects") == 0
            # stop while commands still flow: only the driver's own neutral frame can end
            # external control now (no stale-command neutral, no FC timeout)
            r.drv_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                async with asyncio.timeout(2):
                    await r.drv_task
            assert ("info", "fc.neutral_sent", {}) in r.log.events
            async with asyncio.timeout(2):
                while r.emu.mix(r.clock.now()).external_active:
                    await r.clock.sleep(0.01)
        assert r.emu.counters["extern_timeouts"] == 0


async def test_no_command_follows_the_neutral_of_a_stop(monkeypatch):
    """A command published while the stop's neutral drains is not sent after it."""
    from quadd.drivers.transport import Link

    drain = Link.drain

    async def drain_while_control_publishes(self):
        ctx.bus.publish("fc.command", FcCommand(stamp=r.clock.now(), seq=99, **ACTIVE))
        await drain(self)

    async with rig() as r:
        ctx = r.ctx
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        async with commander(r, ACTIVE):
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active)
        # the last command is fresh (COMMAND_MAX_AGE_S): the stop's neutral alone ends it
        monkeypatch.setattr(Link, "drain", drain_while_control_publishes)
        sent = r.c("extern_sent")
        r.drv_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            async with asyncio.timeout(2):
                await r.drv_task
        assert ("info", "fc.neutral_sent", {}) in r.log.events
        assert r.c("extern_sent") == sent  # the command published during the drain: not sent
        async with asyncio.timeout(2):
            while r.emu.mix(r.clock.now()).external_active:
                await r.clock.sleep(0.01)


async def test_a_command_goes_out_inside_its_publish_and_a_stale_one_never():
    """The driver sends from a tap on fc.command: the frame is written before publish returns
    (no task wake-up between the control tick and the write); a stale command is dropped."""
    async with rig() as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        bus = r.ctx.bus
        sent = r.c("extern_sent")
        bus.publish("fc.command", FcCommand(stamp=r.clock.now(), seq=0, **ACTIVE))
        assert r.c("extern_sent") == sent + 1
        bus.publish("fc.command", FcCommand(stamp=r.clock.now() - 1.0, seq=1, **ACTIVE))
        assert r.c("extern_sent") == sent + 1
        async with commander(r, ACTIVE):
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active)
            await r.until(lambda: r.c("confirms") >= 5)
        assert bus.tap_errors == 0


async def test_stale_commands_become_neutral():
    async with rig() as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        async with commander(r, ACTIVE):
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active)
        stopped = r.clock.now()
        await r.until(lambda: not r.pilot.last.external_active)
        # neutral well before the FC's own 5.1 s timeout (and p requests keep that from firing)
        assert r.clock.now() - stopped < PC_ACCESS_TIMEOUT_S / 2
        assert r.clock.now() - stopped >= COMMAND_MAX_AGE_S * 0.5
        assert r.emu.counters["extern_timeouts"] == 0
        sent = r.c("extern_sent")
        await r.until(lambda: r.c("extern_sent") >= sent + 3)  # neutral keeps going out
        assert not r.pilot.last.external_active


async def test_frame_faults_counted_exactly():
    stall_at = 2.5
    faults = FaultSchedule(bad_checksum_every=7, truncate_every=10, garbage_every=15,
                           stalls=((stall_at, 60.0),), seed=3)
    async with rig(faults) as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()  # the handshake survives the faults (retries)
        e = r.emu.counters

        def settled() -> bool:
            unfinished = 1 if r.emu.last_fault == "truncate" else 0
            return (r.clock.now() > stall_at and r.c("frames") == e["frames"]
                    and r.c("checksum_errors") == e["bad_checksum"]
                    and r.c("resyncs") == e["truncated"] + e["garbage"] - unfinished)

        async with commander(r, ACTIVE):
            await r.until(settled, timeout=6)
        assert r.c("reconnects") == 0
        assert e["bad_checksum"] >= 10 and e["truncated"] >= 5 and e["garbage"] >= 3
        # the stall loses the link; then every ExternControl frame is confirmed or timed out
        await r.until(lambda: r.c("link_errors") >= 1, timeout=3)
        assert r.c("confirms") + r.c("confirm_timeouts") == r.c("extern_sent")
        assert r.c("confirm_timeouts") >= 1
        assert "link_lost" in r.ctx.alarms


async def test_stall_then_streams_again():
    faults = FaultSchedule(stalls=((0.8, 0.9),))
    async with rig(faults) as r:
        rc = r.ctx.bus.latest("fc.rc")
        await r.until(lambda: r.c("link_errors") >= 1 and "link_lost" in r.ctx.alarms, 5)
        await r.until(lambda: rc.value is not None and rc.value.stamp > 1.7, 5)
        assert r.c("reconnects") >= 1 and "link_lost" not in r.ctx.alarms


async def test_a_lost_link_sends_the_neutral_when_only_the_fc_went_silent():
    """The FC's replies stop (a broken FC→host wire) while it still hears the host: the driver
    loses the link and sends the neutral command as it ends the session, so the pilot has full
    authority again long before the FC's own external-control timeout."""
    faults = FaultSchedule(stalls=((1.0, 60.0),))
    async with rig(faults) as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        async with commander(r, ACTIVE):  # commands keep coming, as from a control loop
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active)
            await r.until(lambda: r.c("link_errors") >= 1, 3)
            lost = r.clock.now()
            await r.until(lambda: not r.pilot.last.external_active, 2)
        assert r.clock.now() - lost < 1.0 < PC_ACCESS_TIMEOUT_S
        assert ("info", "fc.neutral_sent", {}) in r.log.events


async def test_unplug_replug_streaming_within_one_second():
    faults = FaultSchedule(unplugs=((0.8, 0.6),))
    async with rig(faults) as r:
        rc = r.ctx.bus.latest("fc.rc")
        await r.until(lambda: not r.port.plugged, 5)
        await r.until(lambda: "link_lost" in r.ctx.alarms, 2)
        await r.until(lambda: r.emu.replugged_at is not None, 3)
        replug = r.emu.replugged_at
        await r.until(lambda: rc.value is not None and rc.value.stamp > replug, 3)
        assert rc.value.stamp - replug <= 1.0
        assert r.c("reconnects") == 1 and r.c("link_errors") == 1
        assert r.emu.counters["unplugs"] == 1
        assert "link_lost" not in r.ctx.alarms


async def test_refuses_0_6x_firmware():
    async with rig(version=(0, 64, 9, 0, 0)) as r:
        async with asyncio.timeout(5):
            with pytest.raises(UnsupportedFirmware):
                await r.drv_task
        assert any(ev[1] == "fc.unsupported_firmware" for ev in r.log.events)


async def test_layout_mismatch_is_a_warning():
    async with rig(version=(2, 0, 11, 0, 0)) as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        assert not any(ev[1] == "fc.layout_mismatch" for ev in r.log.events)
    async with rig(version=(2, 0, 11, 0, 0), layout="2.10a") as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        warn = [ev for ev in r.log.events if ev[1] == "fc.layout_mismatch"]
        assert warn and warn[0][0] == "warning" and warn[0][2]["hint"] == "0.7x"


async def test_2_10a_layout_mixing():
    async with rig(layout="2.10a", version=(2, 10, 11, 0, 0)) as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        async with commander(r, ACTIVE):
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active
                          and r.c("confirms") >= 1)
            m = r.pilot.last
        # channel offsets (12, −6, 3); gas channel min(60, 0) + 120
        assert (m.nick, m.roll, m.yaw, m.gas) == (22, -26, 8, 120)
    async with rig(layout="2.10a", version=(2, 10, 11, 0, 0), gas_mode="direct") as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        await r.until(lambda: r.ctx.bus.latest("fc.rc").value is not None)
        async with commander(r, dict(ACTIVE, gas=0.25)):
            await r.until(lambda: r.pilot.last is not None and r.pilot.last.external_active)
            m = r.pilot.last
        assert m.gas == 60  # gas-add of (60 − 180) to the pilot's 180: the program's gas


async def test_old_layout_is_ignored_by_2_10a_firmware():
    async with rig(layout="2.10a", version=(2, 10, 11, 0, 0), driver_layout="0.7x") as r:
        async with asyncio.timeout(5):
            await r.ctx.ready_event.wait()
        async with commander(r, ACTIVE):
            await r.until(lambda: r.emu.counters["rx_ignored"] >= 10)
        assert r.emu.counters["extern_frames"] == 0 and not r.pilot.last.external_active
        assert r.c("confirms") == 0


# -- the emulator alone, driven by a raw host ---------------------------------------------------
@contextlib.asynccontextmanager
async def raw_host(layout: str = "0.7x", speed: float = 1.0, gas_mode: str = "limit"):
    clock = SimClock(speed=speed, start=0.0)
    pilot = StaticPilot(PILOT)
    emu = MikroKopterEmulator(pilot, clock, layout=layout, gas_mode=gas_mode)
    port = PtyPort(name="fc")
    path = port.open()
    task = asyncio.create_task(emu.serve_pty(port))
    reader, writer = await serial_asyncio.open_serial_connection(url=path, baudrate=57600)
    parser = mk.FrameParser()

    async def answer(frame: bytes, cmd: str) -> mk.Frame:
        writer.write(frame)
        async with asyncio.timeout(2):
            while True:
                for f in parser.feed(await reader.read(1)):
                    if f.cmd == cmd or not cmd:  # "" = whatever comes next
                        return f

    try:
        yield emu, pilot, clock, answer
    finally:
        writer.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        port.close()


@pytest.mark.parametrize(("layout", "timeout_s"), [("0.7x", PC_ACCESS_TIMEOUT_S),
                                                   ("2.10a", EXTERN_TIMEOUT_210_S)])
async def test_emulator_external_control_timeout(layout, timeout_s):
    async with raw_host(layout, speed=8.0) as (emu, pilot, clock, answer):
        if layout == "0.7x":
            payload = mk.ExternControl(nick=30, gas=100, frame=5, config=1).pack()
        else:
            payload = mk.ExternControl210(nick=30, gas=-20, frame=5, config=1).pack()
        b = await answer(mk.build_frame("b", "b", payload), "B")
        sent = clock.now()
        assert mk.decode_confirm(b.data) == 5
        assert pilot.last.external_active and pilot.last.nick == 40
        async with asyncio.timeout(timeout_s / clock.speed + 3):
            while emu.counters["extern_timeouts"] == 0:
                await clock.sleep(0.02)
        elapsed = clock.now() - sent
        assert timeout_s - 0.3 <= elapsed <= timeout_s + 2.0
        assert not pilot.last.external_active and pilot.last.nick == 10
        g = await answer(mk.build_frame("b", "g"), "G")
        assert g.data[:len(payload)] != payload  # Config cleared in the stored struct


async def test_emulator_replies_and_direct_gas():
    async with raw_host(gas_mode="direct") as (emu, pilot, clock, answer):
        v = mk.Version.unpack((await answer(b"#av@w\r", "V")).data)
        assert v.text == "0.70d"
        lab = mk.DebugLabel.unpack((await answer(b"#aa====DV\r", "A")).data)
        assert (lab.index, lab.text) == (0, "AngleNick")
        lab = mk.DebugLabel.unpack((await answer(mk.build_frame("a", "a", b"\x63"), "A")).data)
        assert lab.index == 31  # clamped
        d = mk.DebugData.unpack((await answer(b"#ad>M==Dj\r", "D")).data)
        assert d.analog[9] == 115
        p = mk.decode_rc_channels((await answer(b"#bp@r\r", "P")).data)
        assert p[:9] == PILOT and len(p) == 36
        await answer(b"#bb====?li@o===>mA=R{\r", "B")  # §7 frame: 10, −5, 3, gas 200
        m = pilot.last
        assert (m.nick, m.roll, m.yaw, m.gas) == (20, -25, 8, 200)  # direct: 200 over 180
        await answer(b"#bb================Ot\r" + b"#bv@x\r", "V")  # disable, then a reply
        assert not emu.mix(clock.now()).external_active
        assert emu.counters["rx_checksum_errors"] == 0
        await answer(b"#bv@y\r" + b"#bv@x\r", "V")
        assert emu.counters["rx_checksum_errors"] == 1


def test_emulator_refuses_bad_arguments():
    with pytest.raises(ValueError):
        MikroKopterEmulator(StaticPilot(), SimClock(), layout="0.6x")
    with pytest.raises(ValueError):
        MikroKopterEmulator(StaticPilot(), SimClock(), gas_mode="max")
    with pytest.raises(ValueError):
        MikroKopterEmulator(StaticPilot(), SimClock(), version=(0, 70))


async def test_emulator_reply_order_and_merged_requests():
    async with raw_host() as (emu, _pilot, _clock, answer):
        # one burst: two p (merged into one flag), then v — answered V first, then one P
        first = await answer(b"#bp@r\r#bp@r\r#bv@x\r", "")
        second = await answer(b"", "")
        assert (first.cmd, second.cmd) == ("V", "P")
        assert emu.counters["merged_requests"] == 1


async def test_emulator_paces_replies_at_the_baud_rate():
    async with raw_host(speed=2.0) as (emu, _pilot, clock, answer):
        await answer(mk.build_frame("b", "d", b"\x01"), "D")  # D every 10 ms, please
        start, n0 = clock.now(), emu.counters["debug_frames"]
        await clock.sleep(1.0)
        rate = (emu.counters["debug_frames"] - n0) / (clock.now() - start)
        # a 94-byte D takes 16.3 ms at 57600 bit/s: at most ≈ 61 a second, not the 100 asked
        assert rate <= 57600 / 10 / 94 + 2
        assert rate > 30


def test_emulator_default_version_follows_the_layout():
    assert MikroKopterEmulator(StaticPilot(), SimClock()).version.text == "0.70d"
    assert MikroKopterEmulator(StaticPilot(), SimClock(), layout="2.10a").version.text == "2.10a"


def test_210a_gas_add_is_taken_against_the_stick_the_mixer_bounded():
    # the mixer bounded gas 0.6 against a pilot stick of 0.5 (part +0.1); the stick has since
    # moved to 0.9: the offset sent must still be +0.1 of range, not 0.6 − 0.9
    cmd = FcCommand(stamp=0.0, seq=0, gas=0.6, active=True, pilot_gas=0.5)
    n = mk.ExternControl210.unpack(extern_payload(cmd, "2.10a", "direct", 120, 3,
                                                  pilot_gas_ppm=round(0.9 * 240) - 120))
    assert n.gas == round(0.6 * 240) - round(0.5 * 240)
    free = FcCommand(stamp=0.0, seq=0, gas=1.0, active=True)
    assert mk.ExternControl210.unpack(extern_payload(free, "2.10a", "limit", 120, 3)).gas == 127


def test_the_keep_alive_never_asks_to_run_again_at_the_instant_it_runs():
    """At the instant the newest command turns stale (its stamp + COMMAND_MAX_AGE_S, as a
    float sum) the keep-alive sends the neutral and wakes later, not at once again (a
    lock-step clock standing there would call it forever)."""
    from quadd.drivers.mikrokopter import _Session
    from quadd.logsetup import get_logger

    class Clock:
        t = 0.0

        def now(self) -> float:
            return self.t

    class Link:
        def __init__(self) -> None:
            self.sent: list[bytes] = []

        def write(self, data: bytes) -> None:
            self.sent.append(bytes(data))

    clock = Clock()
    ctx = Context(name="fc", bus=Bus(TOPICS), clock=clock,  # type: ignore[arg-type]
                  log=get_logger("t"))
    s = _Session(MikroKopterDriver(FcConfig()), ctx, Link())  # type: ignore[arg-type]
    s.debug_request = b"d"
    for last in (0.02, 0.04, 0.1, 1.3, 7.62):
        s.next_rc = s.next_debug = s.next_neutral = math.inf
        s.last_cmd_stamp = last
        clock.t = last + COMMAND_MAX_AGE_S
        s.next_neutral = 0.0
        assert s._keep_alive() > clock.now(), last
    assert s.link.sent  # the neutral went out each time


def test_unconfirmed_frames_expire_oldest_first_and_each_once():
    """Frames time out CONFIRM_TIMEOUT_S after they were sent, in the order sent, whichever
    were confirmed in between; a reused Frame byte still pending counts as one timeout."""
    from quadd.drivers.mikrokopter import CONFIRM_TIMEOUT_S, _Session
    from quadd.logsetup import get_logger

    class Clock:
        t = 0.0

        def now(self) -> float:
            return self.t

    class Link:
        def write(self, data: bytes) -> None:
            pass

    clock = Clock()
    ctx = Context(name="fc", bus=Bus(TOPICS), clock=clock,  # type: ignore[arg-type]
                  log=get_logger("t"))
    ctx.counters["confirm_timeouts"] = 0
    s = _Session(MikroKopterDriver(FcConfig()), ctx, Link())  # type: ignore[arg-type]
    for k in range(5):  # frames 1..5 sent at 0, 0.1, … 0.4 s
        clock.t = 0.1 * k
        s._send_extern(None)
    s._confirm(2, clock.t)  # one confirmed out of order
    clock.t = 0.1 + CONFIRM_TIMEOUT_S + 0.01  # frames 1 and 2's times passed; 2 is confirmed
    s._expire_confirms(clock.t)
    assert list(s.pending) == [3, 4, 5] and ctx.counters["confirm_timeouts"] == 1
    s._expire_confirms(clock.t)  # nothing more is due: nothing counted twice
    assert ctx.counters["confirm_timeouts"] == 1
    clock.t = 10.0
    s._expire_confirms(clock.t)
    assert not s.pending and ctx.counters["confirm_timeouts"] == 4
    s.drv._frame_byte = 0  # a Frame byte still pending when it comes round again
    s._send_extern(None)
    s.drv._frame_byte = 0
    s._send_extern(None)
    assert list(s.pending) == [1] and ctx.counters["confirm_timeouts"] == 5
