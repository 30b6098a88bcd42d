"""``quadd map build LOG --out MAP.yaml`` — an occupancy map from a log with known poses.

The corrected CARMEN logs carry the SLAM-corrected pose of every scan; mapping with those
poses gives a map that real data can be localized against (``quadd localize``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from quadd.cli._args import output_error, positive_float
from quadd.cli._bagopts import add_bag_options
from quadd.cli._scanlog import read_log_scans
from quadd.estimation.mcl.mapbuild import ScanWithPose, build_map, select_keyframes, write_map

#: The largest map built [cells]: the builder holds a few 8-byte counters per cell (a
#: 500 m × 500 m area at 5 cm; the largest shared log needs a third of it).
MAX_MAP_CELLS = 100_000_000


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("map", help="occupancy maps (map_server YAML + PGM)")
    msub = p.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    b = msub.add_parser("build", help="build a map from a log with known poses")
    b.add_argument("log", metavar="LOG", help="CARMEN log with poses (.log or .log.gz), or ROS "
                   "1/2 bag with --poses-topic")
    b.add_argument("--out", required=True, metavar="MAP.yaml", help="YAML to write (+ .pgm)")
    b.add_argument("--resolution", type=positive_float, default=0.05, help="cell size [m] (0.05)")
    b.add_argument("--max-range-m", type=positive_float, default=30.0,
                   help="longer beams are not used [m] (30)")
    add_bag_options(b)
    b.set_defaults(func=_build)


def _build(args: argparse.Namespace) -> int:
    pgm_out = Path(args.out).with_suffix(".pgm")
    why = output_error(args.out) or output_error(pgm_out)
    if Path(args.out) == pgm_out:
        why = f"{args.out}: the YAML's name (its image is written beside it as {pgm_out.name})"
    if why is not None:
        print(f"quadd map build: --out {why}", file=sys.stderr)
        return 2
    read = read_log_scans("quadd map build", args.log, None, 0, 0, args.topic,
                          args.poses_topic)
    if read is None:
        return 1
    scans = [ScanWithPose(s.ranges_m, s.angles_rad, s.pose, s.max_range_m)
             for s in read if s.pose is not None]
    if not scans:
        print(f"quadd map build: {args.log}: no scan with a pose", file=sys.stderr)
        return 1
    keys = select_keyframes(scans)
    cells = _cells_bound(keys, args.resolution, args.max_range_m)
    if not cells <= MAX_MAP_CELLS:
        print(f"quadd map build: {args.log}: the poses span up to {cells:.3g} cells of "
              f"{args.resolution} m (at most {MAX_MAP_CELLS:.0e}): a coarser --resolution, "
              "or check the log's poses", file=sys.stderr)
        return 1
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


def _cells_bound(scans: list[ScanWithPose], resolution_m: float, max_range_m: float) -> float:
    """An upper bound of the map's cell count: the poses' bounding box grown by the longest
    beam used, at ``resolution_m`` (a float: a wild pose gives an astronomical count)."""
    xs = [s.pose[0] for s in scans]
    ys = [s.pose[1] for s in scans]
    reach = 2 * min(max_range_m, max(s.max_range_m for s in scans))
    return math.prod((max(v) - min(v) + reach) / resolution_m for v in (xs, ys))
