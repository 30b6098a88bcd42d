"""Laser-only odometry with PyPI small_gicp, as a user would script it: the baseline of
``bench/odom_speed.py`` (whole command) and ``bench/matcher_eval.py`` (accuracy).

    .venv/bin/python bench/gicp_odom.py LOG --out TRAJ.tum

Reads the CARMEN log with quadd's reader (the same parsing work as ``quadd odom``), turns each
scan into level points (beams at the log's max range or beyond 40 m dropped, as ``quadd odom``
does), aligns each scan to the previous one with ``small_gicp.align`` from the previous
increment (constant velocity per scan), and writes the trajectory in TUM format (quadd's writer).

The configuration — point-to-point ICP on the 2-D points (z = 0), 5 cm downsampling, 2 m
correspondence distance, 100 iterations, one thread — was the most accurate of the eleven
tried on the intel, seattle and aces logs (GICP and point-to-plane ICP on scans stacked at
z = −5, 0, +5 cm, 0.05–0.1 m downsampling, 0.5–5 m correspondence distance).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

MAX_RANGE_M = 40.0
MIN_RANGE_M = 0.06


def level_points(ranges_m: np.ndarray, angles_rad: np.ndarray, max_range_m: float
                 ) -> np.ndarray:
    """(N, 2) points [m] of the beams with a return: in (MIN_RANGE_M, min(40 m, max − 1 cm))."""
    ok = (ranges_m > MIN_RANGE_M) & (ranges_m < min(MAX_RANGE_M, max_range_m - 0.01))
    r, a = ranges_m[ok], angles_rad[ok]
    return np.column_stack((r * np.cos(a), r * np.sin(a)))


def gicp_odometry(points: list[np.ndarray]) -> np.ndarray:
    """(N, 3) poses (x, y, yaw) of the scans, the first at the origin."""
    import small_gicp

    poses = np.zeros((len(points), 3))
    pose, last, prev = np.eye(4), np.eye(4), None
    for i, p in enumerate(points):
        cur = np.column_stack((p, np.zeros(p.shape[0])))
        if prev is not None and cur.shape[0] >= 3 and prev.shape[0] >= 3:
            res = small_gicp.align(prev, cur, last, registration_type="ICP",
                                   downsampling_resolution=0.05, max_correspondence_distance=2.0,
                                   num_threads=1, max_iterations=100)
            last = np.asarray(res.T_target_source)
            pose = pose @ last
        prev = cur
        poses[i] = (pose[0, 3], pose[1, 3], math.atan2(pose[1, 0], pose[0, 0]))
    return poses


def main() -> int:
    from quadd.datasets.carmen import read_scans
    from quadd.datasets.tum import write_tum

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    scans = list(read_scans(args.log))
    poses = gicp_odometry([level_points(s.ranges_m, s.angles_rad, s.max_range_m)
                           for s in scans])
    with open(args.out, "w", encoding="ascii") as f:
        write_tum(f, [s.stamp_s for s in scans], poses)
    print(f"{len(scans)} scans → {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
