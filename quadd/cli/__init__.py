"""The ``quadd`` command line.

Each subcommand is one module of this package with a ``register(subparsers)`` function (and an
``ORDER`` number for the help listing); a subcommand that is not built yet has no module and so
does not exist — there are no stubs.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from collections.abc import Sequence

import quadd
from quadd.config import ConfigError
from quadd.logsetup import configure

EXIT_CONFIG = 2


def _subcommand_modules() -> list:
    mods = []
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(mod, "register"):
            mods.append(mod)
    return sorted(mods, key=lambda m: (getattr(m, "ORDER", 100), m.__name__))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="quadd",
        description="Onboard flight daemon of a small indoor quadrotor "
        "(Grzonka, Grisetti, Burgard 2008).",
    )
    parser.add_argument("--version", action="version", version=f"quadd {quadd.__version__}")
    parser.add_argument("--log-format", choices=("auto", "console", "json"), default=None,
                        help="log format (default: the config's log.format, auto)")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"),
                        default=None, help="log level (default: the config's log.level)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _subcommand_modules():
        mod.register(sub)
    return parser


#: One BLAS thread per process, set before numpy loads (the subcommands import it): a flight
#: daemon on 2 cores must not have OpenBLAS worker threads starve the 50 Hz loop (a
#: 10000×3 · 3×60 product measured 7.5 ms threaded vs 0.19 ms single-threaded under load).
#: A user's own setting wins.
SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``quadd`` console script; returns the exit status."""
    for var in SINGLE_THREAD_ENV:
        os.environ.setdefault(var, "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    configure(level=args.log_level or "info", fmt=args.log_format or "auto")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"config error: {exc.line()}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 130


def reconfigure_logging(args: argparse.Namespace, config) -> None:
    """Apply the config's log settings unless the command line overrides them."""
    configure(level=args.log_level or config.log.level, fmt=args.log_format or config.log.format)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
