"""small_gicp laser-only odometry, as the baseline of ``quadd bench scanmatch`` and ``corpus``.

:func:`gicp_odometry` matches each scan against the previous one with PyPI ``small-gicp``
(GICP; each 2-D scan stacked at z = −5, 0, +5 cm, tight convergence, one thread) from the
constant-velocity guess (the previous increment).

``python -m quadd.benchmarks.gicp_odom LOG OUT.tum [--format carmen|breezyslam|rosbag]`` does what
``quadd odom LOG --out OUT.tum`` does with small_gicp as the matcher: read the log (the same
reader), keep the same beams (level projection, from ``estimation.projection.min_range_m`` to
below 40 m and below the log's "no return" value), match, write the TUM trajectory. The corpus
benchmark runs it as a subprocess so that its whole-command time (interpreter start-up,
parsing, matching, writing) is measured like ``quadd odom``'s; it imports numpy, small_gicp
and the log reader only, as a user's script would.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from quadd.cli._args import count
from quadd.cli._scanlog import warn_skipped
from quadd.datasets.carmen import SkippedLines
from quadd.datasets.rosbag import read_laser_log
from quadd.datasets.tum import write_tum

# GICP needs 3-D structure: each 2-D scan is stacked at these heights [m] (the brief's setting).
GICP_LAYERS_M = (-0.05, 0.0, 0.05)
# "Tight convergence" for small_gicp: far below the errors being measured.
GICP_EPS_RAD = 1e-5
GICP_EPS_M = 1e-5
GICP_MAX_ITERATIONS = 50
#: ``quadd odom``'s default range cut [m] and ``estimation.projection.min_range_m`` [m].
MAX_RANGE_M = 40.0
MIN_RANGE_M = 0.06


def gicp_odometry(points: list[np.ndarray]) -> tuple[np.ndarray, list[float]]:
    """((N, 3) poses x, y, yaw of the N (M_i, 2) scans, the first at the origin; wall time
    [s] of each of the N − 1 matches)."""
    import small_gicp  # lazily: a benchmark extra

    poses = np.zeros((len(points), 3))
    secs: list[float] = []
    pose = np.eye(4)
    last = np.eye(4)
    prev = None
    for i, p in enumerate(points):
        t0 = time.perf_counter()
        cur = np.vstack([np.column_stack((p, np.full(p.shape[0], z))) for z in GICP_LAYERS_M])
        if prev is not None:
            res = small_gicp.align(prev, cur, last, registration_type="GICP",
                                   downsampling_resolution=0.05, max_correspondence_distance=0.5,
                                   num_threads=1, max_iterations=GICP_MAX_ITERATIONS,
                                   rotation_epsilon=GICP_EPS_RAD, translation_epsilon=GICP_EPS_M)
            last = np.asarray(res.T_target_source)
            pose = pose @ last
            secs.append(time.perf_counter() - t0)
        prev = cur
        poses[i] = (pose[0, 3], pose[1, 3], math.atan2(pose[1, 0], pose[0, 0]))
    return poses, secs


def level_points(ranges_m: np.ndarray, angles_rad: np.ndarray, device_max_m: float
                 ) -> np.ndarray:
    """(M, 2) endpoints [m] in the laser frame of the valid beams of a level planar scan."""
    hi = min(MAX_RANGE_M, device_max_m - 0.01)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(ranges_m) & (ranges_m > 0) & (ranges_m >= MIN_RANGE_M) & (ranges_m < hi)
    r, a = ranges_m[ok], angles_rad[ok]
    return np.column_stack((r * np.cos(a), r * np.sin(a)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quadd.benchmarks.gicp_odom")
    p.add_argument("log", help="CARMEN log (.log or .log.gz) or BreezySLAM .dat")
    p.add_argument("out", help="TUM trajectory to write")
    p.add_argument("--format", choices=("carmen", "breezyslam", "rosbag"), default=None,
                   help="log format (default: from the file name, as `quadd odom`)")
    p.add_argument("--scans", type=count, default=0, help="first N scans only (0: all)")
    args = p.parse_args(argv)
    skipped = SkippedLines()  # read as `quadd odom` reads: the same scans
    scans = list(read_laser_log(args.log, args.format, skipped=skipped))
    warn_skipped("gicp_odom", args.log, skipped)
    if args.scans > 0:
        scans = scans[:args.scans]
    if len(scans) < 2:
        p.error(f"{args.log}: fewer than 2 scans (format {args.format or 'from the name'})")
    points = [level_points(s.ranges_m, s.angles_rad, s.max_range_m) for s in scans]
    poses, _ = gicp_odometry(points)
    with open(args.out, "w", encoding="ascii") as f:
        write_tum(f, [s.stamp_s for s in scans], poses)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
