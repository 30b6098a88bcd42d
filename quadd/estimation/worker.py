"""The estimation worker: projection, scan matching and the altitude filter on the bus.

Two halves:

* :class:`EstimationCore` — pure and synchronous (no I/O, no clock): the IMU history, the
  altitude filter, and the scan job (eq. 1–2 projection, eq. 3 scan matching, the optional
  localizer). :mod:`quadd.estimation.replay` re-runs exactly this code on a flight log.
* :class:`EstimationWorker` — the supervised component. A bus tap collects ``imu.sample``,
  ``laser.floor`` and ``laser.scan`` in bus order; on the loop every IMU sample is stored and
  predicts the altitude filter, every floor distance updates it (``state.height`` after each).
  The tap handles each event at once (no loop callback per IMU sample). Scans are
  latest-value: when the worker thread is idle and a newer scan exists, at the end of the
  burst that brought it the attitude at the scan stamp is taken from the IMU history (on the
  loop) and the scan job is submitted to a dedicated single-thread executor; newer scans
  replace a waiting one (counted as skipped).
  Results are published on the loop when the job's future completes. The job goes to the
  thread through ``ctx.host.run_in_thread`` (:class:`quadd.component.Host`), so whoever
  provides the host knows when the thread is busy.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

from quadd.bus import TapEvents
from quadd.component import Context
from quadd.config.estimation import EstimationConfig, ScanMatchConfig
from quadd.estimation.altitude import AltitudeFilter, make_altitude_filter
from quadd.estimation.imuhistory import ImuHistory
from quadd.estimation.projection import Projector, make_projector
from quadd.estimation.scanmatch import ScanMatcher, make_scan_matcher
from quadd.estimation.transforms import wrap_angle
from quadd.msg.base import Message
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.state import FloorRange, Height, Odometry, PlanarScan

# Bus-order events waiting for the worker coroutine: ≈ 20 s of IMU at 200 Hz. Only a loop
# stalled that long fills it; then the oldest are dropped and counted.
EVENT_CAP = 4096
#: Consecutive failed scan jobs that fail the component (2 s of scans at 10 Hz): one bad scan
#: is counted and skipped; a pipeline that fails on every scan is a bug for the supervisor.
MAX_CONSECUTIVE_SCAN_ERRORS = 20
#: While scans keep failing, one log line per this many failures (no event per tick).
SCAN_ERROR_LOG_EVERY = 10
TAPPED = ("imu.sample", "laser.floor", "laser.scan")


class Localizer(Protocol):
    """The MCL hook (``quadd.estimation.mcl.onboard.OnboardLocalizer``), called in the worker
    thread right after scan matching; returns the messages to publish."""

    def update(self, odom: Odometry, planar: PlanarScan, imu_yaw_rad: float | None = None
               ) -> list[tuple[str, Message]]: ...


@dataclass(frozen=True, slots=True)
class ScanJob:
    """A scan and the attitude at its stamp, taken on the loop."""

    scan: LaserScan
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    attitude_valid: bool
    imu_seq: int
    # ∫ψ̇ dt of the gyro since the previous scan job's stamp [rad] (None: not known)
    gyro_dyaw_rad: float | None = None
    dt_s: float | None = None  # since the previous scan job's stamp [s]


class EstimationCore:
    """The estimators behind the worker (pure; the scan job runs in one thread at a time).

    Args:
        projector, altitude, matcher: the pure estimators.
        imu_max_age_s: an IMU attitude older than this at the scan stamp is not used.
        localizer: optional MCL hook, see :class:`Localizer`.
        gyro_rate_sigma_radps: 1 σ of the gyro's yaw rate [rad/s]; > 0 fuses the gyro's yaw
            increment into each match as a measurement, 0 uses it as the initial guess only.
    """

    #: CPU seconds the localizer took in the scan jobs so far (a performance counter only).
    localizer_cpu_s = 0.0

    def __init__(self, projector: Projector, altitude: AltitudeFilter, matcher: ScanMatcher,
                 imu_max_age_s: float, localizer: Localizer | None = None,
                 gyro_rate_sigma_radps: float = ScanMatchConfig().gyro_rate_sigma_radps
                 ) -> None:
        self.projector = projector
        self.altitude = altitude
        self.matcher = matcher
        self.imu_max_age_s = imu_max_age_s
        self.gyro_rate_sigma_radps = gyro_rate_sigma_radps
        self.localizer = localizer
        self.imu = ImuHistory()
        self._height_seq = 0
        self._planar_seq = 0
        self._floor_seq = 0
        self._odom_seq = 0
        self._last_yaw: float | None = None
        # the gyro's yaw integrated over the scan jobs [rad] (any origin: the localizer uses its
        # change between scans, eq. 4's IMU part); None after a job without a gyro increment
        self._gyro_yaw: float | None = 0.0
        self._prev_stamp: float | None = None  # the previous scan job's stamp (loop side)

    # -- on the loop ---------------------------------------------------------------------------
    def on_imu(self, msg: ImuSample) -> Height | None:
        """Store the sample and predict the altitude filter; the new height or None."""
        self.imu.add(msg)
        if not self.altitude.predict(msg.stamp, msg.acc_mps2, msg.roll_rad, msg.pitch_rad):
            return None
        return self._height(msg.stamp, False)

    def on_floor(self, msg: FloorRange) -> Height | None:
        """Fuse a floor distance; the new height or None (NaN distance)."""
        est = self.altitude.update(msg.stamp, msg.distance_m)
        return None if est is None else self._height(msg.stamp, est.level_change)

    def _height(self, stamp: float, level_change: bool) -> Height:
        """The filter's state as the next ``state.height`` (read from it directly: this runs
        for every IMU sample)."""
        alt = self.altitude
        (z, vz, b), seq = alt.x, self._height_seq
        self._height_seq = seq + 1
        return Height(stamp=stamp, seq=seq, z_m=z, vz_mps=vz, variance_m2=alt.p[0][0],
                      acc_bias_mps2=b, surface_offset_m=alt.surface_offset_m,
                      level_change=level_change)

    def snapshot(self, scan: LaserScan) -> ScanJob:
        """The scan job with the attitude at the scan stamp from the IMU seen so far, and the
        gyro's yaw increment since the previous job's scan (the matcher's reference)."""
        prev, self._prev_stamp = self._prev_stamp, scan.stamp
        dt = scan.stamp - prev if prev is not None else None
        dpsi = (self.imu.yaw_increment(prev, scan.stamp, 2 * self.imu_max_age_s)
                if prev is not None else None)
        att = self.imu.attitude(scan.stamp, self.imu_max_age_s)
        if att is None:
            return ScanJob(scan, 0.0, 0.0, 0.0, False, self.imu.newest_seq, dpsi, dt)
        return ScanJob(scan, att[0], att[1], att[2], True, self.imu.newest_seq, dpsi, dt)

    def _yaw_hint(self, job: ScanJob) -> tuple[float | None, float | None]:
        """The yaw increment the match starts from [rad] and its variance [rad²] when it is
        also a measurement: the gyro's integral (variance (σ·dt)²), else the change of the
        IMU's own yaw output (a guess only: that output is noisy from sample to sample)."""
        hint = None
        if job.attitude_valid:
            if self._last_yaw is not None:
                hint = wrap_angle(job.yaw_rad - self._last_yaw)
            self._last_yaw = job.yaw_rad
        else:
            self._last_yaw = None
        if job.gyro_dyaw_rad is not None and job.dt_s is not None:
            sigma = self.gyro_rate_sigma_radps * job.dt_s
            return job.gyro_dyaw_rad, (sigma * sigma if sigma > 0 else None)
        return hint, None

    # -- in the worker thread -----------------------------------------------------------------
    def process(self, job: ScanJob) -> list[tuple[str, Message]]:
        """Eq. 1–2 and eq. 3 for one scan; the messages to publish, in order."""
        s = job.scan
        pr = self.projector.project(s.ranges_m, s.angles_rad, job.roll_rad, job.pitch_rad,
                                    s.range_min_m, s.range_max_m)
        pts = pr.points_m
        pts.setflags(write=False)
        planar = PlanarScan(stamp=s.stamp, seq=self._planar_seq, points_m=pts, scan_seq=s.seq,
                            roll_rad=job.roll_rad, pitch_rad=job.pitch_rad,
                            attitude_valid=job.attitude_valid, imu_seq=job.imu_seq)
        self._planar_seq += 1
        out: list[tuple[str, Message]] = [("laser.planar", planar)]
        if self.projector.mirror_beams is not None:
            out.append(("laser.floor", FloorRange(
                stamp=s.stamp, seq=self._floor_seq, distance_m=pr.floor_m, n_valid=pr.n_floor,
                spread_m=pr.floor_spread_m, scan_seq=s.seq)))
            self._floor_seq += 1
        hint, hint_var = self._yaw_hint(job)
        if job.gyro_dyaw_rad is None:
            self._gyro_yaw = None
        else:
            self._gyro_yaw = (self._gyro_yaw if self._gyro_yaw is not None else 0.0) \
                + job.gyro_dyaw_rad
        res = self.matcher.match(pts, s.stamp, hint, hint_var)
        if res is not None:
            cov = res.covariance
            cov.setflags(write=False)
            odom = Odometry(stamp=s.stamp, seq=self._odom_seq, x_m=res.pose[0], y_m=res.pose[1],
                            yaw_rad=res.pose[2], dx_m=res.dx_m, dy_m=res.dy_m,
                            dyaw_rad=res.dyaw_rad, covariance=cov, degenerate=res.degenerate,
                            n_points=res.n_points, iterations=res.iterations, score=res.score,
                            scan_seq=s.seq, failed=res.failed)
            self._odom_seq += 1
            out.append(("state.odometry", odom))
            if self.localizer is not None:
                # the gyro's yaw at this scan: the filter's motion to scan k may not come from
                # scan k itself (paper's rule), and the gyro sees a turn start that the
                # constant-velocity extrapolation does not
                t0 = time.thread_time()
                out.extend(self.localizer.update(odom, planar, imu_yaw_rad=self._gyro_yaw))
                self.localizer_cpu_s += time.thread_time() - t0
        return out


def make_core(cfg: EstimationConfig, localizer: Localizer | None = None) -> EstimationCore:
    """The estimators of ``[estimation]``."""
    return EstimationCore(make_projector(cfg.projection), make_altitude_filter(cfg.altitude),
                          make_scan_matcher(cfg.scanmatch), cfg.imu_max_age_s, localizer,
                          cfg.scanmatch.gyro_rate_sigma_radps)


def _timed(core: EstimationCore, job: ScanJob
           ) -> tuple[list[tuple[str, Message]], float, float]:
    """Run the scan job in the worker thread; its wall and CPU times [s] are performance
    counters only (they never enter an estimate, so replay stays exact)."""
    t0, c0 = time.perf_counter(), time.thread_time()
    out = core.process(job)
    return out, time.perf_counter() - t0, time.thread_time() - c0


class EstimationWorker:
    """The supervised estimation component (see the module docstring).

    Args:
        cfg: the ``[estimation]`` section.
        localizer: optional MCL hook run in the worker thread after each match.
        core_factory: builds a fresh :class:`EstimationCore` per (re)start.

    Counters: ``scans`` (submitted), ``scans_skipped`` (replaced while the thread was busy),
    ``imu_stale`` (projected level: no fresh attitude), ``degenerate`` (matches flagged),
    ``scan_errors``, ``events_dropped``, ``job_s`` (total wall time of the jobs), ``job_max_ms``,
    ``job_cpu_s`` (their CPU time), ``mcl_cpu_s`` (the localizer's part of it).
    """

    name = "estimation"
    critical = True
    required = False
    stage = "main"

    def __init__(self, cfg: EstimationConfig, localizer: Localizer | None = None,
                 core_factory: Callable[[], EstimationCore] | None = None) -> None:
        self.cfg = cfg
        self.localizer = localizer
        self._factory = core_factory or (lambda: make_core(cfg, localizer))
        self.core: EstimationCore | None = None

    async def run(self, ctx: Context) -> None:
        for topic, typ in (("imu.sample", ImuSample), ("laser.floor", FloorRange),
                           ("laser.scan", LaserScan), ("laser.planar", PlanarScan),
                           ("state.odometry", Odometry), ("state.height", Height)):
            ctx.bus.check(topic, typ)
        core = self.core = self._factory()
        session = _Session(ctx, core)
        untap = ctx.bus.tap(session.events, TAPPED)
        ctx.ready()
        ctx.log.info("estimation.started", mirror=core.projector.mirror_beams,
                     localizer=type(self.localizer).__name__ if self.localizer else None)
        try:
            await session.serve()
        finally:
            untap()
            await session.close()


ScanResult = tuple[list[tuple[str, Message]], float, float]


class _Session:
    """One run of the worker: the bus-order events, the newest waiting scan, the job in the
    thread. On the loop only; :meth:`tap` is the bus tap."""

    def __init__(self, ctx: Context, core: EstimationCore) -> None:
        self.ctx, self.core = ctx, core
        self.events = TapEvents(EVENT_CAP, lambda: ctx.count("events_dropped"))
        self.publish_height = ctx.bus.publisher("state.height", Height)
        self.pending: LaserScan | None = None  # the newest scan not yet submitted
        self.busy: asyncio.Future[ScanResult] | None = None  # the job in the thread
        self.failures: list[BaseException] = []  # consecutive failed scan jobs
        self.fatal: Exception | None = None  # a submission that raised: the component fails
        self._submitter: asyncio.Handle | None = None  # the burst's submission, scheduled
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="estimation")

    async def serve(self) -> None:
        """Until cancelled: handle the events, submit the newest scan when the thread is free.

        Raises:
            RuntimeError: :data:`MAX_CONSECUTIVE_SCAN_ERRORS` scan jobs failed in a row.
        """
        await self.events.serve(self._step, at_once=True)

    def _step(self) -> None:
        """In the tap of each event (or at a job's end): IMU samples and floor distances at
        once; the newest waiting scan is submitted at the end of the burst (one loop callback
        after it), so that of two scans published together the newer one wins."""
        self._handle_events()
        if self.busy is not None and self.busy.done():
            self.busy = None
        if self.fatal is not None:
            raise self.fatal
        if len(self.failures) >= MAX_CONSECUTIVE_SCAN_ERRORS:
            # a scan pipeline that fails on every scan is broken, not unlucky: fail the
            # component, so the supervisor's restart and storm rules apply
            raise RuntimeError(f"{len(self.failures)} consecutive scans failed") \
                from self.failures[-1]
        if self.pending is not None and self.busy is None and self._submitter is None:
            self._submitter = asyncio.get_running_loop().call_soon(self._submit_newest)

    def _submit_newest(self) -> None:
        """The burst's end: submit the newest waiting scan if the thread is still free."""
        self._submitter = None
        try:
            if self.pending is not None and self.busy is None:
                self._submit(self.pending)
                self.pending = None
        except Exception as exc:  # a bug: fail the component (through serve) like a job would
            self.fatal = exc
            self.events.poke()

    def _handle_events(self) -> None:
        """IMU samples and floor distances into the altitude filter; scans to ``pending``."""
        core, publish = self.core, self.publish_height
        while (event := self.events.pop()) is not None:
            msg = event[1]
            h: Height | None = None
            if isinstance(msg, ImuSample):
                h = core.on_imu(msg)
            elif isinstance(msg, FloorRange):
                h = core.on_floor(msg)
            elif isinstance(msg, LaserScan):
                if self.pending is not None:
                    self.ctx.count("scans_skipped")
                self.pending = msg
            if h is not None:
                publish(h)

    def _submit(self, scan: LaserScan) -> None:
        job = self.core.snapshot(scan)
        if not job.attitude_valid:
            self.ctx.count("imu_stale")
        self.ctx.count("scans")
        self.busy = self.ctx.host.run_in_thread(self.executor, _timed, self.core, job)
        self.busy.add_done_callback(self._done)

    def _done(self, fut: asyncio.Future[ScanResult]) -> None:
        """A job ended (on the loop): publish its messages, or count its failure."""
        if fut.cancelled():
            return
        ctx = self.ctx
        exc = fut.exception()
        if exc is not None:
            ctx.count("scan_errors")
            self.failures.append(exc)
            n = len(self.failures)
            if n == 1 or n % SCAN_ERROR_LOG_EVERY == 0:
                ctx.log.error("estimation.scan_failed", error=repr(exc), consecutive=n)
        else:
            self.failures.clear()
            out, seconds, cpu_s = fut.result()
            ctx.count("job_s", seconds)
            ctx.count("job_cpu_s", cpu_s)
            ctx.counters["mcl_cpu_s"] = self.core.localizer_cpu_s
            ctx.counters["job_max_ms"] = max(ctx.counters.get("job_max_ms", 0.0), seconds * 1e3)
            for topic, msg in out:
                ctx.bus.publish(topic, msg)
                if isinstance(msg, Odometry) and msg.degenerate:
                    ctx.count("degenerate")
        self.events.poke()

    async def close(self) -> None:
        """Let a running job end (at most 1 s), then drop the thread."""
        if self._submitter is not None:
            self._submitter.cancel()
            self._submitter = None
        busy = self.busy
        if busy is not None and not busy.done():
            busy.remove_done_callback(self._done)
            with contextlib.suppress(Exception):
                await asyncio.wait({busy}, timeout=1.0)
        self.executor.shutdown(wait=False, cancel_futures=True)
