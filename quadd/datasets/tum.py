"""TUM trajectories (``t x y z qx qy qz qw``) and the relative pose error of planar odometry.

The TUM format (Sturm et al., IROS 2012; read by evo and most SLAM tools) is one pose per line:
the time stamp [s], the position [m] and the orientation as a unit quaternion (x, y, z, w).
Planar poses (x, y, yaw) are written with z = 0 and a rotation about z.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from quadd.estimation.transforms import se2_between, yaw_of_quaternion

TUM_FIELDS = 8


def tum_line(stamp_s: float, x: float, y: float, yaw: float) -> str:
    """One TUM line for a planar pose (z = 0, rotation ``yaw`` [rad] about z)."""
    return (f"{stamp_s:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 "
            f"{math.sin(yaw / 2):.9f} {math.cos(yaw / 2):.9f}\n")


def write_tum(f: TextIO, stamps: Sequence[float] | np.ndarray, poses: np.ndarray) -> None:
    """Write (N, 3) planar poses (x, y, yaw) with their stamps to the open text file ``f``."""
    for t, (x, y, th) in zip(stamps, np.asarray(poses), strict=True):
        f.write(tum_line(float(t), float(x), float(y), float(th)))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,), planar poses (N, 3) as x, y, yaw) of a TUM file; blank and ``#`` lines
    skipped.

    Raises:
        ValueError: a line that is not ASCII or not 8 finite numbers (file and line named).
        OSError: the file cannot be read.
    """
    stamps, poses = [], []
    for no, raw in enumerate(Path(path).read_bytes().splitlines(), 1):
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}:{no}: not a TUM pose line (byte "
                             f"{raw[exc.start]:#04x} is not ASCII)") from None
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tok = line.split()
        try:
            if len(tok) != TUM_FIELDS:
                raise ValueError(f"{len(tok)} fields")
            t, x, y, _z, qx, qy, qz, qw = vals = [float(v) for v in tok]
            if not all(math.isfinite(v) for v in vals):
                raise ValueError("a value is not finite")
        except ValueError as exc:
            raise ValueError(f"{path}:{no}: not a TUM pose line ({exc})") from None
        stamps.append(t)
        poses.append((x, y, yaw_of_quaternion(qx, qy, qz, qw)))
    return np.array(stamps), np.array(poses).reshape(-1, 3)


@dataclass(frozen=True, slots=True)
class RelativePoseError:
    """Error of consecutive increments against a reference (same stamps, same order).

    Attributes:
        trans_per_m: Σ‖translation error‖ / Σ‖reference translation‖ (metres of error per
            metre travelled).
        rot_per_scan_rad: mean |rotation error| per increment [rad].
        trans_rmse_m: RMS translation error per increment [m].
        rot_rmse_rad: RMS rotation error per increment [rad].
        pairs: increments compared; travelled_m: Σ reference increment lengths [m].
    """

    trans_per_m: float
    rot_per_scan_rad: float
    trans_rmse_m: float
    rot_rmse_rad: float
    pairs: int
    travelled_m: float


def increment_errors(est: np.ndarray, ref: np.ndarray, delta: int = 1
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per increment i → i+delta: (translation error [m], rotation error [rad], reference
    length [m])."""
    est, ref = np.asarray(est, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 3:
        raise ValueError(f"need two (N, 3) pose arrays, got {est.shape} and {ref.shape}")
    if delta < 1:
        raise ValueError(f"delta must be ≥ 1, got {delta}")
    te, re, tl = [], [], []
    for i in range(est.shape[0] - delta):
        de = se2_between(tuple(est[i]), tuple(est[i + delta]))
        dr = se2_between(tuple(ref[i]), tuple(ref[i + delta]))
        err = se2_between(dr, de)
        te.append(math.hypot(err[0], err[1]))
        re.append(abs(err[2]))
        tl.append(math.hypot(dr[0], dr[1]))
    return np.array(te), np.array(re), np.array(tl)


def relative_pose_error(est: np.ndarray, ref: np.ndarray, delta: int = 1) -> RelativePoseError:
    """RPE of (N, 3) estimated against (N, 3) reference planar poses over increments of
    ``delta`` scans (see the class; rotation is reported per scan, i.e. divided by ``delta``).

    A corrected log's per-scan reference poses carry centimetre jitter, so ``delta`` = 1 mostly
    measures the reference; a longer ``delta`` measures the odometry's drift.

    Raises:
        ValueError: shapes differ, ``delta`` < 1, or fewer than ``delta`` + 1 poses.
    """
    te, re, tl = increment_errors(est, ref, delta)
    if te.size == 0:
        raise ValueError(f"need at least {delta + 1} poses")
    travelled = float(tl.sum())
    return RelativePoseError(float(te.sum() / travelled) if travelled > 0 else math.inf,
                             float(re.mean() / delta), float(np.sqrt((te ** 2).mean())),
                             float(np.sqrt((re ** 2).mean())), int(te.size), travelled)
