"""``quadd log export --format mcap|rosbag2|rosbag1``: the robotics formats (ground extras)."""

from __future__ import annotations

import argparse
import sys

from quadd.gridmap import MapError
from quadd.link.flightlog import FlightLogError, ReadStats, read_config

#: The extra each format needs, and the module it imports.
EXTRAS = {"mcap": ("foxglove", "foxglove"), "rosbag2": ("ros", "rosbags"),
          "rosbag1": ("ros", "rosbags")}


def export_robotics(args: argparse.Namespace) -> int:
    """Run ``quadd log export`` for ``args.format`` in ``EXTRAS``; prints what it wrote."""
    prog = "quadd log export"
    extra, module = EXTRAS[args.format]
    try:
        __import__(module)
    except ImportError:
        print(f"{prog}: --format {args.format} needs the {extra} extra: "
              f"pip install 'quadd[{extra}]'", file=sys.stderr)
        return 2
    from quadd.export import flight_map

    stats = ReadStats()
    try:
        grid = flight_map(read_config(args.file), args.map)
        if args.format == "mcap":
            from quadd.export.mcapfile import export_mcap

            counts = export_mcap(args.file, args.out, grid, stats)
            if args.layout:
                from quadd.export.layout import layout_path, write_layout

                write_layout(layout_path(args.out))
                print(f"layout: {layout_path(args.out)}")
        else:
            from quadd.export.ros import export_bag

            counts = export_bag(args.file, args.out, grid, args.format == "rosbag1", stats)
    except FileExistsError as exc:
        print(f"{prog}: {exc} (a bag is never overwritten)", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"{prog}: {exc.filename or args.file}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except (FlightLogError, MapError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.out}: {sum(counts.values())} messages on {len(counts)} "
          f"{'channels' if args.format == 'mcap' else 'topics'}")
    for name in sorted(counts):
        print(f"  {name:<18}{counts[name]:>7}")
    warn_skipped(prog, stats)
    return 0


def warn_skipped(prog: str, stats: ReadStats) -> None:
    """One line on stderr when a read skipped bad records or an unreadable tail."""
    if stats.bad_records or stats.crc_errors or stats.corrupt_bytes or stats.unreadable_bytes:
        print(f"{prog}: skipped {stats.bad_records} bad records, {stats.crc_errors} frames "
              f"failing their CRC-32, {stats.corrupt_bytes} corrupt bytes, "
              f"{stats.unreadable_bytes} unreadable bytes at the end", file=sys.stderr)
