"""``quadd replay FLIGHTLOG`` — re-run the estimators on a flight log, compare bit for bit.

The recorded sensor messages go through the estimators again in their recorded order (see
:mod:`quadd.estimation.replay`); the replayed ``laser.planar``, ``laser.floor``,
``state.odometry`` and ``state.height`` are compared with the recorded ones. Exit status 0 when
every compared message is bit-identical, 1 otherwise (or when nothing could be compared).
"""

from __future__ import annotations

import argparse
import sys

from quadd import config as cfg_mod
from quadd.estimation.replay import replay
from quadd.link.flightlog import FlightLogError, ReadStats, read_config, read_messages


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="re-run the estimators on a flight log and compare")
    p.add_argument("flightlog", metavar="FLIGHTLOG", help="flight log (.qlog)")
    p.add_argument("--config", "-c", default=None,
                   help="TOML configuration (default: the log's own first-record config)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        if args.config:
            config = cfg_mod.load(args.config)
        else:
            try:
                config = cfg_mod.from_table(read_config(args.flightlog))
            except FlightLogError as exc:  # no log, or its first record is damaged
                raise FlightLogError(f"{exc}; give the flight's configuration with --config "
                                     "(quadd sim keeps it as config.toml in the run "
                                     "directory)") from None
        stats = ReadStats()
        report = replay(read_messages(args.flightlog, stats), config.estimation)
    except (OSError, FlightLogError) as exc:
        print(f"quadd replay: {exc}", file=sys.stderr)
        return 1
    print(f"{args.flightlog}: {report.scans_replayed} scans replayed"
          + (f", {report.missing_scans} planar scans without their laser.scan"
             if report.missing_scans else ""))
    print(f"{'topic':<16} {'compared':>9} {'identical':>9} {'max |diff|':>12} {'unmatched':>9}")
    for t, c in report.topics.items():
        print(f"{t:<16} {c.compared:>9} {c.identical:>9} {c.max_abs_diff:>12.3g} "
              f"{c.unmatched:>9}" + (f"  first: {c.first_difference}" if c.first_difference
                                      else ""))
    if stats.bad_records or stats.crc_errors or stats.corrupt_bytes or stats.unreadable_bytes:
        print(f"(log version {stats.version}: {stats.bad_records} bad records, "
              f"{stats.crc_errors} frames failing their CRC-32, {stats.corrupt_bytes} corrupt "
              f"bytes skipped, {stats.unreadable_bytes} unreadable bytes at the tail)")
    print("bit-identical" if report.ok else "NOT identical")
    return 0 if report.ok else 1
