"""``quadd bench scanmatch`` — per-scan time and error of projection + scan matching (eq. 1–3).

In one run, on the same scans:

1. synthetic rooms with 682-beam (URG-04LX, 240°) and 1081-beam (UTM-30LX, 270°) scans: time of
   the projection alone and of projection + scan matching per scan;
2. real scan pairs — the fr079 corrected CARMEN log (360 beams, with reference poses) and the
   BreezySLAM URG-04LX log exp1 (682 beams, no poses): our matcher and PyPI ``small-gicp``
   (GICP, each 2-D scan stacked at z = −5, 0, +5 cm, tight convergence, one thread, the same
   constant-velocity initial guess), per-scan time and relative pose error against the log's
   poses over 1 and 10 scans.

Prints a Markdown table (medians, p95). ``small-gicp`` is the ``bench`` extra; without it the
comparison rows are skipped with a message.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from quadd.benchmarks.gicp_odom import gicp_odometry as _gicp_run
from quadd.benchmarks.timing import median_ms, p95_ms, time_calls
from quadd.cli._args import count, positive_int
from quadd.config.estimation import EstimationConfig, ProjectionConfig
from quadd.datasets.carmen import CarmenScan, read_breezyslam, read_scans, urg04lx_angles_rad
from quadd.datasets.tum import relative_pose_error
from quadd.estimation.projection import Projector, make_projector
from quadd.estimation.scanmatch import make_scan_matcher

RPE_DELTAS = (1, 10)
UTM_BEAMS = 1081  # UTM-30LX: 270° in 0.25° steps


def _data_dir() -> Path:
    env = os.environ.get("QUADD_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def cast_segments(segs: np.ndarray, pose: tuple[float, float, float], angles: np.ndarray,
          max_range_m: float) -> np.ndarray:
    """Exact 2-D ray casting against segments (x0, y0, x1, y1); 0 where nothing is hit."""
    x, y, th = pose
    d = np.stack((np.cos(angles + th), np.sin(angles + th)), axis=1)
    a, e = segs[:, :2], segs[:, 2:] - segs[:, :2]
    ao = a - np.array([x, y])
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ao[None, :, 0] * e[None, :, 1] - ao[None, :, 1] * e[None, :, 0]) / den
        u = (ao[None, :, 0] * d[:, None, 1] - ao[None, :, 1] * d[:, None, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.where(t < max_range_m, t, 0.0)


def _room() -> np.ndarray:
    segs = [(-4, -2.5, 4, -2.5), (4, -2.5, 4, 2.5), (4, 2.5, -4, 2.5), (-4, 2.5, -4, -2.5),
            (1.0, 0.5, 1.4, 0.5), (1.4, 0.5, 1.4, 0.9), (1.4, 0.9, 1.0, 0.9), (1.0, 0.9, 1.0, 0.5),
            (-3.0, -2.5, -3.0, -1.8), (-3.0, -1.8, -2.2, -1.8), (2.5, 2.5, 3.2, 1.6)]
    return np.array(segs, dtype=np.float64)


def _synthetic(n_beams: int, n_scans: int, cfg: EstimationConfig) -> dict[str, float]:
    rng = np.random.default_rng(1)
    if n_beams == 682:
        angles = urg04lx_angles_rad()
        proj = make_projector(cfg.projection)
        max_r = 5.6
    else:
        angles = np.linspace(-0.75 * math.pi, 0.75 * math.pi, n_beams)
        proj = Projector(ProjectionConfig().imu_to_laser, (0.0,) * 6, None, 0.06, 30.0)
        max_r = 30.0
    segs = _room()
    scans = []
    for k in range(n_scans):
        pose = (0.02 * k * math.cos(0.05 * k), 0.01 * k, 0.03 * k)
        r = cast_segments(segs, pose, angles, max_r) + rng.normal(0, 0.005, angles.shape)
        if proj.mirror_beams is not None:  # the mirror beams see a floor 1 m below
            r[proj.mirror_beams[0]:proj.mirror_beams[1] + 1] = 1.0
        scans.append(r)
    roll, pitch = 0.02, -0.01
    t_proj = time_calls(lambda: proj.project(scans[0], angles, roll, pitch), repeat=200)
    matcher = make_scan_matcher(cfg.scanmatch)
    t_all = []
    for k, r in enumerate(scans):
        t0 = time.perf_counter()
        pr = proj.project(r, angles, roll, pitch)
        matcher.match(pr.points_m, 0.1 * k)
        t_all.append(time.perf_counter() - t0)
    return {"proj_ms": median_ms(t_proj), "all_ms": median_ms(t_all[1:]),
            "all_p95_ms": p95_ms(t_all[1:])}


def _real(name: str, scans: list[CarmenScan], cfg: EstimationConfig, gicp: bool,
          max_range_m: float) -> list[str]:
    proj = Projector((0.0,) * 6, (0.0,) * 6, None, cfg.projection.min_range_m, max_range_m)
    matcher = make_scan_matcher(cfg.scanmatch)
    points, ours_s, poses = [], [], np.zeros((len(scans), 3))
    for i, s in enumerate(scans):
        t0 = time.perf_counter()
        pr = proj.project(s.ranges_m, s.angles_rad, 0.0, 0.0, 0.0, s.max_range_m - 0.01)
        res = matcher.match(pr.points_m, s.stamp_s)
        if res is not None:
            ours_s.append(time.perf_counter() - t0)
        poses[i] = matcher.pose
        points.append(pr.points_m)
    ref = np.array([s.pose for s in scans]) if scans[0].pose is not None else None
    n_beams = scans[0].ranges_m.shape[0]
    rows = [_row(f"{name} ({n_beams} beams, {len(scans)} scans)", "quadd", ours_s, poses, ref)]
    if gicp:
        g_poses, g_s = _gicp_run(points)
        rows.append(_row("", "small_gicp GICP", g_s, g_poses, ref))
    return rows


def _row(label: str, who: str, secs: list[float], poses: np.ndarray,
         ref: np.ndarray | None) -> str:
    errs = []
    for d in RPE_DELTAS:
        if ref is None:
            errs.append("—")
            continue
        e = relative_pose_error(poses, ref, d)
        errs.append(f"{100 * e.trans_per_m:.2f} % / {math.degrees(e.rot_per_scan_rad):.3f}°")
    return (f"| {label} | {who} | {median_ms(secs):.2f} | {p95_ms(secs):.2f} | "
            + " | ".join(errs) + " |")


def _emit(line: str = "") -> None:
    """One line of the report (a benchmark is run by hand: its output is the result)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("scanmatch", help="projection + scan matching vs small_gicp")
    p.add_argument("--scans", type=count, default=0, help="real scans per log (0: all)")
    p.add_argument("--synthetic-scans", type=positive_int, default=200)
    p.add_argument("--no-gicp", action="store_true", help="skip the small_gicp comparison")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    cfg = EstimationConfig()
    gicp = not args.no_gicp
    if gicp:
        try:
            import small_gicp  # noqa: F401
        except ImportError:
            _emit("small_gicp is not installed (pip install 'quadd[bench]'); "
                  "comparison skipped")
            gicp = False
    _emit("| scans | projection median [ms] | projection + match median [ms] | p95 [ms] |")
    _emit("|---|---|---|---|")
    for n in (682, UTM_BEAMS):
        r = _synthetic(n, args.synthetic_scans, cfg)
        _emit(f"| synthetic room, {n} beams | {r['proj_ms']:.3f} | {r['all_ms']:.2f} | "
              f"{r['all_p95_ms']:.2f} |")
    _emit()
    _emit("| real log | matcher | median [ms/scan] | p95 [ms] | "
          + " | ".join(f"RPE over {d} scan(s) (trans/dist, rot/scan)" for d in RPE_DELTAS)
          + " |")
    _emit("|---|---|---|---|" + "---|" * len(RPE_DELTAS))
    data = _data_dir()
    logs = [("fr079 corrected", data / "fr079/freiburg-079-corrected.log.gz", read_scans, 40.0),
            ("breezyslam exp1 URG-04LX", data / "breezyslam-urg04lx/exp1.dat", read_breezyslam,
             5.6)]
    for name, path, reader, max_r in logs:
        if not path.exists():
            _emit(f"| {name} | missing: {path} |")
            continue
        scans = list(reader(path))
        if args.scans > 0:
            scans = scans[:args.scans]
        for row in _real(name, scans, cfg, gicp, max_r):
            _emit(row)
    return 0
