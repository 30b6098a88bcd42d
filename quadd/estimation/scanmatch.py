"""Eq. 3 of Grzonka et al. (2008): the most likely incremental motion between consecutive scans.

    Δx* = argmax_Δx p(s_t | Δx, s_{t−1}),  starting from a constant-velocity guess

(the paper cites Hähnel et al. 2002 for the scan matcher). Under a Gaussian beam model around the
previous scan's surfaces the likelihood's maximum is the weighted least-squares fit of point-to-
line distances, solved here coarse-to-fine.

One departure: the reference is a **key scan**, not always the previous one. A scan stays the
reference until the vehicle is ``keyframe_m`` from it or has turned ``keyframe_rad`` (or a
match fails), then the current scan takes its place (``keyframe_m = 0``: eq. 3 as written).
A match errs by a few millimetres that the geometry decides, not the noise (the corners of
small wall steps tilt the normals the same way scan after scan), so matched scan to scan those
errors add up; in the simulator's Yujin corridor 3 m came out as 2.3 m. Against a key scan
they no longer add up (1.00–1.03 of the distance), and on fr079 the drift over 200 scans falls
from 5.4 % to 3.2 %. The increment reported is the difference of two key-relative poses; its
covariance is that of the key-relative match, rotated into the previous scan's frame.

1. **Preprocess** each scan once (:mod:`quadd.estimation.scanfeatures`; a key scan is the
   reference of the matches that follow): surface normals from the scan-order neighbourhood,
   each window widened until its *predicted* direction error σ·sqrt(12/n)/L (σ the scan's
   range noise, pooled over the scan) is small, one-sided at corners; voxel subsampling; the
   reference points sorted by bearing so a point is associated *projectively* (nearest of the
   reference points around its bearing — a search of a few candidates instead of a k-d tree).
2. **Initial guess**: the previous increment scaled to this scan's dt (constant velocity, then
   expressed relative to the key scan), its yaw replaced by the IMU's yaw change when given
   (the worker gives the gyro's integral between the scan stamps). If that yaw change comes
   with a variance it is also a *measurement*: a yaw prior weighted σ²_residual / σ²_gyro in
   the normal equations, so the fused increment weighs scan and gyro by their information. A
   *coarse yaw search* correlates the histograms of surface directions of both scans within
   ±``search_yaw_rad`` of the guess; if it proposes a different yaw, both hypotheses are tried
   briefly and the better scoring one is kept (fast yaw).
3. **Gauss-Newton refinement** of point-to-line residuals with Cauchy weights (outlier beams) and
   a correspondence gate halving from ``search_xy_m`` to ``fine_gate_m``; a hard iteration cap
   over all hypotheses. The information the normals' predicted direction errors alone put
   into H is taken out of it (a direction carrying no more than that keeps the prior): along
   a corridor the walls' slightly tilted normals would otherwise pose as x information.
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
from quadd.estimation.normals import NORMAL_MAX_SIGMA_RAD, NORMAL_MIN_SPAN_M
from quadd.estimation.scanfeatures import ScanFeatures, coarse_yaw, preprocess
from quadd.estimation.transforms import rot_zyx, se2_between, se2_compose, wrap_angle

# A direction of the scan's information counts only where its real part (less what the
# normals' predicted direction errors put there) exceeds this many times the noise's part.
NOISE_TRUST_RATIO = 1.0
# Components of an uninformed direction (unit vector, scaled units) below this are noise.
UNINFORMED_SNAP = 0.15
# The split of the scan's information into real and noise is recomputed every this many
# Gauss-Newton iterations (and for the covariance): it costs as much as an iteration.
HONEST_EVERY = 3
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


# Reference candidates around the bearing of a query point (projective association).
_CANDIDATES = np.arange(-2, 2)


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
        range_sigma_m: range noise [m] for the normals' predicted errors (0: estimated from
            each scan).
        normal_max_sigma_rad: a normal's window is widened until its predicted direction
            error is below this [rad].
    """

    def __init__(self, max_iterations: int, search_xy_m: float, search_yaw_rad: float,
                 max_points: int, min_points: int, voxel_m: float = 0.05,
                 fine_gate_m: float = 0.15, degenerate_ratio: float = 0.02,
                 min_score: float = 0.3, accel_sigma_mps2: float = 0.0,
                 normal_span_m: float = NORMAL_MIN_SPAN_M, range_sigma_m: float = 0.0,
                 normal_max_sigma_rad: float = NORMAL_MAX_SIGMA_RAD,
                 keyframe_m: float = 0.0, keyframe_rad: float = 0.0) -> None:
        if accel_sigma_mps2 < 0 or normal_span_m < 0 or range_sigma_m < 0:
            raise ValueError("accel_sigma_mps2, normal_span_m and range_sigma_m must be ≥ 0")
        if not normal_max_sigma_rad > 0:
            raise ValueError(f"normal_max_sigma_rad must be > 0, got {normal_max_sigma_rad!r}")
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
        self.range_sigma_m = range_sigma_m
        self.normal_max_sigma_rad = normal_max_sigma_rad
        self.keyframe_m = keyframe_m
        self.keyframe_rad = keyframe_rad
        self.reset()

    def reset(self) -> None:
        """Forget the reference scan, the velocity and the pose."""
        self.pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._ref: ScanFeatures | None = None
        self._key_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._last_stamp = 0.0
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
        cur = preprocess(points_m, stamp_s, self.voxel_m, self.max_points, self.normal_span_m,
                         self.range_sigma_m, self.normal_max_sigma_rad)
        ref = self._ref
        if ref is None:
            self._ref, self._key_pose, self._last_stamp = cur, self.pose, stamp_s
            return None
        dt = stamp_s - self._last_stamp
        guess_inc, info_inc = self._prior(dt, yaw_change_rad, yaw_var)
        # the match is against the key scan: guess and prior in the key's frame
        key_prev = se2_between(self._key_pose, self.pose)
        guess = np.array(se2_compose(key_prev, tuple(float(v) for v in guess_inc)))
        rb = rot_zyx(0.0, 0.0, key_prev[2])  # (x, y) turned, yaw kept
        info = rb @ info_inc @ rb.T
        x, iters, score, h, sigma2, n_corr = self._solve(ref, cur, guess, info)
        degenerate, cov_key = self._covariance(h, sigma2, n_corr, cur, score, info)
        if n_corr < 3:
            x = guess
        new_pose = se2_compose(self._key_pose, (float(x[0]), float(x[1]), float(x[2])))
        delta = np.array(se2_between(self.pose, new_pose))
        rp = rb.T  # the key-relative covariance in the previous frame
        cov = rp @ cov_key @ rp.T
        self._last_delta, self._last_dt = delta, dt if dt > 0 else None
        self._last_cov = cov if self._last_dt is not None else None
        self._last_stamp = stamp_s
        self.pose = new_pose
        if (n_corr < 3 or math.hypot(x[0], x[1]) >= self.keyframe_m
                or abs(wrap_angle(float(x[2]))) >= self.keyframe_rad):
            self._ref, self._key_pose = cur, new_pose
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
        rvar = ref.ref_normal_sigma ** 2
        scale = _direction_scale(cur)
        n_pts, m = px.shape[0], rx.shape[0]
        rows = np.arange(n_pts)
        gate = self.search_xy_m
        h = np.zeros((3, 3))
        sigma2, n_corr, score, it = 0.0, 0, 0.0, 0
        meat = np.zeros((3, 3))
        h_raw = noise = h_eff = shrink = np.zeros((3, 3))
        fresh = 0
        pr = [float(v) for v in prior]
        (ixx, ixy, ixt), (_, iyy, iyt), (_, _, itt) = info.tolist()
        for it in range(1, iterations + 1):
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
            h_raw = np.array([[hxx, hxy, hxt], [hxy, hyy, hyt], [hxt, hyt, htt]])
            if (it - 1) % HONEST_EVERY == 0:  # the split changes slowly between iterations
                noise = _normal_noise(w * rvar[idx], nx, ny, qx - tx, qy - ty)
                h_eff, shrink = _honest(h_raw, noise, scale)
                fresh = it
            gx, gy, gt = shrink @ np.array([wx @ r, wy @ r, wt @ r])
            sigma2 = float((w * r) @ r) / max(n_corr - 3, 1)
            (hxx, hxy, hxt), (_, hyy, hyt), (_, _, htt) = h_eff.tolist()
            lam = PRIOR_RELATIVE * max(hxx + hyy + htt, 1e-12)
            s2 = max(sigma2, SIGMA2_FLOOR_M2)  # the prior in the units of H
            ex, ey, et = tx - pr[0], ty - pr[1], th - pr[2]
            dx, dy, dt = _solve3(hxx + lam + s2 * ixx, hxy + s2 * ixy, hxt + s2 * ixt,
                                 hyy + lam + s2 * iyy, hyt + s2 * iyt, htt + lam + s2 * itt,
                                 -gx - lam * ex - s2 * (ixx * ex + ixy * ey + ixt * et),
                                 -gy - lam * ey - s2 * (ixy * ex + iyy * ey + iyt * et),
                                 -gt - lam * et - s2 * (ixt * ex + iyt * ey + itt * et))
            tx, ty, th = tx + dx, ty + dy, th + dt
            psi = w * r  # the score of each residual, for the sandwich covariance
            sx, sy, st = psi * nx, psi * ny, psi * jt
            meat = np.array([[sx @ sx, sx @ sy, sx @ st], [sx @ sy, sy @ sy, sy @ st],
                             [sx @ st, sy @ st, st @ st]])
            gate = max(self.fine_gate_m, gate * 0.5)
            if abs(dx) + abs(dy) < CONVERGED_M and abs(dt) < CONVERGED_RAD \
                    and gate <= self.fine_gate_m:
                break
        if n_corr >= 3 and it > 0:  # the covariance's information: the last iteration's
            if fresh != it:
                noise = _normal_noise(w * rvar[idx], nx, ny, qx - tx, qy - ty)
                h_eff = _honest(h_raw, noise, scale)[0]
            h = h_eff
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
        scale = _direction_scale(cur)  # compare directions in common units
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


