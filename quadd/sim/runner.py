"""One simulated flight: the world process, the daemon (the same code as ``quadd run``), the log.

:func:`run_sim` does, in order:

1. load the scenario and build the daemon's configuration: the code's defaults ←
   :data:`SIM_BASE_CONFIG` ← the scenario's ``[config]`` ← the run's seed and speed; write it
   to ``<out>/config.toml`` (the world process reads the same file);
2. bind the ground-truth UDP socket on loopback and start the world process
   (:mod:`quadd.sim.worldproc`, started by :mod:`quadd.sim.processes`), which answers with
   its pty paths and its clock origin;
3. point the device URLs at those ptys (``dataclasses.replace`` on the frozen sections), build
   the components with :func:`quadd.app.build_components` plus :class:`TruthReceiver`, and run
   :class:`quadd.daemon.Daemon` on a :class:`SimClock` sharing the world's origin, the flight
   log at ``<out>/flight.qlog``;
   When the scenario turns on-board MCL off, ``quadd ground`` runs as a third process on
   loopback: telemetry to it, authenticated poses back to the daemon's inbound port;
4. stop the daemon when the scenario's time is up, then the world process (and the peer);
   compute the report from the flight log (:mod:`quadd.sim.report`) and, if asked, the plots.

The two processes share the two cores: the control loop's timing is measured in a process that
does nothing but the vehicle computer's work.

In lock-step (the default; ``--realtime`` turns it off) the world process is the master of
simulated time (:mod:`quadd.sim.lockstep`): the daemon runs on a
:class:`~quadd.sim.eventclock.LockstepClock` with a :class:`~quadd.sim.gates.GatedHost`: its
three device links gated by the barrier, each worker-thread job holding the step it started
in, the truth delivered through the barrier. The
same seed then gives the same report (every figure but the wall-clock and CPU ones); ``speed``
is the pacing bound (0 = flat out) and ``lockstep.achieved_speed`` the simulated seconds per
wall second the run really made (``realtime.achieved_speed`` is nominal in lock-step: the
device rates are exact by construction). The report says ``"mode": "lockstep"``; its control
timing figures are simulated time (a tick is exactly one period): the daemon's true timing is
what ``--realtime`` (and ``quadd bench flight``) measure. A scenario with the off-board peer
runs in real time by default and is refused with an explicit ``--lockstep`` (the peer is not in
the barrier).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from quadd import config as cfg
from quadd import cpu
from quadd.app import Overrides, build_components
from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.component import Component
from quadd.daemon import Daemon
from quadd.link.auth import load_key
from quadd.link.flightlog import FlightLogWriter
from quadd.logsetup import get_logger
from quadd.sim import report as rep
from quadd.sim.eventclock import LockstepClock
from quadd.sim.gates import GatedHost
from quadd.sim.goals import GoalSender
from quadd.sim.lockstep import DaemonBarrier, LockstepError
from quadd.sim.processes import (
    WORLD_START_TIMEOUT_S,
    Processes,
    SimError,
    cpu_figures,
    ground_setup,
    inbound_setup,
    read_json_line,
    start_processes,
    stop_processes,
)
from quadd.sim.scenario import Scenario, load_scenario, scenario_path
from quadd.sim.truth import TruthReceiver
from quadd.topics import TOPICS

__all__ = ["SIM_BASE_CONFIG", "SimError", "SimOptions", "SimResult", "run_sim"]

#: What every simulated flight changes from the vehicle's defaults: MCL runs on board (there is
#: no ground peer in a plain `quadd sim`). A scenario's [config] may override it.
SIM_BASE_CONFIG: dict[str, Any] = {"estimation": {"mcl": {"onboard": True}}}
#: Real seconds between two status-line updates.
STATUS_PERIOD_S = 0.5
#: The simulated devices, as the world process names their ptys.
DEVICES = ("laser", "imu", "fc")


@dataclass
class SimOptions:
    """What ``quadd sim`` was asked to do."""

    scenario: str = "paper"
    out_dir: Path = field(default_factory=lambda: Path("quadd-sim"))
    duration_s: float | None = None
    speed: float = 1.0
    seed: int = 0
    telemetry: tuple[str, ...] = ()
    report_path: Path | None = None
    plots_dir: Path | None = None
    handle_signals: bool = True
    world_log_level: str = "warning"
    status: Callable[[str], None] | None = None
    #: True: the world steps the daemon's clock (0 speed = flat out); False: free-running real
    #: time; None (the default): lock-step unless the scenario runs MCL off board — the ground
    #: peer is a third process on UDP, outside the barrier.
    lockstep: bool | None = None
    lockstep_step_s: float | None = None  # None: the config's sim.lockstep_step_s


@dataclass
class SimResult:
    """What a run produced."""

    exit_code: int
    out_dir: Path
    log_path: Path | None
    meta: dict[str, Any]
    report: dict[str, Any]
    plots: list[Path] = field(default_factory=list)


def _device_urls(config: cfg.Config, paths: dict[str, Any], out_dir: Path) -> cfg.Config:
    """The config with every device URL on the world's ptys (a missing emulator gets a path
    that does not exist, so the driver can never open real hardware)."""
    def url(name: str) -> str:
        return paths.get(name) or str(out_dir / f"{name}-emulator-missing")
    return dataclasses.replace(
        config,
        laser=dataclasses.replace(config.laser, url=url("laser")),
        imu=dataclasses.replace(config.imu, url=url("imu")),
        fc=dataclasses.replace(config.fc, url=url("fc")),
    )


def _status_line(bus: Bus, t: float, duration: float) -> str:
    tr = bus.latest("sim.truth").value
    h = bus.latest("state.height").value
    pose = bus.latest("state.pose").value
    cs = bus.latest("control.status").value
    parts = [f"t {t:6.1f}/{duration:.0f} s"]
    if tr is not None:
        parts.append(f"z {tr.z_m:4.2f} m  yaw {math.degrees(tr.yaw_rad):+6.1f}°")
        if pose is not None:
            err = math.hypot(pose.x_m - tr.x_m, pose.y_m - tr.y_m)
            parts.append(f"pose err {err:5.2f} m{' ✓' if pose.converged else ''}")
    if h is not None:
        parts.append(f"z est {h.z_m:4.2f}")
    if cs is not None:
        parts.append(f"ctl {'on' if cs.engaged else 'off'} overruns {cs.overruns}")
    return "  ".join(parts)


def _show_status(opts: SimOptions, bus: Bus, t: float, duration: float, log: Any) -> None:
    """Show the live status line (if asked); a failing one is turned off, never kept flying."""
    if opts.status is None:
        return
    try:
        opts.status(_status_line(bus, t, duration))
    except Exception as exc:  # a status line must never keep us flying
        log.warning("sim.status_failed", error=repr(exc))
        opts.status = None


async def _lockstep_until_done(host: GatedHost, proc: asyncio.subprocess.Process,
                               bus: Bus, daemon: Daemon, duration: float, opts: SimOptions,
                               stats: dict[str, Any], log: Any) -> None:
    """The daemon's side of the barrier until ``duration``; then the clock runs free (for the
    shutdown) and the daemon is asked to stop. A broken barrier stops it with code 1."""
    assert proc.stdout is not None and proc.stdin is not None
    clock = host.clock
    barrier = DaemonBarrier(host, proc.stdout, proc.stdin, bus, duration)

    async def status() -> None:  # reads the bus only: no effect on the run
        while opts.status is not None:
            await asyncio.sleep(STATUS_PERIOD_S)
            _show_status(opts, bus, min(clock.now(), duration), duration, log)

    shower = asyncio.create_task(status(), name="sim.status")
    code, reason = 0, "scenario complete"
    try:
        await barrier.run()
    except LockstepError as exc:
        log.error("sim.lockstep_failed", error=str(exc))
        stats["error"] = str(exc)
        code, reason = 1, f"lock-step barrier: {exc}"
    finally:
        shower.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await shower
        stats.update(barrier.stats.as_dict())
        clock.free_run()
        host.free_run()
        daemon.request_stop(code, reason)


@dataclass
class _Plan:
    """What a run is, before anything starts: the scenario, its config and its mode."""

    scenario: Scenario
    duration_s: float
    out: Path
    config: cfg.Config
    config_path: Path
    scenario_file: Path
    lockstep: bool
    step_s: float
    telemetry: tuple[str, ...]
    ground_args: list[str] | None


def _plan(opts: SimOptions) -> _Plan:
    """The scenario and the daemon's config (written to ``<out>/config.toml``), the mode.

    Raises:
        SimError: a speed the mode cannot run, or lock-step asked of the off-board peer.
    """
    scenario = load_scenario(opts.scenario)
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not (opts.speed > 0 or (opts.lockstep is not False and opts.speed == 0)):
        raise SimError(f"speed must be > 0 (0 = flat out, lock-step only), got {opts.speed!r}")
    sim_over: dict[str, Any] = {"seed": opts.seed}
    if opts.lockstep_step_s is not None:
        sim_over["lockstep_step_s"] = opts.lockstep_step_s
    if 0 < opts.speed <= 50:  # [sim] speed's range; flat out / faster lock-step keep 1
        sim_over["speed"] = opts.speed
    config = scenario.daemon_config(SIM_BASE_CONFIG, {"sim": sim_over})
    telemetry = tuple(opts.telemetry)
    ground_args: list[str] | None = None
    lockstep = config.estimation.mcl.onboard if opts.lockstep is None else opts.lockstep
    if lockstep is False and opts.speed == 0:
        raise SimError(f"scenario {scenario.name!r} runs in real time (MCL off board): "
                       "speed 0 (flat out) needs lock-step")
    if not config.estimation.mcl.onboard:  # the scenario wants the off-board peer
        if lockstep:
            raise SimError(f"scenario {scenario.name!r} runs MCL off board (quadd ground, a "
                           "third process on UDP), which is not in the lock-step barrier; "
                           "run it without --lockstep")
        config, telemetry, ground_args = ground_setup(config, telemetry, out)
    if scenario.goals:  # sent over the authenticated inbound link, as a ground peer does
        config = inbound_setup(config, out)
    config_path = out / "config.toml"
    config_path.write_text(cfg.dump(config), encoding="utf-8")
    return _Plan(scenario, float(opts.duration_s or scenario.duration_s), out, config,
                 config_path, scenario_path(opts.scenario), bool(lockstep),
                 config.sim.lockstep_step_s, telemetry, ground_args)


@dataclass
class _Flight:
    """What the daemon's side of a run produced."""

    exit_code: int = 1
    sim_end_s: float = 0.0
    log_path: Path | None = None
    barrier: dict[str, Any] = field(default_factory=dict)
    worker: dict[str, float] = field(default_factory=dict)  # the estimation's counters


