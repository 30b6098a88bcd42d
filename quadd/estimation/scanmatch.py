"""Eq. 3 of Grzonka et al. (2008): the most likely incremental motion between scans.

    Δx* = argmax_Δx p(s_t | Δx, s_key),  starting from a constant-velocity guess

(the paper cites Hähnel et al. 2002 for the scan matcher). Under a Gaussian beam model around the
reference scan's surfaces the likelihood's maximum is the weighted least-squares fit of point-to-
line distances, solved coarse-to-fine.

The reference is a **key scan**: a scan stays the reference until the vehicle is ``keyframe_m``
from it or has turned ``keyframe_rad`` (or a match fails), then the current scan takes its place
(``keyframe_m = 0``: against the previous scan, eq. 3 as written). A match errs by a few
millimetres that the geometry decides, not the noise (the corners of small wall steps tilt the
normals the same way scan after scan), so matched scan to scan those errors add up; against a
key scan they do not. The increment reported is the difference of two key-relative poses; its
covariance is that of the key-relative match, rotated into the previous scan's frame.

1. **Preprocess** each scan once (:mod:`quadd.estimation.scanfeatures`): voxel subsampling;
   and for a scan that is matched against (the key scan, or the current one in the coarse
   yaw search), its surface normals and the reference points sorted by bearing for
   projective association, built when first needed.
2. **Initial guess**: the previous increment scaled to this scan's dt (constant velocity, then
   expressed relative to the key scan), its yaw replaced by the IMU's yaw change when given
   (the worker gives the gyro's integral between the scan stamps). If that yaw change comes
   with a variance it is also a *measurement*: a yaw prior weighted σ²_residual / σ²_gyro in
   the normal equations, so the fused increment weighs scan and gyro by their information. A
   *coarse yaw search* correlates the histograms of surface directions of both scans within
   ±``search_yaw_rad`` of the guess; if it proposes a different yaw, both hypotheses are tried
   briefly and the better scoring one is kept (fast yaw). A yaw measured far more tightly
   than the search's smallest proposal (the gyro's) is not searched.
3. **Gauss-Newton refinement** (:mod:`quadd.estimation.pointline`) with a hard iteration cap
   over all hypotheses. When the guess has no velocity behind it (stamps that give no valid
   dt), the *wide correlative search* (:mod:`quadd.estimation.correlative`, ±``recover_xy_m``,
   ±``recover_yaw_rad``) runs instead of the coarse yaw search and the refinement starts from
   its pose: the search covers the guess's own neighbourhood. A refinement from the guess
   that matches fewer than ``recover_score`` of the points is checked by the same search.
4. **Covariance** σ²·H⁻¹ from the final normal equations (sandwich form); a *degenerate* match
   (too few points, too few correspondences, or an information matrix whose weakest direction
   carries less than ``degenerate_ratio`` of the strongest — a featureless corridor) is
   flagged, and along the weak direction the estimate stays at the guess (a tiny prior).

Frames: points in each scan's level frame; Δx = (dx, dy, dyaw) is the pose of the current level
frame in the previous one: p_prev = R(dyaw) · p_cur + (dx, dy).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadd.config.estimation import ScanMatchConfig
from quadd.estimation.correlative import LikelihoodGrid, SearchWindow, reference_grid, search
from quadd.estimation.pointline import UNKNOWN_VARIANCE, Refined, covariance, refine
from quadd.estimation.scanfeatures import (
    ScanFeatures,
    coarse_yaw,
    preprocess,
    preprocess_many,
)
from quadd.estimation.transforms import rot_zyx, se2_between, se2_compose, wrap_angle

# Yaw hypotheses closer than this to the guess are not tried separately (2°).
YAW_ALT_MIN_RAD = math.radians(2.0)
# The coarse yaw search runs unless the guess's yaw is a measurement whose σ is this many
# times smaller than YAW_ALT_MIN_RAD, the least offset it would propose: the gyro's increment
# over a scan period (≈ 0.2 mrad at the default 0.002 rad/s over 0.1 s) is; the IMU's yaw
# output, a guess only, or no IMU at all, is not. A yaw the search would propose then
# contradicts the measurement by hundreds of σ, and the current scan needs no reference
# (its normals and direction histogram: most of a scan's preprocessing) unless it becomes
# the key scan.
YAW_MEASURED_RATIO = 10.0
# Gauss-Newton iterations spent per yaw hypothesis when two compete: one at the coarse
# radius, one at the fine radius whose score (the share of points matched) judges them.
HYPOTHESIS_ITERATIONS = 2
# Stamps closer than this [s] are a repeat (no laser scans at 1 kHz): their dt is no velocity.
MIN_DT_S = 1e-3
# Points of the current scan the wide search scores (evenly spread over the scan): enough to
# tell places apart, few enough for a bounded search.
SEARCH_POINTS = 120
# The wide search's grid and likelihood σ [m] (the refinement's basin is a few cells wide),
# its yaw step (1°: 17 cm at 10 m, within the likelihood's reach), branch-and-bound levels
# (coarsest candidates 1.6 m wide) and candidates kept per level.
SEARCH_RES_M = 0.1
SEARCH_SIGMA_M = 0.1
SEARCH_YAW_STEP_RAD = math.radians(1.0)
SEARCH_DEPTH = 4
SEARCH_MAX_CANDIDATES = 128
# The wide search's refinement is another solution only if it ends farther than this from the
# one from the guess [m, rad]; closer, they are the same one (the guess's keeps its prior).
SAME_SOLUTION_M = 0.05
SAME_SOLUTION_RAD = math.radians(1.0)
# A wide-search pose within a search cell and two yaw steps of the refinement from the guess
# lies in that refinement's basin: it is not refined again.
NEAR_SEARCH_M = SEARCH_RES_M
NEAR_SEARCH_RAD = 2 * SEARCH_YAW_STEP_RAD
# A wide-search solution the motion prior puts beyond this squared Mahalanobis distance from
# the guess is rejected (χ² with 3 degrees of freedom, 99 %): the search only proposes.
PRIOR_GATE_CHI2 = 11.34


@dataclass(frozen=True, slots=True)
class MatchResult:
    """One increment: see :class:`quadd.msg.state.Odometry` for the fields; ``searched``: the
    wide correlative search ran (no velocity behind the guess, or its refinement was poor)."""

    dx_m: float
    dy_m: float
    dyaw_rad: float
    covariance: np.ndarray
    degenerate: bool
    n_points: int
    iterations: int
    score: float
    pose: tuple[float, float, float]
    failed: bool = False
    searched: bool = False


class ScanMatcher:
    """Incremental scan matcher against a key scan, with a constant-velocity prior.

    Args:
        cfg: the ``[estimation.scanmatch]`` section (its docstrings give each parameter).
    """

    def __init__(self, cfg: ScanMatchConfig) -> None:
        if cfg.accel_sigma_mps2 < 0 or cfg.normal_span_m < 0 or cfg.range_sigma_m < 0:
            raise ValueError("accel_sigma_mps2, normal_span_m and range_sigma_m must be ≥ 0")
        if not cfg.normal_max_sigma_rad > 0:
            raise ValueError(
                f"normal_max_sigma_rad must be > 0, got {cfg.normal_max_sigma_rad!r}")
        self.cfg = cfg
        self.fine_radius_m = min(cfg.fine_radius_m, cfg.search_xy_m)
        self.window = SearchWindow(cfg.recover_xy_m, cfg.recover_yaw_rad, SEARCH_YAW_STEP_RAD,
                                   SEARCH_RES_M, SEARCH_SIGMA_M, SEARCH_DEPTH,
                                   SEARCH_MAX_CANDIDATES)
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
        # the wide search's grid of the key scan it was built for (built on first need)
        self._grid: tuple[ScanFeatures, LikelihoodGrid] | None = None

    def _search_grid(self, ref: ScanFeatures) -> LikelihoodGrid:
        """The wide search's likelihood grid of key scan ``ref``: once per key scan, which
        the hard stretches that need the search match several scans against in a row."""
        if self._grid is None or self._grid[0] is not ref:
            self._grid = (ref, reference_grid(ref.points, self.window))
        return self._grid[1]

    def match(self, points_m: np.ndarray, stamp_s: float,
              yaw_change_rad: float | None = None,
              yaw_change_var_rad2: float | None = None) -> MatchResult | None:
        """Match a projected scan ((N, 2) level-frame points [m]) against the key scan.

        ``yaw_change_rad``: the IMU's yaw change since the previous scan, if known (the initial
        guess's yaw). ``yaw_change_var_rad2``: its variance [rad²] if it is also to be fused as
        a measurement (None: a guess only). Returns None for the first scan (it only becomes
        the reference); the pose is then (0, 0, 0). Raises ValueError for a variance ≤ 0.

        ``stamp_s`` only scales the constant-velocity prior: a stamp that goes backwards,
        repeats within ``MIN_DT_S`` or jumps by more than ``max_prior_dt_s`` gives no velocity
        prior (the previous increment is then only the starting point). A match that
        the wide search checked and whose points' mean likelihood in the search's grid stays
        below ``fail_likelihood`` (or that has no correspondences) is *failed*: the increment
        is the guess, its covariance ``UNKNOWN_VARIANCE`` on every axis, and the scan becomes
        the key.
        """
        c = self.cfg
        cur = preprocess(points_m, stamp_s, c.voxel_m, c.max_points, c.normal_span_m,
                         c.range_sigma_m, c.normal_max_sigma_rad)
        return self.match_features(cur, yaw_change_rad, yaw_change_var_rad2)

    def features(self, points_m: Sequence[np.ndarray], stamps_s: Sequence[float]
                 ) -> list[ScanFeatures]:
        """The preprocessed scans (step 1) of the (N_i, 2) level-frame point sets [m] with
        their stamps [s], computed together (:func:`preprocess_many`), for
        :meth:`match_features`: what :meth:`match` does to each scan first."""
        c = self.cfg
        return preprocess_many(points_m, stamps_s, c.voxel_m, c.max_points, c.normal_span_m,
                               c.range_sigma_m, c.normal_max_sigma_rad)

    def match_features(self, cur: ScanFeatures, yaw_change_rad: float | None = None,
                       yaw_change_var_rad2: float | None = None) -> MatchResult | None:
        """:meth:`match` of a scan already preprocessed (:meth:`features`; its stamp is
        ``cur.stamp_s``)."""
        if yaw_change_var_rad2 is not None and not yaw_change_var_rad2 > 0:
            raise ValueError(f"yaw_change_var_rad2 must be > 0, got {yaw_change_var_rad2!r}")
        yaw_var = yaw_change_var_rad2 if yaw_change_rad is not None else None
        c = self.cfg
        stamp_s = cur.stamp_s
        ref = self._ref
        if ref is None:
            self._ref, self._key_pose, self._last_stamp = cur, self.pose, stamp_s
            return None
        dt_raw = stamp_s - self._last_stamp
        dt = dt_raw if MIN_DT_S <= dt_raw <= c.max_prior_dt_s else None  # NaN: None
        founded = dt is not None and self._last_dt is not None  # a velocity over a valid dt
        guess_inc, info_inc = self._prior(dt, yaw_change_rad, yaw_var)
        # the match is against the key scan: guess and prior in the key's frame
        key_prev = se2_between(self._key_pose, self.pose)
        g_inc = (float(guess_inc[0]), float(guess_inc[1]), float(guess_inc[2]))
        guess = np.array(se2_compose(key_prev, g_inc), dtype=np.float64)
        rb = rot_zyx(0.0, 0.0, key_prev[2])  # (x, y) turned, yaw kept
        info = rb @ info_inc @ rb.T
        res, iters, info_used, likelihood = self._solve(ref, cur, guess, info, not founded)
        searched = likelihood is not None
        failed = res.n_corr < 3 or (likelihood is not None and likelihood < c.fail_likelihood)
        if failed:
            degenerate, cov_key = True, np.eye(3) * UNKNOWN_VARIANCE
        else:
            degenerate, cov_key = covariance(res, cur, info_used, c.min_points,
                                             c.degenerate_ratio, c.min_score)
        x = guess if failed else res.x  # a failed match is no measurement: dead reckoning
        new_pose = se2_compose(self._key_pose, (float(x[0]), float(x[1]), float(x[2])))
        delta = np.array(se2_between(self.pose, new_pose))
        rp = rb.T  # the key-relative covariance in the previous frame
        cov = rp @ cov_key @ rp.T
        self._last_delta, self._last_dt = delta, dt
        self._last_cov = cov if dt is not None and not failed else None
        self._last_stamp = stamp_s
        self.pose = new_pose
        if (failed or math.hypot(x[0], x[1]) >= c.keyframe_m
                or abs(wrap_angle(float(x[2]))) >= c.keyframe_rad):
            self._ref, self._key_pose = cur, new_pose
        return MatchResult(float(delta[0]), float(delta[1]), float(delta[2]), cov, degenerate,
                           int(cur.points.shape[0]), iters, res.score, self.pose, failed,
                           searched)

    def _prior(self, dt: float | None, yaw_change_rad: float | None,
               yaw_var: float | None) -> tuple[np.ndarray, np.ndarray]:
        """The initial guess (3,) and the information (3, 3) [1/m², 1/(m·rad), 1/rad²] of the
        prior measurements on it: the constant-velocity (dx, dy), the gyro's yaw. ``dt``: the
        time since the previous scan [s], None when the stamps do not give one."""
        g = self._last_delta.copy()
        info = np.zeros((3, 3))
        scale = 1.0
        if self._last_dt is not None and dt is not None:
            scale = min(dt / self._last_dt, 3.0)  # same velocity; cap a long gap's extrapolation
            g *= scale
        if yaw_change_rad is not None:
            g[2] = yaw_change_rad
        if yaw_var is not None:
            info[2, 2] = 1.0 / yaw_var
        accel = self.cfg.accel_sigma_mps2
        if accel > 0 and self._last_cov is not None and dt is not None:
            # The previous increment's uncertainty, scaled like the increment, plus what an
            # acceleration of σ_a changes the displacement by over dt (velocity random walk).
            q = accel * dt * dt
            c = self._last_cov[:2, :2] * scale * scale + np.eye(2) * (q * q)
            if np.isfinite(c).all() and np.linalg.det(c) > 0:
                info[:2, :2] = np.linalg.inv(c)
        return g, info

    def _refine(self, ref: ScanFeatures, cur: ScanFeatures, x0: np.ndarray,
                prior: np.ndarray, iterations: int, info: np.ndarray,
                covariance_terms: bool = True) -> Refined:
        return refine(ref, cur, x0, prior, iterations, info, self.cfg.search_xy_m,
                      self.fine_radius_m, covariance_terms)

    def _solve(self, ref: ScanFeatures, cur: ScanFeatures, guess: np.ndarray,
               info: np.ndarray, wide: bool) -> tuple[Refined, int, np.ndarray, float | None]:
        """The refined match, the iterations spent in all, the prior information it used, and
        its likelihood in the wide search's grid (None: the search did not run).

        ``wide`` (the guess has no velocity behind it): the wide search around the guess
        first (it covers the guess's own neighbourhood), refined from its pose. Otherwise the
        refinement from ``guess`` (after the coarse yaw search); if it matches fewer than
        ``recover_score`` of the points, the wide search checks it (:meth:`_check`). Each
        start has its own ``max_iterations``."""
        z = np.zeros((3, 3))
        if ref.reference.points.shape[0] < 3 or cur.points.shape[0] < 3:
            return Refined(guess, 0, 0.0, z, z, 0.0, 0), 0, info, None
        g = (float(guess[0]), float(guess[1]), float(guess[2]))
        grid = self._search_grid(ref) if wide else None
        if grid is not None:
            x_s = np.array(search(grid, _search_points(cur.points), g, self.window).pose)
            # the search's translation also anchors the corridor's free axis, the guess's yaw
            # stays the gyro's measurement (when there is one)
            prior_s = np.array([x_s[0], x_s[1], guess[2]])
            res = self._refine(ref, cur, x_s, prior_s, self.cfg.max_iterations, info)
            return res, res.iterations, info, grid.score(cur.points, res.x)
        res, iters = self._from_guess(ref, cur, guess, info)
        if res.score >= self.cfg.recover_score:
            return res, iters, info, None
        return self._check(ref, cur, guess, info, res, iters)

    def _check(self, ref: ScanFeatures, cur: ScanFeatures, guess: np.ndarray, info: np.ndarray,
               res: Refined, iters: int) -> tuple[Refined, int, np.ndarray, float | None]:
        """A poor refinement ``res`` from ``guess`` checked by the wide search (as
        :meth:`_solve` returns it): the search's pose is refined without the velocity prior
        unless it lies in ``res``'s basin or scores no better than ``res`` on the search's
        points (:func:`_search_points`), and the one more likely in the search's grid is kept
        — unless the two are the same solution or the prior rules the search's out."""
        grid = self._search_grid(ref)
        pts = _search_points(cur.points)
        g = (float(guess[0]), float(guess[1]), float(guess[2]))
        found = search(grid, pts, g, self.window, grid.score(pts, res.x))
        x_s = np.array(found.pose)
        d = x_s - res.x
        if found.floored or (math.hypot(d[0], d[1]) < NEAR_SEARCH_M
                             and abs(wrap_angle(float(d[2]))) < NEAR_SEARCH_RAD):
            return res, iters, info, grid.score(cur.points, res.x)
        # from the search's pose, without the velocity prior; the gyro's yaw still measures
        info_s = np.zeros((3, 3))
        info_s[2, 2] = info[2, 2]
        prior_s = np.array([x_s[0], x_s[1], guess[2]])
        alt = self._refine(ref, cur, x_s, prior_s, self.cfg.max_iterations, info_s)
        iters += alt.iterations
        # judged on the grid: the projective association's score misses points that moved
        # behind another surface's bearing
        s_alt, s_res = grid.score(cur.points, alt.x), grid.score(cur.points, res.x)
        d = alt.x - res.x
        same = (math.hypot(d[0], d[1]) < SAME_SOLUTION_M
                and abs(wrap_angle(float(d[2]))) < SAME_SOLUTION_RAD)
        e = alt.x - guess
        e[2] = wrap_angle(float(e[2]))
        ruled_out = float(e @ info @ e) > PRIOR_GATE_CHI2
        if s_alt > s_res and not same and not ruled_out:
            return alt, iters, info_s, s_alt
        return res, iters, info, s_res

    def _from_guess(self, ref: ScanFeatures, cur: ScanFeatures, guess: np.ndarray,
                    info: np.ndarray) -> tuple[Refined, int]:
        """The refined match from ``guess`` (after the coarse yaw search, unless the yaw is
        measured: ``YAW_MEASURED_RATIO``) and the iterations spent on it in all
        (≤ ``max_iterations``)."""
        max_it = self.cfg.max_iterations
        x0, used = guess, 0
        measured = info[2, 2] * (YAW_ALT_MIN_RAD / YAW_MEASURED_RATIO) ** 2 > 1.0
        alt = (float(guess[2]) if measured
               else coarse_yaw(ref, cur, float(guess[2]), self.cfg.search_yaw_rad))
        if abs(wrap_angle(alt - guess[2])) > YAW_ALT_MIN_RAD:
            # Two yaw hypotheses (the guess, the coarse search's): a few iterations each, the
            # better scoring one is refined.
            n = min(HYPOTHESIS_ITERATIONS, max(1, max_it // 4))
            a = self._refine(ref, cur, guess, guess, n, info, covariance_terms=False)
            g2 = np.array([guess[0], guess[1], alt])
            info_b = info.copy()
            info_b[2, :] = info_b[:, 2] = 0.0  # the search's own hypothesis: no yaw measurement
            b = self._refine(ref, cur, g2, g2, n, info_b, covariance_terms=False)
            used = a.iterations + b.iterations
            x0 = b.x if b.score > a.score else a.x
        res = self._refine(ref, cur, x0, guess, max(1, max_it - used), info)
        return res, min(used + res.iterations, max_it)


def _search_points(points: np.ndarray) -> np.ndarray:
    """At most ``SEARCH_POINTS`` of the (N, 2) points [m], spread evenly over the scan."""
    picked: np.ndarray = points[_spread(points.shape[0], SEARCH_POINTS)]
    return picked


@functools.lru_cache(maxsize=64)
def _spread(n: int, k: int) -> np.ndarray:
    """min(n, k) indices spread evenly over 0 … n − 1 (read only: shared between calls)."""
    idx = np.linspace(0, n - 1, min(n, k)).astype(np.int64)
    idx.flags.writeable = False
    return idx


def make_scan_matcher(cfg: ScanMatchConfig) -> ScanMatcher:
    """The scan matcher of ``[estimation.scanmatch]``."""
    return ScanMatcher(cfg)
