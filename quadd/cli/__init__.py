"""The ``quadd`` command line, loaded lazily so that it starts at once.

:data:`COMMANDS` is the static table of the subcommands: name → the module that implements it
and the one-line help that ``quadd --help`` lists. **Adding a subcommand is one line in that
table** (and its module in this package, with a ``register(subparsers)`` function that adds the
parser of that name); ``tests/test_cli_lazy.py`` fails when a module here is missing from the
table, so none is forgotten.

Parsing runs in two passes. The first knows only the global options and the table (each
subcommand a placeholder that takes its arguments unparsed), which is all ``quadd --version``,
``quadd --help`` and a mistyped command need: no subcommand module, no numpy, no structlog is
imported. The second imports the one module chosen, lets it register its parser and parses the
whole command line again, so ``quadd sim --help`` and every error message are that
subcommand's own.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

import quadd

TYPE_CHECKING = False  # not typing's: importing typing would cost the start-up a module
if TYPE_CHECKING:
    from quadd.config import Config

EXIT_CONFIG = 2


class Command:
    """One subcommand: where it lives and what ``quadd --help`` says about it.

    Attributes:
        module: the module implementing it (imported only when the command is chosen).
        help: the one-line help of the ``quadd --help`` listing.
        logs: False when the command never logs, so structlog is not even imported (its
            import would cost ``quadd config check`` a start-up for nothing).
    """

    __slots__ = ("help", "logs", "module")

    def __init__(self, module: str, help: str, logs: bool = True) -> None:
        self.module = module
        self.help = help
        self.logs = logs


class _Formatter(argparse.HelpFormatter):
    """argparse's help formatter, the terminal width found as ``shutil.get_terminal_size``
    finds it but without importing shutil: argparse builds a formatter for every
    ``add_argument``, so the default one would import shutil (and the compression modules it
    pulls in) into ``quadd --version``."""

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 24,
                 width: int | None = None) -> None:
        super().__init__(prog, indent_increment, max_help_position,
                         width if width is not None else _columns() - 2)


def _columns() -> int:
    """The terminal's width in columns: ``$COLUMNS``, else stdout's terminal, else 80."""
    try:
        return int(os.environ["COLUMNS"])
    except (KeyError, ValueError):
        pass
    try:
        return os.get_terminal_size(sys.__stdout__.fileno()).columns if sys.__stdout__ else 80
    except (AttributeError, ValueError, OSError):  # not a terminal, or a stream without a fd
        return 80


class _Version(argparse.Action):
    """``--version``: print and exit without formatting (argparse's own action would import
    textwrap to wrap one line)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        sys.stdout.write(f"quadd {quadd.__version__}\n")
        parser.exit()


#: The subcommands in the order ``quadd --help`` lists them.
COMMANDS: dict[str, Command] = {
    "run": Command("quadd.cli.run", "run the vehicle daemon"),
    "sim": Command("quadd.cli.sim", "fly a simulated scenario (default: the paper's §5)"),
    "ground": Command("quadd.cli.ground", "off-board MCL peer with the user's web view"),
    "goto": Command("quadd.cli.goto", "send a go-to goal (map frame) and wait for the vehicle"),
    "listen": Command("quadd.cli.listen", "print live telemetry values"),
    "log": Command("quadd.cli.log", "inspect or export a flight log"),
    "replay": Command("quadd.cli.replay", "re-run the estimators on a flight log and compare"),
    "odom": Command("quadd.cli.odom",
                    "scan-matching odometry over a laser log → TUM trajectory", logs=False),
    "map": Command("quadd.cli.map", "occupancy maps (map_server YAML + PGM)"),
    "localize": Command("quadd.cli.localize",
                        "global localization (MCL) over a laser log → TUM"),
    "emulate": Command("quadd.cli.emulate",
                       "run one device emulator (pty, or TCP for the Hokuyo)"),
    "keygen": Command("quadd.cli.keygen", "write a new HMAC key file for the inbound channel",
                      logs=False),
    "bench": Command("quadd.cli.bench", "run a benchmark by hand (medians, with a baseline)"),
    "config": Command("quadd.cli.config_cmd", "validate and show the configuration",
                      logs=False),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser.

    Args:
        command: None → the first pass: the global options and every subcommand of
            :data:`COMMANDS` as a placeholder (its one-line help, its arguments left unparsed);
            a name → the second pass: that subcommand's real parser (its module imported).
    """
    parser = argparse.ArgumentParser(
        prog="quadd", formatter_class=_Formatter,
        description="Onboard flight daemon of a small indoor quadrotor "
        "(Grzonka, Grisetti, Burgard 2008).",
    )
    parser.add_argument("--version", action=_Version, nargs=0,
                        help="show the version and exit")
    parser.add_argument("--log-format", choices=("auto", "console", "json"), default=None,
                        help="log format (default: the config's log.format, auto)")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"),
                        default=None, help="log level (default: the config's log.level)")
    # (prog given: argparse would build a help formatter to compute it, importing shutil)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", prog="quadd")
    if command is None:
        for name, cmd in COMMANDS.items():
            sub.add_parser(name, help=cmd.help, add_help=False)
    else:
        importlib.import_module(COMMANDS[command].module).register(sub)
    return parser


#: One BLAS thread per process, set before numpy loads (the subcommands import it): a flight
#: daemon on 2 cores must not have OpenBLAS worker threads starve the 50 Hz loop (the matrices
#: here are small, so threads only add wake-ups and contention with the loop's core).
#: A user's own setting wins.
SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``quadd`` console script; returns the exit status."""
    for var in SINGLE_THREAD_ENV:
        os.environ.setdefault(var, "1")
    argv = list(sys.argv[1:] if argv is None else argv)
    first = build_parser()
    known, rest = first.parse_known_args(argv)
    if known.command is None:
        if rest:
            first.error(f"unrecognized arguments: {' '.join(rest)}")
        first.print_help()
        return 0
    args = build_parser(known.command).parse_args(argv)
    if COMMANDS[known.command].logs:
        from quadd.logsetup import configure

        configure(level=args.log_level or "info", fmt=args.log_format or "auto")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        # a ConfigError can only come from a loaded quadd.config.schema: no import for this
        schema = sys.modules.get("quadd.config.schema")
        if schema is None or not isinstance(exc, schema.ConfigError):
            raise
        print(f"config error: {exc.line()}", file=sys.stderr)
        return EXIT_CONFIG


def reconfigure_logging(args: argparse.Namespace, config: Config) -> None:
    """Apply the config's log settings unless the command line overrides them."""
    from quadd.logsetup import configure

    configure(level=args.log_level or config.log.level, fmt=args.log_format or config.log.format)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