def _direction_scale(cur: ScanFeatures) -> np.ndarray:
    """(3,) units that make (x, y, yaw) directions comparable: yaw scaled by the RMS point
    radius [m] (a rotation moves the points by about that much per radian)."""
    if cur.points.shape[0] == 0:
        return np.ones(3)
    rho = max(float(np.sqrt((cur.px @ cur.px + cur.py @ cur.py) / cur.points.shape[0])), 1e-3)
    return np.array([1.0, 1.0, 1.0 / rho])


def _normal_noise(v: np.ndarray, nx: np.ndarray, ny: np.ndarray, ox: np.ndarray,
                  oy: np.ndarray) -> np.ndarray:
    """(3, 3) what the normals' direction errors alone put into the information H = Σ w J Jᵀ
    in expectation: a normal tilted by e has the Jacobian J + e·K, K = (−n_y, n_x, n·o), so
    E[Ĥ] = H + Σ w·σ_θ²·K Kᵀ. ``v``: (M,) w·σ_θ² [rad²]; ``nx, ny``: the normals; ``ox,
    oy``: the matched points relative to the translation [m] (o = q − t)."""
    kt = nx * ox + ny * oy
    vx, vy, vt = v * ny, v * nx, v * kt
    xy, xt, yt = -(vx @ nx), -(vx @ kt), vy @ kt
    return np.array([[vx @ ny, xy, xt], [xy, vy @ nx, yt], [xt, yt, vt @ kt]])


