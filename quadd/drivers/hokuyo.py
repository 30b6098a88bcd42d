"""The Hokuyo laser driver: SCIP 2.0 handshake, TM time sync, MD streaming → ``laser.scan``.

Per connection (``transport.run_reconnecting`` reconnects with backoff):

1. ``SCIP2.0`` then ``QT`` — switch a classic URG-04LX to SCIP 2.0 and stop whatever a previous
   session left streaming; everything before the QT reply is discarded. A ``0E`` reply to QT
   means the sensor sits in time-adjust mode: ``TM2`` and QT again (urg_c does so).
2. ``PP`` → :class:`~quadd.drivers.scip2.Geometry`; ``VV`` → model and serial, ``II`` → the
   sensor's own status line (both logged).
3. TM time sync: ``TM0``, ``TM1`` × :data:`TM_SAMPLES`, ``TM2``. Each TM1 gives the device's
   ms counter ``d`` between host send and receive times; the offset is taken from the sample
   with the shortest round trip (its midpoint), as in NTP.
4. ``MD`` (or ``ME`` with intensity) continuous; each frame is decoded and published.

``stamp`` = host time of the scan's first requested beam = host time of the frame's device
timestamp (step 0) + ``start_step`` · step time. ``QT`` is sent when the driver is cancelled
(daemon stop); after a lost link the next handshake's QT stops a stream left running.
"""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from quadd.component import Context
from quadd.config.devices import LaserConfig
from quadd.drivers import scip2
from quadd.drivers.scip2 import Geometry, Reply, ReplyParser, ScanRequest, ScipError
from quadd.drivers.transport import Backoff, Link, LinkLost, run_reconnecting
from quadd.msg.sensors import LaserScan

TOPIC = "laser.scan"
#: TM1 samples per sync: the best of a few round trips is enough at USB/pty latencies, and
#: each costs a round trip before streaming resumes after a replug.
TM_SAMPLES = 3
#: Longest wait for the reply to one handshake command [s of clock time].
REPLY_TIMEOUT_S = 0.5
#: Bytes asked of the port per read: a full UTM-30LX frame fits twice.
READ_CHUNK = 8192


class HokuyoDriver:
    """Component ``laser``: streams the Hokuyo's scans onto ``laser.scan``.

    Counters: ``frames`` (scans published), ``checksum_errors``, ``resyncs``, ``malformed``,
    ``bad_frames`` (well-formed replies that are not a valid scan of our request),
    ``overflows``, and the transport's ``reconnects`` / ``connect_failures`` / ``link_errors``.

    Raises (to the supervisor): :class:`~quadd.drivers.scip2.ScipError` when the sensor refuses
    the configured request (e.g. steps out of its range) or sends an unusable PP reply.
    """

    name = "laser"
    critical = True
    required = True
    stage = "main"

    def __init__(self, cfg: LaserConfig) -> None:
        self.cfg = cfg
        self.geometry: Geometry | None = None
        self.offset_ms: float | None = None  # device ms − host ms, from TM
        self._seq = 0

    async def run(self, ctx: Context) -> None:
        for key in ("frames", "checksum_errors", "resyncs", "malformed", "bad_frames",
                    "overflows", "reconnects", "connect_failures"):
            ctx.counters.setdefault(key, 0)
        backoff = Backoff(self.cfg.reconnect_min_s, self.cfg.reconnect_max_s)
        await run_reconnecting(ctx, self.cfg.url, self.cfg.baudrate,
                               lambda link: self._session(ctx, link), backoff)

    # -- one connection ----------------------------------------------------------------------
    async def _session(self, ctx: Context, link: Link) -> None:
        session = _Session(self, ctx, link)
        try:
            await session.run()
        except asyncio.CancelledError:
            # leaving: switch the laser off. Best effort — the transport flushes it on close;
            # after a lost link the next session's handshake sends QT anyway.
            with contextlib.suppress(Exception):
                link.write(scip2.encode_command("QT"))
            raise

    def stamp_of(self, device_ms: int, host_now: float, start_step: int) -> float:
        """Host time [s] of the first beam of a scan with device timestamp ``device_ms``.

        The 24-bit device counter is unwrapped to the value nearest to the one expected at
        ``host_now`` (the scan is at most a few revolutions old), so wraps cost nothing.
        """
        assert self.offset_ms is not None and self.geometry is not None
        expected = host_now * 1000.0 + self.offset_ms
        wrap = scip2.DEVICE_TIME_WRAP_MS
        unwrapped = device_ms + wrap * round((expected - device_ms) / wrap)
        return (unwrapped - self.offset_ms) / 1000.0 + start_step * self.geometry.step_time_s


