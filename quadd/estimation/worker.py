"""The estimation worker: projection, scan matching and the altitude filter on the bus.

Two halves:

* :class:`EstimationCore` — pure and synchronous (no I/O, no clock): the IMU history, the
  altitude filter, and the scan job (eq. 1–2 projection, eq. 3 scan matching, the optional
  localizer). :mod:`quadd.estimation.replay` re-runs exactly this code on a flight log.
* :class:`EstimationWorker` — the supervised component. A bus tap collects ``imu.sample``,
  ``laser.floor`` and ``laser.scan`` in bus order; on the loop every IMU sample is stored and
  predicts the altitude filter, every floor distance updates it (``state.height`` after each).
  Scans are latest-value: when the worker thread is idle and a newer scan exists, the attitude
  at the scan stamp is taken from the IMU history (on the loop) and the scan job is submitted to
  a dedicated single-thread executor; newer scans replace a waiting one (counted as skipped).
  Results are published on the loop when the job's future completes.

  :meth:`EstimationWorker.wait_idle` is the lock-step barrier's hook
  (:meth:`quadd.clock.LockstepClock.add_hold`): None when no job runs and no event or scan is
  waiting, else an awaitable that completes when that is so. The barrier awaits it before it
  moves the clock, so under lock-step a scan job takes zero simulated time (its results carry
  the scan's stamp as always, and are published at the same clock time as the scan).
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import contextlib
import itertools
import math
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

from quadd.component import Context
from quadd.config.estimation import EstimationConfig
from quadd.estimation.altitude import AltitudeFilter, make_altitude_filter
from quadd.estimation.projection import Projector, attitude_at, make_projector
from quadd.estimation.scanmatch import ScanMatcher, make_scan_matcher
from quadd.estimation.transforms import wrap_angle
from quadd.msg.base import Message
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.state import FloorRange, Height, Odometry, PlanarScan

# IMU samples kept for attitude look-ups: ≈ 2.5 s at 200 Hz, enough to bracket a scan stamp
# even behind the laser's latency; older samples can never bracket a new scan.
IMU_HISTORY = 512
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


def yaw_rate(gyro_radps: tuple[float, float, float], roll_rad: float, pitch_rad: float) -> float:
    """ψ̇ [rad/s] from body rates (p, q, r) at roll φ, pitch θ: (q·sin φ + r·cos φ) / cos θ
    (Z-Y-X Euler kinematics; the attitude keeps |θ| far from 90°)."""
    _, q, r = gyro_radps
    return (q * math.sin(roll_rad) + r * math.cos(roll_rad)) / math.cos(pitch_rad)


class ImuHistory:
    """The last ``maxlen`` IMU samples (stamps ascending as received)."""

    def __init__(self, maxlen: int = IMU_HISTORY) -> None:
        self.stamps: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.rolls: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.pitches: collections.deque[float] = collections.deque(maxlen=maxlen)
        # yaw as a unit vector, so interpolating across ±π needs no unwrapping
        self.cos_yaw: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.sin_yaw: collections.deque[float] = collections.deque(maxlen=maxlen)
        # ψ̇ [rad/s] from the body rates (Z-Y-X Euler kinematics), for the yaw increment
        self.yaw_rates: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.newest_seq = -1

    def add(self, msg: ImuSample) -> None:
        if self.stamps and msg.stamp < self.stamps[-1]:
            return  # out of order: keep the history sorted for the bisection
        self.stamps.append(msg.stamp)
        self.rolls.append(msg.roll_rad)
        self.pitches.append(msg.pitch_rad)
        self.cos_yaw.append(math.cos(msg.yaw_rad))
        self.sin_yaw.append(math.sin(msg.yaw_rad))
        self.yaw_rates.append(yaw_rate(msg.gyro_radps, msg.roll_rad, msg.pitch_rad))
        self.newest_seq = msg.seq

    def yaw_increment(self, t0: float, t1: float, max_gap_s: float) -> float | None:
        """∫ψ̇ dt [rad] from ``t0`` to ``t1`` [s] (trapezoids over the samples, the rate
        interpolated linearly at the ends), or None unless samples bracket both ends with no
        gap longer than ``max_gap_s`` in between (a gap would hide rotation)."""
        st = self.stamps
        n = len(st)
        if n < 2 or not t0 < t1 or st[0] > t0 or st[-1] < t1:
            return None
        i = bisect.bisect_right(st, t0) - 1  # st[i] ≤ t0 < st[i+1]
        j = bisect.bisect_left(st, t1)  # st[j-1] < t1 ≤ st[j]
        ts = [t0, *itertools.islice(st, i + 1, j), t1]
        rates = [self._rate_at(t0, i), *itertools.islice(self.yaw_rates, i + 1, j),
                 self._rate_at(t1, j - 1)]
        total = 0.0
        for k in range(1, len(ts)):
            h = ts[k] - ts[k - 1]
            if h > max_gap_s:
                return None
            total += 0.5 * h * (rates[k] + rates[k - 1])
        return total

    def _rate_at(self, t: float, i: int) -> float:
        """ψ̇ at ``t`` in [stamps[i], stamps[i+1]] (linear)."""
        st, r = self.stamps, self.yaw_rates
        if i + 1 >= len(st) or st[i + 1] <= st[i]:
            return r[i]
        w = (t - st[i]) / (st[i + 1] - st[i])
        return r[i] + w * (r[i + 1] - r[i])


    def attitude(self, t: float, max_age_s: float) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) [rad] at ``t``, or None if no sample is fresh enough."""
        st = list(self.stamps)
        rp = attitude_at(st, list(self.rolls), list(self.pitches), t, max_age_s)
        if rp is None:
            return None
        cs = attitude_at(st, list(self.cos_yaw), list(self.sin_yaw), t, max_age_s)
        assert cs is not None  # same stamps, same rule
        return rp[0], rp[1], math.atan2(cs[1], cs[0])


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

    def __init__(self, projector: Projector, altitude: AltitudeFilter, matcher: ScanMatcher,
                 imu_max_age_s: float, localizer: Localizer | None = None,
                 gyro_rate_sigma_radps: float = 0.0) -> None:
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
        e = self.altitude.estimate()
        h = Height(stamp=stamp, seq=self._height_seq, z_m=e.z_m, vz_mps=e.vz_mps,
                   variance_m2=e.variance_m2, acc_bias_mps2=e.acc_bias_mps2,
                   surface_offset_m=e.surface_offset_m, level_change=level_change)
        self._height_seq += 1
        return h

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
        IMU's own yaw output (a guess only: 0.3° of noise per sample in the sim)."""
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
                # constant-velocity extrapolation does not (a 2° error at each yaw pulse)
                out.extend(self.localizer.update(odom, planar, imu_yaw_rad=self._gyro_yaw))
        return out


