"""The 50 Hz control loop: the thin async shell around :class:`~quadd.control.core.ControlCore`.

Every tick (absolute deadlines ``start + k·period`` on the injected clock, never accumulated
sleeps) it reads the *latest* ``state.height``, ``state.odometry``, ``state.pose``, ``fc.rc``,
``fc.status``, ``imu.sample``, ``state.velocity``, ``nav.setpoint`` and ``control.setpoint``
into one :class:`~quadd.control.core.ControlInputs`, lets the pure core run the controllers and
the mixer, publishes ``fc.command`` and ``control.status``, applies the core's alarms and logs its
events. Each tick is a clock timer's callback that arms the next one (one loop callback a tick,
no task to wake); at each deadline it first runs ``ctx.host.ticks`` (the drivers' reads of the
ports read on its schedule).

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
import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass

from quadd.bus import Bus
from quadd.clock import run_timed
from quadd.component import Context
from quadd.config.control import ControlConfig
from quadd.control.core import ControlCore, ControlInputs, Event, TickTiming
from quadd.control.mixer import Mixer
from quadd.msg.control import ControlStatus, NavSetpoint, Setpoint
from quadd.msg.fc import FcCommand, FcRc, FcStatus
from quadd.msg.sensors import ImuSample
from quadd.msg.state import Height, Odometry, PlanarScan, Pose, Velocity

STORM_WINDOW_S = 1.0  # "overruns within 1 s" (config doc of control.overrun_storm)
DT_CLAMP_PERIODS = 2.0  # PX4 habit: dt from stamps, clamped, so one stall cannot kick the PID
ALARMS = ("overrun_storm", "stale_height", "stale_yaw", "fc_link", "position_lost")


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
        core = ControlCore(cfg, mixer)
        bus.check("fc.command", FcCommand)
        bus.check("control.status", ControlStatus)
        ticker = _Ticker(ctx, cfg, core, _Inputs(bus))
        ctx.log.info("control.started", rate_hz=cfg.rate_hz,
                     gas_mode=self.gas_mode, max_fraction=cfg.mixer.max_fraction)
        ctx.ready()
        try:
            await ticker.run()
        finally:
            # the pilot gets full authority before anything else happens
            bus.publish("fc.command", core.neutral(clock.now()))
            ctx.log.info("control.stopped", ticks=int(ctx.counters["ticks"]))


class _Ticker:
    """The ticks' state; :meth:`tick` runs one and returns the next deadline (each tick a
    clock timer's callback, :func:`~quadd.clock.run_timed`)."""

    def __init__(self, ctx: Context, cfg: ControlConfig, core: ControlCore,
                 inputs: _Inputs) -> None:
        self.ctx, self.cfg, self.core, self.inputs = ctx, cfg, core, inputs
        self.clock = ctx.clock
        self.period = 1.0 / cfg.rate_hz
        self.storm = _Storm(cfg.overrun_storm)
        self.start = self.prev = self.clock.now()
        self.k = 1
        for key in ("ticks", "overruns", "late_ticks"):
            ctx.counters.setdefault(key, 0)
        # the topics' types are checked here, once: no look-up and no check per tick
        self.publish_command = ctx.bus.publisher("fc.command", FcCommand)
        self.publish_status = ctx.bus.publisher("control.status", ControlStatus)

    async def run(self) -> None:
        """Tick at ``start + k·period`` until cancelled (or a tick raises: raised here)."""
        await run_timed(self.clock, self.start + self.period, self.tick)

    def tick(self) -> float:
        """One tick at its deadline ``start + k·period`` (the port reads, the timing, the core,
        the publishing); returns the next deadline."""
        ctx, cfg, period, counters = self.ctx, self.cfg, self.period, self.ctx.counters
        deadline = self.start + self.k * period
        ctx.host.ticks.run()  # the ports read on the tick's schedule: fresh inputs
        now = self.clock.now()
        lateness = max(0.0, now - deadline)
        missed = int(lateness // period)
        if missed:
            self.k += missed
            ctx.count("overruns", missed)
            self.storm.overrun(now, missed)
        late = lateness > cfg.late_tolerance_s
        if late:
            ctx.count("late_ticks")
        counters["ticks"] += 1
        in_storm = self.storm.active(now)
        if in_storm != ("overrun_storm" in ctx.alarms):
            _alarm(ctx, "overrun_storm", in_storm)
        prev = self.prev
        timing = TickTiming(
            period_s=now - prev, lateness_s=lateness,
            dt_s=min(max(now - prev, 0.0), DT_CLAMP_PERIODS * period),
            overruns=int(counters["overruns"]), late_ticks=int(counters["late_ticks"]),
            inhibit=in_storm)
        res = self.core.tick(now, self.inputs.read(), timing)
        compute_s = self.clock.now() - now
        self.publish_command(res.command)
        if res.events:
            _log_events(ctx, res.events)
        alarms = ctx.alarms
        for name, active in res.alarms.items():
            if active != (name in alarms):
                _alarm(ctx, name, active)
        status = res.status
        # The tick's own status, not yet published (no one else holds it): its compute time is
        # set in place, as a frozen dataclass's __init__ sets its fields. dataclasses.replace
        # would build all 25 fields again, every tick.
        object.__setattr__(status, "compute_s", compute_s)
        self.publish_status(status)
        if not late and not missed:
            ctx.watchdog()
        self.prev = now
        self.k += 1
        return self.start + self.k * period


class _Inputs:
    """Latest-value views of the loop's input topics, read into one :class:`ControlInputs`."""

    def __init__(self, bus: Bus) -> None:
        self.rc = bus.latest("fc.rc", FcRc)
        self.fc_status = bus.latest("fc.status", FcStatus)
        self.height = bus.latest("state.height", Height)
        self.odom = bus.latest("state.odometry", Odometry)
        self.pose = bus.latest("state.pose", Pose)
        self.setpoint = bus.latest("control.setpoint", Setpoint)
        self.imu = bus.latest("imu.sample", ImuSample)
        self.velocity = bus.latest("state.velocity", Velocity)
        self.nav = bus.latest("nav.setpoint", NavSetpoint)
        self.scan = bus.latest("laser.planar", PlanarScan)
        # a setpoint published before the loop started is not a new one
        self._setpoint_gen0 = self.setpoint.generation

    def read(self) -> ControlInputs:
        return ControlInputs(
            rc=self.rc.value, fc_status=self.fc_status.value, height=self.height.value,
            odom=self.odom.value, odom_gen=self.odom.generation,
            pose=self.pose.value, pose_gen=self.pose.generation, imu=self.imu.value,
            setpoint=self.setpoint.value,
            setpoint_gen=self.setpoint.generation - self._setpoint_gen0,
            velocity=self.velocity.value, nav=self.nav.value, scan=self.scan.value)


def _log_events(ctx: Context, events: Iterable[Event]) -> None:
    """Count and log a tick's events."""
    for ev in events:
        if ev.counter:
            ctx.count(ev.counter)
        getattr(ctx.log, ev.level)(ev.name, **ev.fields)


def _alarm(ctx: Context, name: str, active: bool) -> None:
    """Raise/clear an alarm, logging transitions only (never per tick)."""
    if active != (name in ctx.alarms):
        ctx.alarm(name, active)
        log = ctx.log.warning if active else ctx.log.info
        log("control.alarm", alarm=name, active=active)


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