def _clocks(plan: _Plan, opts: SimOptions, ready: dict[str, Any]
            ) -> tuple[LockstepClock | SimClock, GatedHost | None]:
    """The daemon's clock, and in lock-step the gated host of its device links."""
    if not plan.lockstep:
        return SimClock(opts.speed, origin=float(ready["origin"])), None
    lock = LockstepClock(speed=opts.speed or 1.0)
    gated = GatedHost(lock)
    for name in DEVICES:
        if ready.get(name):
            gated.add_gate(str(ready[name]), name)
    return lock, gated


def _components(config: cfg.Config, plan: _Plan, procs: Processes
                ) -> tuple[list[Component], Path]:
    """The daemon's components (those of ``quadd run``) and the flight log's path."""
    components = build_components(config, Overrides(
        telemetry_peers=plan.telemetry, flight_log=str(plan.out / "flight.qlog")))
    # a re-used run directory keeps its old log: this flight's is another file
    log_path = next(c.path for c in components if isinstance(c, FlightLogWriter))
    if not plan.lockstep:  # in lock-step the truth comes through the barrier
        components.insert(0, TruthReceiver(procs.sock))
    return components, log_path


async def _realtime_until_done(clock: SimClock, run: asyncio.Task[int], daemon: Daemon,
                               duration: float, opts: SimOptions, bus: Bus, log: Any) -> None:
    """Show the status until the scenario's time is up, then ask the daemon to stop."""
    try:
        while clock.now() < duration and not run.done():
            await asyncio.sleep(min(STATUS_PERIOD_S, max(0.0, duration - clock.now())
                                    / opts.speed))
            _show_status(opts, bus, min(clock.now(), duration), duration, log)
    finally:
        daemon.request_stop(0, "scenario complete")


