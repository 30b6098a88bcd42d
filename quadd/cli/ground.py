"""``quadd ground`` — the off-board localization peer and the user's view (a web page)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.util
import signal
import sys

from quadd import config as cfg
from quadd.cli import reconfigure_logging
from quadd.cli._args import count, host_port, particle_count
from quadd.gridmap import MapError, load_map


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("ground", help="off-board MCL peer with the user's web view")
    p.add_argument("--listen", type=host_port, default=("0.0.0.0", 9870), metavar="[HOST:]PORT",
                   help="telemetry port to receive on (default 9870)")
    p.add_argument("--vehicle", type=host_port, default=None, metavar="HOST:PORT",
                   help="the vehicle's inbound port to send state.pose to")
    p.add_argument("--key", default=None, metavar="FILE",
                   help="shared key file (quadd keygen), needed with --vehicle")
    p.add_argument("--map", default=None, metavar="MAP.yaml",
                   help="ROS map_server map (default: the bundled Yujin office map)")
    p.add_argument("--config", "-c", default=None,
                   help="TOML configuration; its [estimation.mcl] section tunes the filter")
    p.add_argument("--particles", type=particle_count, default=None,
                   help="maximum particle count")
    p.add_argument("--seed", type=count, default=None, help="random seed of the filter")
    p.add_argument("--http", type=host_port, default=("127.0.0.1", 8080), metavar="HOST:PORT",
                   help="where the web view listens (default 127.0.0.1:8080)")
    p.add_argument("--no-web", action="store_true", help="no web view")
    p.add_argument("--foxglove", type=host_port, nargs="?", const=("127.0.0.1", 8765),
                   default=None, metavar="HOST:PORT",
                   help="also serve the flight live to Foxglove over its WebSocket protocol "
                   "(default 127.0.0.1:8765; needs pip install '.[foxglove]')")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import dataclasses

    from quadd.ground.runner import Ground, GroundOptions
    from quadd.link.auth import load_key

    config = cfg.load(args.config)
    reconfigure_logging(args, config)
    mcl = config.estimation.mcl
    if args.particles is not None:
        mcl = dataclasses.replace(mcl, max_particles=args.particles,
                                  min_particles=min(mcl.min_particles, args.particles))
    if args.seed is not None:
        mcl = dataclasses.replace(mcl, seed=args.seed)
    if args.vehicle and not args.key:
        raise cfg.ConfigError("--key", "sending poses to the vehicle needs the shared key file")
    key = load_key(args.key) if args.key else None
    if args.foxglove is not None and importlib.util.find_spec("foxglove") is None:
        raise cfg.ConfigError("--foxglove", "needs the foxglove extra: pip install "
                              "'quadd[foxglove]'")
    opts = GroundOptions(listen_host=args.listen[0], listen_port=args.listen[1],
                         vehicle=args.vehicle, key=key, http_host=args.http[0],
                         http_port=None if args.no_web else args.http[1],
                         foxglove=args.foxglove,
                         laser_mount=config.estimation.projection.imu_to_laser)
    try:
        grid = load_map(args.map or mcl.map_yaml or None)
    except MapError as exc:
        print(f"quadd ground: {exc}", file=sys.stderr)
        return 1
    ground = Ground(opts, grid, mcl)

    async def main() -> None:
        task = asyncio.create_task(ground.run())
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        started = asyncio.create_task(ground.started.wait())
        await asyncio.wait({task, started}, return_when=asyncio.FIRST_COMPLETED)
        if ground.url:
            print(f"quadd ground: view at {ground.url}, telemetry on port {ground.listen_port}",
                  flush=True)
        if ground.foxglove_url:
            print(f"quadd ground: Foxglove at {ground.foxglove_url} (Open connection → "
                  "Foxglove WebSocket)", flush=True)
        started.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    asyncio.run(main())
    return 0
