"""Eq. 3 of Grzonka et al. (2008): the most likely incremental motion between consecutive scans.

    Δx* = argmax_Δx p(s_t | Δx, s_{t−1}),  starting from a constant-velocity guess

(the paper cites Hähnel et al. 2002 for the scan matcher). Under a Gaussian beam model around the
previous scan's surfaces the likelihood's maximum is the weighted least-squares fit of point-to-
line distances, solved here coarse-to-fine:

1. **Preprocess** each scan once (it is the reference of the next match): surface normals from
   the scan-order neighbourhood, voxel subsampling, the reference points sorted by bearing so a
   point is associated *projectively* (nearest of the reference points around its bearing — a
   search of a few candidates instead of a k-d tree).
2. **Initial guess**: the previous increment scaled to this scan's dt (constant velocity), its
   yaw replaced by the IMU's yaw change when given (the worker gives the gyro's integral
   between the scan stamps). If that yaw change comes with a variance it is also a
   *measurement*: a yaw prior weighted σ²_residual / σ²_gyro in the normal equations, so the
   fused increment weighs scan and gyro by their information. A *coarse yaw search* correlates
   the histograms of surface directions of both scans within ±``search_yaw_rad`` of the guess;
   if it proposes a different yaw, both hypotheses are tried briefly and the better scoring one
   is kept (fast yaw).
3. **Gauss-Newton refinement** of point-to-line residuals with Cauchy weights (outlier beams) and
   a correspondence gate halving from ``search_xy_m`` to ``fine_gate_m``; a hard iteration cap
   over all hypotheses.
4. **Covariance** σ²·H⁻¹ from the final normal equations; a *degenerate* match (too few points,
   too few correspondences, or an information matrix whose weakest direction carries less than
   ``degenerate_ratio`` of the strongest — a featureless corridor) is flagged, and along the weak
   direction the estimate stays at the guess (a tiny prior) instead of drifting.

Frames: points in each scan's level frame; Δx = (dx, dy, dyaw) is the pose of the current level
frame in the previous one: p_prev = R(dyaw) · p_cur + (dx, dy).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np

from quadd.config.estimation import ScanMatchConfig
from quadd.estimation.transforms import se2_compose, wrap_angle

# Normals come from a window of ±h neighbours in scan order, h the first of these whose window
# spans NORMAL_MIN_SPAN_M (a point beside the sensor has neighbours millimetres apart).
NORMAL_HALF_WINDOWS = (2, 3, 4, 6, 8, 11, 16, 22, 32)
# A window whose end points are this far apart [m] is long enough for a normal under 1 cm of
# noise (sim Yujin corridor: per-scan x error 17 → 11 mm; fr079 RPE unchanged at 0.05 m).
NORMAL_MIN_SPAN_M = 0.05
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
CONVERGED_M = 3e-4
CONVERGED_RAD = 3e-5
# Cauchy kernel scale [m] of the point-to-line residual: beams farther off weigh little.
CAUCHY_C_M = 0.05
# Prior weight towards the guess, relative to the information matrix trace: keeps a corridor's
# unconstrained axis at the guess without biasing constrained directions measurably.
PRIOR_RELATIVE = 1e-6
# Residual variance floor [m²] for weighing a yaw measurement: (5 mm)², below any real laser's
# noise, so a noise-free synthetic scan does not make the measurement vanish.
SIGMA2_FLOOR_M2 = 0.005 ** 2
# Variance given to an increment the match could not determine at all [m², rad²].
UNKNOWN_VARIANCE = 1.0


@dataclass(frozen=True, slots=True)
class ScanFeatures:
    """A preprocessed scan.

    Attributes:
        points: (N, 2) subsampled points [m] (the source role).
        ref_points, ref_normals: (M, 2) the points that have a surface normal and their unit
            normals, sorted by bearing from the scan origin (the reference role).
        ref_bearing: (M,) their bearings [rad], ascending (projective association).
        histogram: smoothed histogram of surface directions (coarse yaw search).
        stamp_s: the scan's stamp [s].
    """

    points: np.ndarray
    ref_points: np.ndarray
    ref_normals: np.ndarray
    ref_bearing: np.ndarray
    histogram: np.ndarray
    stamp_s: float
    # contiguous components of points / ref_points / ref_normals for the inner loop
    px: np.ndarray
    py: np.ndarray
    rx: np.ndarray
    ry: np.ndarray
    rnx: np.ndarray
    rny: np.ndarray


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


def _normals(p: np.ndarray, min_span_m: float) -> np.ndarray:
    """(N, 2) unit normals of ordered points from a sliding-window PCA (NaN where none).

    Each point's window is the narrowest of ``NORMAL_HALF_WINDOWS`` whose end points are at
    least ``min_span_m`` [m] apart (the widest if none is): a fixed count of neighbours spans a
    few millimetres on a wall beside the sensor, where 1 cm of range noise makes the normal's
    direction random — and a random normal's x component poses as information along a
    corridor (the Yujin corridor: σ_x 3 mm claimed, 17 mm per-scan error)."""
    n = p.shape[0]
    out = np.full((n, 2), np.nan)
    hs = [h for h in NORMAL_HALF_WINDOWS if 2 * h + 1 <= n]
    if not hs:
        return out
    # span[k, i]: distance between the ends of point i's window of half-width hs[k]
    span = np.full((len(hs), n), np.nan)
    for k, h in enumerate(hs):
        span[k, h:n - h] = np.hypot(*(p[2 * h:] - p[:n - 2 * h]).T)
    wide = np.nan_to_num(span, nan=-1.0) >= min_span_m
    avail = np.isfinite(span)
    # the first window wide enough, else the widest available
    k_first = np.where(wide.any(axis=0), np.argmax(wide, axis=0),
                       avail.sum(axis=0) - 1)
    valid = avail.any(axis=0)
    k_first = np.maximum(k_first, 0)
    h = np.asarray(hs)[k_first]
    i = np.arange(n)
    lo, hi = np.clip(i - h, 0, n), np.clip(i + h + 1, 0, n)
    # Window sums from cumulative sums of coordinates relative to the scan's mean (exact
    # enough: |p − mean| ≤ a few metres, windows of ≤ 2·32 + 1 points).
    q = p - p.mean(axis=0)
    x, y = q[:, 0], q[:, 1]
    w = (hi - lo).astype(np.float64)
    w[w == 0] = 1.0
    mx, my = _window_sum(lo, hi, x) / w, _window_sum(lo, hi, y) / w
    cxx = _window_sum(lo, hi, x * x) / w - mx * mx
    cyy = _window_sum(lo, hi, y * y) / w - my * my
    cxy = _window_sum(lo, hi, x * y) / w - mx * my
    # Closed-form eigen-decomposition of the 2×2 scatter matrix.
    tr = cxx + cyy
    disc = np.sqrt(np.maximum(((cxx - cyy) * 0.5) ** 2 + cxy ** 2, 0.0))
    lmax, lmin = tr * 0.5 + disc, tr * 0.5 - disc
    theta = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # direction of the major axis
    sp = span[k_first, i]
    ok = valid & (sp < NORMAL_MAX_SPAN_M) & (lmin <= NORMAL_MAX_FLATNESS * lmax) & (lmax > 0)
    out[ok, 0] = -np.sin(theta[ok])
    out[ok, 1] = np.cos(theta[ok])
    return out


def _window_sum(lo: np.ndarray, hi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Σ v[lo[i]:hi[i]] for every i, from one cumulative sum."""
    c = np.concatenate(([0.0], np.cumsum(v)))
    return c[hi] - c[lo]


