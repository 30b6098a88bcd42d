"""An XSens MTi-G behind a pseudo-terminal, speaking the legacy MT binary protocol (Xbus).

The emulator is the device's side of ``protocols/xsens-mt.md``: power-up WakeUp and the 500 ms
window for WakeUpAck (§3), the Config and Measurement states, acks (MID + 1) and Error 0x42
answers (§4), the Configuration message (§7) and MTData (§6) at the configured period, made on
the injected clock from an :class:`~quadd.sim.sources.ImuSource` (the world or a static scene).

Frames: the source's body frame (x fwd, y left, z up) is emitted as the sensor frame S, and
its Z-Y-X Euler angles as the device's orientation of S in the legacy global frame (X north,
Y west, Z up), i.e. the device is mounted aligned with the body. Settings bit 31 (NED) is
refused with Error 0x21, like every output this emulator does not produce (raw inertial, raw
GPS, UTC time stamps, fixed-point formats).

Faults (:class:`~quadd.sim.faults.FaultSchedule`): per-frame faults apply to MTData frames
(numbered from 1 per emulator); acks are never spoiled so a handshake is deterministic. Time
windows (stalls, unplugs) are seconds since :meth:`XsensEmulator.serve_pty` started. During a
stall the device keeps sampling (its sample counter advances) but sends and answers nothing.
An unplug removes the port; the replug is a power-up (WakeUp, then Measurement with the stored
settings unless the host answers within 500 ms), as when a USB device loses power.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import struct

from quadd.clock import Clock, MonotonicClock
from quadd.drivers import xbus
from quadd.drivers.xbus import MID, Mode, MtData, MtLayout, Settings, XbusError, XbusParser
from quadd.estimation.transforms import quaternion_zyx
from quadd.sim import faults as faultlib
from quadd.sim.emulators.standalone import serve_pty_until_signal
from quadd.sim.faults import FaultSchedule
from quadd.sim.pty import PtyPort
from quadd.sim.sources import ImuSource, ImuTruth, LevelAtRest

DEVICE_ID = 0x00500322  # an MTi-G id (type nibble 0x005xxxxx, §4), as in the spec's example
PRODUCT_CODE = b"MTi-G-28A53G35"
FIRMWARE = bytes((2, 5, 0))
#: Host's time to answer WakeUp before the device starts measuring (§3).
WAKEUP_WINDOW_S = 0.5
#: Factory output mode/settings/period (§5: orientation, quaternion + sample counter, 100 Hz).
FACTORY = (int(Mode.ORIENTATION), int(Settings.TIMESTAMP_COUNTER), 1152)
#: Smallest period accepted: 512 Hz, the rate limit of ``ImuConfig.rate_hz``.
MIN_PERIOD_TICKS = 225
#: Output the emulator can produce.
EMULATED_MODE = (Mode.TEMPERATURE | Mode.CALIBRATED | Mode.ORIENTATION | Mode.AUXILIARY
                 | Mode.POSITION | Mode.VELOCITY | Mode.STATUS)
#: Status byte: self-test ok, filter valid, no GPS fix (indoors), §6 row 9.
STATUS_OK = 0x03
TEMPERATURE_C = 25.0
#: Behind schedule by more than this many periods (loop starved) → skip ahead, not burst.
MAX_LAG_PERIODS = 10
#: Messages only valid in Config state (§4).
CONFIG_ONLY = frozenset({MID.SET_PERIOD, MID.SET_OUTPUT_MODE, MID.SET_OUTPUT_SETTINGS,
                         MID.GOTO_MEASUREMENT})
ERR_PERIOD, ERR_MESSAGE, ERR_PARAMETER = 0x03, 0x04, 0x21


def matrix_zyx(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """MTData matrix elements a…i: R_GS = Rz·Ry·Rx sent column by column (§6)."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    r = ((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
         (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
         (-sp, cp * sr, cp * cr))
    return tuple(r[i][j] for j in range(3) for i in range(3))


