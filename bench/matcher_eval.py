"""Consecutive-scan accuracy of quadd's scan matcher and PyPI small_gicp on every shared log.

    .venv/bin/python bench/matcher_eval.py [--logs NAME ...] [--no-gicp] [--scans N]

For each CARMEN log with poses under $QUADD_DATA (the corrected logs, radish-corrected-logs/
included): both matchers over the same projected scans (laser only, level, beams at the log's
max range dropped), then per consecutive pair and per 10-apart pair the relative error against
the log's poses: median and mean translation error [m], median rotation error [°], and the
failure rate (pairs off by more than 0.3 m or 5°). One configuration (the defaults) for all.

small_gicp: bench/gicp_odom.py's configuration (point-to-point ICP, the previous increment as
the initial guess) on the same points.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from gicp_odom import gicp_odometry

from quadd.config.estimation import EstimationConfig
from quadd.datasets.carmen import CarmenScan, read_scans
from quadd.datasets.tum import increment_errors, relative_pose_error
from quadd.estimation.projection import Projector
from quadd.estimation.scanmatch import make_scan_matcher

MAX_RANGE_M = 40.0
FAIL_M = 0.3
FAIL_RAD = math.radians(5.0)


def shared_logs(data: Path) -> list[Path]:
    """Every corrected CARMEN log under ``data``, sorted by name."""
    return sorted(p for p in data.rglob("*.log.gz") if "corrected" in p.name)


def project_all(scans: list[CarmenScan]) -> list[np.ndarray]:
    """(N_i, 2) level-frame points [m] of every scan, as ``quadd odom`` projects them."""
    cfg = EstimationConfig()
    proj = Projector((0.0,) * 6, (0.0,) * 6, None, cfg.projection.min_range_m, MAX_RANGE_M)
    return [proj.project(s.ranges_m, s.angles_rad, 0.0, 0.0, 0.0,
                         s.max_range_m - 0.01).points_m for s in scans]


def run_quadd(points: list[np.ndarray], stamps: np.ndarray
              ) -> tuple[np.ndarray, float, int, int]:
    """(poses (N, 3), seconds per scan, failed matches flagged, wide searches run)."""
    matcher = make_scan_matcher(EstimationConfig().scanmatch)
    poses = np.zeros((len(points), 3))
    flagged = searched = 0
    t0 = time.perf_counter()
    for i, p in enumerate(points):
        res = matcher.match(p, float(stamps[i]))
        if res is not None:
            flagged += res.failed
            searched += res.searched
        poses[i] = matcher.pose
    return poses, (time.perf_counter() - t0) / len(points), flagged, searched


def run_gicp(points: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """(poses (N, 3), seconds per scan) of bench/gicp_odom.py's small_gicp odometry."""
    t0 = time.perf_counter()
    poses = gicp_odometry(points)
    return poses, (time.perf_counter() - t0) / len(points)


def stats(poses: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    te, re, _ = increment_errors(poses, ref, 1)
    out = {"med_m": float(np.median(te)), "mean_m": float(np.mean(te)),
           "med_deg": math.degrees(float(np.median(re))),
           "fail": float(np.mean((te > FAIL_M) | (re > FAIL_RAD)))}
    te10, _, _ = increment_errors(poses, ref, 10)
    out["med10_m"] = float(np.median(te10))
    out["rpe10"] = 100 * relative_pose_error(poses, ref, 10).trans_per_m
    return out


def fmt(s: dict[str, float]) -> str:
    return (f"{s['med_m']:.3f} | {s['mean_m']:.3f} | {s['med_deg']:.2f} | "
            f"{100 * s['fail']:.1f} % | {s['med10_m']:.3f} | {s['rpe10']:.2f} %")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="*", default=None, help="log name substrings to keep")
    ap.add_argument("--no-gicp", action="store_true")
    ap.add_argument("--scans", type=int, default=0, help="first N scans per log (0: all)")
    args = ap.parse_args()
    data = Path(os.environ.get("QUADD_DATA", "/work/shared/data"))
    print("| log | scans | matcher | median [m] | mean [m] | median [°] | fail | "
          "10-apart median [m] | RPE/10 | s/scan |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in shared_logs(data):
        if args.logs and not any(k in path.name for k in args.logs):
            continue
        scans = list(read_scans(path))
        if args.scans > 0:
            scans = scans[:args.scans]
        ref = np.array([s.pose for s in scans])
        stamps = np.array([s.stamp_s for s in scans])
        points = project_all(scans)
        name = path.name.replace("-corrected.log.gz", "")
        poses, sec, flagged, searched = run_quadd(points, stamps)
        print(f"| {name} | {len(scans)} | quadd ({searched} searched, {flagged} failed) | "
              f"{fmt(stats(poses, ref))} "
              f"| {1e3 * sec:.1f} ms |", flush=True)
        if not args.no_gicp:
            g, gsec = run_gicp(points)
            print(f"| | | small_gicp | {fmt(stats(g, ref))} | {1e3 * gsec:.1f} ms |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
