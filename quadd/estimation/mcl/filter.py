"""Monte Carlo localization (eq. 4–5): a particle filter on a likelihood-field map.

Pure and vectorised: the particle set is a (P, 3) array of map-frame poses and a (P,) array
of log weights; every random number comes from the injected ``np.random.Generator``, so a run
replays bit for bit from its seed. No I/O, no clock.

One cycle (the caller decides *when*, e.g. after a travelled distance):

1. :meth:`ParticleFilter.predict` — eq. 4, sample the motion model with the increment Δ.
2. :meth:`ParticleFilter.update` — eq. 5, weight by the likelihood field with the beams
   subsampled (``beams``, default 60), in log space, tempered by ``likelihood_exponent``
   (neighbouring beams are not independent; the exponent keeps the filter from being sure
   of a pose after one scan). Then, when the effective sample size drops below
   ``resample_ess_ratio · P``, :meth:`resample`.
3. :meth:`resample` — low-variance (systematic) resampling; the new particle count is chosen
   by KLD sampling (Fox 2003) between ``min_particles`` and ``max_particles``; augmented MCL
   (Thrun et al., *Probabilistic Robotics* Table 8.3) replaces a fraction
   ``max(0, 1 − w_fast / (ρ · w_slow))`` (capped; ρ = ``recovery_ratio`` < 1 ignores the
   dips of real data) by new particles while the best particle explains fewer than
   ``recovery_inlier_fraction`` of the beams; and every *rival* that explains the scan
   better than the best particle is injected too (up to the same cap). Rivals: each update
   scores ``recovery_pool`` uniform free-space poses by the scan alone and hill-climbs the
   best to their peaks — a kidnap into a look-alike place keeps the likelihood up, so the
   averages alone never notice it, but a better rival does. Injected particles start
   lighter by the oversampling factor.
4. :meth:`estimate` — the weighted mean of the best cluster (connected cells of a coarse
   x-y histogram of the particles) with an *honest* covariance: the second moment of **all**
   particles about that mean, so a competing hypothesis elsewhere inflates it; plus, while
   the track is in doubt, the last jump of the mean and the rivals (see
   :meth:`ParticleFilter._honest_covariance`). ``converged`` also needs
   ``converged_min_updates`` estimates since the last jump (a new hypothesis has to hold
   for a while before it is believed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from quadd.estimation.mcl.likelihood import LikelihoodField
from quadd.estimation.mcl.motion import MotionNoise, compose, sample_motion, wrap

#: Covariance floor added to every estimate: particles that collapsed on a few poses after
#: resampling must not claim millimetre accuracy [m², m², rad²].
COV_FLOOR = (0.02**2, 0.02**2, math.radians(0.5) ** 2)
#: Cap on the clustering histogram (cells): a particle cloud spread over a huge map is
#: clustered with coarser cells rather than with an unbounded array.
MAX_CLUSTER_CELLS = 1 << 20
#: Candidates per particle of a global initialisation from a scan (sensor resetting).
GLOBAL_OVERSAMPLE = 20
#: Bisection steps of the adaptive tempering: 2⁻¹² of the exponent is far below its effect.
TEMPERING_STEPS = 12
#: Rivals kept from a pool (the best by likelihood): enough for an injection of
#: ``recovery_max_fraction`` × a KLD-shrunk set, and for the covariance of the doubt.
#: Every n-th beam ranks the rival pool (the shortlist is re-ranked on all beams).
RIVAL_POOL_BEAM_STRIDE = 3
MAX_RIVALS = 1000
#: Hill-climbing of the best rivals: how many, trials per step, and the steps' std. dev.
#: (x_m, y_m, yaw_rad), coarse to fine (about the likelihood field's σ_hit and below).
REFINE_RIVALS = 64
REFINE_TRIALS = 16
REFINE_STEPS = (np.array([0.15, 0.15, math.radians(4.0)]),
                np.array([0.07, 0.07, math.radians(2.0)]),
                np.array([0.03, 0.03, math.radians(1.0)]))


@dataclass(frozen=True)
class FilterParams:
    """Tunables of :class:`ParticleFilter` (units in the names)."""

    min_particles: int = 500
    max_particles: int = 5000
    beams: int = 60
    likelihood_exponent: float = 0.5
    resample_ess_ratio: float = 0.5
    min_ess_fraction: float = 0.1
    kld_err: float = 0.05
    kld_z: float = 2.326  # upper 0.99 quantile of the standard normal
    kld_bin_xy_m: float = 0.5
    kld_bin_yaw_rad: float = math.radians(10.0)
    recovery_alpha_slow: float = 0.02
    recovery_alpha_fast: float = 0.2
    recovery_max_fraction: float = 0.2
    recovery_inlier_fraction: float = 0.9
    recovery_ratio: float = 0.8
    inlier_distance_m: float = 0.2
    cluster_cell_m: float = 0.5
    converged_weight: float = 0.9
    converged_std_xy_m: float = 0.3
    converged_std_yaw_rad: float = math.radians(10.0)
    recovery_pool: int = 20000
    rival_pool_every: int = 1
    converged_min_updates: int = 8
    track_jump_m: float = 1.0
    noise: MotionNoise = field(default_factory=MotionNoise)

    def __post_init__(self) -> None:
        if not 1 <= self.min_particles <= self.max_particles:
            raise ValueError("need 1 ≤ min_particles ≤ max_particles")
        if self.beams < 1 or not self.likelihood_exponent > 0:
            raise ValueError("beams must be ≥ 1 and likelihood_exponent > 0")
        if not 0 <= self.recovery_max_fraction < 1:
            raise ValueError("recovery_max_fraction must be in [0, 1)")
        if self.recovery_pool < 1 or self.converged_min_updates < 0 or self.track_jump_m <= 0:
            raise ValueError("need recovery_pool ≥ 1, converged_min_updates ≥ 0, "
                             "track_jump_m > 0")
        if self.rival_pool_every < 1:
            raise ValueError("rival_pool_every must be ≥ 1")


@dataclass(frozen=True)
class Estimate:
    """The filter's answer.

    Attributes:
        pose: (3,) (x_m, y_m, yaw_rad), weighted mean of the best cluster (map frame).
        covariance: (3, 3) second moment of all particles about ``pose`` [m², m·rad, rad²].
        converged: best cluster holds ≥ ``converged_weight`` and its spread is small.
        best_weight: weight fraction of the best cluster.
        n_clusters: number of clusters found.
    """

    pose: np.ndarray
    covariance: np.ndarray
    converged: bool
    best_weight: float
    n_clusters: int


@dataclass(frozen=True)
class UpdateInfo:
    """What one :meth:`ParticleFilter.update` did."""

    ess: float
    resampled: bool
    injected: int
    n_particles: int
    w_fast_over_slow: float


def kld_particle_count(k: int, err: float, z: float) -> int:
    """Fox's KLD bound: particles needed so the K-L error is < err with quantile z, k bins."""
    if k <= 1:
        return 1
    a = 2.0 / (9.0 * (k - 1))
    return math.ceil((k - 1) / (2 * err) * (1 - a + math.sqrt(a) * z) ** 3)