def mtdata_from_truth(truth: ImuTruth, layout: MtLayout, counter: int) -> MtData:
    """The device's output for ``truth`` under ``layout`` (angles to degrees, §6)."""
    s = layout.settings
    orient = s & Settings.ORIENT_MASK
    r, p, y = truth.roll_rad, truth.pitch_rad, truth.yaw_rad
    return MtData(
        temperature_c=TEMPERATURE_C,
        acc=truth.acc_mps2, gyr=truth.gyro_radps, mag=truth.mag,
        euler_deg=(math.degrees(r), math.degrees(p), math.degrees(y))
        if orient == Settings.ORIENT_EULER else None,
        quaternion=quaternion_zyx(r, p, y) if orient == Settings.ORIENT_QUATERNION else None,
        matrix=matrix_zyx(r, p, y) if orient == Settings.ORIENT_MATRIX else None,
        analog=(0, 0)[: 2 - bool(s & Settings.NO_AIN1) - bool(s & Settings.NO_AIN2)],
        position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0), status=STATUS_OK,
        sample_counter=counter & 0xFFFF,
    )


class XsensEmulator:
    """The MTi-G's side of the serial line.

    Args:
        source: the IMU truth over time.
        clock: the injected clock (device timing, fault windows).
        faults: what goes wrong and when (None = nothing).

    ``counters``: ``frames`` (all frames sent), ``mtdata``, ``acks``, ``errors``, ``wakeups``,
    ``bad_checksum``, ``truncated``, ``garbage`` (spoiled MTData), ``stalled`` (samples taken
    but not sent), ``late`` (samples skipped because the loop was starved), ``unplugs``.
    ``replug_times``: clock time of each replug.
    """

    def __init__(self, source: ImuSource, clock: Clock,
                 faults: FaultSchedule | None = None) -> None:
        self.source = source
        self.clock = clock
        self.faults = faults or FaultSchedule()
        self._rng = self.faults.rng()
        self.counters: dict[str, int] = dict.fromkeys(
            ("frames", "mtdata", "acks", "errors", "wakeups", "bad_checksum", "truncated",
             "garbage", "stalled", "late", "unplugs"), 0)
        self.replug_times: list[float] = []
        self.mode, self.settings, self.period = FACTORY
        self.layout = MtLayout(self.mode, self.settings)
        self.state = "off"
        self.sample_counter = 0
        self._parser = XbusParser(bid=xbus.BID_MASTER, max_data_len=254)
        self._port: PtyPort | None = None
        self._t0 = 0.0
        self._next_t = 0.0
        self._wake_deadline = 0.0
        self._plugged = asyncio.Event()

    # -- life cycle ----------------------------------------------------------------------------
    async def serve_pty(self, port: PtyPort) -> None:
        """Power up behind ``port`` (opened if needed) and serve until cancelled."""
        self._port = port
        port.open()
        self._t0 = self.clock.now()
        self._plugged = asyncio.Event()
        self._power_up()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._reader(port), name="xsens-emulator-reader")
            tg.create_task(self._ticker(port), name="xsens-emulator-ticker")

    def _power_up(self) -> None:
        now = self.clock.now()
        self._parser.reset()
        self.sample_counter = 0
        self.state = "waking"
        self._wake_deadline = now + WAKEUP_WINDOW_S
        self._next_t = now + self.period / xbus.PERIOD_CLOCK_HZ
        self._plugged.set()
        self.counters["wakeups"] += 1
        self._send(MID.WAKEUP)

    def _rel(self) -> float:
        return self.clock.now() - self._t0

    # -- output --------------------------------------------------------------------------------
    def _send(self, mid: int, data: bytes = b"") -> None:
        if self._port is None or self.faults.stalled(self._rel()):
            return  # a stalled device says nothing
        self._port.write(xbus.encode_frame(mid, data))
        self.counters["frames"] += 1

    def _ack(self, mid: int, data: bytes = b"") -> None:
        self.counters["acks"] += 1
        self._send(mid + 1, data)

    def _error(self, code: int) -> None:
        self.counters["errors"] += 1
        self._send(MID.ERROR, bytes((code,)))

    def _configuration(self) -> bytes:
        return xbus.encode_configuration(xbus.Configuration(
            master_id=DEVICE_ID, period=self.period, skip_factor=0, device_id=DEVICE_ID,
            data_length=self.layout.length, mode=self.mode, settings=self.settings))

    def _sample(self, port: PtyPort, t: float) -> None:
        """Take one sample at time ``t``; send it unless stalled, spoiled as scheduled."""
        counter = self.sample_counter
        self.sample_counter = (counter + 1) & 0xFFFF
        if self.faults.stalled(t - self._t0):
            self.counters["stalled"] += 1
            return
        payload = xbus.encode_mtdata(self.layout,
                                     mtdata_from_truth(self.source.imu(t), self.layout, counter))
        frame = xbus.encode_frame(MID.MTDATA, payload)
        self.counters["mtdata"] += 1
        self.counters["frames"] += 1
        fault = self.faults.frame_fault(self.counters["mtdata"])
        if fault == "bad_checksum":
            frame = frame[:-1] + bytes(((frame[-1] + 1) & 0xFF,))
            self.counters["bad_checksum"] += 1
        elif fault == "truncate":
            frame = faultlib.truncate(frame, self._rng)
            self.counters["truncated"] += 1
        elif fault == "garbage":
            frame = faultlib.garbage(self._rng) + frame
            self.counters["garbage"] += 1
        port.write(frame)

    async def _ticker(self, port: PtyPort) -> None:
        """Sample clock: MTData on absolute deadlines, wake-up timeout, unplug windows."""
        clock = self.clock
        while True:
            await clock.sleep_until(self._next_t)
            now = clock.now()
            if now < self._next_t:
                continue  # a command moved the schedule (GoToMeasurement, SetPeriod)
            period = self.period / xbus.PERIOD_CLOCK_HZ
            if self.faults.unplugged(now - self._t0):
                await self._unplugged(port)
                continue
            if self.state == "waking" and now >= self._wake_deadline:
                self.state = "measurement"  # no WakeUpAck: legacy devices report their config
                self._send(MID.CONFIGURATION, self._configuration())
            if self.state == "measurement":
                self._sample(port, self._next_t)
            self._next_t += period
            lag = now - self._next_t
            if lag > MAX_LAG_PERIODS * period:
                skipped = int(lag / period) + 1
                self.counters["late"] += skipped
                self.sample_counter = (self.sample_counter + skipped) & 0xFFFF
                self._next_t += skipped * period

    async def _unplugged(self, port: PtyPort) -> None:
        port.unplug()
        self._plugged.clear()
        self.counters["unplugs"] += 1
        rel = self._rel()
        end = max(a + d for a, d in self.faults.unplugs if a <= rel < a + d)
        await self.clock.sleep_until(self._t0 + end)
        port.replug()
        self.replug_times.append(self.clock.now())
        self._power_up()

    # -- input ---------------------------------------------------------------------------------
    async def _reader(self, port: PtyPort) -> None:
        while True:
            data = await port.read()
            if not data:
                await self._plugged.wait()  # unplugged: wait for the replug
                continue
            if self.faults.stalled(self._rel()):
                continue  # a stalled device hears nothing either
            for frame in self._parser.feed(data):
                self._handle(frame.mid, frame.data)

    def _handle(self, mid: int, data: bytes) -> None:
        if self.state == "waking":
            self.state = "config"  # any message within the window keeps it in Config (§3)
        if mid == MID.WAKEUP_ACK:
            return
        if mid in CONFIG_ONLY and self.state != "config":
            self._error(ERR_MESSAGE)
            return
        if mid == MID.GOTO_CONFIG:
            self.state = "config"
            self._ack(mid)
        elif mid == MID.GOTO_MEASUREMENT:
            self.state = "measurement"
            self._next_t = self.clock.now() + self.period / xbus.PERIOD_CLOCK_HZ
            self._ack(mid)
        elif mid == MID.RESET:
            self._ack(mid)
            self._power_up()
        elif mid == MID.REQ_DID and not data:
            self._ack(mid, struct.pack(">I", DEVICE_ID))
        elif mid == MID.REQ_PRODUCT_CODE and not data:
            self._ack(mid, PRODUCT_CODE)
        elif mid == MID.REQ_FW_REV and not data:
            self._ack(mid, FIRMWARE)
        elif mid == MID.REQ_CONFIGURATION and not data:
            self._ack(mid, self._configuration())
        elif mid == MID.SET_PERIOD:
            self._set_period(data)
        elif mid == MID.SET_OUTPUT_MODE:
            self._set_output(data, ">H", is_mode=True)
        elif mid == MID.SET_OUTPUT_SETTINGS:
            self._set_output(data, ">I", is_mode=False)
        else:
            self._error(ERR_MESSAGE)  # not implemented by this device model

    def _set_period(self, data: bytes) -> None:
        if not data:
            self._ack(MID.SET_PERIOD, struct.pack(">H", self.period))
        elif len(data) != 2:
            self._error(ERR_MESSAGE)
        else:
            (ticks,) = struct.unpack(">H", data)
            if ticks < MIN_PERIOD_TICKS:
                self._error(ERR_PERIOD)
                return
            self.period = ticks
            self._ack(MID.SET_PERIOD)

    def _set_output(self, data: bytes, fmt: str, is_mode: bool) -> None:
        mid = MID.SET_OUTPUT_MODE if is_mode else MID.SET_OUTPUT_SETTINGS
        if not data:
            self._ack(mid, struct.pack(fmt, self.mode if is_mode else self.settings))
            return
        if len(data) != struct.calcsize(fmt):
            self._error(ERR_MESSAGE)
            return
        (value,) = struct.unpack(fmt, data)
        mode, settings = (value, self.settings) if is_mode else (self.mode, value)
        try:
            layout = MtLayout(mode, settings)
        except XbusError:
            self._error(ERR_PARAMETER)
            return
        if (mode & ~EMULATED_MODE or settings & Settings.NED
                or settings & Settings.TIMESTAMP_MASK == Settings.TIMESTAMP_UTC):
            self._error(ERR_PARAMETER)  # outputs this emulator does not produce
            return
        self.mode, self.settings, self.layout = mode, settings, layout
        self._ack(mid)