def make_core(cfg: EstimationConfig, localizer: Localizer | None = None) -> EstimationCore:
    """The estimators of ``[estimation]``."""
    return EstimationCore(make_projector(cfg.projection), make_altitude_filter(cfg.altitude),
                          make_scan_matcher(cfg.scanmatch), cfg.imu_max_age_s, localizer,
                          cfg.scanmatch.gyro_rate_sigma_radps)


def _timed(core: EstimationCore, job: ScanJob) -> tuple[list[tuple[str, Message]], float]:
    """Run the scan job in the worker thread; its wall time [s] is a performance counter only
    (it never enters an estimate, so replay stays exact)."""
    t0 = time.perf_counter()
    out = core.process(job)
    return out, time.perf_counter() - t0


class EstimationWorker:
    """The supervised estimation component (see the module docstring).

    Args:
        cfg: the ``[estimation]`` section.
        localizer: optional MCL hook run in the worker thread after each match.
        core_factory: builds a fresh :class:`EstimationCore` per (re)start.

    Counters: ``scans`` (submitted), ``scans_skipped`` (replaced while the thread was busy),
    ``imu_stale`` (projected level: no fresh attitude), ``degenerate`` (matches flagged),
    ``scan_errors``, ``events_dropped``, ``job_s`` (total thread time), ``job_max_ms``.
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
        self._idle: asyncio.Event | None = None  # set: no job running, nothing waiting

    def wait_idle(self) -> Coroutine[Any, Any, bool] | None:
        """None if idle (no scan job running, no event or scan waiting; or not running),
        else an awaitable that completes once idle (see the module docstring)."""
        idle = self._idle
        if idle is None or idle.is_set():
            return None
        return idle.wait()

    async def run(self, ctx: Context) -> None:
        bus = ctx.bus
        for topic, typ in (("imu.sample", ImuSample), ("laser.floor", FloorRange),
                           ("laser.scan", LaserScan), ("laser.planar", PlanarScan),
                           ("state.odometry", Odometry), ("state.height", Height)):
            bus.check(topic, typ)
        core = self.core = self._factory()
        loop = asyncio.get_running_loop()
        events: collections.deque[tuple[str, Message]] = collections.deque()
        wake = asyncio.Event()
        idle = self._idle = asyncio.Event()

        def tap(topic: str, msg: Message) -> None:
            if topic in TAPPED:
                if len(events) >= EVENT_CAP:
                    events.popleft()
                    ctx.count("events_dropped")
                events.append((topic, msg))
                idle.clear()
                wake.set()

        pending: LaserScan | None = None
        busy: asyncio.Future | None = None
        failures: list[BaseException] = []  # consecutive failed scan jobs
        executor = ThreadPoolExecutor(1, thread_name_prefix="estimation")
        untap = bus.tap(tap)
        ctx.ready()
        ctx.log.info("estimation.started", mirror=core.projector.mirror_beams,
                     localizer=type(self.localizer).__name__ if self.localizer else None)

        def done(fut: asyncio.Future) -> None:
            if fut.cancelled():
                return
            exc = fut.exception()
            if exc is not None:
                ctx.count("scan_errors")
                failures.append(exc)
                if len(failures) == 1 or len(failures) % SCAN_ERROR_LOG_EVERY == 0:
                    ctx.log.error("estimation.scan_failed", error=repr(exc),
                                  consecutive=len(failures))
            else:
                failures.clear()
                out, seconds = fut.result()
                ctx.count("job_s", seconds)
                ctx.counters["job_max_ms"] = max(ctx.counters.get("job_max_ms", 0.0),
                                                 seconds * 1e3)
                for topic, msg in out:
                    bus.publish(topic, msg)
                    if topic == "state.odometry" and msg.degenerate:  # type: ignore[attr-defined]
                        ctx.count("degenerate")
            wake.set()

        try:
            while True:
                if busy is None and pending is None and not events:
                    idle.set()
                await wake.wait()
                wake.clear()
                while events:
                    topic, msg = events.popleft()
                    if topic == "imu.sample":
                        h = core.on_imu(msg)  # type: ignore[arg-type]
                    elif topic == "laser.floor":
                        h = core.on_floor(msg)  # type: ignore[arg-type]
                    else:
                        if pending is not None:
                            ctx.count("scans_skipped")
                        pending = msg  # type: ignore[assignment]
                        h = None
                    if h is not None:
                        bus.publish("state.height", h)
                if busy is not None and busy.done():
                    busy = None
                if len(failures) >= MAX_CONSECUTIVE_SCAN_ERRORS:
                    # a scan pipeline that fails on every scan is broken, not unlucky: fail
                    # the component, so the supervisor's restart and storm rules apply
                    raise RuntimeError(f"{len(failures)} consecutive scans failed") \
                        from failures[-1]
                if pending is not None and busy is None:
                    job = core.snapshot(pending)
                    if not job.attitude_valid:
                        ctx.count("imu_stale")
                    pending = None
                    ctx.count("scans")
                    idle.clear()
                    busy = loop.run_in_executor(executor, _timed, core, job)
                    busy.add_done_callback(done)
        finally:
            untap()
            self._idle = None  # a stopped worker holds nothing up
            if busy is not None and not busy.done():
                busy.remove_done_callback(done)
                with contextlib.suppress(Exception):
                    await asyncio.wait({busy}, timeout=1.0)
            executor.shutdown(wait=False, cancel_futures=True)
