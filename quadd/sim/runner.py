"""One simulated flight: the world process, the daemon (the same code as ``quadd run``), the log.

:func:`run_sim` does, in order:

1. load the scenario and build the daemon's configuration: the code's defaults ←
   :data:`SIM_BASE_CONFIG` ← the scenario's ``[config]`` ← the run's seed and speed; write it
   to ``<out>/config.toml`` (the world process reads the same file);
2. bind the ground-truth UDP socket on loopback and start the world process
   (:mod:`quadd.sim.worldproc`), which answers with its pty paths and its clock origin;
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
:class:`~quadd.clock.LockstepClock`, its three device links gated by the barrier, the
estimation worker's idle hook holding each step, the truth delivered through the barrier. The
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
import resource
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from quadd import config as cfg
from quadd import cpu
from quadd.app import Overrides, build_components
from quadd.bus import Bus
from quadd.clock import LockstepClock, SimClock
from quadd.daemon import Daemon
from quadd.link.flightlog import FlightLogWriter
from quadd.logsetup import get_logger
from quadd.sim import report as rep
from quadd.sim.scenario import load_scenario
from quadd.sim.truth import TruthReceiver
from quadd.topics import TOPICS

#: What every simulated flight changes from the vehicle's defaults: MCL runs on board (there is
#: no ground peer in a plain `quadd sim`). A scenario's [config] may override it.
SIM_BASE_CONFIG: dict[str, Any] = {"estimation": {"mcl": {"onboard": True}}}
#: Telemetry rate of the scans and odometry the off-board peer needs [Hz]: every URG scan
#: (a UTM-30LX's 40 Hz is thinned to this, which MCL's update-after-travel rule tolerates).
GROUND_SCAN_RATE_HZ = 10.0
#: Real seconds the world process gets to open its ports and to exit.
WORLD_START_TIMEOUT_S = 30.0
WORLD_STOP_TIMEOUT_S = 10.0
#: Real seconds between two status-line updates.
STATUS_PERIOD_S = 0.5


class SimError(RuntimeError):
    """The world process failed to start or answered nonsense."""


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


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ground_setup(config: cfg.Config, telemetry: tuple[str, ...], out: Path
                  ) -> tuple[cfg.Config, tuple[str, ...], list[str]]:
    """The off-board peer on loopback: a fresh key, the daemon's inbound channel, telemetry to
    the peer; returns the config, the telemetry peers and the ``quadd ground`` arguments."""
    from quadd.link.auth import write_key

    key_path = out / "ground.key"
    write_key(key_path, force=True)
    g_port, in_port = _free_udp_port(), _free_udp_port()
    # the peer pairs each projected scan with its odometry: both at the scan rate
    rates = {**dict(config.link.rates_hz), "laser.planar": GROUND_SCAN_RATE_HZ,
             "state.odometry": GROUND_SCAN_RATE_HZ}
    config = dataclasses.replace(config, link=dataclasses.replace(
        config.link, inbound_host="127.0.0.1", inbound_port=in_port, key_file=str(key_path),
        rates_hz=rates))
    args = ["--listen", f"127.0.0.1:{g_port}", "--vehicle", f"127.0.0.1:{in_port}",
            "--key", str(key_path), "--no-web"]
    return config, (*telemetry, f"127.0.0.1:{g_port}"), args


async def _stop_process(proc: asyncio.subprocess.Process) -> None:
    """SIGTERM, then SIGKILL after :data:`WORLD_STOP_TIMEOUT_S`."""
    with contextlib.suppress(ProcessLookupError):
        proc.terminate()
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(WORLD_STOP_TIMEOUT_S):
            await proc.wait()
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


async def _read_json_line(stream: asyncio.StreamReader, timeout: float) -> dict[str, Any]:
    async with asyncio.timeout(timeout):
        while True:
            line = await stream.readline()
            if not line:
                raise SimError("the world process exited before answering")
            with contextlib.suppress(ValueError):
                obj = json.loads(line)
                if isinstance(obj, dict):
                    return obj


def _show_status(opts: SimOptions, bus: Bus, t: float, duration: float, log: Any) -> None:
    """Show the live status line (if asked); a failing one is turned off, never kept flying."""
    if opts.status is None:
        return
    try:
        opts.status(_status_line(bus, t, duration))
    except Exception as exc:  # a status line must never keep us flying
        log.warning("sim.status_failed", error=repr(exc))
        opts.status = None


async def _lockstep_until_done(clock: LockstepClock, proc: asyncio.subprocess.Process,
                               bus: Bus, daemon: Daemon, duration: float, opts: SimOptions,
                               stats: dict[str, Any], log: Any) -> None:
    """The daemon's side of the barrier until ``duration``; then the clock runs free (for the
    shutdown) and the daemon is asked to stop. A broken barrier stops it with code 1."""
    from quadd.sim.lockstep import DaemonBarrier, LockstepError

    assert proc.stdout is not None and proc.stdin is not None
    barrier = DaemonBarrier(clock, proc.stdout, proc.stdin, bus, duration)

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
        daemon.request_stop(code, reason)


async def run_sim(opts: SimOptions) -> SimResult:
    """Fly one scenario; returns the result (the report is also written to the out dir)."""
    log = get_logger("sim")
    scenario = load_scenario(opts.scenario)
    duration = float(opts.duration_s or scenario.duration_s)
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
        config, telemetry, ground_args = _ground_setup(config, telemetry, out)
    step_s = config.sim.lockstep_step_s
    config_path = out / "config.toml"
    config_path.write_text(cfg.dump(config), encoding="utf-8")
    from quadd.sim.scenario import scenario_path
    sc_path = scenario_path(opts.scenario)

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    wall0, cpu0 = time.monotonic(), time.process_time()
    account = cpu.account()  # the per-component figures (None unless an AccountingLoop runs)
    cpu_first = account.snapshot() if account is not None else None
    worker_counters: dict[str, float] = {}
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    ground = None
    if ground_args is not None:
        ground = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadd", "--log-level", opts.world_log_level, "ground",
            *ground_args, "--config", str(config_path), stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "quadd.sim.worldproc", "--scenario", str(sc_path),
        "--config", str(config_path), "--seed", str(opts.seed), "--speed", str(opts.speed),
        "--truth-port", str(sock.getsockname()[1]), "--log-level", opts.world_log_level,
        *(["--lockstep", repr(step_s)] if lockstep else []),
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    world_stats: dict[str, Any] = {}
    exit_code = 1
    sim_end = 0.0
    log_path: Path | None = None
    barrier_stats: dict[str, Any] = {}
    try:
        assert proc.stdout is not None and proc.stdin is not None
        ready = await _read_json_line(proc.stdout, WORLD_START_TIMEOUT_S)
        if not ready.get("ready"):
            raise SimError(f"unexpected first line from the world process: {ready}")
        config = _device_urls(config, ready, out)
        lock = LockstepClock(speed=opts.speed or 1.0) if lockstep else None
        clock = lock if lock is not None else SimClock(opts.speed, origin=float(ready["origin"]))
        if lock is not None:
            for name in ("laser", "imu", "fc"):
                if ready.get(name):
                    lock.add_gate(str(ready[name]), name)
        bus = Bus(TOPICS)
        log_path = out / "flight.qlog"
        components = build_components(config, clock, Overrides(
            telemetry_peers=telemetry, flight_log=str(log_path)))
        # a re-used run directory keeps its old log: this flight's is another file
        log_path = next(c.path for c in components if isinstance(c, FlightLogWriter))
        if lock is None:
            components.insert(0, TruthReceiver(sock))
        else:  # truth comes through the barrier; a scan job holds the step until it is done
            for comp in components:
                hold = getattr(comp, "wait_idle", None)
                if hold is not None:
                    lock.add_hold(hold)
        log.info("sim.start", scenario=scenario.name, duration_s=duration, speed=opts.speed,
                 seed=opts.seed, devices={k: ready.get(k) for k in ("laser", "imu", "fc")})
        daemon = Daemon(components, bus, clock, config.daemon,
                        handle_signals=opts.handle_signals)
        # (the daemon sets the GIL switch interval, scaled with the clock's speed)
        run = asyncio.create_task(daemon.run(), name="daemon")

        async def until_done() -> None:
            try:
                while clock.now() < duration and not run.done():
                    await asyncio.sleep(min(STATUS_PERIOD_S, max(0.0, duration - clock.now())
                                            / opts.speed))
                    _show_status(opts, bus, min(clock.now(), duration), duration, log)
            finally:
                daemon.request_stop(0, "scenario complete")

        if lock is None:
            watcher = asyncio.create_task(until_done(), name="sim.until_done")
        else:
            watcher = asyncio.create_task(_lockstep_until_done(
                lock, proc, bus, daemon, duration, opts, barrier_stats, log),
                name="sim.lockstep")
        try:
            exit_code = await run
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
        sim_end = barrier_stats.get("sim_s", 0.0) if lock is not None else clock.now()
        if "estimation" in daemon.contexts:
            worker_counters = daemon.contexts["estimation"].counters
        if barrier_stats.get("error"):
            exit_code = exit_code or 1
    finally:
        wall_s = time.monotonic() - wall0
        cpu_s = time.process_time() - cpu0
        cpu_last = account.snapshot() if account is not None else None
        if proc.stdin is not None:
            with contextlib.suppress(Exception):
                proc.stdin.close()
        try:
            assert proc.stdout is not None
            while True:
                line = await _read_json_line(proc.stdout, WORLD_STOP_TIMEOUT_S)
                if line.get("done"):
                    world_stats = line
                    break
        except (SimError, TimeoutError):
            log.warning("sim.world_no_stats")
        await _stop_process(proc)
        sock.close()
        if ground is not None:
            await _stop_process(ground)

    world_cpu = float(world_stats.get("cpu_s", float("nan")))
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    children_cpu = (children.ru_utime + children.ru_stime
                    - children0.ru_utime - children0.ru_stime)
    ground_cpu = max(0.0, children_cpu - world_cpu) if ground is not None else 0.0
    meta = {
        "scenario": scenario.name, "seed": opts.seed, "speed": opts.speed,
        "mode": "lockstep" if lockstep else "realtime",
        "duration_s": duration, "sim_end_s": sim_end, "wall_s": wall_s,
        "cpu": {"daemon_cpu_s": cpu_s, "world_cpu_s": world_cpu,
                "daemon_cpu_percent": 100.0 * cpu_s / wall_s,
                "world_cpu_percent": 100.0 * world_cpu / wall_s,
                "ground_cpu_percent": 100.0 * ground_cpu / wall_s if ground else None,
                "process_cpu_percent": 100.0 * (cpu_s + world_cpu) / wall_s,
                **(cpu.breakdown(cpu_first, cpu_last, worker_counters)
                   if cpu_first is not None and cpu_last is not None else {})},
        "world": world_stats, "daemon_exit_code": exit_code,
    }
    if lockstep:
        meta["lockstep"] = {"step_s": step_s, "daemon": barrier_stats,
                            "world": world_stats.get("lockstep", {})}
    (out / "run.json").write_text(json.dumps(meta, indent=2), encoding="utf-8")
    report = rep.report_from_log(log_path, meta) if log_path is not None else {}
    text = json.dumps(report, indent=2, allow_nan=False)
    (out / "report.json").write_text(text, encoding="utf-8")
    if opts.report_path is not None:
        Path(opts.report_path).write_text(text, encoding="utf-8")
    plots: list[Path] = []
    if opts.plots_dir is not None and log_path is not None:
        from quadd.sim import plots as pl
        plots = pl.write_plots(log_path, Path(opts.plots_dir))
    return SimResult(exit_code, out, log_path, meta, report, plots)