class _Session:
    def __init__(self, drv: HokuyoDriver, ctx: Context, link: Link) -> None:
        self.drv, self.ctx, self.link = drv, ctx, link
        self.parser = ReplyParser(tagged=False)  # the driver sends no ;string tags
        self.pending: list[tuple[Reply, float]] = []  # replies parsed, not yet consumed
        self._seen = dict.fromkeys(("checksum_errors", "resyncs", "malformed", "overflows"), 0)
        self._last_scan = 0.0  # clock time [s] the last scan was published (streaming)

    def _sync_counters(self) -> None:
        p = self.parser
        for key in self._seen:
            now = getattr(p, key)
            if now != self._seen[key]:
                self.ctx.count(key, now - self._seen[key])
                self._seen[key] = now

    async def _next_reply(self, timeout_s: float) -> tuple[Reply, float]:
        """The next reply and the host time its last bytes arrived. Raises LinkLost."""
        while not self.pending:
            data = await self.link.read(timeout_s, READ_CHUNK)
            t = self.ctx.clock.now()
            self.pending.extend((r, t) for r in self.parser.feed(data))
            self._sync_counters()
        return self.pending.pop(0)

    async def request(self, line: bytes) -> tuple[Reply, float, float]:
        """Send ``line``; return (reply, host send time, host receive time). Replies to
        earlier commands (or leftover scans) are skipped. Raises LinkLost on no answer."""
        echo = line.rstrip(b"\n")
        clock = self.ctx.clock
        self.link.write(line)
        t_sent = clock.now()
        deadline = t_sent + REPLY_TIMEOUT_S
        while True:
            left = deadline - clock.now()
            if left <= 0:
                raise LinkLost(f"no reply to {echo.decode()}")
            reply, t_recv = await self._next_reply(left)
            if reply.echo == echo:
                return reply, t_sent, t_recv

    async def run(self) -> None:
        drv, ctx, cfg = self.drv, self.ctx, self.drv.cfg
        log = ctx.log
        # 1. SCIP 2.0 mode, nothing streaming
        self.link.write(scip2.encode_command("SCIP2.0"))
        reply, _, _ = await self.request(scip2.encode_command("QT"))
        if reply.status == b"0E":
            await self.request(scip2.encode_command("TM", "2"))
            reply, _, _ = await self.request(scip2.encode_command("QT"))
        # 2. geometry and identity
        reply, _, _ = await self.request(scip2.encode_command("PP"))
        geo = Geometry.from_info(scip2.parse_info(reply))
        drv.geometry = geo
        reply, _, _ = await self.request(scip2.encode_command("VV"))
        vv = scip2.check_version(scip2.parse_info(reply)) if reply.status == b"00" else {}
        reply, _, _ = await self.request(scip2.encode_command("II"))
        ii = scip2.parse_state(scip2.parse_info(reply)).info if reply.status == b"00" else {}
        # 3. time sync
        drv.offset_ms = await self.time_sync()
        # 4. stream
        start, end = cfg.steps(geo.amin, geo.amax)
        req = ScanRequest("ME" if cfg.intensity else "MD", start, end, cfg.cluster)
        reply, _, _ = await self.request(req.encode())
        if reply.status != b"00":
            raise ScipError(f"laser refused {req.echo().decode()}: status {reply.status.decode()}")
        angles = geo.step_angle_rad(geo.beam_steps(start, end, cfg.cluster))
        angles.setflags(write=False)  # shared by every message of this session
        log.info("laser.streaming", url=self.link.url, model=geo.model,
                 product=vv.get("PROD", ""), serial=vv.get("SERI", ""),
                 status=ii.get("STAT", "").strip(), beams=len(angles),
                 offset_ms=round(drv.offset_ms, 1))
        ctx.alarm("link_lost", False)
        await self.stream(req, geo, angles)

    async def time_sync(self) -> float:
        """Device-minus-host clock offset [ms] from the best of TM_SAMPLES TM1 round trips."""
        reply, _, _ = await self.request(scip2.encode_command("TM", "0"))
        if reply.status not in (b"00", b"02"):  # 02: already in adjust mode
            raise ScipError(f"TM0 refused: status {reply.status.decode()}")
        best: tuple[float, float] | None = None  # (round trip, offset)
        for _ in range(TM_SAMPLES):
            reply, t_sent, t_recv = await self.request(scip2.encode_command("TM", "1"))
            if reply.status != b"00" or len(reply.lines) != 1 or len(reply.lines[0]) != 4:
                raise ScipError(f"bad TM1 reply: {reply}")
            d = scip2.decode_int(reply.lines[0])
            offset = d - (t_sent + t_recv) * 500.0  # device ms − host ms at the midpoint
            rtt = t_recv - t_sent
            if best is None or rtt < best[0]:
                best = (rtt, offset)
        await self.request(scip2.encode_command("TM", "2"))
        assert best is not None
        return best[1]

    async def stream(self, req: ScanRequest, geo: Geometry, angles: np.ndarray) -> None:
        clock = self.ctx.clock
        self._last_scan = clock.now()
        pending, self.pending = self.pending, []
        for reply, t_recv in pending:
            self._scan(reply, t_recv, req, geo, angles)

        def consume(data: bytes) -> bool:
            t = clock.now()
            replies = self.parser.feed(data)
            self._sync_counters()
            for reply in replies:
                self._scan(reply, t, req, geo, angles)
            return False

        await self.link.stream(consume, self.drv.cfg.timeout_s, lambda: self._last_scan, "scan")

    def _scan(self, reply: Reply, t_recv: float, req: ScanRequest, geo: Geometry,
              angles: np.ndarray) -> None:
        """Publish the scan in ``reply`` (received at ``t_recv``); skip anything else."""
        drv, ctx = self.drv, self.ctx
        if not reply.echo.startswith(req.command.encode()):
            return  # a late reply to a handshake command
        try:
            scan = scip2.decode_scan(reply, req)
        except ScipError:
            ctx.count("bad_frames")
            return
        dmin, dmax = geo.dmin_mm, geo.dmax_mm
        v = scan.values.reshape(-1, req.per_step)
        mm = v[:, 0].astype(np.float32)
        ranges = np.where((mm >= dmin) & (mm <= dmax), mm / 1000.0, np.nan).astype(np.float32)
        ranges.setflags(write=False)
        msg = LaserScan(
            stamp=drv.stamp_of(scan.timestamp_ms, t_recv, req.start),
            seq=drv._seq, ranges_m=ranges, angles_rad=angles,
            intensity=v[:, 1].astype(np.float32) if req.per_step == 2 else None,
            range_min_m=dmin / 1000.0, range_max_m=dmax / 1000.0,
            scan_time_s=geo.scan_period_s, device_stamp_ms=scan.timestamp_ms,
            model=geo.model,
        )
        drv._seq += 1
        ctx.bus.publish(TOPIC, msg)
        ctx.count("frames")
        self._last_scan = ctx.clock.now()
        self.link.healthy()
        ctx.ready()
