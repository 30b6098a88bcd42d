"""The world process: the simulated hardware — world, vehicle, pilot, sensors, three emulators.

It is the "outside" of the vehicle computer: the daemon (another process, see
:mod:`quadd.sim.runner`) reaches it only through the emulators' pseudo-terminals, exactly as the
flying daemon reaches the real devices, and gets the ground truth over loopback UDP
(:mod:`quadd.sim.truth`).

:class:`WorldSim` is the whole simulated world behind one object that is the emulators' data
source (:class:`~quadd.sim.sources.LaserSource`, ``ImuSource`` and ``VehicleSource``). The
dynamics are advanced lazily, in fixed steps of ``1/vehicle.step_hz`` (≥ 200 Hz) of clock time,
whenever a device asks for its data — so the vehicle is integrated on the clock at any
``--speed`` without a task waking 400 times a simulated second.

Process protocol (``python -m quadd.sim.worldproc --scenario F --config F --truth-port P …``):
one JSON line on stdout when the ports are open — ``{"ready": true, "origin": …, "laser": path,
"imu": path, "fc": path}`` (a path is null when that emulator is not available) — then it serves
until stdin closes or SIGTERM, and prints ``{"done": true, "cpu_s": …, "wall_s": …, …}``.

With ``--lockstep STEP_S`` the world is the master of simulated time instead
(:mod:`quadd.sim.lockstep`): its clock is a :class:`~quadd.sim.eventclock.LockstepClock` stepped by
:class:`~quadd.sim.lockstep.WorldBarrier`, stdin/stdout carry the barrier's messages after the
ready line, the ground truth rides in the step messages (not UDP), and ``--speed`` is the
pacing bound (0 = flat out).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import importlib
import json
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, TextIO

import msgpack
import numpy as np

from quadd import config as cfg
from quadd.clock import SimClock
from quadd.gridmap import MapError, load_map
from quadd.logsetup import configure, get_logger
from quadd.sim import truth as truth_stream
from quadd.sim.eventclock import LockstepClock
from quadd.sim.pilot import Pilot
from quadd.sim.scenario import Event, Scenario, load_scenario
from quadd.sim.sensors import GEOMETRIES, ImuModel, LaserModel
from quadd.sim.sources import ImuTruth, MixedControl, Sticks
from quadd.sim.vehicle import NEUTRAL, Gusts, VehicleModel, VehicleState
from quadd.sim.world import World

#: Largest catch-up in one call [s of clock time]: a device asking far ahead (a stalled
#: process) must not freeze the loop for long; the world then jumps (counted).
MAX_CATCHUP_S = 1.0
#: Pending truth events kept (they are attached one per truth message; a handful at most).
EVENT_QUEUE_CAP = 64


class WorldSim:
    """The simulated world as the emulators' data source.

    Args:
        scenario: the flight.
        config: the effective configuration (``[sim]``, ``[fc]`` channel map, the
            ``[estimation.projection]`` calibration the laser model follows).
        seed: seeds the sensor noise (laser and IMU get independent streams).
    """

    def __init__(self, scenario: Scenario, config: cfg.Config, seed: int) -> None:
        sim = config.sim
        self.scenario = scenario
        self.world = World(load_map(sim.map_yaml or None), scenario.obstacles(),
                           ceiling_m=sim.sensors.ceiling_m)
        self._walkers = any(o.walks for o in scenario.objects)
        st = scenario.start
        self.vehicle = VehicleModel(sim.vehicle, VehicleState(
            x_m=st.x_m, y_m=st.y_m, z_m=sim.vehicle.rest_height_m,
            yaw_rad=math.radians(st.yaw_deg)))
        self.z_max_m = sim.sensors.ceiling_m - 0.2  # the vehicle bumps into the ceiling
        self.pilot = Pilot(scenario, config.fc, sim.vehicle.tilt_full_rad,
                           sim.vehicle.rest_height_m)
        laser_rng, imu_rng = (np.random.default_rng(s)
                              for s in np.random.SeedSequence(seed).spawn(2))
        proj = config.estimation.projection
        self.laser = LaserModel(self.world, GEOMETRIES[sim.laser_model], proj.imu_to_laser,
                                proj.imu_to_mirror, (proj.mirror_first_beam,
                                                     proj.mirror_last_beam),
                                sim.sensors.range_noise_m, sim.sensors.dropout_prob, laser_rng)
        self.imu_model = ImuModel(sim.sensors, imu_rng, sim.vehicle.mag_declination_rad)
        # a third stream: the first two (laser, IMU) are the same with or without gusts
        gust_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])
        self.gusts = Gusts(sim.vehicle.gust_mps2, sim.vehicle.gust_tau_s, gust_rng)
        self.dt = 1.0 / sim.vehicle.step_hz
        self.t = 0.0
        self._k = 0  # integration steps so far: t = k·dt
        self.u: MixedControl = NEUTRAL
        self.counters = {"steps": 0, "jumps": 0, "commands": 0, "scans": 0}
        timeline: list[tuple[float, str, Event | None]] = [
            (e.t_s, "yaw_disturbance", e) for e in scenario.events
            if e.kind == "yaw_disturbance"]
        timeline += [(e.t_s + e.duration_s, "release", e) for e in scenario.events
                     if e.kind == "yaw_disturbance"]
        timeline += [(e.t_s, "kidnap", e) for e in scenario.events if e.kind == "kidnap"]
        p = scenario.pilot
        timeline += [(p.autonomy_on_s, "autonomy_on", None), (p.takeoff_s, "takeoff", None)]
        if scenario.waypoints:
            timeline.append((p.path_start_s, "path_start", None))
        if p.hands_off_s >= 0:
            timeline.append((p.hands_off_s, "hands_off", None))
        self._timeline = collections.deque(sorted(timeline, key=lambda x: x[0]))
        self.events: collections.deque[str] = collections.deque(maxlen=EVENT_QUEUE_CAP)

    @property
    def state(self) -> VehicleState:
        return self.vehicle.state

    def advance_to(self, t: float) -> None:
        """Integrate the dynamics in fixed steps up to time ``t`` [s] (never backwards)."""
        if t - self.t > MAX_CATCHUP_S:
            self.counters["jumps"] += 1
            self._k = math.floor((t - MAX_CATCHUP_S) / self.dt)
        # time is k·dt with an integer k: no drift from summing dt
        while (self._k + 1) * self.dt <= t:
            self._k += 1
            self.t = self._k * self.dt
            while self._timeline and self._timeline[0][0] <= self.t:
                _, name, ev = self._timeline.popleft()
                if name == "kidnap" and ev is not None:
                    self.vehicle.teleport(ev.x_m, ev.y_m, math.radians(ev.yaw_deg))
                    self.pilot.kidnapped(ev.x_m, ev.y_m)
                self.events.append(name)
            s = self.vehicle.step(self.dt, self.u, self.gusts.step(self.dt))
            if s.z_m > self.z_max_m:
                # pressed against the ceiling: it holds the vehicle (no net upward acceleration)
                self.vehicle.state = replace(s, z_m=self.z_max_m, vz_mps=min(0.0, s.vz_mps),
                                             az_mps2=min(0.0, s.az_mps2))
            self.counters["steps"] += 1

    # -- the emulators' sources ---------------------------------------------------------------
    def ranges(self, t: float, angles_rad: np.ndarray) -> np.ndarray:
        self.advance_to(t)
        self.counters["scans"] += 1
        if self._walkers:  # people walk: the laser sees them where they are now
            self.world.objects = tuple(self.scenario.obstacles(self.t))
        return self.laser.ranges(self.state, angles_rad)

    def imu(self, t: float) -> ImuTruth:
        self.advance_to(t)
        return self.imu_model.sample(self.state)

    def rc(self, t: float) -> Sticks:
        self.advance_to(t)
        return Sticks(self.pilot.sticks(self.t, self.state))

    def command(self, t: float, mixed: MixedControl) -> None:
        self.advance_to(t)
        self.u = mixed
        self.counters["commands"] += 1

    # -- ground truth ----------------------------------------------------------------------------
    def truth(self) -> dict[str, float | str]:
        """The ``SimTruth`` fields now (one pending scenario event attached, if any)."""
        s = self.state
        return {
            "stamp": self.t, "x_m": s.x_m, "y_m": s.y_m, "z_m": s.z_m,
            "roll_rad": s.roll_rad, "pitch_rad": s.pitch_rad, "yaw_rad": s.yaw_rad,
            "vx_mps": s.vx_mps, "vy_mps": s.vy_mps, "vz_mps": s.vz_mps,
            "surface_z_m": self.world.surface_below(s.x_m, s.y_m, s.z_m),
            "event": self.events.popleft() if self.events else "",
        }


def _emulator(module: str, cls: str) -> Any:
    """The emulator class, or None while that module does not exist yet."""
    try:
        return getattr(importlib.import_module(f"quadd.sim.emulators.{module}"), cls)
    except (ImportError, AttributeError):
        return None


def _stop_event(loop: asyncio.AbstractEventLoop, watch_stdin: bool) -> asyncio.Event:
    """An event set by SIGTERM/SIGINT and, with ``watch_stdin``, when stdin closes."""
    stop = asyncio.Event()
    with contextlib.suppress(NotImplementedError, RuntimeError):
        loop.add_signal_handler(signal.SIGTERM, stop.set)
        loop.add_signal_handler(signal.SIGINT, stop.set)
    if watch_stdin and not sys.stdin.closed and not sys.stdin.isatty():
        def _stdin() -> None:
            if not os.read(sys.stdin.fileno(), 4096):
                loop.remove_reader(sys.stdin.fileno())
                stop.set()
        loop.add_reader(sys.stdin.fileno(), _stdin)
    return stop


def _open_emulators(sim: WorldSim, clock: Any, config: cfg.Config, log: Any
                    ) -> tuple[dict[str, Any], dict[str, Any], dict[str, str | None]]:
    """(emulators, their pty ports, the ports' paths) of the three devices; a device whose
    emulator module is missing has the path None."""
    from quadd.sim.pty import PtyPort

    makers: dict[str, tuple[Any, Callable[[Any], Any]]] = {
        "laser": (_emulator("hokuyo", "HokuyoEmulator"),
                  lambda c: c(sim, clock, model=config.sim.laser_model)),
        "imu": (_emulator("xsens", "XsensEmulator"), lambda c: c(sim, clock)),
        "fc": (_emulator("mikrokopter", "MikroKopterEmulator"),
               lambda c: c(sim, clock, layout=config.fc.extern_layout,
                           gas_mode=config.fc.gas_mode)),
    }
    ports: dict[str, Any] = {}
    paths: dict[str, str | None] = {}
    emulators: dict[str, Any] = {}
    for name, (cls, make) in makers.items():
        if cls is None:
            paths[name] = None
            log.warning("sim.emulator_missing", device=name)
            continue
        emulators[name] = make(cls)
        ports[name] = PtyPort(name=name)
        paths[name] = ports[name].open()
    return emulators, ports, paths


class _Truth:
    """The world's ground truth at ``truth_rate_hz``: sent to ``dest`` in bursts of
    :data:`~quadd.sim.truth.BURST_S` (free-running, best effort: a msgpack array of records a
    datagram, the last partial burst too when the stream stops), or kept for the lock-step
    barrier to hand over per step."""

    def __init__(self, sim: WorldSim, clock: Any, rate_hz: float, dest: tuple[str, int],
                 lockstep: bool) -> None:
        self.sim, self.clock, self.period = sim, clock, 1.0 / rate_hz
        self.dest, self.lockstep = dest, lockstep
        self.burst = max(1, min(truth_stream.MAX_BURST, round(truth_stream.BURST_S * rate_hz)))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self._kept: list[dict[str, float | str]] = []

    async def run(self) -> None:
        nxt = self.clock.now()
        try:
            while True:
                await self.clock.sleep_until(nxt)
                nxt += self.period
                self.sim.advance_to(self.clock.now())
                self._kept.append(self.sim.truth())
                if not self.lockstep and len(self._kept) >= self.burst:
                    self._send()
        finally:
            if not self.lockstep and self._kept:
                self._send()

    def _send(self) -> None:
        with contextlib.suppress(OSError):  # no listener yet / gone: truth is best effort
            self.sock.sendto(msgpack.packb(self._kept), self.dest)
        self._kept.clear()

    def take(self) -> list[dict[str, float | str]]:
        recs = self._kept.copy()
        self._kept.clear()
        return recs


async def _fly(emulators: dict[str, Any], ports: dict[str, Any], truth: _Truth,
               lock: LockstepClock | None, stop: asyncio.Event, speed: float,
               lockstep_s: float, log: Any) -> dict[str, Any]:
    """Serve the emulators and the truth until ``stop`` (free-running) or the barrier ends
    (lock-step); returns the barrier's statistics (empty when free-running)."""
    barrier_stats: dict[str, Any] = {}
    async with asyncio.TaskGroup() as tg:
        tasks: list[asyncio.Task[Any]] = []

        def power_up() -> None:
            tasks.extend(tg.create_task(emu.serve_pty(ports[n]), name=f"emu.{n}")
                         for n, emu in emulators.items())
            tasks.append(tg.create_task(truth.run(), name="truth"))

        if lock is None:
            power_up()
            await stop.wait()
        else:
            barrier_task = tg.create_task(_lockstep(
                lock, ports, speed, lockstep_s, truth.take, power_up, barrier_stats, log),
                name="lockstep")
            tasks.append(barrier_task)
            stopper = tg.create_task(stop.wait(), name="stop")
            tasks.append(stopper)
            await asyncio.wait({barrier_task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        for t in tasks:
            t.cancel()
    return barrier_stats


async def serve(sim: WorldSim, config: cfg.Config, speed: float, truth_port: int,
                out: TextIO = sys.stdout, lockstep_s: float = 0.0) -> dict[str, Any]:
    """Open the ports, announce them on ``out``, serve until stdin closes or SIGTERM
    (``lockstep_s`` > 0: step the world in lock-step with the daemon over stdin/stdout)."""
    log = get_logger("sim.world")
    lock = LockstepClock(speed=speed or 1.0) if lockstep_s > 0 else None
    clock = lock if lock is not None else SimClock(speed)
    stop = _stop_event(asyncio.get_running_loop(), watch_stdin=lock is None)
    emulators, ports, paths = _open_emulators(sim, clock, config, log)
    truth = _Truth(sim, clock, config.sim.sensors.truth_rate_hz, ("127.0.0.1", truth_port),
                   lockstep=lock is not None)
    origin = clock.origin if isinstance(clock, SimClock) else time.monotonic()
    out.write(json.dumps({"ready": True, "origin": origin, **paths}) + "\n")
    out.flush()
    wall0, cpu0 = time.monotonic(), time.process_time()
    try:
        barrier_stats = await _fly(emulators, ports, truth, lock, stop, speed, lockstep_s, log)
    finally:
        for p in ports.values():
            p.close()
        truth.sock.close()
    stats: dict[str, Any] = {"cpu_s": time.process_time() - cpu0,
                             "wall_s": time.monotonic() - wall0, "sim_t_s": sim.t,
                             **sim.counters}
    if lock is not None:
        stats["lockstep"] = barrier_stats
    for name, emu in emulators.items():
        for k, v in getattr(emu, "counters", {}).items():
            if isinstance(v, (int, float)):
                stats[f"{name}.{k}"] = v
    return stats


async def _lockstep(clock: LockstepClock, ports: dict[str, Any], speed: float, step_s: float,
                    take_truth: Callable[[], list[dict[str, float | str]]],
                    power_up: Callable[[], None], stats: dict[str, Any], log: Any) -> None:
    """Run the world's side of the barrier over stdin/stdout; its statistics into ``stats``."""
    from quadd.sim.lockstep import LockstepError, WorldBarrier

    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)

    def write(line: bytes) -> None:
        # a blocking write of one short line: the daemon reads the pipe at every step
        sys.stdout.buffer.write(line)
        sys.stdout.buffer.flush()

    barrier = WorldBarrier(clock, ports, reader, write, step_s, speed, take_truth)
    try:
        await barrier.run(power_up)
    except LockstepError as exc:
        log.error("sim.lockstep_failed", error=str(exc))
        stats["error"] = str(exc)
    finally:
        stats.update(barrier.stats.as_dict())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m quadd.sim.worldproc")
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--config", default=None, help="effective TOML configuration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--truth-port", type=int, required=True)
    ap.add_argument("--log-level", default="warning")
    ap.add_argument("--lockstep", type=float, default=0.0, metavar="STEP_S",
                    help="lock-step with the daemon in steps of STEP_S simulated seconds")
    args = ap.parse_args(argv)
    configure(level=args.log_level, fmt="console")
    try:
        scenario = load_scenario(args.scenario)
        config = cfg.load(args.config)
        sim = WorldSim(scenario, config, args.seed)
    except (cfg.ConfigError, MapError) as exc:  # one line for the parent, no traceback
        why = exc.line() if isinstance(exc, cfg.ConfigError) else str(exc)
        sys.stderr.write(f"quadd sim (world): {why}\n")
        return 2
    stats = asyncio.run(serve(sim, config, args.speed, args.truth_port,
                              lockstep_s=args.lockstep))
    sys.stdout.write(json.dumps({"done": True, **stats}) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
