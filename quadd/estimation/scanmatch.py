"""Eq. 3 of Grzonka et al. (2008): the most likely incremental motion between consecutive scans.

    Δx* = argmax_Δx p(s_t | Δx, s_{t−1}),  starting from a constant-velocity guess

(the paper cites Hähnel et al. 2002 for the scan matcher). Under a Gaussian beam model around the
previous scan's surfaces the likelihood's maximum is the weighted least-squares fit of point-to-
line distances, solved here coarse-to-fine:

1. **Preprocess** each scan once (it is the reference of the next match): voxel subsampling,
   surface normals from the scan-order neighbourhood, a k-d tree.
2. **Initial guess**: the previous increment scaled to this scan's dt (constant velocity), its
   yaw replaced by the IMU's yaw change when given. A *coarse yaw search* correlates the histograms
   of surface directions of both scans within ±``search_yaw_rad`` of the guess; if it proposes a
   different yaw, both hypotheses are tried briefly and the better scoring one is kept (fast yaw).
3. **Gauss-Newton refinement** of point-to-line residuals with Cauchy weights (outlier beams) and
   a correspondence gate shrinking from ``search_xy_m`` to the fine gate; a hard iteration cap.
4. **Covariance** σ²·H⁻¹ from the final normal equations; a *degenerate* match (too few points,
   too few correspondences, or an information matrix whose weakest direction carries less than
   ``degenerate_ratio`` of the strongest — a featureless corridor) is flagged, and along the weak
   direction the estimate stays at the guess (a tiny prior) instead of drifting.

Frames: points in each scan's level frame; Δx = (dx, dy, dyaw) is the pose of the current level
frame in the previous one: p_prev = R(dyaw) · p_cur + (dx, dy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from quadd.config.estimation import ScanMatchConfig
from quadd.estimation.transforms import se2_compose, wrap_angle

# Normals come from a window of ±NORMAL_HALF_WINDOW neighbours in scan order.
NORMAL_HALF_WINDOW = 2
# A window longer than this [m] spans a depth jump, not one surface: no normal.
NORMAL_MAX_SPAN_M = 0.5
# Smallest/largest eigenvalue of a window above this is not a line: no normal.
NORMAL_MAX_FLATNESS = 0.1
# Histogram resolution of the coarse yaw search [rad] (1°).
YAW_BIN_RAD = math.pi / 180
# Yaw hypotheses closer than this to the guess are not tried separately (2°).
YAW_ALT_MIN_RAD = math.radians(2.0)
# Gauss-Newton iterations spent per yaw hypothesis when two compete.
HYPOTHESIS_ITERATIONS = 4
# Converged when an update is smaller than this [m] and [rad].
CONVERGED_M = 1e-4
CONVERGED_RAD = 1e-5
# Cauchy kernel scale [m] of the point-to-line residual: beams farther off weigh little.
CAUCHY_C_M = 0.05
# Prior weight towards the guess, relative to the information matrix trace: keeps a corridor's
# unconstrained axis at the guess without biasing constrained directions measurably.
PRIOR_RELATIVE = 1e-6
# Variance given to an increment the match could not determine at all [m², rad²].
UNKNOWN_VARIANCE = 1.0


@dataclass(frozen=True, slots=True)
class ScanFeatures:
    """A preprocessed scan: points (N, 2) [m], unit normals (N, 2) (NaN = none), tree of the
    points that have a normal (the reference role) with their indices."""

    points: np.ndarray
    normals: np.ndarray
    ref_points: np.ndarray
    ref_normals: np.ndarray
    tree: cKDTree | None
    stamp_s: float


@dataclass(frozen=True, slots=True)
class MatchResult:
    """One increment: see :class:`quadd.msg.state.Odometry` for the fields."""

    dx_m: float
    dy_m: float
    dyaw_rad: float
    covariance: np.ndarray
    degenerate: bool
    n_points: int
    iterations: int
    score: float
    pose: tuple[float, float, float]


def _normals(p: np.ndarray) -> np.ndarray:
    """(N, 2) unit normals of ordered points from a sliding-window PCA (NaN where none)."""
    n = p.shape[0]
    w = 2 * NORMAL_HALF_WINDOW + 1
    out = np.full((n, 2), np.nan)
    if n < w:
        return out
    win = np.lib.stride_tricks.sliding_window_view(p, w, axis=0)  # (n-w+1, 2, w)
    mean = win.mean(axis=2)
    d = win - mean[:, :, None]
    sxx = (d[:, 0] ** 2).mean(axis=1)
    syy = (d[:, 1] ** 2).mean(axis=1)
    sxy = (d[:, 0] * d[:, 1]).mean(axis=1)
    # Closed-form eigen-decomposition of the 2×2 scatter matrix.
    tr = sxx + syy
    disc = np.sqrt(np.maximum(((sxx - syy) * 0.5) ** 2 + sxy ** 2, 0.0))
    lmax, lmin = tr * 0.5 + disc, tr * 0.5 - disc
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # direction of the major axis
    nx, ny = -np.sin(theta), np.cos(theta)
    span = np.hypot(win[:, 0, -1] - win[:, 0, 0], win[:, 1, -1] - win[:, 1, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = (span < NORMAL_MAX_SPAN_M) & (lmin <= NORMAL_MAX_FLATNESS * lmax) & (lmax > 0)
    core = np.stack((nx, ny), axis=1)
    core[~ok] = np.nan
    out[NORMAL_HALF_WINDOW:n - NORMAL_HALF_WINDOW] = core
    return out


def preprocess(points_m: np.ndarray, stamp_s: float, voxel_m: float,
               max_points: int) -> ScanFeatures:
    """Normals on the ordered scan, then voxel subsampling (scan order kept) and a k-d tree."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    nrm = _normals(p)
    if p.shape[0]:
        keys = np.floor(p / voxel_m).astype(np.int64)
        _, first = np.unique(keys, axis=0, return_index=True)
        keep = np.sort(first)
        if keep.shape[0] > max_points:  # even stride keeps the coverage of the scan
            keep = keep[np.linspace(0, keep.shape[0] - 1, max_points).astype(np.int64)]
        p, nrm = p[keep], nrm[keep]
    has = np.isfinite(nrm[:, 0])
    ref_p, ref_n = p[has], nrm[has]
    tree = cKDTree(ref_p) if ref_p.shape[0] else None
    return ScanFeatures(p, nrm, ref_p, ref_n, tree, stamp_s)