async def _fly(plan: _Plan, opts: SimOptions, procs: Processes, log: Any) -> _Flight:
    """Wait for the world's ptys, run the daemon on them until the scenario's end."""
    ready = await read_json_line(procs.world_out, WORLD_START_TIMEOUT_S)
    if not ready.get("ready"):
        raise SimError(f"unexpected first line from the world process: {ready}")
    config = _device_urls(plan.config, ready, plan.out)
    clock, gated = _clocks(plan, opts, ready)
    bus = Bus(TOPICS)
    flight = _Flight()
    components, flight.log_path = _components(config, plan, procs)
    log.info("sim.start", scenario=plan.scenario.name, duration_s=plan.duration_s,
             speed=opts.speed, seed=opts.seed, devices={k: ready.get(k) for k in DEVICES})
    # (the daemon sets the GIL switch interval, scaled with the clock's speed)
    daemon = Daemon(components, bus, clock, config.daemon, handle_signals=opts.handle_signals,
                    host=gated.host() if gated is not None else None)
    run = asyncio.create_task(daemon.run(), name="daemon")
    if gated is None:
        assert isinstance(clock, SimClock)
        watcher = asyncio.create_task(_realtime_until_done(
            clock, run, daemon, plan.duration_s, opts, bus, log), name="sim.until_done")
    else:
        watcher = asyncio.create_task(_lockstep_until_done(
            gated, procs.world, bus, daemon, plan.duration_s, opts, flight.barrier, log),
            name="sim.lockstep")
    tasks = [watcher]
    if plan.scenario.goals:
        sender = GoalSender(plan.scenario.goals, load_key(config.link.key_file),
                            config.link.inbound_port, clock, bus)
        tasks.append(asyncio.create_task(sender.run(), name="sim.goals"))
    try:
        flight.exit_code = await run
    finally:
        for task in tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    flight.sim_end_s = flight.barrier.get("sim_s", 0.0) if gated is not None else clock.now()
    if "estimation" in daemon.contexts:
        flight.worker = daemon.contexts["estimation"].counters
    if flight.barrier.get("error"):
        flight.exit_code = flight.exit_code or 1
    return flight