def _direction_histogram(normals: np.ndarray) -> np.ndarray:
    ang = np.arctan2(normals[:, 1], normals[:, 0]) % math.pi  # a line's direction is mod π
    nb = round(math.pi / YAW_BIN_RAD)
    h = np.bincount((ang / YAW_BIN_RAD).astype(np.int64) % nb, minlength=nb).astype(np.float64)
    # Smooth by one bin each side (circularly) so a 1° misalignment still correlates.
    return h + 0.5 * (np.concatenate((h[-1:], h[:-1])) + np.concatenate((h[1:], h[:1])))


# Voxel keys are packed into one int64: x and y cell indices offset into [0, 2**31).
_KEY_OFFSET = 1 << 30


def preprocess(points_m: np.ndarray, stamp_s: float, voxel_m: float,
               max_points: int, normal_span_m: float = NORMAL_MIN_SPAN_M) -> ScanFeatures:
    """Normals on the ordered scan (windows spanning ``normal_span_m`` [m]), then voxel
    subsampling (scan order kept) and the bearing-sorted reference."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    nrm = _normals(p, normal_span_m)
    if p.shape[0]:
        cells = np.floor(p / voxel_m).astype(np.int64) + _KEY_OFFSET
        _, first = np.unique((cells[:, 0] << 31) | cells[:, 1], return_index=True)
        keep = np.sort(first)
        if keep.shape[0] > max_points:  # even stride keeps the coverage of the scan
            keep = keep[np.linspace(0, keep.shape[0] - 1, max_points).astype(np.int64)]
        p, nrm = p[keep], nrm[keep]
    has = np.isfinite(nrm[:, 0])
    ref_p, ref_n = p[has], nrm[has]
    bearing = np.arctan2(ref_p[:, 1], ref_p[:, 0])
    order = np.argsort(bearing, kind="stable")
    ref_p, ref_n = ref_p[order], ref_n[order]
    c = np.ascontiguousarray
    return ScanFeatures(p, ref_p, ref_n, bearing[order], _direction_histogram(ref_n), stamp_s,
                        c(p[:, 0]), c(p[:, 1]), c(ref_p[:, 0]), c(ref_p[:, 1]), c(ref_n[:, 0]),
                        c(ref_n[:, 1]))


# Reference candidates around the bearing of a query point (projective association).
_CANDIDATES = np.arange(-2, 2)


def coarse_yaw(ref: ScanFeatures, cur: ScanFeatures, guess_rad: float,
               window_rad: float) -> float:
    """The yaw within guess ± window that best aligns the scans' surface directions [rad]."""
    hr, hc = ref.histogram, cur.histogram
    nb = hr.shape[0]
    # c[s] = Σ_k hr[k] · hc[k − s]: current directions rotated by s bins onto the reference.
    corr = np.fft.irfft(np.fft.rfft(hr) * np.conj(np.fft.rfft(hc)), n=nb)
    lo = math.floor((guess_rad - window_rad) / YAW_BIN_RAD)
    hi = math.ceil((guess_rad + window_rad) / YAW_BIN_RAD)
    shifts = np.arange(lo, hi + 1)
    best = shifts[int(np.argmax(corr[shifts % nb]))]
    return float(best * YAW_BIN_RAD)


