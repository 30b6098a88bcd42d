"""The XSens MTi-G driver: configure over Xbus, stream MTData, publish ``imu.sample``.

Session (``protocols/xsens-mt.md`` §3, §8 "typical host session"): GoToConfig → SetOutputMode
(calibrated + orientation) → SetOutputSettings (Euler or quaternion, sample counter) →
SetPeriod (115200 / rate) → ReqConfiguration (the device must confirm mode, settings, period and
the MTData length) → GoToMeasurement → stream. Each request waits for its ack (MID + 1) for
:data:`ACK_TIMEOUT_S`, resent up to :data:`ACK_TRIES` times; MTData still in flight before the
GoToConfig ack is skipped. An Error (0x42) answer is counted, logged and ends the session
(reconnect with backoff); a WakeUp while streaming (the device restarted) redoes the handshake.

Frames: the MTi-G is taken to be mounted with its sensor frame S aligned with the body frame
(x forward, y left, z up), so acceleration, rate of turn and magnetic field pass unchanged. The
legacy global frame is X magnetic north, Y west, Z up (§6) — a z-up frame — so the device's
Z-Y'-X'' roll/pitch/yaw are already the body's attitude w.r.t. the local level frame with yaw
about z up; they are converted from degrees to radians (or from the quaternion). NED output
(settings bit 31) is never requested. Any other mounting belongs to the calibration transforms
in the configuration, not here.

Reading: while streaming, the port is read at every control tick (so the tick sees every
sample that arrived before it) and wakes the loop by itself only once
:data:`SAMPLES_PER_WAKE` samples wait (``Link.stream``'s ``wake_bytes``): at 100 Hz beside a
50 Hz control loop, one wake-up per two samples at most, and the read that ends a pair's wait
happens at the second sample's true arrival. The samples of one read are published as one
batch (``Bus.batch_publisher``): each consumer takes them in a row, with one accounting switch.

Stamps: host arrival time (the time of the read) minus ``latency_s``, smoothed with the sample
counter by :class:`StampSmoother`, so that stamps are regular at the device period. Only the
least-delayed arrivals pull the estimate down, so a sample read late (the first of a pair, one
read at a tick) moves the stamps by ``follow`` of its delay only, and the pair reads keep
arrivals that are exact.
"""

from __future__ import annotations

import math
import struct
from functools import partial

from quadd.component import Context
from quadd.config.devices import ImuConfig
from quadd.drivers import xbus
from quadd.drivers.fdport import MAX_WAKE_BYTES
from quadd.drivers.transport import Backoff, Link, LinkLost, ParserCounts, run_reconnecting
from quadd.drivers.xbus import MID, Mode, MtLayout, Settings, XbusError, XbusParser
from quadd.msg.sensors import ImuSample

TOPIC = "imu.sample"
#: A request's ack arrives within a few ms at 115200 bit/s; 0.2 s also covers a busy host.
ACK_TIMEOUT_S = 0.2
#: GoToConfig may be answered after MTData already queued in the device (§3); ethz resends.
ACK_TRIES = 3
#: Longest DATA the driver accepts: every MTi-G reply we ask for fits a standard frame, so a
#: corrupt length byte delays the stream by at most 259 bytes (≈ 50 ms at 100 Hz).
MAX_DATA_LEN = xbus.MAX_STANDARD_LEN
#: Samples that wake the loop by themselves (the port's wake threshold is this many MTData
#: frames); fewer are read at the next control tick.
SAMPLES_PER_WAKE = 2
_COUNTERS = ("frames", "checksum_errors", "resyncs", "header_errors", "discarded_bytes",
             "spliced")
_DEG = math.pi / 180.0  # math.radians' own factor: the same product
_MTDATA, _ERROR, _WAKEUP = int(MID.MTDATA), int(MID.ERROR), int(MID.WAKEUP)  # (no enum look-ups)


class DeviceRefused(LinkLost):
    """The device answered a request with an Error message (or a wrong configuration)."""


