"""The 50 Hz control loop: the thin async shell around the controllers and the mixer.

Every tick (absolute deadlines ``start + k·period`` on the injected clock, never accumulated
sleeps) it reads the *latest* ``state.height``, ``state.odometry``, ``state.pose``, ``fc.rc``,
``fc.status`` and ``control.setpoint``, runs :class:`~quadd.control.altitude.AltitudePid`
(eq. 6) and :class:`~quadd.control.yaw.YawP` (eq. 7), mixes with
:class:`~quadd.control.mixer.Mixer`, and publishes ``fc.command`` and ``control.status``. It
awaits nothing but its deadline.

Timing: a tick starting more than ``late_tolerance_s`` after its deadline is *late*; one whose
lateness reaches a whole period *overran*: the missed deadlines are skipped (counted, not
bursted). ``ctx.watchdog()`` is called only on ticks that were on time, so a starved loop stops
feeding systemd. ``overrun_storm`` overruns within :data:`STORM_WINDOW_S` hold every program
part at zero (alarm ``overrun_storm``) until a full window passes without an overrun.

Failsafes: stale height → gas part zero (alarm ``stale_height``); no fresh yaw → yaw part zero
(``stale_yaw``); FC link down or stale RC → neutral command (``fc_link``; the driver
reconnects); on any exit, cancellation included, a neutral command is published first.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass

from quadd.component import Context
from quadd.config.control import ControlConfig
from quadd.control.altitude import AltitudePid
from quadd.control.mixer import Demand, Mixer
from quadd.control.yaw import YawFusion, YawP, yaw_rate
from quadd.msg.control import ControlStatus, Setpoint
from quadd.msg.fc import FcRc, FcStatus
from quadd.msg.sensors import ImuSample
from quadd.msg.state import Height, Odometry, Pose

STORM_WINDOW_S = 1.0  # "overruns within 1 s" (config doc of control.overrun_storm)
MAX_TARGET_M = 10.0  # same bound as control.altitude.target_m: a setpoint beyond is refused
DT_CLAMP_PERIODS = 2.0  # PX4 habit: dt from stamps, clamped, so one stall cannot kick the PID
ALARMS = ("overrun_storm", "stale_height", "stale_yaw", "fc_link")
# A yaw estimate is carried forward by the IMU rate only with an IMU sample this fresh [s]
# (5 samples at 100 Hz) and over at most PREDICT_MAX_S (the mixer's yaw age bounds it anyway).
PREDICT_IMU_AGE_S = 0.05
PREDICT_MAX_S = 0.3


class ControlLoop:
    """The control component (``name="control"``, critical, control stage).

    Args:
        config: the ``[control]`` section.
        gas_mode: ``fc.gas_mode`` (``"limit"`` or ``"direct"``).
        stick_full_scale: ``fc.stick_full_scale`` (FC units of full deflection).
    """

    name = "control"
    critical = True
    required = False
    stage = "control"
    feeds_watchdog = True

    def __init__(self, config: ControlConfig, gas_mode: str = "limit",
                 stick_full_scale: int = 120) -> None:
        self.config = config
        self.gas_mode = gas_mode
        self.stick_full_scale = stick_full_scale
        Mixer.from_config(config.mixer, gas_mode, stick_full_scale)  # refuse bad values now

    async def run(self, ctx: Context) -> None:
        """Tick until cancelled; publish a neutral command on the way out."""
        cfg = self.config
        mixer = Mixer.from_config(cfg.mixer, self.gas_mode, self.stick_full_scale)
        bus, clock = ctx.bus, ctx.clock
        core = _Core(cfg, mixer, ctx)
        period = 1.0 / cfg.rate_hz
        for key in ("ticks", "overruns", "late_ticks"):
            ctx.counters.setdefault(key, 0)
        storm = _Storm(cfg.overrun_storm)
        start = clock.now()
        prev = start
        k = 1
        ctx.log.info("control.started", rate_hz=cfg.rate_hz,
                     gas_mode=self.gas_mode, max_fraction=cfg.mixer.max_fraction)
        ctx.ready()
        try:
            while True:
                deadline = start + k * period
                await clock.sleep_until(deadline)
                now = clock.now()
                lateness = max(0.0, now - deadline)
                missed = int(lateness // period)
                if missed:
                    k += missed
                    ctx.count("overruns", missed)
                    storm.overrun(now, missed)
                late = lateness > cfg.late_tolerance_s
                if late:
                    ctx.count("late_ticks")
                ctx.count("ticks")
                in_storm = storm.active(now)
                core.alarm("overrun_storm", in_storm)
                core.tick(now, period_s=now - prev, lateness_s=lateness, inhibit=in_storm,
                          dt_s=min(max(now - prev, 0.0), DT_CLAMP_PERIODS * period))
                if not late and not missed:
                    ctx.watchdog()
                prev = now
                k += 1
        finally:
            # the pilot gets full authority before anything else happens
            bus.publish("fc.command", mixer.neutral(clock.now(), core.cmd_seq))
            core.cmd_seq += 1
            ctx.log.info("control.stopped", ticks=int(ctx.counters["ticks"]))


class _Storm:
    """Overrun-storm detector: ``n`` overruns within the window; holds for a clean window."""

    def __init__(self, n: int) -> None:
        self._times: collections.deque[float] = collections.deque(maxlen=n)  # only n matter
        self._until = -math.inf

    def overrun(self, now: float, missed: int = 1) -> None:
        """``missed`` deadlines were missed at ``now`` (one long stall counts as many)."""
        self._times.extend([now] * min(missed, self._times.maxlen or 1))
        full = len(self._times) == self._times.maxlen
        if full and self._times[-1] - self._times[0] <= STORM_WINDOW_S:
            self._until = now + STORM_WINDOW_S
        elif now < self._until:
            self._until = now + STORM_WINDOW_S  # still overrunning: keep holding

    def active(self, now: float) -> bool:
        return now < self._until


class _Core:
    """One tick's work: read latest inputs, run the controllers, mix, publish."""

    def __init__(self, cfg: ControlConfig, mixer: Mixer, ctx: Context) -> None:
        self.cfg, self.mixer, self.ctx = cfg, mixer, ctx
        self.pid = AltitudePid.from_config(cfg.altitude)
        self.yaw = YawP(cfg.yaw.kp, math.radians(cfg.yaw.target_deg), limit=1.0)
        self.fusion = YawFusion(cfg.yaw.fusion_tau_s) if cfg.yaw.fusion_tau_s > 0 else None
        self._odom_gen = self._pose_gen = 0
        self.height_target_m = cfg.altitude.target_m
        bus = ctx.bus
        self.rc = bus.latest("fc.rc", FcRc)
        self.fc_status = bus.latest("fc.status", FcStatus)
        self.height = bus.latest("state.height", Height)
        self.odom = bus.latest("state.odometry", Odometry)
        self.pose = bus.latest("state.pose", Pose)
        self.setpoint = bus.latest("control.setpoint", Setpoint)
        self.imu = bus.latest("imu.sample", ImuSample)
        bus.check("fc.command", type(mixer.neutral(0.0, 0)))
        bus.check("control.status", ControlStatus)
        self._setpoint_gen = self.setpoint.generation
        self.cmd_seq = 0
        self.status_seq = 0
        self._engaged = False

    def alarm(self, name: str, active: bool) -> None:
        """Raise/clear an alarm, logging transitions only (never per tick)."""
        if active != (name in self.ctx.alarms):
            self.ctx.alarm(name, active)
            log = self.ctx.log.warning if active else self.ctx.log.info
            log("control.alarm", alarm=name, active=active)

    def _apply_setpoint(self) -> None:
        gen = self.setpoint.generation
        if gen == self._setpoint_gen:
            return
        self._setpoint_gen = gen
        sp = self.setpoint.value
        if sp is None:
            return
        h, y = sp.height_m, sp.yaw_rad
        if (h is not None and not (math.isfinite(h) and 0 < h <= MAX_TARGET_M)) or (
                y is not None and not math.isfinite(y)):
            self.ctx.count("bad_setpoints")
            self.ctx.log.warning("control.bad_setpoint", height_m=h, yaw_rad=y)
            return
        before = (self.height_target_m, self.yaw.target_rad)
        if h is not None:
            self.height_target_m = h
        if y is not None:
            self.yaw.set_target(y)
        if (self.height_target_m, self.yaw.target_rad) != before:  # a peer may repeat itself
            self.ctx.log.info("control.setpoint", height_m=self.height_target_m,
                              yaw_rad=self.yaw.target_rad, frame=self.yaw.frame)

    def _imu_rate(self, now: float) -> float | None:
        """The latest IMU yaw rate [rad/s] if prediction is on and the sample is fresh."""
        m = self.imu.value
        if (not self.cfg.yaw.predict_with_gyro or m is None
                or not 0.0 <= now - m.stamp <= PREDICT_IMU_AGE_S):
            return None
        r = yaw_rate(m.gyro_radps, m.roll_rad, m.pitch_rad)
        return r if math.isfinite(r) else None

    def _feed_fusion(self, od: Odometry | None, po: Pose | None) -> None:
        """Give the yaw fusion each new odometry and converged pose once (by generation)."""
        f = self.fusion
        if f is None:
            return
        gen = self.odom.generation
        if gen != self._odom_gen and od is not None and math.isfinite(od.yaw_rad):
            f.add_odometry(od.stamp, od.yaw_rad)
        self._odom_gen = gen
        gen = self.pose.generation
        if gen != self._pose_gen and po is not None:
            if po.converged and math.isfinite(po.yaw_rad):
                f.add_pose(po.stamp, po.yaw_rad)
            else:
                f.reset()
        self._pose_gen = gen

    def tick(self, now: float, *, period_s: float, lateness_s: float, inhibit: bool,
             dt_s: float) -> None:
        mixer, clock = self.mixer, self.ctx.clock
        self._apply_setpoint()
        rc = self.rc.value
        rc_ok = mixer.rc_usable(now, rc)
        want = rc_ok and rc is not None and rc.autonomy and not inhibit
        st = self.fc_status.value
        self.alarm("fc_link", not rc_ok or st is None or not st.link_ok)

        # altitude, eq. 6
        h = self.height.value
        h_ok = (h is not None and math.isfinite(h.z_m) and math.isfinite(h.vz_mps)
                and mixer.fresh("gas", now, h.stamp))
        self.alarm("stale_height", not h_ok)
        gas, gas_stamp = None, math.nan
        h_err = (h.z_m - self.height_target_m) if h is not None else math.nan
        if want and h_ok:
            assert rc is not None and h is not None
            if not self.pid.engaged:
                self.pid.engage(h.z_m, h.vz_mps, rc.gas)
            lo, hi = mixer.gas_window(now, rc.gas)
            out = self.pid.step(h.z_m, h.vz_mps, self.height_target_m, dt_s, lo, hi)
            gas, gas_stamp = out.gas, h.stamp
        else:
            self.pid.disengage()

        # yaw, eq. 7: frames are tracked even while disengaged so the target stays consistent
        od, po = self.odom.value, self.pose.value
        self._feed_fusion(od, po)
        odom_yaw = od.yaw_rad if (od is not None and math.isfinite(od.yaw_rad)
                                  and mixer.fresh("yaw", now, od.stamp)) else None
        map_yaw = po.yaw_rad if (self.cfg.yaw.use_pose and po is not None and po.converged
                                 and math.isfinite(po.yaw_rad)
                                 and mixer.fresh("yaw", now, po.stamp)) else None
        if map_yaw is not None and odom_yaw is not None and self.fusion is not None:
            fused = self.fusion.yaw(odom_yaw)
            if fused is not None:
                map_yaw = fused
                assert od is not None
                po = dataclasses.replace(po, stamp=od.stamp) if po is not None else po
        rate = self._imu_rate(now)
        if rate is not None:
            if odom_yaw is not None and od is not None:
                odom_yaw += rate * min(max(now - od.stamp, 0.0), PREDICT_MAX_S)
            if map_yaw is not None and po is not None:
                map_yaw += rate * min(max(now - po.stamp, 0.0), PREDICT_MAX_S)
        yout = self.yaw.step(odom_yaw, map_yaw, dt_s)
        self.alarm("stale_yaw", yout is None)
        yaw, yaw_stamp = None, math.nan
        if yout is not None and want:
            assert od is not None or po is not None
            yaw = yout.offset
            yaw_stamp = po.stamp if (yout.frame == "map" and po is not None) else (
                od.stamp if od is not None else math.nan)

        res = mixer.mix(now, self.cmd_seq, rc,
                        Demand(yaw=yaw, yaw_stamp=yaw_stamp, gas=gas, gas_stamp=gas_stamp),
                        inhibit=inhibit)
        stale = list(res.stale)
        stale += [n for n, bad in (("height", not h_ok), ("yaw", yout is None))
                  if bad and n not in stale]
        bus = self.ctx.bus
        bus.publish("fc.command", res.command)
        self.cmd_seq += 1
        if res.engaged != self._engaged:
            self._engaged = res.engaged
            self.ctx.log.info("control.engaged" if res.engaged else "control.disengaged",
                              stale=list(res.stale))
        counters = self.ctx.counters
        bus.publish("control.status", ControlStatus(
            stamp=now, seq=self.status_seq, period_s=period_s, lateness_s=lateness_s,
            overruns=int(counters.get("overruns", 0)), engaged=res.engaged,
            height_target_m=self.height_target_m, height_error_m=h_err,
            yaw_target_rad=yout.target_rad if yout else math.nan,
            yaw_error_rad=yout.error_rad if yout else math.nan,
            program_nick=res.nick, program_roll=res.roll, program_yaw=res.yaw,
            program_gas=res.gas, program_fraction=res.fraction, stale=tuple(stale),
            late_ticks=int(counters.get("late_ticks", 0)),
            compute_s=clock.now() - now, yaw_frame=yout.frame if yout else "",
            storm=inhibit,
        ))
        self.status_seq += 1