def _direction_histogram(normals: np.ndarray) -> np.ndarray:
    ang = np.arctan2(normals[:, 1], normals[:, 0])
    ang = ang[np.isfinite(ang)] % math.pi  # a line's direction is defined modulo π
    nb = round(math.pi / YAW_BIN_RAD)
    h = np.bincount((ang / YAW_BIN_RAD).astype(np.int64) % nb, minlength=nb).astype(np.float64)
    # Smooth by one bin each side so a 1° misalignment still correlates.
    return h + 0.5 * (np.roll(h, 1) + np.roll(h, -1))


def coarse_yaw(ref: ScanFeatures, cur: ScanFeatures, guess_rad: float,
               window_rad: float) -> float:
    """The yaw within guess ± window that best aligns the scans' surface directions [rad]."""
    hr, hc = _direction_histogram(ref.ref_normals), _direction_histogram(cur.ref_normals)
    nb = hr.shape[0]
    # c[s] = Σ_k hr[k] · hc[k − s]: current directions rotated by s bins onto the reference.
    corr = np.fft.irfft(np.fft.rfft(hr) * np.conj(np.fft.rfft(hc)), n=nb)
    lo = math.floor((guess_rad - window_rad) / YAW_BIN_RAD)
    hi = math.ceil((guess_rad + window_rad) / YAW_BIN_RAD)
    shifts = np.arange(lo, hi + 1)
    best = shifts[int(np.argmax(corr[shifts % nb]))]
    return float(best * YAW_BIN_RAD)