def euler_from_quaternion(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Z-Y-X (roll, pitch, yaw) [rad] of the unit quaternion (w, x, y, z)."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class StampSmoother:
    """Regular sample stamps from noisy arrival times and the device's sample counter.

    The device samples every ``period_s``; the serial line and the host only ever *add* delay.
    The estimate advances by ``n · period_s`` for a counter step of n. An arrival earlier than
    predicted (the least-delayed sample seen is the best evidence) pulls the estimate down to
    it, but by no more than half a period per step, so stamps always increase; a later arrival
    raises it by ``follow`` of the excess (clipped at ``reset_s``), which follows a device
    clock slightly slower than the host's without taking in a busy host's delays. Only
    ``reset_run`` consecutive arrivals later than ``reset_s`` (a real discontinuity), a counter
    step of 0 or above ``max_step`` restart from the arrival. Pure: time is passed in.

    Args:
        period_s: device sample period [s].
        latency_s: fixed device latency subtracted from arrivals [s].
        follow: fraction (0…1] of a late arrival's excess taken into the estimate.
        reset_s: excess [s] treated as suspicious.
        reset_run: that many suspicious arrivals in a row restart the estimate.
        max_step: largest counter step (missed samples + 1) bridged by prediction.
    """

    def __init__(self, period_s: float, latency_s: float, follow: float = 0.02,
                 reset_s: float = 0.05, reset_run: int = 20, max_step: int = 1000) -> None:
        if not (period_s > 0 and 0 < follow <= 1 and reset_s > 0 and reset_run >= 1):
            raise ValueError("need period_s > 0, 0 < follow <= 1, reset_s > 0, reset_run >= 1")
        self.period_s, self.latency_s = period_s, latency_s
        self.follow, self.reset_s, self.reset_run = follow, reset_s, reset_run
        self.max_step = max_step
        self._t: float | None = None
        self._c = 0
        self._late = 0

    def reset(self) -> None:
        """Forget the history (new session)."""
        self._t = None
        self._late = 0

    def update(self, arrival_s: float, counter: int) -> float:
        """The stamp [s] of the sample with 16-bit ``counter`` that arrived at ``arrival_s``."""
        raw = arrival_s - self.latency_s
        step = (counter - self._c) & 0xFFFF
        if self._t is None or not 0 < step <= self.max_step:
            est = raw
            self._late = 0
        else:
            pred = self._t + step * self.period_s
            excess = raw - pred
            if excess < 0:
                est = max(raw, self._t + 0.5 * step * self.period_s)
                self._late = 0
            else:
                self._late = self._late + 1 if excess > self.reset_s else 0
                if self._late >= self.reset_run:
                    est = raw
                    self._late = 0
                else:
                    est = pred + self.follow * min(excess, self.reset_s)
        self._t, self._c = est, counter
        return est


class XsensDriver:
    """The MTi-G as a supervised component publishing :class:`ImuSample` on ``imu.sample``.

    Counters (in ``ctx``): ``frames`` (valid Xbus frames), ``samples`` (published),
    ``checksum_errors``, ``resyncs``, ``header_errors``, ``discarded_bytes`` (parser),
    ``counter_gaps`` (samples missed per the sample counter), ``counter_repeats``,
    ``device_errors`` (Error messages), ``bad_mtdata`` (MTData of an unexpected length),
    ``device_restarts`` (WakeUp while streaming), ``wakeups`` (answered during the handshake),
    ``ignored_frames`` (not used: MTData before
    the GoToConfig ack, unexpected replies), plus the transport's ``reconnects``,
    ``link_errors``, ``connect_failures``.

    Raises:
        XbusError: at construction, for a rate that gives no valid period.
    """

    name = "imu"
    critical = True
    required = True
    stage = "main"

    def __init__(self, cfg: ImuConfig) -> None:
        self.cfg = cfg
        orient = Settings.ORIENT_EULER if cfg.orientation == "euler" else \
            Settings.ORIENT_QUATERNION
        self.mode = int(Mode.CALIBRATED | Mode.ORIENTATION)
        self.settings = int(Settings.TIMESTAMP_COUNTER | orient)
        self.layout = MtLayout(self.mode, self.settings)
        self.euler = cfg.orientation == "euler"
        idx = [self.layout.index(n) for n in
               ("acc", "gyr", "mag", "euler_deg" if self.euler else "quaternion",
                "sample_counter")]
        assert None not in idx  # the mode and settings above ask for every one
        #: value indices of acc, gyr, mag, the orientation and the counter in the payload
        self.fields: tuple[int, ...] = tuple(i for i in idx if i is not None)
        self.period_ticks = xbus.period_ticks(cfg.rate_hz)
        self.period_s = self.period_ticks / xbus.PERIOD_CLOCK_HZ
        self._seq = 0

    async def run(self, ctx: Context) -> None:
        ctx.bus.check(TOPIC, ImuSample)
        for key in (*_COUNTERS, "samples", "counter_gaps", "device_errors"):
            ctx.counters.setdefault(key, 0)
        backoff = Backoff(self.cfg.reconnect_min_s, self.cfg.reconnect_max_s)
        await run_reconnecting(ctx, self.cfg.url, self.cfg.baudrate,
                               partial(self._session, ctx), backoff)

    # -- one connection ------------------------------------------------------------------------
    async def _session(self, ctx: Context, link: Link) -> None:
        s = _Session(self, ctx, link)
        while True:
            await s.configure()
            ctx.alarm("link_lost", False)
            ctx.ready()
            await s.stream()  # returns when the device restarted


class _Session:
    """State of one connection: parser, leftovers, counter bookkeeping."""

    def __init__(self, drv: XsensDriver, ctx: Context, link: Link) -> None:
        self.drv, self.ctx, self.link = drv, ctx, link
        self.parser = XbusParser(mids=xbus.DEVICE_MIDS, max_data_len=MAX_DATA_LEN)
        self.counts = ParserCounts(ctx, _COUNTERS[1:])
        self.publish_all = ctx.bus.batch_publisher(TOPIC, ImuSample)
        self.pending: list[xbus.Frame] = []
        self.smoother = StampSmoother(drv.period_s, drv.cfg.latency_s)
        self.delivered = False
        self._prev: int | None = None  # the last sample counter (streaming)
        self._last = 0.0  # arrival time [clock s] of the last sample (streaming)

    def _feed(self, data: bytes) -> list[xbus.Frame]:
        frames = self.parser.feed(data)
        self.counts.update(self.parser)
        return frames

    def _device_error(self, frame: xbus.Frame, during: str) -> tuple[int, str]:
        code, why = xbus.error_message(frame.data)
        self.ctx.count("device_errors")
        self.ctx.log.warning("imu.device_error", code=code, error=why, during=during)
        return code, why

    async def _read(self, timeout_s: float) -> bytes:
        try:
            return await self.link.read(timeout_s)
        except LinkLost:
            if self.link.at_eof():
                raise
            return b""  # a timeout: the caller decides

    async def request(self, frame: bytes, ack: int, what: str) -> bytes:
        """Send ``frame`` and return the data of the ``ack`` reply (frames after it are kept).

        Raises:
            DeviceRefused: the device answered with Error.
            LinkLost: no ack after :data:`ACK_TRIES` tries, or the port closed.
        """
        clock = self.link.clock
        for _ in range(ACK_TRIES):
            self.pending.clear()
            self.link.write(frame)
            deadline = clock.now() + ACK_TIMEOUT_S
            while (left := deadline - clock.now()) > 0:
                frames = self._feed(await self._read(left))
                for i, f in enumerate(frames):
                    if f.mid == ack:
                        self.pending = frames[i + 1:]
                        return f.data
                    if f.mid == MID.ERROR:
                        code, why = self._device_error(f, what)
                        raise DeviceRefused(f"{what}: device error 0x{code:02X} ({why})")
                    if f.mid == MID.WAKEUP:
                        self.ctx.count("wakeups")  # powered up: stay in Config
                        self.link.write(xbus.encode_frame(MID.WAKEUP_ACK))
                    else:
                        self.ctx.count("ignored_frames")  # e.g. MTData still in flight
        raise LinkLost(f"{what}: no ack after {ACK_TRIES} tries")

    async def configure(self) -> None:
        drv, log = self.drv, self.ctx.log
        self.parser.lengths.pop(MID.MTDATA, None)  # old-layout MTData may still be in flight
        await self.request(xbus.encode_frame(MID.GOTO_CONFIG), MID.GOTO_CONFIG_ACK, "GoToConfig")
        await self.request(xbus.set_output_mode(drv.mode), MID.OUTPUT_MODE_ACK, "SetOutputMode")
        await self.request(xbus.set_output_settings(drv.settings), MID.OUTPUT_SETTINGS_ACK,
                           "SetOutputSettings")
        await self.request(xbus.set_period(drv.period_ticks), MID.PERIOD_ACK, "SetPeriod")
        raw = await self.request(xbus.encode_frame(MID.REQ_CONFIGURATION), MID.CONFIGURATION,
                                 "ReqConfiguration")
        try:
            conf = xbus.decode_configuration(raw)
        except XbusError as exc:
            raise DeviceRefused(str(exc)) from None
        want = (drv.mode, drv.settings, drv.period_ticks, drv.layout.length)
        got = (conf.mode, conf.settings, conf.period, conf.data_length)
        if got != want:
            raise DeviceRefused(f"device configuration {got} differs from requested {want}")
        self.parser.lengths[MID.MTDATA] = drv.layout.length
        await self.request(xbus.encode_frame(MID.GOTO_MEASUREMENT), MID.GOTO_MEASUREMENT_ACK,
                           "GoToMeasurement")
        log.info("imu.measuring", url=self.link.url, device_id=f"0x{conf.device_id:08X}",
                 rate_hz=round(xbus.PERIOD_CLOCK_HZ / drv.period_ticks, 3),
                 mode=f"0x{drv.mode:04X}", settings=f"0x{drv.settings:08X}")

    async def stream(self) -> None:
        """Publish samples until the device restarts (return) or goes quiet (LinkLost)."""
        clock = self.link.clock
        self.smoother.reset()
        self._prev = None
        self._last = clock.now()
        frames, self.pending = self.pending, []
        if self._handle(frames, self._last):
            return
        frame_len = self.drv.layout.length + 5  # preamble, BID, MID, LEN, checksum
        await self.link.stream(lambda data: self._handle(self._feed(data), clock.now()),
                               self.drv.cfg.timeout_s, lambda: self._last, "sample",
                               at_ticks=True,
                               wake_bytes=min(MAX_WAKE_BYTES, SAMPLES_PER_WAKE * frame_len))

    def _handle(self, frames: list[xbus.Frame], arrival: float) -> bool:
        """Publish the samples in ``frames`` (read at ``arrival``); True when the device
        restarted (the rest of ``frames`` is dropped: the handshake starts over)."""
        ctx = self.ctx
        samples: list[tuple[float | int, ...]] = []
        restarted = False
        unpack = self.drv.layout.struct.unpack
        for f in frames:
            mid = f.mid
            if mid == _MTDATA:
                try:  # the parser pinned MTData's length: only a bug could make this fail
                    samples.append(unpack(f.data))
                except struct.error:
                    ctx.count("bad_mtdata")
            elif mid == _ERROR:
                self._device_error(f, "measurement")
            elif mid == _WAKEUP:
                ctx.count("device_restarts")
                ctx.log.warning("imu.device_restarted")
                restarted = True
                break
            else:
                ctx.count("ignored_frames")
        if samples:
            # one batch: each consumer takes the read's samples in a row
            self.publish_all([self._sample(values, arrival) for values in samples])
            ctx.count("samples", len(samples))
            self._last = arrival
            if not self.delivered:
                self.delivered = True
                self.link.healthy()  # data flows: the next reconnect starts from the shortest delay
        return restarted

    def _count_gap(self, counter: int) -> None:
        prev, self._prev = self._prev, counter
        if prev is None:
            return
        step = (counter - prev) & 0xFFFF
        if step == 0:
            self.ctx.count("counter_repeats")
        elif step > 1:
            self.ctx.count("counter_gaps", step - 1)

    def _sample(self, v: tuple[float | int, ...], arrival: float) -> ImuSample:
        """The sample of one MTData payload's values (``layout.struct`` order)."""
        drv = self.drv
        a, g, m, o, c = drv.fields
        if drv.euler:
            roll, pitch, yaw = v[o] * _DEG, v[o + 1] * _DEG, v[o + 2] * _DEG
        else:
            roll, pitch, yaw = euler_from_quaternion(v[o], v[o + 1], v[o + 2], v[o + 3])
        counter: int = v[c]  # type: ignore[assignment]  # the u16 of struct format "H"
        if self._prev != counter - 1:  # (anything but the next counter: a gap or a repeat)
            self._count_gap(counter)
        else:
            self._prev = counter
        seq = drv._seq
        drv._seq = seq + 1
        return ImuSample(
            stamp=self.smoother.update(arrival, counter), seq=seq,
            acc_mps2=v[a:a + 3], gyro_radps=v[g:g + 3], mag=v[m:m + 3],  # type: ignore[arg-type]
            roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, sample_counter=counter)
