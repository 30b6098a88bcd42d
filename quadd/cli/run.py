"""``quadd run --config FILE`` — the vehicle daemon (what systemd starts)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from quadd import config as cfg
from quadd import cpu
from quadd.app import Overrides, build_components
from quadd.bus import Bus
from quadd.cli import EXIT_CONFIG, reconfigure_logging
from quadd.cli._args import directory_error
from quadd.cli.config_cmd import check_files
from quadd.clock import MonotonicClock
from quadd.daemon import Daemon
from quadd.logsetup import get_logger
from quadd.topics import TOPICS


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("run", help="run the vehicle daemon")
    p.add_argument("--config", "-c", default=None,
                   help="TOML configuration (default: the defaults in code)")
    p.add_argument("--telemetry", action="append", default=[], metavar="HOST:PORT",
                   help="add a telemetry peer (repeatable)")
    p.add_argument("--flight-log", default="", metavar="FILE",
                   help="write the flight log to FILE (overrides log.flight_log_dir)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    config = cfg.load(args.config)
    if args.flight_log:
        why = ("is a directory" if Path(args.flight_log).is_dir()
               else directory_error(Path(args.flight_log).parent))
        if why:
            print(f"quadd run: --flight-log {args.flight_log}: {why}", file=sys.stderr)
            return EXIT_CONFIG
    check_files(config, args.config or "", log_dir=not args.flight_log)
    reconfigure_logging(args, config)
    get_logger("daemon").info("config.effective", source=args.config or "defaults",
                              config=cfg.as_table(config))
    return cpu.run(run_daemon(config, Overrides(telemetry_peers=tuple(args.telemetry),
                                                        flight_log=args.flight_log)))


async def run_daemon(config: cfg.Config, overrides: Overrides) -> int:
    """Build the components and run the daemon until a signal or a restart storm."""
    clock = MonotonicClock()
    bus = Bus(TOPICS)
    components = build_components(config, overrides)
    return await Daemon(components, bus, clock, config.daemon).run()