class ScanMatcher:
    """Incremental scan matcher with a constant-velocity model (keeps the previous scan).

    Args:
        max_iterations: hard cap on Gauss-Newton iterations per match.
        search_xy_m: initial correspondence gate [m] (how far the guess may be off).
        search_yaw_rad: half-width of the coarse yaw search [rad].
        max_points: points kept per scan after voxel subsampling.
        min_points: fewer points (or correspondences) → degenerate.
        voxel_m: voxel size of the subsampling [m].
        fine_gate_m: final correspondence gate [m].
        degenerate_ratio: weakest/strongest information below this → degenerate.
        min_score: fraction of points with a correspondence below this → degenerate.
    """

    def __init__(self, max_iterations: int, search_xy_m: float, search_yaw_rad: float,
                 max_points: int, min_points: int, voxel_m: float = 0.05,
                 fine_gate_m: float = 0.15, degenerate_ratio: float = 0.02,
                 min_score: float = 0.3) -> None:
        self.max_iterations = max_iterations
        self.search_xy_m = search_xy_m
        self.search_yaw_rad = search_yaw_rad
        self.max_points = max_points
        self.min_points = min_points
        self.voxel_m = voxel_m
        self.fine_gate_m = min(fine_gate_m, search_xy_m)
        self.degenerate_ratio = degenerate_ratio
        self.min_score = min_score
        self.reset()

    def reset(self) -> None:
        """Forget the reference scan, the velocity and the pose."""
        self.pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._ref: ScanFeatures | None = None
        self._last_delta = np.zeros(3)
        self._last_dt: float | None = None

    # -- the algorithm ---------------------------------------------------------------------------
    def match(self, points_m: np.ndarray, stamp_s: float,
              yaw_change_rad: float | None = None) -> MatchResult | None:
        """Match a projected scan ((N, 2) level-frame points [m]) against the previous one.

        ``yaw_change_rad``: the IMU's yaw change since the previous scan, if known. Returns None
        for the first scan (it only becomes the reference); the pose is then (0, 0, 0).
        """
        cur = preprocess(points_m, stamp_s, self.voxel_m, self.max_points)
        ref, self._ref = self._ref, cur
        if ref is None:
            return None
        dt = stamp_s - ref.stamp_s
        guess = self._guess(dt, yaw_change_rad)
        x, iters, score, h, sigma2, n_corr = self._solve(ref, cur, guess)
        degenerate, cov = self._covariance(h, sigma2, n_corr, cur, score)
        if n_corr < 3:
            x = guess
        delta = np.array([x[0], x[1], wrap_angle(x[2])])
        self._last_delta, self._last_dt = delta, dt if dt > 0 else None
        self.pose = se2_compose(self.pose, (float(delta[0]), float(delta[1]), float(delta[2])))
        return MatchResult(float(delta[0]), float(delta[1]), float(delta[2]), cov, degenerate,
                           int(cur.points.shape[0]), iters, score, self.pose)

    def _guess(self, dt: float, yaw_change_rad: float | None) -> np.ndarray:
        g = self._last_delta.copy()
        if self._last_dt and dt > 0:
            g *= min(dt / self._last_dt, 3.0)  # same velocity; cap a long gap's extrapolation
        if yaw_change_rad is not None:
            g[2] = yaw_change_rad
        return g

    def _solve(self, ref: ScanFeatures, cur: ScanFeatures, guess: np.ndarray):
        if ref.tree is None or cur.points.shape[0] < 3:
            return guess, 0, 0.0, np.zeros((3, 3)), 0.0, 0
        x0 = guess.copy()
        alt = coarse_yaw(ref, cur, float(guess[2]), self.search_yaw_rad)
        used = 0
        if abs(wrap_angle(alt - guess[2])) > YAW_ALT_MIN_RAD:
            # Two yaw hypotheses: give each a few iterations and keep the better score.
            xa, ia, sa, *_ = self._gauss_newton(ref, cur, guess, guess, HYPOTHESIS_ITERATIONS)
            gb = np.array([guess[0], guess[1], alt])
            xb, ib, sb, *_ = self._gauss_newton(ref, cur, gb, gb, HYPOTHESIS_ITERATIONS)
            used = ia + ib
            x0 = xb if sb > sa else xa
        budget = max(1, self.max_iterations - used)
        x, it, score, h, sigma2, n_corr = self._gauss_newton(ref, cur, x0, guess, budget,
                                                             shrink_from=used > 0)
        return x, min(used + it, self.max_iterations), score, h, sigma2, n_corr

    def _gauss_newton(self, ref: ScanFeatures, cur: ScanFeatures, x0: np.ndarray,
                      prior: np.ndarray, iterations: int, shrink_from: bool = False):
        """Point-to-line GN; returns (x, iterations, score, H, σ², correspondences)."""
        x = x0.astype(np.float64).copy()
        p = cur.points
        n_pts = p.shape[0]
        gate = self.search_xy_m * (0.5 if shrink_from else 1.0)
        h = np.zeros((3, 3))
        sigma2, n_corr, score, it = 0.0, 0, 0.0, 0
        for it in range(1, iterations + 1):  # noqa: B007 - `it` is reported
            c, s = math.cos(x[2]), math.sin(x[2])
            q = p @ np.array([[c, s], [-s, c]]) + x[:2]  # R·p + t, row-vector form
            dist, idx = ref.tree.query(q, distance_upper_bound=gate, workers=1)
            ok = np.isfinite(dist)
            n_corr = int(ok.sum())
            score = n_corr / n_pts if n_pts else 0.0
            if n_corr < 3:
                break
            qo, nrm = q[ok], ref.ref_normals[idx[ok]]
            r = np.einsum("ij,ij->i", nrm, qo - ref.ref_points[idx[ok]])
            # d(R p)/dθ = perp(R p − t) = (−(q−t)_y, (q−t)_x)
            rel = qo - x[:2]
            jth = nrm[:, 0] * -rel[:, 1] + nrm[:, 1] * rel[:, 0]
            jac = np.column_stack((nrm, jth))
            w = 1.0 / (1.0 + (r / CAUCHY_C_M) ** 2)  # Cauchy (IRLS) weights
            jw = jac * w[:, None]
            h = jac.T @ jw
            grad = jw.T @ r
            sigma2 = float((w * r * r).sum() / max(n_corr - 3, 1))
            lam = PRIOR_RELATIVE * max(float(np.trace(h)), 1e-12)
            step = np.linalg.solve(h + lam * np.eye(3), -grad - lam * (x - prior))
            x += step
            gate = max(self.fine_gate_m, gate * 0.5)
            if abs(step[0]) + abs(step[1]) < CONVERGED_M and abs(step[2]) < CONVERGED_RAD \
                    and gate <= self.fine_gate_m:
                break
        return x, it, score, h, sigma2, n_corr

    def _covariance(self, h: np.ndarray, sigma2: float, n_corr: int, cur: ScanFeatures,
                    score: float) -> tuple[bool, np.ndarray]:
        n = cur.points.shape[0]
        if n_corr < 3 or not np.all(np.isfinite(h)):
            return True, np.eye(3) * UNKNOWN_VARIANCE
        # Compare directions in common units: rotation scaled by the RMS point radius.
        rho = max(float(np.sqrt((cur.points ** 2).sum(axis=1).mean())), 1e-3)
        scale = np.array([1.0, 1.0, 1.0 / rho])
        evals, evecs = np.linalg.eigh(h * np.outer(scale, scale))
        ratio = evals[0] / evals[-1] if evals[-1] > 0 else 0.0
        degenerate = (n < self.min_points or n_corr < self.min_points
                      or ratio < self.degenerate_ratio or score < self.min_score)
        floor = max(evals[-1], 1e-12) * 1e-9
        inv = (evecs / np.maximum(evals, floor)) @ evecs.T
        cov = np.minimum(sigma2, 1.0) * inv * np.outer(scale, scale)
        cov = np.clip(cov, -UNKNOWN_VARIANCE * 1e3, UNKNOWN_VARIANCE * 1e3)
        return degenerate, 0.5 * (cov + cov.T)


def make_scan_matcher(cfg: ScanMatchConfig) -> ScanMatcher:
    """The scan matcher of ``[estimation.scanmatch]``."""
    return ScanMatcher(cfg.max_iterations, cfg.search_xy_m, cfg.search_yaw_rad, cfg.max_points,
                       cfg.min_points, cfg.voxel_m, cfg.fine_gate_m, cfg.degenerate_ratio,
                       cfg.min_score)