def _meta(plan: _Plan, opts: SimOptions, flight: _Flight, wall_s: float,
          cpu: dict[str, Any], world_stats: dict[str, Any]) -> dict[str, Any]:
    """The run's metadata (``run.json``; the report's input besides the flight log)."""
    meta: dict[str, Any] = {
        "scenario": plan.scenario.name, "seed": opts.seed, "speed": opts.speed,
        # the objects not in the map, for the report's clearance figures
        "objects": [dataclasses.asdict(o) for o in plan.scenario.objects],
        "mode": "lockstep" if plan.lockstep else "realtime",
        "duration_s": plan.duration_s, "sim_end_s": flight.sim_end_s, "wall_s": wall_s,
        "cpu": cpu, "world": world_stats, "daemon_exit_code": flight.exit_code,
    }
    if plan.lockstep:
        meta["lockstep"] = {"step_s": plan.step_s, "daemon": flight.barrier,
                            "world": world_stats.get("lockstep", {})}
    return meta


def _write_plots(log_path: Path, plots_dir: Path) -> list[Path]:
    # matplotlib is an optional extra ('.[plots]'): imported only when plots are asked for
    from quadd.sim import plots

    return plots.write_plots(log_path, plots_dir)


def _write_outputs(opts: SimOptions, out: Path, meta: dict[str, Any], log_path: Path | None
                   ) -> tuple[dict[str, Any], list[Path]]:
    """``run.json``, the report (``report.json`` and ``--report``), the plots."""
    (out / "run.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")
    report = rep.report_from_log(log_path, meta) if log_path is not None else {}
    text = json.dumps(report, indent=2, allow_nan=False)
    (out / "report.json").write_text(text, encoding="utf-8")
    if opts.report_path is not None:
        Path(opts.report_path).write_text(text, encoding="utf-8")
    plots: list[Path] = []
    if opts.plots_dir is not None and log_path is not None:
        plots = _write_plots(log_path, Path(opts.plots_dir))
    return report, plots


async def run_sim(opts: SimOptions) -> SimResult:
    """Fly one scenario; returns the result (the report is also written to the out dir)."""
    log = get_logger("sim")
    plan = _plan(opts)
    account = cpu.account()  # the per-component figures (None unless an AccountingLoop runs)
    cpu_first = account.snapshot() if account is not None else None
    procs = await start_processes(plan.scenario_file, plan.config_path, opts.seed, opts.speed,
                                  opts.world_log_level,
                                  plan.step_s if plan.lockstep else None, plan.ground_args)
    try:
        flight = await _fly(plan, opts, procs, log)
    finally:
        wall_s = time.monotonic() - procs.wall0
        cpu_s = time.process_time() - procs.cpu0
        cpu_last = account.snapshot() if account is not None else None
        world_stats = await stop_processes(procs, log)
    shares = cpu_figures(procs, wall_s, cpu_s, world_stats)
    if cpu_first is not None and cpu_last is not None:
        shares.update(cpu.breakdown(cpu_first, cpu_last, flight.worker))
        # the daemon as it would fly: without the harness's own callbacks (the truth receiver;
        # the flight log's and telemetry's records of sim.truth stay in theirs)
        shares["daemon_without_sim_percent"] = (shares["daemon_cpu_percent"]
                                                - shares.get("sim_percent", 0.0))
    meta = _meta(plan, opts, flight, wall_s, shares, world_stats)
    report, plots = _write_outputs(opts, plan.out, meta, flight.log_path)
    return SimResult(flight.exit_code, plan.out, flight.log_path, meta, report, plots)
