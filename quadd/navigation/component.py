"""The navigation component: the thin async shell around
:class:`~quadd.navigation.core.NavigationCore`.

At start it loads the localization map and builds the planner on a dedicated worker thread;
then, on absolute deadlines at ``navigation.rate_hz``, it reads the latest
``control.setpoint``, ``state.velocity`` and ``laser.planar``, submits a due plan to the worker
thread (one at a time; the result is applied on the loop) and publishes ``nav.setpoint``.
The worker thread is reached through ``ctx.host.run_in_thread`` (:class:`quadd.component.Host`),
like the estimation worker's scan jobs, so whoever hosts the daemon decides how a plan's
thread time relates to clock time.
"""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

from quadd.clock import run_timed
from quadd.component import Context
from quadd.config.navigation import NavigationConfig
from quadd.gridmap import load_map
from quadd.msg.base import Message
from quadd.msg.control import NavPath, NavSetpoint, Setpoint
from quadd.msg.state import PlanarScan, Velocity
from quadd.navigation.core import NavigationCore
from quadd.navigation.planner import GridPlanner


def make_planner(cfg: NavigationConfig, map_yaml: str) -> GridPlanner:
    """The planner of ``[navigation]`` on the map ``map_yaml`` ("" = the bundled one)."""
    return GridPlanner(load_map(map_yaml or None), cfg.vehicle_radius_m + cfg.margin_m,
                       max(cfg.preferred_clearance_m, cfg.vehicle_radius_m + cfg.margin_m
                           + 0.05), cfg.wall_cost, cfg.max_speed_mps, cfg.min_speed_mps)


class NavigationComponent:
    """Component ``navigation`` (not flight-critical: without it a go-to holds).

    Counters: ``plans``, ``replans`` (the scan blocked the path), ``unreachable``.
    """

    name = "navigation"
    critical = False
    required = False
    stage = "main"

    def __init__(self, cfg: NavigationConfig, map_yaml: str = "") -> None:
        self.cfg = cfg
        self.map_yaml = map_yaml

    async def run(self, ctx: Context) -> None:
        bus, clock = ctx.bus, ctx.clock
        bus.check("nav.setpoint", NavSetpoint)
        bus.check("nav.path", NavPath)
        setpoint = bus.latest("control.setpoint", Setpoint)
        vel = bus.latest("state.velocity", Velocity)
        planar = bus.latest("laser.planar", PlanarScan)
        sp_gen, scan_gen = setpoint.generation, planar.generation
        run_in_thread = ctx.host.run_in_thread
        executor = ThreadPoolExecutor(1, thread_name_prefix="navigation")
        try:
            planner = await run_in_thread(executor, make_planner, self.cfg, self.map_yaml)
            core = NavigationCore(self.cfg, planner)
            ctx.ready()
            ctx.log.info("navigation.started", inflation_m=planner.inflation_m)
            period = 1.0 / self.cfg.rate_hz
            start, k = clock.now(), 1
            busy: asyncio.Future[list[tuple[str, Message]]] | None = None

            def step() -> float:  # one period's work, a clock timer's callback
                nonlocal k, sp_gen, scan_gen, busy
                k = max(k + 1, int((clock.now() - start) / period) + 1)  # skip missed ticks
                now = clock.now()
                if setpoint.generation != sp_gen and setpoint.value is not None:
                    sp_gen = setpoint.generation
                    core.on_setpoint(setpoint.value)
                if planar.generation != scan_gen and planar.value is not None:
                    scan_gen = planar.generation
                    if core.check_scan(planar.value, vel.value):
                        ctx.count("replans")
                if busy is None:
                    job = core.plan_job(vel.value)
                    if job is not None:  # made on the thread, applied on a later tick
                        busy = run_in_thread(executor, core.plan, job, now)
                if busy is not None and busy.done():
                    self._apply(ctx, core, busy.result())
                    busy = None
                out = core.step(now, vel.value)
                if out is not None:
                    bus.publish("nav.setpoint", out)
                return start + k * period

            await run_timed(clock, start + period, step)
        finally:
            executor.shutdown(wait=False, cancel_futures=True)

    @staticmethod
    def _apply(ctx: Context, core: NavigationCore, out: list[tuple[str, Message]]) -> None:
        ctx.count("plans")
        for topic, msg in out:
            ctx.bus.publish(topic, msg)
            if isinstance(msg, NavPath):
                ctx.log.info("navigation.path", goal=(msg.goal_x_m, msg.goal_y_m),
                             length_m=round(msg.length_m, 2), corners=len(msg.points_m))
        if core.unreachable:
            ctx.count("unreachable")
            ctx.log.warning("navigation.unreachable", goal=core.goal,
                            reason=core.unreachable)