def _honest(h: np.ndarray, noise: np.ndarray,
            scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scan's information less what its normals' direction errors put into it.

    ``h``: (3, 3) the Gauss-Newton information Σ w J Jᵀ; ``noise``: (3, 3) its expected part
    from the normals' predicted direction errors. Returns (H_real (3, 3), S (3, 3)): H_real
    keeps each eigen-direction (in ``scale``'s units) of H − noise with its real information
    (≥ 0), S scales the gradient along it by the real share of H there — so along a corridor,
    where the walls' tilted normals are all the x information, x keeps the prior."""
    ss = scale[:, None] * scale
    nz = noise * ss
    evals, u = np.linalg.eigh(h * ss - nz)
    fake = ((nz @ u) * u).sum(axis=0)  # uᵀ·noise·u per direction; uᵀ·H·u = evals + fake
    # the noise's share fluctuates around its expectation (a scan has a few dozen independent
    # windows): a direction whose real part is not clearly above it carries nothing
    informed = evals > NOISE_TRUST_RATIO * fake
    real = np.where(informed, evals, 0.0)
    share = real / np.maximum(evals + fake, 1e-300)
    hz = (u * real) @ u.T
    sz = (u * share) @ u.T
    if not informed.all():
        # An uninformed direction's small components are the noise's cross terms (a
        # corridor's axis carries a few % of yaw): left in, the gyro's tight yaw would steer x
        # through the informed directions. Snapped to the axes, it is projected out.
        v = u[:, ~informed]
        v = np.where(np.abs(v) < UNINFORMED_SNAP, 0.0, v)
        if v.shape[1] == 1:
            v = v / max(float(np.sqrt((v * v).sum())), 1e-300)
        else:
            v, _ = np.linalg.qr(v)
        p = np.eye(3) - v @ v.T
        hz, sz = p @ hz @ p, p @ sz @ p
    h_real = hz / ss
    shrink = sz * (scale / scale[:, None])
    return h_real, shrink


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
                       cfg.min_score, cfg.accel_sigma_mps2, cfg.normal_span_m,
                       cfg.range_sigma_m, cfg.normal_max_sigma_rad, cfg.keyframe_m,
                       cfg.keyframe_rad)
