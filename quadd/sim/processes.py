"""The simulator's processes: the world process, the optional ground peer, what they cost.

:func:`start_processes` binds the ground-truth UDP socket on loopback and starts the world
process (:mod:`quadd.sim.worldproc`; it answers with its pty paths and clock origin on its
stdout) and, for a scenario that runs MCL off board, ``quadd ground`` on loopback
(:func:`ground_setup` gives the daemon the matching config). :func:`stop_processes` reads the
world's final statistics and stops them; :func:`cpu_figures` is the run's CPU accounting.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import resource
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from quadd import config as cfg
from quadd.link.auth import write_key

#: Telemetry rate of the scans and odometry the off-board peer needs [Hz]: every URG scan
#: (a UTM-30LX's 40 Hz is thinned to this, which MCL's update-after-travel rule tolerates).
GROUND_SCAN_RATE_HZ = 10.0
#: Real seconds the world process gets to open its ports and to exit.
WORLD_START_TIMEOUT_S = 30.0
WORLD_STOP_TIMEOUT_S = 10.0


class SimError(RuntimeError):
    """The world process failed to start or answered nonsense."""



def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ground_setup(config: cfg.Config, telemetry: tuple[str, ...], out: Path
                  ) -> tuple[cfg.Config, tuple[str, ...], list[str]]:
    """The off-board peer on loopback: a fresh key, the daemon's inbound channel, telemetry to
    the peer; returns the config, the telemetry peers and the ``quadd ground`` arguments."""
    config = inbound_setup(config, out)
    g_port = _free_udp_port()
    # the peer pairs each projected scan with its odometry: both at the scan rate
    rates = {**dict(config.link.rates_hz), "laser.planar": GROUND_SCAN_RATE_HZ,
             "state.odometry": GROUND_SCAN_RATE_HZ}
    config = dataclasses.replace(config, link=dataclasses.replace(config.link, rates_hz=rates))
    args = ["--listen", f"127.0.0.1:{g_port}", "--vehicle",
            f"127.0.0.1:{config.link.inbound_port}", "--key", config.link.key_file, "--no-web"]
    return config, (*telemetry, f"127.0.0.1:{g_port}"), args


def inbound_setup(config: cfg.Config, out: Path) -> cfg.Config:
    """The daemon's authenticated inbound channel on loopback (a fresh key in ``out``, a free
    port); a config that already has one is returned unchanged."""
    if config.link.inbound_port:
        return config
    key_path = out / "ground.key"
    write_key(key_path, force=True)
    return dataclasses.replace(config, link=dataclasses.replace(
        config.link, inbound_host="127.0.0.1", inbound_port=_free_udp_port(),
        key_file=str(key_path)))


async def stop_process(proc: asyncio.subprocess.Process) -> None:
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


async def read_json_line(stream: asyncio.StreamReader, timeout: float) -> dict[str, Any]:
    async with asyncio.timeout(timeout):
        while True:
            line = await stream.readline()
            if not line:
                raise SimError("the world process exited before answering")
            with contextlib.suppress(ValueError):
                obj = json.loads(line)
                if isinstance(obj, dict):
                    return obj


@dataclass
class Processes:
    """The world process, the optional ground peer, the truth socket, and the CPU they used."""

    world: asyncio.subprocess.Process
    ground: asyncio.subprocess.Process | None
    sock: socket.socket
    wall0: float
    cpu0: float
    children0: Any  # resource.struct_rusage

    @property
    def world_out(self) -> asyncio.StreamReader:
        assert self.world.stdout is not None  # started with stdout=PIPE
        return self.world.stdout


async def start_processes(scenario_file: Path, config_path: Path, seed: int, speed: float,
                          log_level: str, lockstep_step_s: float | None,
                          ground_args: list[str] | None) -> Processes:
    """Bind the truth socket, start the ground peer (with ``ground_args``) and the world (in
    lock-step when ``lockstep_step_s`` is given); the children log at ``log_level``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    wall0, cpu0 = time.monotonic(), time.process_time()
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    ground = None
    if ground_args is not None:
        ground = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadd", "--log-level", log_level, "ground",
            *ground_args, "--config", str(config_path),
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.DEVNULL)
    world = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "quadd.sim.worldproc", "--scenario", str(scenario_file),
        "--config", str(config_path), "--seed", str(seed), "--speed", str(speed),
        "--truth-port", str(sock.getsockname()[1]), "--log-level", log_level,
        *(["--lockstep", repr(lockstep_step_s)] if lockstep_step_s is not None else []),
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    return Processes(world, ground, sock, wall0, cpu0, children0)


async def stop_processes(procs: Processes, log: Any) -> dict[str, Any]:
    """Close the world's stdin, read its final statistics line, stop every process."""
    if procs.world.stdin is not None:
        with contextlib.suppress(Exception):
            procs.world.stdin.close()
    world_stats: dict[str, Any] = {}
    try:
        while True:
            line = await read_json_line(procs.world_out, WORLD_STOP_TIMEOUT_S)
            if line.get("done"):
                world_stats = line
                break
    except (SimError, TimeoutError):
        log.warning("sim.world_no_stats")
    await stop_process(procs.world)
    procs.sock.close()
    if procs.ground is not None:
        await stop_process(procs.ground)
    return world_stats


def cpu_figures(procs: Processes, wall_s: float, cpu_s: float, world_stats: dict[str, Any]
         ) -> dict[str, Any]:
    """CPU seconds and percent of one core of the daemon, the world and the ground peer."""
    world_cpu = float(world_stats.get("cpu_s", float("nan")))
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    children_cpu = (children.ru_utime + children.ru_stime
                    - procs.children0.ru_utime - procs.children0.ru_stime)
    ground = procs.ground is not None
    ground_cpu = max(0.0, children_cpu - world_cpu) if ground else 0.0
    return {"daemon_cpu_s": cpu_s, "world_cpu_s": world_cpu,
            "daemon_cpu_percent": 100.0 * cpu_s / wall_s,
            "world_cpu_percent": 100.0 * world_cpu / wall_s,
            "ground_cpu_percent": 100.0 * ground_cpu / wall_s if ground else None,
            "process_cpu_percent": 100.0 * (cpu_s + world_cpu) / wall_s}
