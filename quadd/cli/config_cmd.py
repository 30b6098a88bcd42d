"""``quadd config check [FILE]`` — validate a configuration and print the effective one."""

from __future__ import annotations

import argparse
import sys

from quadd import config as cfg
from quadd.cli._args import directory_error


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("config", help="validate and show the configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = csub.add_parser("check", help="validate FILE and print the effective configuration")
    check.add_argument("file", nargs="?", default=None,
                       help="TOML file (default: none, the defaults in code)")
    check.add_argument("--quiet", "-q", action="store_true", help="validate only, print nothing")
    check.set_defaults(func=_check)


def _check(args: argparse.Namespace) -> int:
    config = cfg.load(args.file)
    _check_maps(config, args.file or "")
    check_files(config, args.file or "")
    if not args.quiet:
        sys.stdout.write(f"# effective configuration of {args.file or 'the defaults'}\n")
        sys.stdout.write(cfg.dump(config))
    return 0


def _check_maps(config: cfg.Config, source: str) -> None:
    """Load the maps the configuration names, as ``quadd run`` and ``quadd sim`` will: a map
    that does not load is a bad value of its key.

    Raises:
        ConfigError: the key and why its map does not load.
    """
    keys = (("estimation.mcl.map_yaml", config.estimation.mcl.map_yaml),
            ("sim.map_yaml", config.sim.map_yaml))
    named = {key: path for key, path in keys if path}
    if not named:
        return
    from quadd.gridmap import MapError, load_map

    for key, path in named.items():
        try:
            load_map(path)
        except MapError as exc:
            raise cfg.ConfigError(key, str(exc), source) from None


def check_files(config: cfg.Config, source: str, log_dir: bool = True) -> None:
    """Check the files ``quadd run`` needs before it starts anything: the inbound channel's key
    file (when the channel is on) and, unless ``log_dir`` is False (a ``--flight-log`` path
    replaces it), the flight-log directory (writable, or creatable).

    Raises:
        ConfigError: the key and why its file will not do.
    """
    if config.link.inbound_port:
        from quadd.link.auth import load_key

        try:
            load_key(config.link.key_file)
        except cfg.ConfigError as exc:
            raise cfg.ConfigError(exc.key, exc.why, source) from None
    log_dir_path = config.log.flight_log_dir if log_dir else ""
    if log_dir_path and (why := directory_error(log_dir_path)):
        raise cfg.ConfigError("log.flight_log_dir", why, source)
