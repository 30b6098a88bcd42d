"""``quadd localize LOG --map MAP.yaml --out TRAJ`` — global localization over a laser log.

Laser-only odometry (projection at level attitude + the scan matcher, as ``quadd odom``) feeds
:class:`~quadd.estimation.mcl.onboard.OnboardLocalizer` — the same code as on board — from a
uniform start. Writes the map-frame trajectory in TUM format (scans before the first estimate
are left out) and, next to it (``--csv``, default TRAJ with the suffix ``.csv``), one row per
pose of the TUM file: the scan's index in the log, its stamp, whether the filter called the pose
converged, the standard deviations of its covariance (σx, σy [m] in the map frame, σyaw
[rad]), the particle clusters it held at its last update (``hypotheses``), the rival places
it carried (``rivals``) and, when a look-alike place withheld the claim at that update, its
distance from the pose [m] (``lookalike_m``; empty otherwise: see
:mod:`~quadd.estimation.mcl.aliases`).

Errors are printed only against a real reference:

* ``--reference TRAJ.tum``: poses in the map's frame, matched to the scans by stamp (nearest
  within :data:`REFERENCE_TOLERANCE_S`; scans without one are not compared);
* else the log's own poses when the log is a *corrected* one — its file name says so
  (``*corrected*``, the naming of the Radish and Freiburg benchmark logs whose poses are the
  SLAM-corrected ones) — with a map in the log's frame (``quadd map build`` of the log);
* else the command says that there is no reference: a raw log's poses are wheel odometry, and
  an error against them is not an error of the localization.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadd import config as cfg_mod
from quadd.cli._args import count, output_error, particle_count
from quadd.cli._bagopts import add_bag_options
from quadd.cli._scanlog import read_log_scans
from quadd.config.estimation import EstimationConfig
from quadd.datasets.carmen import CarmenScan, is_corrected_log, log_reference
from quadd.datasets.tum import read_tum, write_tum
from quadd.estimation.mcl.onboard import OnboardLocalizer
from quadd.estimation.projection import Projector
from quadd.estimation.scanmatch import MatchResult, make_scan_matcher
from quadd.gridmap import GridMap, MapError, load_map
from quadd.msg.state import Odometry, PlanarScan, Pose

#: SICK logs mark "no return" with 50–81.91 m readings; real indoor endpoints are nearer.
DEFAULT_MAX_RANGE_M = 40.0
#: Increment covariance used when the matcher has none (the first scan) [m², m², rad²].
FIRST_COV = (1e-4, 1e-4, 1e-4)
#: A converged pose farther than this from the reference is a confident wrong pose: the
#: filter claims σ ≤ 0.3 m when it calls a pose converged.
CONFIDENT_WRONG_M = 0.5
#: A ``--reference`` pose stands for a scan when their stamps differ by at most this [s].
REFERENCE_TOLERANCE_S = 0.005
#: The longest step between consecutive scans counted as elapsed time [s].
MAX_STEP_S = 10.0
#: The per-pose CSV's columns.
CSV_HEADER = ("scan,stamp,converged,sigma_x_m,sigma_y_m,sigma_yaw_rad,hypotheses,rivals,"
              "lookalike_m")


@dataclass
class LocalizeRun:
    """Result of :func:`localize_scans`, one row per scan of the log (N):

    stamps (N,) [s]; poses (N, 3) map-frame x, y [m], yaw [rad] (NaN before the first
    estimate); converged (N,) flags; std_xy_m (N,) the largest σ of the x-y covariance [m];
    reference (N, 3) or None (NaN rows: no reference for that scan); sigmas (N, 3) σx, σy [m],
    σyaw [rad]; hypotheses (N,) particle clusters and rivals (N,) rival places at the last
    update (−1 before the first estimate); lookalike_m (N,) the distance [m] from the pose to
    the look-alike place that withheld the claim at the last update (NaN: none)."""

    stamps: np.ndarray
    poses: np.ndarray
    converged: np.ndarray
    std_xy_m: np.ndarray
    reference: np.ndarray | None
    sigmas: np.ndarray | None = None
    hypotheses: np.ndarray | None = None
    rivals: np.ndarray | None = None
    lookalike_m: np.ndarray | None = None


def _odometry_msg(i: int, s: CarmenScan, res: MatchResult | None,
                  pose: tuple[float, float, float]) -> Odometry:
    """The ``state.odometry`` message of scan ``i`` from the matcher's result (None: the
    first scan, no increment)."""
    px, py, pyaw = pose
    if res is None:
        return Odometry(stamp=s.stamp_s, seq=i, x_m=px, y_m=py, yaw_rad=pyaw, dx_m=0.0,
                        dy_m=0.0, dyaw_rad=0.0, covariance=np.diag(FIRST_COV),
                        degenerate=False, n_points=0, iterations=0, score=0.0, scan_seq=i)
    return Odometry(stamp=s.stamp_s, seq=i, x_m=px, y_m=py, yaw_rad=pyaw, dx_m=res.dx_m,
                    dy_m=res.dy_m, dyaw_rad=res.dyaw_rad, covariance=res.covariance,
                    degenerate=res.degenerate, n_points=res.n_points,
                    iterations=res.iterations, score=res.score, scan_seq=i)


def localize_scans(scans: Sequence[CarmenScan], grid: GridMap, cfg: EstimationConfig,
                   max_range_m: float = DEFAULT_MAX_RANGE_M,
                   progress: Callable[[int, int], None] | None = None,
                   reference: np.ndarray | None = None) -> LocalizeRun:
    """Scan matching + MCL over ``scans`` in order (uniform start); ``reference`` (N, 3)
    is carried into the result."""
    proj = Projector((0.0,) * 6, (0.0,) * 6, None, cfg.projection.min_range_m, max_range_m)
    matcher = make_scan_matcher(cfg.scanmatch)
    loc = OnboardLocalizer(cfg.mcl, grid, source="ground")
    n = len(scans)
    poses, sig = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    conv = np.zeros(n, dtype=bool)
    std = np.full(n, np.nan)
    hyp, riv = np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)
    alike = np.full(n, np.nan)
    for i, s in enumerate(scans):
        pr = proj.project(s.ranges_m, s.angles_rad, 0.0, 0.0, 0.0, s.max_range_m - 0.01)
        res = matcher.match(pr.points_m, s.stamp_s)
        odom = _odometry_msg(i, s, res, matcher.pose)
        planar = PlanarScan(stamp=s.stamp_s, seq=i, points_m=pr.points_m, scan_seq=i)
        for topic, msg in loc.update(odom, planar):
            if topic == "state.pose" and isinstance(msg, Pose):
                poses[i] = (msg.x_m, msg.y_m, msg.yaw_rad)
                conv[i] = msg.converged
                c = np.asarray(msg.covariance)
                std[i] = math.sqrt(max(np.linalg.eigvalsh(c[:2, :2])))
                sig[i] = np.sqrt(np.maximum(np.diag(c), 0.0))
                est = loc.estimate
                hyp[i] = est.n_clusters if est is not None else 0
                riv[i] = loc.filter.rivals.poses.shape[0]
                if loc.lookalike is not None and est is not None:
                    alike[i] = math.hypot(*(loc.lookalike.pose[:2] - est.pose[:2]))
        if progress is not None:
            progress(i + 1, n)
    return LocalizeRun(np.array([s.stamp_s for s in scans]), poses, conv, std, reference,
                       sig, hyp, riv, alike)


def match_reference(stamps: np.ndarray, ref_stamps: np.ndarray, ref_poses: np.ndarray,
                    tol_s: float = REFERENCE_TOLERANCE_S) -> np.ndarray:
    """(N, 3) the reference pose nearest in time to each of the N ``stamps``; NaN where the
    nearest is more than ``tol_s`` away."""
    out = np.full((stamps.shape[0], 3), np.nan)
    if ref_stamps.size == 0:
        return out
    order = np.argsort(ref_stamps, kind="stable")
    rs = ref_stamps[order]
    j = np.clip(np.searchsorted(rs, stamps), 1, max(rs.size - 1, 1))
    lo = np.clip(j - 1, 0, rs.size - 1)
    hi = np.clip(j, 0, rs.size - 1)
    pick = np.where(np.abs(rs[lo] - stamps) <= np.abs(rs[hi] - stamps), lo, hi)
    ok = np.abs(rs[pick] - stamps) <= tol_s
    out[ok] = ref_poses[order[pick[ok]]]
    return out


def errors(run: LocalizeRun) -> tuple[np.ndarray, np.ndarray]:
    """(position error [m], |yaw error| [rad]) per scan against the reference (NaN without)."""
    if run.reference is None:
        nan = np.full(run.poses.shape[0], np.nan)
        return nan, nan
    d = np.hypot(*(run.poses[:, :2] - run.reference[:, :2]).T)
    a = np.abs((run.poses[:, 2] - run.reference[:, 2] + math.pi) % (2 * math.pi) - math.pi)
    return d, a


def elapsed_s(stamps: np.ndarray) -> float:
    """The log's time over ``stamps`` (N,) [s]: the sum of the steps between consecutive
    scans that are in (0, :data:`MAX_STEP_S`] (a real log's clock can step back, repeat, or
    jump by an unsigned wrap-around; those steps are not time the vehicle spent)."""
    d = np.diff(np.asarray(stamps, dtype=np.float64))
    return float(np.sum(d[(d > 0) & (d <= MAX_STEP_S)]))


def first_converged(run: LocalizeRun, tol_m: float = 0.2) -> int | None:
    """Index of the first scan from which on the filter is converged within ``tol_m`` of the
    reference for at least 10 scans, or None."""
    d, _ = errors(run)
    with np.errstate(invalid="ignore"):
        ok = run.converged & (d < tol_m)
    for i in range(len(ok) - 10):
        if ok[i:i + 10].all():
            return i
    return None


def write_pose_csv(path: str | Path, run: LocalizeRun) -> int:
    """One CSV row (:data:`CSV_HEADER`) per scan with an estimate; returns the rows."""
    have = np.flatnonzero(~np.isnan(run.poses[:, 0]))
    sig = run.sigmas if run.sigmas is not None else np.full((run.poses.shape[0], 3), np.nan)
    n = run.poses.shape[0]
    hyp = run.hypotheses if run.hypotheses is not None else np.full(n, -1)
    riv = run.rivals if run.rivals is not None else np.full(n, -1)
    alike = run.lookalike_m if run.lookalike_m is not None else np.full(n, np.nan)
    with open(path, "w", encoding="ascii") as f:
        f.write(CSV_HEADER + "\n")
        for i in have:
            la = "" if np.isnan(alike[i]) else f"{alike[i]:.3f}"
            f.write(f"{i},{run.stamps[i]:.6f},{int(run.converged[i])},{sig[i, 0]:.6f},"
                    f"{sig[i, 1]:.6f},{sig[i, 2]:.6f},{hyp[i]},{riv[i]},{la}\n")
    return int(have.size)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("localize", help="global localization (MCL) over a laser log → TUM")
    p.add_argument("log", metavar="LOG", help="CARMEN log (.log or .log.gz) or ROS 1/2 bag")
    p.add_argument("--map", required=True, metavar="MAP.yaml", help="map_server YAML")
    p.add_argument("--out", required=True, metavar="TRAJ", help="TUM trajectory to write")
    p.add_argument("--csv", default=None, metavar="POSES.csv",
                   help="per-pose CSV to write (default: TRAJ with the suffix .csv)")
    p.add_argument("--reference", default=None, metavar="REF.tum",
                   help="reference trajectory in the map frame (TUM; default: the log's "
                        "poses when it is a corrected log, else none)")
    p.add_argument("--particles", type=particle_count, default=None,
                   help="max particles (KLD bound)")
    p.add_argument("--seed", type=count, default=None, help="random seed")
    p.add_argument("--config", "-c", default=None, help="TOML configuration ([estimation])")
    p.add_argument("--scans", type=count, default=0, help="use only the first N scans (0: all)")
    add_bag_options(p)
    p.set_defaults(func=_run)


def _mcl_config(args: argparse.Namespace) -> EstimationConfig:
    """The estimation config with the command line's overrides (argparse checked them)."""
    config = cfg_mod.load(args.config)
    mcl = config.estimation.mcl
    if args.particles is not None:
        mcl = dataclasses.replace(mcl, max_particles=args.particles,
                                  min_particles=min(mcl.min_particles, args.particles))
    if args.seed is not None:
        mcl = dataclasses.replace(mcl, seed=args.seed)
    return dataclasses.replace(config.estimation, mcl=mcl)


