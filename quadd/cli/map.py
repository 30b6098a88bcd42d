"""``quadd map build LOG --out MAP.yaml`` — an occupancy map from a log with known poses.

The corrected CARMEN logs carry the SLAM-corrected pose of every scan; mapping with those
poses gives a map that real data can be localized against (``quadd localize``).
"""

from __future__ import annotations

import argparse
import sys

from quadd.cli._bagopts import add_bag_options
from quadd.datasets.carmen import LogFormatError
from quadd.datasets.rosbag import read_laser_log
from quadd.estimation.mcl.mapbuild import ScanWithPose, build_map, select_keyframes, write_map


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map", help="occupancy maps (map_server YAML + PGM)")
    msub = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    b = msub.add_parser("build", help="build a map from a log with known poses")
    b.add_argument("log", metavar="LOG", help="CARMEN log with poses (.log or .log.gz), or ROS "
                   "1/2 bag with --poses-topic")
    b.add_argument("--out", required=True, metavar="MAP.yaml", help="YAML to write (+ .pgm)")
    b.add_argument("--resolution", type=float, default=0.05, help="cell size [m] (0.05)")
    b.add_argument("--max-range-m", type=float, default=30.0,
                   help="longer beams are not used [m] (30)")
    add_bag_options(b)
    b.set_defaults(func=_build)


def _build(args: argparse.Namespace) -> int:
    if not args.resolution > 0 or not args.max_range_m > 0:
        print("quadd map build: --resolution and --max-range-m must be > 0", file=sys.stderr)
        return 2
    try:
        scans = [ScanWithPose(s.ranges_m, s.angles_rad, s.pose, s.max_range_m)
                 for s in read_laser_log(args.log, None, args.topic, args.poses_topic)
                 if s.pose is not None]
    except (OSError, LogFormatError) as exc:
        print(f"quadd map build: {exc}", file=sys.stderr)
        return 1
    if not scans:
        print(f"quadd map build: {args.log}: no scan with a pose", file=sys.stderr)
        return 1
    keys = select_keyframes(scans)
    try:
        grid = build_map(keys, args.resolution, args.max_range_m)
        pgm = write_map(grid, args.out)
    except ValueError as exc:
        print(f"quadd map build: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"quadd map build: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    h, w = grid.shape
    print(f"{len(scans)} scans ({len(keys)} keyframes) → {args.out} + {pgm.name}: "
          f"{w} × {h} cells of {args.resolution} m, origin {grid.origin[:2]}")
    return 0