class ScanMatcher:
    """Incremental scan matcher with a constant-velocity prior (keeps the previous scan).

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
        accel_sigma_mps2: 1 σ of the vehicle's acceleration [m/s²] per axis: the constant-
            velocity guess of (dx, dy) is a measurement with the previous increment's covariance
            plus (σ_a·dt²)² [m²] (0: a guess only, no prior term).
        normal_span_m: a surface normal's window spans at least this [m] where it can.
    """

    def __init__(self, max_iterations: int, search_xy_m: float, search_yaw_rad: float,
                 max_points: int, min_points: int, voxel_m: float = 0.05,
                 fine_gate_m: float = 0.15, degenerate_ratio: float = 0.02,
                 min_score: float = 0.3, accel_sigma_mps2: float = 0.0,
                 normal_span_m: float = NORMAL_MIN_SPAN_M) -> None:
        if accel_sigma_mps2 < 0 or normal_span_m < 0:
            raise ValueError("accel_sigma_mps2 and normal_span_m must be ≥ 0")
        self.max_iterations = max_iterations
        self.search_xy_m = search_xy_m
        self.search_yaw_rad = search_yaw_rad
        self.max_points = max_points
        self.min_points = min_points
        self.voxel_m = voxel_m
        self.fine_gate_m = min(fine_gate_m, search_xy_m)
        self.degenerate_ratio = degenerate_ratio
        self.min_score = min_score
        self.accel_sigma_mps2 = accel_sigma_mps2
        self.normal_span_m = normal_span_m
        self.reset()

    def reset(self) -> None:
        """Forget the reference scan, the velocity and the pose."""
        self.pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._ref: ScanFeatures | None = None
        self._last_delta = np.zeros(3)
        self._last_cov: np.ndarray | None = None  # None: the velocity is unknown
        self._last_dt: float | None = None

    # -- the algorithm ---------------------------------------------------------------------------
    def match(self, points_m: np.ndarray, stamp_s: float,
              yaw_change_rad: float | None = None,
              yaw_change_var_rad2: float | None = None) -> MatchResult | None:
        """Match a projected scan ((N, 2) level-frame points [m]) against the previous one.

        ``yaw_change_rad``: the IMU's yaw change since the previous scan, if known (the initial
        guess's yaw). ``yaw_change_var_rad2``: its variance [rad²] if it is also to be fused as
        a measurement (None: a guess only). Returns None for the first scan (it only becomes
        the reference); the pose is then (0, 0, 0). Raises ValueError for a variance ≤ 0.
        """
        if yaw_change_var_rad2 is not None and not yaw_change_var_rad2 > 0:
            raise ValueError(f"yaw_change_var_rad2 must be > 0, got {yaw_change_var_rad2!r}")
        yaw_var = yaw_change_var_rad2 if yaw_change_rad is not None else None
        cur = preprocess(points_m, stamp_s, self.voxel_m, self.max_points, self.normal_span_m)
        ref, self._ref = self._ref, cur
        if ref is None:
            return None
        dt = stamp_s - ref.stamp_s
        guess, info = self._prior(dt, yaw_change_rad, yaw_var)
        x, iters, score, h, sigma2, n_corr = self._solve(ref, cur, guess, info)
        degenerate, cov = self._covariance(h, sigma2, n_corr, cur, score, info)
        if n_corr < 3:
            x = guess
        delta = np.array([x[0], x[1], wrap_angle(x[2])])
        self._last_delta, self._last_dt = delta, dt if dt > 0 else None
        self._last_cov = cov if self._last_dt is not None else None
        self.pose = se2_compose(self.pose, (float(delta[0]), float(delta[1]), float(delta[2])))
        return MatchResult(float(delta[0]), float(delta[1]), float(delta[2]), cov, degenerate,
                           int(cur.points.shape[0]), iters, score, self.pose)

    def _prior(self, dt: float, yaw_change_rad: float | None,
               yaw_var: float | None) -> tuple[np.ndarray, np.ndarray]:
        """The initial guess (3,) and the information (3, 3) [1/m², 1/(m·rad), 1/rad²] of the
        prior measurements on it: the constant-velocity (dx, dy), the gyro's yaw."""
        g = self._last_delta.copy()
        info = np.zeros((3, 3))
        scale = 1.0
        if self._last_dt and dt > 0:
            scale = min(dt / self._last_dt, 3.0)  # same velocity; cap a long gap's extrapolation
            g *= scale
        if yaw_change_rad is not None:
            g[2] = yaw_change_rad
        if yaw_var is not None:
            info[2, 2] = 1.0 / yaw_var
        if self.accel_sigma_mps2 > 0 and self._last_cov is not None and dt > 0:
            # The previous increment's uncertainty, scaled like the increment, plus what an
            # acceleration of σ_a changes the displacement by over dt (velocity random walk).
            q = self.accel_sigma_mps2 * dt * dt
            c = self._last_cov[:2, :2] * scale * scale + np.eye(2) * (q * q)
            if np.all(np.isfinite(c)) and np.linalg.det(c) > 0:
                info[:2, :2] = np.linalg.inv(c)
        return g, info

    def _solve(self, ref: ScanFeatures, cur: ScanFeatures, guess: np.ndarray,
               info: np.ndarray):
        if ref.ref_points.shape[0] < 3 or cur.points.shape[0] < 3:
            return guess, 0, 0.0, (np.zeros((3, 3)), np.zeros((3, 3))), 0.0, 0
        x0, used = guess, 0
        alt = coarse_yaw(ref, cur, float(guess[2]), self.search_yaw_rad)
        if abs(wrap_angle(alt - guess[2])) > YAW_ALT_MIN_RAD:
            # Two yaw hypotheses (the guess, the coarse search's): a few iterations each, the
            # better scoring one is refined.
            n = min(HYPOTHESIS_ITERATIONS, max(1, self.max_iterations // 4))
            a = self._gauss_newton(ref, cur, guess, guess, n, info)
            g2 = np.array([guess[0], guess[1], alt])
            info_b = info.copy()
            info_b[2, :] = info_b[:, 2] = 0.0  # the search's own hypothesis: no yaw measurement
            b = self._gauss_newton(ref, cur, g2, g2, n, info_b)
            used = a[1] + b[1]
            x0 = b[0] if b[2] > a[2] else a[0]
        budget = max(1, self.max_iterations - used)
        x, it, score, h, sigma2, n_corr = self._gauss_newton(ref, cur, x0, guess, budget, info)
        return x, min(used + it, self.max_iterations), score, h, sigma2, n_corr

    def _gauss_newton(self, ref: ScanFeatures, cur: ScanFeatures, x0: np.ndarray,
                      prior: np.ndarray, iterations: int, info: np.ndarray):
        """Point-to-line GN; returns (x, iterations, score, H, σ², correspondences).

        ``info``: (3, 3) information [1/units²] of ``prior`` as a measurement (zeros: none).
        The scan's H is in the units of unnormalized residuals, so the prior enters the normal
        equations as Λ = σ²·info (σ² the residual variance, floored); the returned H is the
        scan's alone."""
        tx, ty, th = (float(v) for v in x0)
        px, py = cur.px, cur.py
        rx, ry, rnx, rny, bearing = ref.rx, ref.ry, ref.rnx, ref.rny, ref.ref_bearing
        n_pts, m = px.shape[0], rx.shape[0]
        rows = np.arange(n_pts)
        gate = self.search_xy_m
        h = np.zeros((3, 3))
        sigma2, n_corr, score, it = 0.0, 0, 0.0, 0
        meat = np.zeros((3, 3))
        pr = [float(v) for v in prior]
        (ixx, ixy, ixt), (_, iyy, iyt), (_, _, itt) = info.tolist()
        for it in range(1, iterations + 1):  # noqa: B007 - `it` is reported
            c, s = math.cos(th), math.sin(th)
            qx = c * px - s * py + tx
            qy = s * px + c * py + ty
            # projective association: nearest of the reference points around the bearing
            k = np.searchsorted(bearing, np.arctan2(qy, qx))
            cand = np.clip(k[:, None] + _CANDIDATES, 0, m - 1)
            d2 = (rx[cand] - qx[:, None]) ** 2 + (ry[cand] - qy[:, None]) ** 2
            j = np.argmin(d2, axis=1)
            idx = cand[rows, j]
            ok = d2[rows, j] < gate * gate
            n_corr = int(np.count_nonzero(ok))
            score = n_corr / n_pts
            if n_corr < 3:
                break
            nx, ny = rnx[idx], rny[idx]
            r = nx * (qx - rx[idx]) + ny * (qy - ry[idx])
            # d(R p)/dθ = perp(R p) = (−(q−t)_y, (q−t)_x)
            jt = ny * (qx - tx) - nx * (qy - ty)
            w = ok / (1.0 + (r / CAUCHY_C_M) ** 2)  # Cauchy (IRLS) weights, 0 if unmatched
            wx, wy, wt = w * nx, w * ny, w * jt
            hxx, hxy, hxt = wx @ nx, wx @ ny, wx @ jt
            hyy, hyt, htt = wy @ ny, wy @ jt, wt @ jt
            gx, gy, gt = wx @ r, wy @ r, wt @ r
            sigma2 = float((w * r) @ r) / max(n_corr - 3, 1)
            lam = PRIOR_RELATIVE * max(hxx + hyy + htt, 1e-12)
            s2 = max(sigma2, SIGMA2_FLOOR_M2)  # the prior in the units of H
            ex, ey, et = tx - pr[0], ty - pr[1], th - pr[2]
            dx, dy, dt = _solve3(hxx + lam + s2 * ixx, hxy + s2 * ixy, hxt + s2 * ixt,
                                 hyy + lam + s2 * iyy, hyt + s2 * iyt, htt + lam + s2 * itt,
                                 -gx - lam * ex - s2 * (ixx * ex + ixy * ey + ixt * et),
                                 -gy - lam * ey - s2 * (ixy * ex + iyy * ey + iyt * et),
                                 -gt - lam * et - s2 * (ixt * ex + iyt * ey + itt * et))
            tx, ty, th = tx + dx, ty + dy, th + dt
            h = np.array([[hxx, hxy, hxt], [hxy, hyy, hyt], [hxt, hyt, htt]])
            psi = w * r  # the score of each residual, for the sandwich covariance
            sx, sy, st = psi * nx, psi * ny, psi * jt
            meat = np.array([[sx @ sx, sx @ sy, sx @ st], [sx @ sy, sy @ sy, sy @ st],
                             [sx @ st, sy @ st, st @ st]])
            gate = max(self.fine_gate_m, gate * 0.5)
            if abs(dx) + abs(dy) < CONVERGED_M and abs(dt) < CONVERGED_RAD \
                    and gate <= self.fine_gate_m:
                break
        return np.array([tx, ty, th]), it, score, (h, meat), sigma2, n_corr

    def _covariance(self, hm: tuple[np.ndarray, np.ndarray], sigma2: float, n_corr: int,
                    cur: ScanFeatures, score: float,
                    info: np.ndarray) -> tuple[bool, np.ndarray]:
        """(degenerate, covariance): degeneracy judged on the scan's H alone; the covariance
        (I_scan + info)⁻¹ of the fused increment, I_scan the inverse of the sandwich
        H⁻¹·M·H⁻¹ (M = Σ ψ² J Jᵀ, ψ the weighted residual, plus the σ² floor): the x of a
        corridor is carried by a few door-frame points whose residuals are larger than the
        walls', which one pooled σ² hides."""
        h, meat = hm
        n = cur.points.shape[0]
        if n_corr < 3 or not np.all(np.isfinite(h)):
            return True, np.eye(3) * UNKNOWN_VARIANCE
        # Compare directions in common units: rotation scaled by the RMS point radius.
        rho = max(float(np.sqrt((cur.points ** 2).sum(axis=1).mean())), 1e-3)
        scale = np.array([1.0, 1.0, 1.0 / rho])
        evals = np.linalg.eigvalsh(h * np.outer(scale, scale))
        ratio = evals[0] / evals[-1] if evals[-1] > 0 else 0.0
        degenerate = (n < self.min_points or n_corr < self.min_points
                      or ratio < self.degenerate_ratio or score < self.min_score)
        s2 = min(max(sigma2, SIGMA2_FLOOR_M2), 1.0)
        i_scan = h / s2
        m = meat + SIGMA2_FLOOR_M2 * h
        with contextlib.suppress(np.linalg.LinAlgError):  # singular: the pooled-σ² one
            i_scan = h @ np.linalg.solve(m, h)
        i_scan = np.minimum(i_scan, i_scan.T)  # exact symmetry: (H M⁻¹ H)ᵀ = H M⁻¹ H
        evals, evecs = np.linalg.eigh((i_scan + info) * np.outer(scale, scale))
        # An unconstrained direction gets UNKNOWN_VARIANCE, not an astronomic number.
        evals = np.maximum(evals, 1.0 / UNKNOWN_VARIANCE)
        cov = (evecs / evals) @ evecs.T * np.outer(scale, scale)
        return degenerate, 0.5 * (cov + cov.T)


def _solve3(a: float, b: float, c: float, d: float, e: float, f: float, u: float, v: float,
            w: float) -> tuple[float, float, float]:
    """Solve the symmetric system [[a, b, c], [b, d, e], [c, e, f]] · x = (u, v, w) (Cramer)."""
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if det == 0.0 or not math.isfinite(det):
        return 0.0, 0.0, 0.0
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    return ((c00 * u + c01 * v + c02 * w) / det, (c01 * u + c11 * v + c12 * w) / det,
            (c02 * u + c12 * v + c22 * w) / det)


def make_scan_matcher(cfg: ScanMatchConfig) -> ScanMatcher:
    """The scan matcher of ``[estimation.scanmatch]``."""
    return ScanMatcher(cfg.max_iterations, cfg.search_xy_m, cfg.search_yaw_rad, cfg.max_points,
                       cfg.min_points, cfg.voxel_m, cfg.fine_gate_m, cfg.degenerate_ratio,
                       cfg.min_score, cfg.accel_sigma_mps2, cfg.normal_span_m)