def csv_path(out: str, csv: str | None) -> Path:
    """The per-pose CSV's path: ``csv``, else ``out`` with the suffix ``.csv``."""
    if csv is not None:
        return Path(csv)
    p = Path(out)
    return p.with_suffix(".csv") if p.suffix != ".csv" else p.with_name(p.name + ".csv")


def _reference(args: argparse.Namespace, scans: Sequence[CarmenScan]
               ) -> tuple[np.ndarray | None, str] | None:
    """(reference (N, 3) or None, what it is), or None after printing why it is unreadable."""
    if args.reference is not None:
        try:
            ts, ps = read_tum(args.reference)
        except (OSError, ValueError) as exc:
            print(f"quadd localize: --reference: {exc}", file=sys.stderr)
            return None
        if ts.size == 0:
            print(f"quadd localize: --reference: {args.reference}: no pose line",
                  file=sys.stderr)
            return None
        stamps = np.array([s.stamp_s for s in scans])
        return match_reference(stamps, ts, ps), args.reference
    if is_corrected_log(args.log):
        return log_reference(scans), "the log's corrected poses"
    return None, ""


def _run(args: argparse.Namespace) -> int:
    est = _mcl_config(args)
    csv = csv_path(args.out, args.csv)
    for opt, path in (("--out", args.out), ("--csv", csv)):
        why = output_error(path)
        if why is not None:
            print(f"quadd localize: {opt} {why}", file=sys.stderr)
            return 2
    try:
        grid = load_map(args.map)
    except MapError as exc:
        print(f"quadd localize: {exc}", file=sys.stderr)
        return 1
    scans = read_log_scans("quadd localize", args.log, None, args.scans, 3, args.topic,
                           args.poses_topic)
    if scans is None:
        return 1
    ref = _reference(args, scans)
    if ref is None:
        return 1
    reference, ref_name = ref
    run = localize_scans(scans, grid, est, reference=reference)
    have = ~np.isnan(run.poses[:, 0])
    try:
        with open(args.out, "w", encoding="ascii") as f:
            write_tum(f, run.stamps[have], run.poses[have])
        write_pose_csv(csv, run)
    except OSError as exc:
        print(f"quadd localize: cannot write {exc.filename}: {exc.strerror}", file=sys.stderr)
        return 1
    print(f"{len(scans)} scans → {args.out} + {csv} ({int(have.sum())} poses, "
          f"{int(run.converged.sum())} converged)")
    if reference is None:
        print("no reference: the log is not a corrected one (its poses are no ground truth) "
              "and no --reference was given; errors not computed")
        return 0
    compared = int(np.sum(have & ~np.isnan(reference[:, 0])))
    print(f"reference: {ref_name} ({compared} poses compared)")
    k = first_converged(run)
    if k is None:
        print("did not converge within 0.2 m of the reference for 10 scans in a row")
    else:
        steps = np.diff(reference[:k + 1, :2], axis=0)
        travelled = float(np.nansum(np.hypot(steps[:, 0], steps[:, 1])))
        print(f"converged at scan {k} after {travelled:.2f} m of travel "
              f"({elapsed_s(run.stamps[:k + 1]):.1f} s)")
    for line in error_summary(run, k):
        print(line)
    return 0