# -- `quadd emulate xsens` ---------------------------------------------------------------------
def register_cli(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``xsens`` to ``quadd emulate``: a level, resting MTi-G behind a pty."""
    p = subparsers.add_parser("xsens", help="emulate an XSens MTi-G (MT binary protocol)")
    p.add_argument("--pty", action="store_true",
                   help="print the device path on stdout (one line), then serve")
    p.add_argument("--link", default=None, help="path of the device symlink (default: temp)")
    p.add_argument("--yaw-deg", type=float, default=0.0, help="heading of the resting IMU")
    p.add_argument("--bad-checksum-every", type=int, default=0, metavar="N")
    p.add_argument("--truncate-every", type=int, default=0, metavar="N")
    p.add_argument("--garbage-every", type=int, default=0, metavar="N")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cli_main)


def _cli_main(args: argparse.Namespace) -> int:
    faults = FaultSchedule(bad_checksum_every=args.bad_checksum_every,
                           truncate_every=args.truncate_every,
                           garbage_every=args.garbage_every, seed=args.seed)
    emu = XsensEmulator(LevelAtRest(math.radians(args.yaw_deg)), MonotonicClock(), faults)
    return asyncio.run(serve_pty_until_signal(emu.serve_pty, PtyPort(args.link, name="xsens"),
                                              announce=args.pty))