@dataclass(frozen=True, slots=True)
class TimingStats:
    """Loop timing recomputed from ``control.status`` records (all times in ms).

    Attributes:
        ticks: records used; period_p50_ms, period_p99_ms, period_max_ms: tick period;
        lateness_p99_ms, lateness_max_ms: start jitter after the deadline; overruns,
        late_ticks: counted between the first and the last record (differences of their
        cumulative counts); max_program_fraction: max |program part| seen.
    """

    ticks: int
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    overruns: int
    late_ticks: int
    max_program_fraction: float

    @classmethod
    def from_status(cls, records: Iterable[ControlStatus]) -> TimingStats:
        """Statistics of ``records`` (in publish order). Raises ValueError if fewer than 2."""
        recs = list(records)
        if len(recs) < 2:
            raise ValueError("need at least 2 control.status records")
        periods = sorted(r.period_s for r in recs[1:])  # the first period has no predecessor
        late = sorted(r.lateness_s for r in recs)
        return cls(
            ticks=len(recs),
            period_p50_ms=statistics.median(periods) * 1e3,
            period_p99_ms=_quantile(periods, 0.99) * 1e3,
            period_max_ms=periods[-1] * 1e3,
            lateness_p99_ms=_quantile(late, 0.99) * 1e3,
            lateness_max_ms=late[-1] * 1e3,
            overruns=recs[-1].overruns - recs[0].overruns,
            late_ticks=recs[-1].late_ticks - recs[0].late_ticks,
            max_program_fraction=max(r.program_fraction for r in recs),
        )


def _quantile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank quantile of an already sorted list."""
    i = min(len(sorted_values) - 1, max(0, math.ceil(q * len(sorted_values)) - 1))
    return sorted_values[i]