def error_summary(run: LocalizeRun, k: int | None) -> list[str]:
    """The error lines: over every pose the filter called converged (what it claims, from the
    first scan on), the scans from ``k`` on (None: none) it said it was lost on (not a claim)
    with their largest error, and the confident wrong poses among all the claims — a wrong
    pose flagged unconverged is honest, a converged one beyond :data:`CONFIDENT_WRONG_M` is
    not. Scans without a reference pose are left out."""
    d, a = errors(run)
    known = ~np.isnan(d)
    conv = run.converged & known
    lines = []
    if conv.any():
        dc, ac = d[conv], np.degrees(a[conv])
        lines.append(f"error vs the reference on the {int(conv.sum())} converged poses: "
                     f"position median {np.median(dc):.3f} m, p95 "
                     f"{np.percentile(dc, 95):.3f} m, max {dc.max():.3f} m; yaw median "
                     f"{np.median(ac):.2f}°, p95 {np.percentile(ac, 95):.2f}°, "
                     f"max {ac.max():.2f}°")
    wrong = int(np.sum(d[conv] > CONFIDENT_WRONG_M))
    lost_part = ""
    if k is not None:
        lost = ~run.converged[k:] & known[k:]
        lost_max = f", max error {np.max(d[k:][lost]):.2f} m" if lost.any() else ""
        lost_part = f"not converged on {int(lost.sum())} scans after that{lost_max}; "
    lines.append(f"{lost_part}converged but off by more than {CONFIDENT_WRONG_M} m: "
                 f"{wrong} scans")
    return lines
