"""``quadd localize LOG --map MAP.yaml --out TRAJ`` — global localization over a laser log.

Laser-only odometry (projection at level attitude + the scan matcher, as ``quadd odom``) feeds
:class:`~quadd.estimation.mcl.onboard.OnboardLocalizer` — the same code as on board — from a
uniform start. Writes the map-frame trajectory in TUM format (scans before the first estimate
are left out). With reference poses in the log (the corrected CARMEN logs) and a map in the
log's frame (``quadd map build`` of the same log), prints the error against them.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from quadd import config as cfg_mod
from quadd.cli._bagopts import add_bag_options
from quadd.cli._scanlog import read_log_scans
from quadd.config.estimation import EstimationConfig
from quadd.datasets.carmen import CarmenScan
from quadd.datasets.tum import write_tum
from quadd.estimation.mcl.onboard import OnboardLocalizer
from quadd.estimation.projection import Projector
from quadd.estimation.scanmatch import make_scan_matcher
from quadd.gridmap import GridMap, MapError, load_map
from quadd.msg.state import Odometry, PlanarScan, Pose

#: SICK logs mark "no return" with 50–81.91 m readings; real indoor endpoints are nearer.
DEFAULT_MAX_RANGE_M = 40.0
#: Increment covariance used when the matcher has none (the first scan) [m², m², rad²].
FIRST_COV = (1e-4, 1e-4, 1e-4)
#: A converged pose farther than this from the reference is a confident wrong pose (issue 8's
#: "whenever the error is above 0.5 m, the reported covariance says so").
CONFIDENT_WRONG_M = 0.5


@dataclass
class LocalizeRun:
    """Result of :func:`localize_scans`: per-scan stamps (N,), map-frame poses (N, 3) (NaN
    before the first estimate), converged flags (N,), σ_xy (N,) [m], reference (N, 3) or None."""

    stamps: np.ndarray
    poses: np.ndarray
    converged: np.ndarray
    std_xy_m: np.ndarray
    reference: np.ndarray | None


def localize_scans(scans: Sequence[CarmenScan], grid: GridMap, cfg: EstimationConfig,
                   max_range_m: float = DEFAULT_MAX_RANGE_M,
                   progress: Callable[[int, int], None] | None = None) -> LocalizeRun:
    """Scan matching + MCL over ``scans`` in order (uniform start)."""
    proj = Projector((0.0,) * 6, (0.0,) * 6, None, cfg.projection.min_range_m, max_range_m)
    matcher = make_scan_matcher(cfg.scanmatch)
    loc = OnboardLocalizer(cfg.mcl, grid, source="ground")
    n = len(scans)
    poses = np.full((n, 3), np.nan)
    conv = np.zeros(n, dtype=bool)
    std = np.full(n, np.nan)
    for i, s in enumerate(scans):
        pr = proj.project(s.ranges_m, s.angles_rad, 0.0, 0.0, 0.0, s.max_range_m - 0.01)
        res = matcher.match(pr.points_m, s.stamp_s)
        px, py, pyaw = matcher.pose
        if res is None:
            inc, cov, deg, npts, it, score = (0.0, 0.0, 0.0), np.diag(FIRST_COV), False, 0, 0, 0.0
        else:
            inc = (res.dx_m, res.dy_m, res.dyaw_rad)
            cov, deg, npts, it, score = (res.covariance, res.degenerate, res.n_points,
                                         res.iterations, res.score)
        odom = Odometry(stamp=s.stamp_s, seq=i, x_m=px, y_m=py, yaw_rad=pyaw, dx_m=inc[0],
                        dy_m=inc[1], dyaw_rad=inc[2], covariance=cov, degenerate=deg,
                        n_points=npts, iterations=it, score=score, scan_seq=i)
        planar = PlanarScan(stamp=s.stamp_s, seq=i, points_m=pr.points_m, scan_seq=i)
        for topic, msg in loc.update(odom, planar):
            if topic == "state.pose" and isinstance(msg, Pose):
                poses[i] = (msg.x_m, msg.y_m, msg.yaw_rad)
                conv[i] = msg.converged
                std[i] = math.sqrt(max(np.linalg.eigvalsh(msg.covariance[:2, :2])))
        if progress is not None:
            progress(i + 1, n)
    ref = None
    if n and all(s.pose is not None for s in scans):
        ref = np.array([s.pose for s in scans], dtype=np.float64)
    return LocalizeRun(np.array([s.stamp_s for s in scans]), poses, conv, std, ref)


def errors(run: LocalizeRun) -> tuple[np.ndarray, np.ndarray]:
    """(position error [m], |yaw error| [rad]) per scan against the reference (NaN without)."""
    if run.reference is None:
        nan = np.full(run.poses.shape[0], np.nan)
        return nan, nan
    d = np.hypot(*(run.poses[:, :2] - run.reference[:, :2]).T)
    a = np.abs((run.poses[:, 2] - run.reference[:, 2] + math.pi) % (2 * math.pi) - math.pi)
    return d, a


def first_converged(run: LocalizeRun, tol_m: float = 0.2) -> int | None:
    """Index of the first scan from which on the filter is converged within ``tol_m`` for at
    least 10 scans, or None."""
    d, _ = errors(run)
    ok = run.converged & (d < tol_m)
    for i in range(len(ok) - 10):
        if ok[i:i + 10].all():
            return i
    return None


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("localize", help="global localization (MCL) over a laser log → TUM")
    p.add_argument("log", metavar="LOG", help="CARMEN log (.log or .log.gz) or ROS 1/2 bag")
    p.add_argument("--map", required=True, metavar="MAP.yaml", help="map_server YAML")
    p.add_argument("--out", required=True, metavar="TRAJ", help="TUM trajectory to write")
    p.add_argument("--particles", type=int, default=None, help="max particles (KLD bound)")
    p.add_argument("--seed", type=int, default=None, help="random seed")
    p.add_argument("--config", "-c", default=None, help="TOML configuration ([estimation])")
    p.add_argument("--scans", type=int, default=0, help="use only the first N scans (0: all)")
    add_bag_options(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    config = cfg_mod.load(args.config)
    mcl = config.estimation.mcl
    if args.particles is not None:
        if args.particles < 10:
            print("quadd localize: --particles must be ≥ 10", file=sys.stderr)
            return 2
        mcl = dataclasses.replace(mcl, max_particles=args.particles,
                                  min_particles=min(mcl.min_particles, args.particles))
    if args.seed is not None:
        if args.seed < 0:
            print("quadd localize: --seed must be ≥ 0", file=sys.stderr)
            return 2
        mcl = dataclasses.replace(mcl, seed=args.seed)
    est = dataclasses.replace(config.estimation, mcl=mcl)
    try:
        grid = load_map(args.map)
    except MapError as exc:
        print(f"quadd localize: {exc}", file=sys.stderr)
        return 1
    scans = read_log_scans("quadd localize", args.log, None, args.scans, 3, args.topic,
                           args.poses_topic)
    if scans is None:
        return 1
    run = localize_scans(scans, grid, est)
    have = ~np.isnan(run.poses[:, 0])
    with open(args.out, "w", encoding="ascii") as f:
        write_tum(f, run.stamps[have], run.poses[have])
    print(f"{len(scans)} scans → {args.out} ({int(have.sum())} poses, "
          f"{int(run.converged.sum())} converged)")
    k = first_converged(run)
    if run.reference is not None:
        if k is None:
            print("did not converge (within 0.2 m of the log's poses)")
            return 0
        travelled = float(np.sum(np.hypot(*np.diff(run.reference[:k + 1, :2], axis=0).T)))
        print(f"converged at scan {k} after {travelled:.2f} m of travel "
              f"({run.stamps[k] - run.stamps[0]:.1f} s)")
        for line in error_summary(run, k):
            print(line)
    return 0


def error_summary(run: LocalizeRun, k: int) -> list[str]:
    """The error lines from scan ``k`` on: over the poses the filter called converged (what
    it claims), and apart from them the scans it said it was lost on (not a claim) with their
    largest error — a wrong pose flagged unconverged is honest, a converged one beyond
    :data:`CONFIDENT_WRONG_M` is not."""
    d, a = errors(run)
    d, a, conv = d[k:], np.degrees(a[k:]), run.converged[k:]
    lines = []
    if conv.any():
        dc, ac = d[conv], a[conv]
        lines.append(f"error vs the log's poses on the {int(conv.sum())} converged poses from "
                     f"then on: position median {np.median(dc):.3f} m, p95 "
                     f"{np.percentile(dc, 95):.3f} m, max {dc.max():.3f} m; yaw median "
                     f"{np.median(ac):.2f}°, p95 {np.percentile(ac, 95):.2f}°, "
                     f"max {ac.max():.2f}°")
    wrong = int(np.sum(conv & (d > CONFIDENT_WRONG_M)))
    lost = ~conv
    lost_max = f", max error {np.nanmax(d[lost]):.2f} m" if lost.any() else ""
    lines.append(f"not converged on {int(lost.sum())} scans after that{lost_max}; converged "
                 f"but off by more than {CONFIDENT_WRONG_M} m: {wrong} scans")
    return lines
