"""``quadd odom LOG --out TRAJ`` — scan-matching odometry (eq. 1–3) over a real laser log.

Runs projection and the scan matcher on the scans only (no wheel odometry, level attitude: a
ground robot's log has no IMU) and writes the trajectory in TUM format with the log's own time
stamps. With reference poses in the log (the corrected CARMEN logs), prints the relative pose
error against them.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from quadd import config as cfg_mod
from quadd.cli._args import count, output_error, positive_float
from quadd.cli._bagopts import add_bag_options
from quadd.cli._scanlog import read_log_scans
from quadd.config.estimation import EstimationConfig
from quadd.datasets.carmen import CarmenScan, log_reference
from quadd.datasets.tum import relative_pose_error, write_tum
from quadd.estimation.projection import Projector
from quadd.estimation.scanmatch import make_scan_matcher

# SICK logs mark "no return" with 50–81.91 m readings; real indoor endpoints are nearer.
DEFAULT_MAX_RANGE_M = 40.0
# Show a progress bar on stderr for logs longer than this many scans.
PROGRESS_MIN_SCANS = 200
# Scans projected and preprocessed together: enough to spread the array operations' fixed
# cost, few enough that their arrays stay in the cache.
FEATURE_CHUNK = 32
# Drift is also reported over this many scans: the corrected logs' per-scan poses jitter.
RPE_DELTA_SCANS = 10


@dataclass
class OdometryRun:
    """Result of :func:`run_odometry`: stamps (N,), poses (N, 3) x, y, yaw in the odom frame,
    reference poses (N, 3) or None, per-scan wall time [s], degenerate and failed-match flags
    (N,) (the first scan is neither)."""

    stamps: np.ndarray
    poses: np.ndarray
    reference: np.ndarray | None
    seconds: np.ndarray
    degenerate: np.ndarray
    failed: np.ndarray


def run_odometry(scans: Sequence[CarmenScan], cfg: EstimationConfig,
                 max_range_m: float = DEFAULT_MAX_RANGE_M,
                 progress: Callable[[int, int], None] | None = None) -> OdometryRun:
    """Projection + scan matching over ``scans`` in order (the first scan defines the origin).

    The scans are projected and preprocessed ``FEATURE_CHUNK`` at a time (step 1 of the
    matcher does not depend on the poses), then matched one by one; a scan's time is its
    share of its chunk's preparation plus its match."""
    proj = Projector((0.0,) * 6, (0.0,) * 6, None, cfg.projection.min_range_m, max_range_m)
    matcher = make_scan_matcher(cfg.scanmatch)
    n = len(scans)
    stamps, poses, secs = np.empty(n), np.empty((n, 3)), np.empty(n)
    deg, failed = np.zeros(n, bool), np.zeros(n, bool)
    for lo in range(0, n, FEATURE_CHUNK):
        chunk = scans[lo:lo + FEATURE_CHUNK]
        t0 = time.perf_counter()
        # the log's max-range value means "no return": keep only beams clearly below it
        pts = [proj.project(s.ranges_m, s.angles_rad, 0.0, 0.0, 0.0,
                            s.max_range_m - 0.01).points_m for s in chunk]
        feats = matcher.features(pts, [s.stamp_s for s in chunk])
        prep = (time.perf_counter() - t0) / len(chunk)
        for i, (s, f) in enumerate(zip(chunk, feats, strict=True), start=lo):
            t0 = time.perf_counter()
            res = matcher.match_features(f)
            secs[i] = prep + time.perf_counter() - t0
            stamps[i] = s.stamp_s
            poses[i] = matcher.pose
            deg[i] = bool(res is not None and res.degenerate)
            failed[i] = bool(res is not None and res.failed)
            if progress is not None:
                progress(i + 1, n)
    ref = log_reference(scans)
    return OdometryRun(stamps, poses, ref, secs, deg, failed)


def _bar(done: int, total: int) -> None:
    if done != total and done % max(1, total // 100):
        return
    width = 40
    k = width * done // total
    sys.stderr.write(f"\r[{'#' * k}{'.' * (width - k)}] {100 * done // total:3d}% "
                     f"{done}/{total} scans")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("odom", help="scan-matching odometry over a laser log → TUM trajectory")
    p.add_argument("log", metavar="LOG", help="CARMEN log (.log or .log.gz), BreezySLAM .dat, "
                   "or ROS 1/2 bag (.bag, bag directory)")
    p.add_argument("--format", choices=("carmen", "breezyslam", "rosbag"), default=None,
                   help="log format (default: rosbag for a bag, breezyslam for .dat, else carmen)")
    p.add_argument("--out", required=True, metavar="TRAJ", help="TUM trajectory to write")
    p.add_argument("--config", "-c", default=None, help="TOML configuration ([estimation])")
    p.add_argument("--max-range-m", type=positive_float, default=DEFAULT_MAX_RANGE_M,
                   help=f"drop longer beams [m] (default {DEFAULT_MAX_RANGE_M})")
    p.add_argument("--scans", type=count, default=0, help="use only the first N scans (0: all)")
    add_bag_options(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    config = cfg_mod.load(args.config)
    why = output_error(args.out)
    if why is not None:
        print(f"quadd odom: --out {why}", file=sys.stderr)
        return 2
    scans = read_log_scans("quadd odom", args.log, args.format, args.scans, 2, args.topic,
                           args.poses_topic)
    if scans is None:
        return 1
    progress = _bar if len(scans) > PROGRESS_MIN_SCANS else None
    run = run_odometry(scans, config.estimation, args.max_range_m, progress)
    try:
        with open(args.out, "w", encoding="ascii") as f:
            write_tum(f, run.stamps, run.poses)
    except OSError as exc:
        print(f"quadd odom: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    # the median by one sort: np.median would import numpy.ma into the command's start-up
    sec = np.sort(run.seconds)
    ms = 0.5 * (sec[(sec.shape[0] - 1) // 2] + sec[sec.shape[0] // 2]) * 1e3
    print(f"{len(scans)} scans → {args.out}  (median {ms:.2f} ms/scan, "
          f"{int(run.degenerate.sum())} degenerate, {int(run.failed.sum())} failed matches)")
    if run.reference is not None:
        for delta in sorted({1, min(RPE_DELTA_SCANS, len(scans) - 1)}):
            e = relative_pose_error(run.poses, run.reference, delta)
            print(f"RPE vs the log's poses over {delta} scan(s): {100 * e.trans_per_m:.2f} % of "
                  f"distance travelled, {math.degrees(e.rot_per_scan_rad):.3f} °/scan")
    return 0