def systematic_indices(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Low-variance resampling: ``n`` indices drawn with one random offset (weights sum 1)."""
    c = np.cumsum(weights)
    c[-1] = 1.0  # guard against round-off leaving the last bin short
    pos = (rng.random() + np.arange(n)) / n
    return np.searchsorted(c, pos, side="left")


class ParticleFilter:
    """MCL over one map. Attributes ``poses`` (P, 3) and ``log_w`` (P,) are the state.

    Args:
        field: the map's precomputed likelihood field.
        params: tunables.
        rng: the seeded generator (every draw comes from it).
    """

    def __init__(self, field: LikelihoodField, params: FilterParams,
                 rng: np.random.Generator) -> None:
        self.field = field
        self.params = params
        self.rng = rng
        self.poses = np.zeros((0, 3))
        self.log_w = np.zeros(0)
        self.w_slow = 0.0
        self.w_fast = 0.0
        self.last_exponent = params.likelihood_exponent
        self.converged = False  # of the last estimate(): switches the tempering off
        self._last_beams = np.zeros((0, 2))  # the last weighed beams, guide the injection
        self.fit = 1.0  # fraction of the last beams within inlier_distance_m at the best particle
        self._best_ll = 0.0  # log-likelihood of the last scan at the best particle
        # rivals: the best poses of a free-space pool by the last scan alone, best first
        # ((R, 3), (R,)); found only while the scan is poorly explained (fit low)
        self._rivals = np.zeros((0, 3))
        self._rival_ll = np.zeros(0)
        self._updates = 0  # filter updates so far (paces the rival pool)
        self._forget_track()

    def _forget_track(self) -> None:
        self._track: np.ndarray | None = None  # last best-cluster mean, moved by predict()
        self._jump = np.zeros(3)  # the last change of mind (new mean − tracked mean)
        self.settled = 0  # estimates since the last change of mind
        self._fresh = False  # an update happened since the last estimate()
        self._rivals = np.zeros((0, 3))
        self._rival_ll = np.zeros(0)

    @property
    def n(self) -> int:
        return self.poses.shape[0]

    def weights(self) -> np.ndarray:
        """(P,) normalised weights."""
        w = np.exp(self.log_w - self.log_w.max())
        return w / w.sum()

    # -- initialisation --------------------------------------------------------------------
    def init_global(self, n: int | None = None, points: np.ndarray | None = None,
                    oversample: int = GLOBAL_OVERSAMPLE) -> None:
        """Uniform over the free space (global localization); ``n`` default max_particles.

        With ``points`` (the first scan, (N, 2) level frame), ``oversample`` × n uniform
        candidates are weighed by that scan — tempered so their ESS stays ≥ n — and n are
        drawn from them: the set starts ten times denser near poses that fit the scan
        (Lenser & Veloso's sensor resetting). The draw replaces the first update; the scan
        is not weighed again.
        """
        n = n or self.params.max_particles
        self.w_slow = self.w_fast = 0.0
        self.converged = False
        self._forget_track()
        if points is None or oversample <= 1:
            self.poses = self.field.sample_free(n, self.rng)
            self.log_w = np.full(n, -math.log(n))
            return
        self.poses = self._scan_guided(n, self.select_beams(points), oversample)
        self.log_w = np.full(n, -math.log(n))

    def _scan_guided(self, n: int, pts: np.ndarray, oversample: int = GLOBAL_OVERSAMPLE
                     ) -> np.ndarray:
        """(n, 3) poses from ``oversample`` × n uniform free-space candidates, drawn by
        their (tempered, ESS ≥ n) likelihood of the beams ``pts`` (sensor resetting)."""
        cand = self.field.sample_free(n * oversample, self.rng)
        if pts.shape[0] == 0:
            return cand[:n]
        ll = self.field.log_likelihood(cand, pts)
        gamma = self._tempering(ll, target=float(n), base=np.zeros(cand.shape[0]))
        w = np.exp(gamma * (ll - ll.max()))
        return cand[systematic_indices(w / w.sum(), n, self.rng)]

    def init_pose(self, mean: np.ndarray, cov: np.ndarray, n: int | None = None) -> None:
        """Gaussian around a known pose (x_m, y_m, yaw_rad) with (3, 3) covariance."""
        n = n or self.params.min_particles
        chol = np.linalg.cholesky(np.asarray(cov, dtype=np.float64) + np.eye(3) * 1e-12)
        p = np.asarray(mean, dtype=np.float64) + self.rng.standard_normal((n, 3)) @ chol.T
        p[:, 2] = wrap(p[:, 2])
        self.poses = p
        self.log_w = np.full(n, -math.log(n))
        self.w_slow = self.w_fast = 0.0
        self.converged = False
        self._forget_track()

    # -- eq. 4 -----------------------------------------------------------------------------
    def predict(self, delta: np.ndarray, cov: np.ndarray | None = None) -> None:
        """Move every particle by the increment ``delta`` (dx_m, dy_m, dyaw_rad), expressed in
        the vehicle's previous level frame, plus noise (see :mod:`.motion`); ``cov`` is the
        increment's own (3, 3) covariance (scan matcher), or None."""
        delta = np.asarray(delta, dtype=np.float64)
        self.poses = sample_motion(self.poses, delta, self.params.noise, self.rng, cov)
        if self._track is not None:
            self._track = compose(self._track, delta)
        if self._rivals.shape[0]:  # a rival is a hypothesis too: it moves like the vehicle
            self._rivals = compose(self._rivals, delta)

    # -- eq. 5 -----------------------------------------------------------------------------
    def select_beams(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) level-frame endpoints → at most ``beams`` evenly spaced, within range."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        r2 = np.einsum("ij,ij->i", pts, pts)
        pts = pts[np.isfinite(r2) & (r2 < self.field.max_range_m ** 2) & (r2 > 0)]
        if pts.shape[0] > self.params.beams:
            idx = np.linspace(0, pts.shape[0] - 1, self.params.beams).round().astype(np.int64)
            pts = pts[idx]
        return pts

    def update(self, points: np.ndarray, *, resample: bool = True) -> UpdateInfo:
        """Weight the particles by the scan ``points`` ((N, 2) [m], level frame of the vehicle);
        resample when the effective sample size is low (unless ``resample`` is False).

        A scan with no usable beam changes nothing (ess reported as the current one).
        """
        pts = self.select_beams(points)
        p = self.params
        if pts.shape[0] == 0:
            return UpdateInfo(self.ess(), False, 0, self.n, 1.0)
        ll = self.field.log_likelihood(self.poses, pts)
        self._last_beams = pts
        best = int(np.argmax(ll))
        self._best_ll = float(ll[best])
        self.fit = self.field.inlier_fraction(self.poses[best], pts, p.inlier_distance_m)
        self._fresh = True
        # the wide pool every rival_pool_every-th update (it costs more than the weighting);
        # in between, the rivals carried by predict() are re-scored on this scan
        if self._updates % self.params.rival_pool_every == 0 or not self._rivals.shape[0]:
            self._find_rivals(pts)
        else:
            self._rescore_rivals(pts)
        self._updates += 1
        # augmented MCL: average likelihood per beam (a geometric mean makes it independent of
        # how many beams were used)
        m = ll.max()
        log_avg = (m + math.log(np.mean(np.exp(ll - m)))) / pts.shape[0]
        w_avg = math.exp(log_avg)
        if self.w_slow == 0.0:
            self.w_slow = self.w_fast = w_avg
        else:
            self.w_slow += p.recovery_alpha_slow * (w_avg - self.w_slow)
            self.w_fast += p.recovery_alpha_fast * (w_avg - self.w_fast)
        gamma = self._tempering(ll)
        self.log_w = self.log_w + gamma * ll
        self.log_w -= self.log_w.max()
        self.last_exponent = gamma
        ess = self.ess()
        ratio = self.w_fast / self.w_slow
        if resample and self.needs_resample(ess):
            injected = self.resample()
            return UpdateInfo(ess, True, injected, self.n, ratio)
        return UpdateInfo(ess, False, 0, self.n, ratio)

    def _rescore_rivals(self, pts: np.ndarray) -> None:
        """Rank the carried rivals by this scan alone (best first)."""
        ll = self.field.log_likelihood(self._rivals, pts)
        order = np.argsort(-ll, kind="stable")
        self._rivals, self._rival_ll = self._rivals[order], ll[order]

    def _find_rivals(self, pts: np.ndarray) -> None:
        """The best :data:`MAX_RIVALS` of ``recovery_pool`` uniform free-space poses by the
        beams ``pts`` alone (best first): where else the vehicle may be. A wide pool is what
        finds a narrow basin: in the Yujin corridor 100 000 candidates put 6–12 within
        0.3 m / 8° of the true pose, and the best of those ranked 0–6th."""
        p = self.params
        cand = self.field.sample_free(p.recovery_pool, self.rng)
        # the wide pool is ranked on a third of the beams (it only has to find the basins;
        # this was 5 of the step's 10 ms), the shortlist then on all of them
        ll = self.field.log_likelihood(cand, pts[::RIVAL_POOL_BEAM_STRIDE])
        k = min(MAX_RIVALS, cand.shape[0])
        idx = np.argpartition(-ll, k - 1)[:k]
        cand = cand[idx]
        ll = self.field.log_likelihood(cand, pts)
        order = np.argsort(-ll, kind="stable")
        cand, ll = cand[order], ll[order]
        # a pool pose lies somewhere in its basin, the tracked particles near their peak:
        # climb the best rivals to their peaks, so the two are compared fairly
        m = min(REFINE_RIVALS, k)
        for step in REFINE_STEPS:
            trial = cand[:m, None, :] + self.rng.standard_normal((m, REFINE_TRIALS, 3)) * step
            trial[..., 2] = wrap(trial[..., 2])
            tll = self.field.log_likelihood(trial.reshape(-1, 3), pts).reshape(m, -1)
            j = np.argmax(tll, axis=1)
            up = tll[np.arange(m), j] > ll[:m]
            cand[:m][up] = trial[np.arange(m), j][up]
            ll[:m][up] = tll[np.arange(m), j][up]
        order = np.argsort(-ll, kind="stable")
        self._rivals, self._rival_ll = cand[order], ll[order]

    def _tempering(self, ll: np.ndarray, target: float | None = None,
                   base: np.ndarray | None = None) -> float:
        """The likelihood exponent of this update: ``likelihood_exponent``, lowered (bisection,
        :data:`TEMPERING_STEPS` steps) until the ESS after the update is at least
        ``min_ess_fraction`` × P. One scan can then never make the filter sure of a pose
        that a handful of lucky particles happen to fit; the rest of its information comes
        with the next scans (adaptive tempering, as in annealed SMC). Once the filter has
        converged (last :meth:`estimate`), the full exponent applies: tracking needs every
        scan's information to hold the pose against odometry drift."""
        p = self.params
        hi = p.likelihood_exponent
        if base is None:
            if self.converged:
                return hi
            base = self.log_w
        if target is None:
            target = p.min_ess_fraction * base.shape[0]
        if target <= 0 or self._ess_of(base + hi * ll) >= target:
            return hi
        lo = 0.0
        for _ in range(TEMPERING_STEPS):
            mid = 0.5 * (lo + hi)
            if self._ess_of(base + mid * ll) >= target:
                lo = mid
            else:
                hi = mid
        return lo

    @staticmethod
    def _ess_of(log_w: np.ndarray) -> float:
        w = np.exp(log_w - log_w.max())
        s = w.sum()
        return float(s * s / np.dot(w, w))

    def needs_resample(self, ess: float) -> bool:
        """True when ``ess`` is below ``resample_ess_ratio`` × the particle count."""
        return ess < self.params.resample_ess_ratio * self.n

    def ess(self) -> float:
        """Effective sample size 1 / Σ w² of the normalised weights."""
        w = self.weights()
        return float(1.0 / np.dot(w, w))

    # -- resampling ------------------------------------------------------------------------
    def kld_bins(self, poses: np.ndarray) -> int:
        """Number of occupied (x, y, yaw) KLD bins among ``poses``."""
        p = self.params
        bx = np.floor(poses[:, 0] / p.kld_bin_xy_m).astype(np.int64)
        by = np.floor(poses[:, 1] / p.kld_bin_xy_m).astype(np.int64)
        bt = np.floor((poses[:, 2] + math.pi) / p.kld_bin_yaw_rad).astype(np.int64)
        key = (bx << 42) ^ (by << 21) ^ bt  # 21 bits each: ±1e6 bins, far beyond any map
        key.sort()  # np.unique is ~20× slower here than sort + count of steps
        return int(np.count_nonzero(np.diff(key))) + 1

    def resample(self) -> int:
        """Low-variance resampling with a KLD-chosen count and augmented-MCL injection.

        The count: a systematic draw of ``max_particles`` tells how many KLD bins the
        posterior occupies (k); the new set has ``clip(kld(k), min, max)`` particles, drawn
        by a second systematic pass. Returns the number of injected random particles.
        """
        p = self.params
        w = self.weights()
        probe = systematic_indices(w, p.max_particles, self.rng)
        k = self.kld_bins(self.poses[probe])
        n = int(np.clip(kld_particle_count(k, p.kld_err, p.kld_z), p.min_particles,
                        p.max_particles))
        frac = 0.0
        # inject only when lost: the likelihood fell (w_fast < w_slow) *and* the best particle
        # explains few beams — the ratio alone dips on real data while tracking well
        if self.w_slow > 0 and self.fit < p.recovery_inlier_fraction:
            frac = min(p.recovery_max_fraction,
                       max(0.0, 1.0 - self.w_fast / (self.w_slow * p.recovery_ratio)))
        # a failed track also shows as rivals that explain the scan better than every
        # particle does (a kidnap into a look-alike place keeps the likelihood up, so the
        # averages alone miss it): each such rival is injected, up to the cap
        better = int(np.count_nonzero(self._rival_ll > self._best_ll))
        n_rand = min(round(max(frac * n, better)), round(p.recovery_max_fraction * n))
        idx = probe if n - n_rand == p.max_particles else systematic_indices(
            w, n - n_rand, self.rng)
        poses = self.poses[idx]
        if n_rand:
            k = min(n_rand, self._rivals.shape[0])
            extra = [self._rivals[:k]]
            if n_rand > k:
                extra.append(self._scan_guided(n_rand - k, self._last_beams))
            poses = np.concatenate([poses, *extra])
            # the injected particles answer this drop in likelihood; do not inject again
            # for the same drop
            self.w_fast = self.w_slow = 0.5 * (self.w_fast + self.w_slow)
        self.poses = poses
        self.log_w = np.full(n, -math.log(n))
        if n_rand:
            # the injected particles were picked by the last scan among `oversample` × more
            # candidates: they start that much lighter (the importance correction of the
            # guided draw), so one lucky fit cannot steal the estimate from a tracked pose
            self.log_w[n - n_rand:] -= math.log(GLOBAL_OVERSAMPLE)
        return n_rand

    # -- output ----------------------------------------------------------------------------
    def estimate(self) -> Estimate:
        """Mean of the best cluster and the honest covariance (see the module docstring).

        Raises:
            RuntimeError: the filter has no particles (not initialised).
        """
        if self.n == 0:
            raise RuntimeError("particle filter not initialised")
        p = self.params
        w = self.weights()
        xy = self.poses[:, :2]
        lo = xy.min(axis=0)
        span = xy.max(axis=0) - lo
        cell = p.cluster_cell_m
        while np.prod(np.floor(span / cell) + 1) > MAX_CLUSTER_CELLS:
            cell *= 2
        b = np.floor((xy - lo) / cell).astype(np.int64)
        shape = tuple(int(s) for s in b.max(axis=0) + 1)
        occ = np.zeros(shape, dtype=bool)
        occ[b[:, 0], b[:, 1]] = True
        labels, n_lab = ndimage.label(occ, structure=np.ones((3, 3), dtype=bool))
        lab = labels[b[:, 0], b[:, 1]]
        cw = np.bincount(lab, weights=w, minlength=n_lab + 1)
        best = int(np.argmax(cw))
        m = lab == best
        wb = w[m] / cw[best]
        mean_xy = wb @ xy[m]
        yaw = float(np.arctan2(wb @ np.sin(self.poses[m, 2]), wb @ np.cos(self.poses[m, 2])))
        mean = np.array([mean_xy[0], mean_xy[1], yaw])
        self._follow(mean)
        cov = self._honest_covariance(mean, w)
        std_xy = math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])))
        conv = bool(cw[best] >= p.converged_weight and std_xy <= p.converged_std_xy_m
                    and math.sqrt(cov[2, 2]) <= p.converged_std_yaw_rad
                    and self.settled >= p.converged_min_updates)
        self.converged = conv
        return Estimate(mean, cov, conv, float(cw[best]), int(n_lab))

    def _follow(self, mean: np.ndarray) -> None:
        """Count the estimates since the filter last changed its mind: a best-cluster mean
        more than ``track_jump_m`` from the previous one (moved by the predictions since)
        is a jump to another hypothesis, and it restarts the count. Once per update."""
        if not self._fresh and self._track is not None:
            return
        self._fresh = False
        if self._track is not None:
            d = mean - self._track
            d[2] = wrap(d[2])
            if math.hypot(d[0], d[1]) > self.params.track_jump_m:
                self.settled = 0
                self._jump = d
            else:
                self.settled += 1
        self._track = mean.copy()

    def _honest_covariance(self, mean: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(3, 3) second moment about ``mean`` of everything the filter cannot rule out.

        - all particles (weights ``w``), so a competing cluster inflates it;
        - the last jump d (outer product d·dᵀ) until ``converged_min_updates`` estimates
          have passed without one: the pose it held a moment ago is a competing hypothesis
          that the resampling has just erased;
        - while in doubt (a jump less than ``converged_min_updates`` estimates ago, or the
          best particle explains fewer than ``recovery_inlier_fraction`` of the beams), the
          rivals, each as one more hypothesis of weight exp(γ·(ℓ_rival − ℓ_best)) ≤ 1
          against the whole particle set (γ the likelihood exponent, ℓ the scan's
          log-likelihood): a place that explains the scan as well as a fresh or poor track
          does is as likely as the track. A settled track that fits well has its history on
          its side (a rival judged by one scan is not), so there the rivals only compete
          through the injection: one that explains the scan better joins the particles, and
          if it wins, the jump reopens the doubt.
        """
        p = self.params
        d = self.poses - mean
        d[:, 2] = wrap(d[:, 2])
        cov = (d * w[:, None]).T @ d
        if self.settled < p.converged_min_updates:
            cov = cov + np.outer(self._jump, self._jump)
        doubt = (self.settled < p.converged_min_updates
                 or self.fit < p.recovery_inlier_fraction)
        if doubt and self._rivals.shape[0]:
            r = np.exp(np.minimum(0.0, p.likelihood_exponent * (self._rival_ll - self._best_ll)))
            dr = self._rivals - mean
            dr[:, 2] = wrap(dr[:, 2])
            cov = (cov + (dr * r[:, None]).T @ dr) / (1.0 + r.sum())
        return cov + np.diag(COV_FLOOR)

    def subsample(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """At most ``m`` particles for display: ((M, 3) float32 poses, (M,) float32 weights
        renormalised over the subsample)."""
        m = min(m, self.n)
        idx = np.linspace(0, self.n - 1, m).round().astype(np.int64) if m else np.zeros(0, int)
        w = self.weights()[idx]
        s = w.sum()
        return self.poses[idx].astype(np.float32), (w / s if s > 0 else w).astype(np.float32)
