"""Monte Carlo localization (eq. 4–5): a particle filter on a likelihood-field map.

Pure and vectorised: the particle set is a (P, 3) array of map-frame poses and a (P,) array
of log weights; every random number comes from the injected ``np.random.Generator``, so a run
replays bit for bit from its seed. No I/O, no clock.

One cycle (the caller decides *when*, e.g. after a travelled distance):

1. :meth:`ParticleFilter.predict` — eq. 4, sample the motion model with the increment Δ.
2. :meth:`ParticleFilter.update` — eq. 5, weight by the likelihood field with the beams
   subsampled (``beams``, default 60), in log space, tempered by ``likelihood_exponent``
   (neighbouring beams are not independent; the exponent keeps the filter from being sure
   of a pose after one scan), through the scan's yaw-binned beam table
   (:class:`~quadd.estimation.mcl.likelihood.ScanTable`: a pose weighs as its cell centre
   and 0.35° bin). Then the rivals are tracked (below; unless ``rivals`` is off, which
   halves the cost of an update) and, when the effective sample size drops below
   ``resample_ess_ratio · P``, :meth:`resample`.
3. :meth:`resample` — low-variance (systematic) resampling; the new particle count is chosen
   by KLD sampling (Fox 2003) between ``min_particles`` and ``max_particles``; augmented MCL
   (Thrun et al., *Probabilistic Robotics* Table 8.3) replaces a fraction
   ``max(0, 1 − w_fast / (ρ · w_slow))`` (capped; ρ = ``recovery_ratio`` < 1 ignores the
   dips of real data) by new particles while the best particle explains fewer than
   ``recovery_inlier_fraction`` of the beams; and every *rival* that explains the scan
   better than the best particle is injected too (up to the same cap), and every distinct
   hypothesis the particles are losing is re-seeded (:meth:`ParticleFilter._reseed`).
   Rivals: distinct places that explain the scans, each with log odds against the track
   (the rival search, :class:`~quadd.estimation.mcl.rivals.Rivals`, carried by
   :meth:`predict` and tracked by :meth:`update`). Injected particles start lighter by the
   oversampling factor.
4. :meth:`estimate` — the weighted mean of the best cluster (connected cells of a coarse
   x-y histogram of the particles) with an *honest* covariance: the second moment of **all**
   particles about that mean, so a competing hypothesis elsewhere inflates it; plus, while
   the track is in doubt, the last jump of the mean and the rivals by this scan, and always
   the rivals farther than ``track_jump_m`` by their odds (see
   :meth:`ParticleFilter._honest_covariance`). ``converged`` also needs
   ``converged_min_updates`` estimates since the last jump (a new hypothesis has to hold
   for a while before it is believed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from quadd.estimation.mcl.likelihood import LikelihoodField, ScanTable
from quadd.estimation.mcl.motion import MotionNoise, sample_motion, wrap
from quadd.estimation.mcl.rivals import (
    COPIES_PER_BETTER_RIVAL,
    INJECT_TOP_RIVALS,
    RESEED_MIN_AGE,
    RESEED_STD,
    Rivals,
    held_elsewhere,
    same_place,
)

if TYPE_CHECKING:
    from quadd.config.estimation import MclConfig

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


@dataclass(frozen=True)
class FilterParams:
    """Tunables of :class:`ParticleFilter` (units in the names): the filter's part of the
    ``[estimation.mcl]`` section, which declares them and their defaults
    (:meth:`from_config`)."""

    min_particles: int
    max_particles: int
    beams: int
    likelihood_exponent: float
    resample_ess_ratio: float
    min_ess_fraction: float
    kld_err: float
    kld_z: float
    kld_bin_xy_m: float
    kld_bin_yaw_rad: float
    recovery_alpha_slow: float
    recovery_alpha_fast: float
    recovery_max_fraction: float
    recovery_inlier_fraction: float
    recovery_ratio: float
    inlier_distance_m: float
    cluster_cell_m: float
    converged_weight: float
    converged_std_xy_m: float
    converged_std_yaw_rad: float
    recovery_pool: int
    rival_pool_every: int
    rivals: bool
    converged_min_updates: int
    track_jump_m: float
    noise: MotionNoise

    @classmethod
    def from_config(cls, cfg: MclConfig) -> FilterParams:
        """The same-named keys of the config section, and its ``noise_*`` keys as the
        :class:`~quadd.estimation.mcl.motion.MotionNoise`."""
        own = {f.name: getattr(cfg, f.name) for f in fields(cls) if f.name != "noise"}
        return cls(**own, noise=MotionNoise.from_config(cfg))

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
    """Low-variance resampling: ``n`` indices drawn with one random offset (weights sum 1),
    sorted."""
    counts = systematic_counts(np.cumsum(weights), n, rng)
    return np.repeat(np.arange(counts.shape[0]), counts)


def systematic_counts(cum: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(P,) int64 copies of each particle in a low-variance draw of ``n`` (one random offset
    u): particle i gets the positions (u + j)/n, j = 0 … n − 1, in (c_{i−1}, c_i], where
    ``cum`` (P,) is the cumulative sum of the normalised weights (its last entry is taken
    as 1: round-off must not leave the last bin short).

    The same draw as ``searchsorted(cum, (u + arange(n))/n)`` bit for bit, without the
    binary search: the number of positions ≤ c_i is ⌊c_i·n − u⌋ + 1 up to the round-off of
    that product, so one check of the position just past and just before the estimate
    (computed as the searchsorted ones are) makes it exact (≈ 1.5× faster at 5000)."""
    u = rng.random()
    c = cum.copy()
    c[-1] = 1.0
    t = c * n
    t -= u
    k = np.floor(t, out=t).astype(np.int64)
    k += 1  # positions ≤ c_i (estimate, off by one at most; ≥ 0 as c_i ≥ 0 > u − 1)
    k += (u + k) / n <= c  # position k is ≤ c_i after all
    k -= (u + (k - 1)) / n > c  # position k − 1 is > c_i after all
    np.minimum(k, n, out=k)  # (c_i may exceed 1 by round-off: all n positions are < 1)
    counts = np.empty_like(k)
    counts[0] = k[0]
    np.subtract(k[1:], k[:-1], out=counts[1:])
    return counts


class ParticleFilter:
    """MCL over one map. Attributes ``poses`` (P, 3) and ``log_w`` (P,) are the state;
    ``rivals`` (:class:`~quadd.estimation.mcl.rivals.Rivals`, its ``poses``, ``ll``, ``odds``,
    ``age``) is the rival search's, restarted with the track by every initialisation.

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
        self._last_table: ScanTable | None = None  # the same, precomputed
        self.fit = 1.0  # fraction of the last beams within inlier_distance_m at the best particle
        self._best_ll = 0.0  # log-likelihood of the last scan at the best particle
        self._forget_track()

    def _forget_track(self) -> None:
        self._track: np.ndarray | None = None  # last best-cluster mean, moved by predict()
        self._jump = np.zeros(3)  # the last change of mind (new mean − tracked mean)
        self.settled = 0  # estimates since the last change of mind
        self._fresh = False  # an update happened since the last estimate()
        p = self.params
        # the rival search (distinct places that explain the scans), started afresh with the
        # track; it draws from self.rng
        self.rivals = Rivals(self.field, -(-p.recovery_pool // p.rival_pool_every),
                             p.likelihood_exponent, p.beams)

    @property
    def n(self) -> int:
        return self.poses.shape[0]

    def weights(self) -> np.ndarray:
        """(P,) normalised weights."""
        w = np.subtract(self.log_w, self.log_w.max())
        np.exp(w, out=w)
        w /= w.sum()
        return w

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
        self.poses = self._scan_guided(n, self.field.scan_table(self.select_beams(points)),
                                       oversample)
        self.log_w = np.full(n, -math.log(n))

    def _scan_guided(self, n: int, table: ScanTable | None,
                     oversample: int = GLOBAL_OVERSAMPLE) -> np.ndarray:
        """(n, 3) poses from ``oversample`` × n uniform free-space candidates, drawn by
        their (tempered, ESS ≥ n) likelihood of the scan ``table`` (sensor resetting)."""
        cand = self.field.sample_free(n * oversample, self.rng)
        if table is None or table.n_beams == 0:
            return cand[:n]
        ll = table.log_likelihood(cand)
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
        # the track moves with the rivals (a rival is a hypothesis too: it moves like the
        # vehicle), in one compose
        self._track = self.rivals.move(delta, self._track)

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
        table = self.field.scan_table(pts)
        ll = table.log_likelihood(self.poses)
        self._last_beams, self._last_table = pts, table
        best = int(np.argmax(ll))
        self._best_ll = float(ll[best])
        self.fit = self.field.inlier_fraction(self.poses[best], pts, p.inlier_distance_m)
        self._fresh = True
        if p.rivals:
            held = held_elsewhere(self.poses, ll, best)
            self.rivals.track(table, self.poses[best], self.poses[held], ll[held],
                              self._best_ll, self.rng)
        # augmented MCL: average likelihood per beam (a geometric mean makes it independent of
        # how many beams were used)
        m = ll[best]  # the max
        e = np.subtract(ll, m)
        log_avg = (m + math.log(float(np.exp(e, out=e).sum()) / e.shape[0])) / pts.shape[0]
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

    def _tempering(self, ll: np.ndarray, target: float | None = None,
                   base: np.ndarray | None = None) -> float:
        """The likelihood exponent of this update: ``likelihood_exponent``, lowered (to the
        result of a :data:`TEMPERING_STEPS`-step bisection) until the ESS after the update
        is at least ``min_ess_fraction`` × P. One scan can then never make the filter sure of a pose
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
        if target <= 0:
            return hi
        buf = np.empty(ll.shape[0])  # one scratch array for all the bisection's trials

        def ess_at(gamma: float) -> float:  # the ESS of base + γ·ll, in buf
            np.multiply(ll, gamma, out=buf)
            np.add(buf, base, out=buf)
            return self._ess_of(buf, out=buf)

        if ess_at(hi) >= target:
            return hi
        lo = 0.0
        for _ in range(TEMPERING_STEPS):
            mid = 0.5 * (lo + hi)
            if ess_at(mid) >= target:
                lo = mid
            else:
                hi = mid
        return lo

    @staticmethod
    def _ess_of(log_w: np.ndarray, out: np.ndarray | None = None) -> float:
        """ESS (Σw)²/Σw² of unnormalised log weights; ``out`` (may be ``log_w``) is scratch."""
        w = np.subtract(log_w, log_w.max(), out=out)
        np.exp(w, out=w)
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
        cum = np.cumsum(w)  # both systematic draws read it
        probe = systematic_counts(cum, p.max_particles, self.rng)
        # the probe's distinct particles occupy the same bins as all of it (np.compress:
        # 4× faster than fancy-indexing rows)
        k = self.kld_bins(np.compress(probe > 0, self.poses, axis=0))
        n = min(max(kld_particle_count(k, p.kld_err, p.kld_z), p.min_particles),
                p.max_particles)  # (np.clip of three ints costs more than the KLD count)
        frac = 0.0
        # inject only when lost: the likelihood fell (w_fast < w_slow) *and* the best particle
        # explains few beams — the ratio alone dips on real data while tracking well
        if self.w_slow > 0 and self.fit < p.recovery_inlier_fraction:
            frac = min(p.recovery_max_fraction,
                       max(0.0, 1.0 - self.w_fast / (self.w_slow * p.recovery_ratio)))
        # a failed track also shows as rivals that explain the scan better than every
        # particle does (a kidnap into a look-alike place keeps the likelihood up, so the
        # averages alone miss it): each such rival is injected, up to the cap
        better = int(np.count_nonzero(self.rivals.ll > self._best_ll))
        cap = round(p.recovery_max_fraction * n)
        n_rand = min(round(max(frac * n, better * COPIES_PER_BETTER_RIVAL)), cap)
        # distinct hypotheses the particles are losing are re-seeded (not lighter: they
        # stand for the rival's odds by their count)
        seeded = self._reseed(w, n, cap - n_rand)
        n_new = n_rand + seeded.shape[0]
        counts = probe if n - n_new == p.max_particles else systematic_counts(
            cum, n - n_new, self.rng)
        # the copies by row (4× faster than gathering the repeated indices)
        parts = [np.repeat(self.poses, counts, axis=0), seeded]
        if n_rand:
            n_better = min(better * COPIES_PER_BETTER_RIVAL, n_rand)
            if n_better:
                parts.append(self._copies(self.rivals.poses[:better], n_better))
            # the rest (a drop in likelihood): half around the best rivals (the places that
            # explain the scan best), half drawn by the scan from the whole free space
            rest = n_rand - n_better
            k = min(rest // 2, rest if self.rivals.poses.shape[0] else 0)
            if k:
                parts.append(self._copies(self.rivals.poses[:INJECT_TOP_RIVALS], k))
            if rest > k:
                parts.append(self._scan_guided(rest - k, self._last_table))
            # the injected particles answer this drop in likelihood; do not inject again
            # for the same drop
            self.w_fast = self.w_slow = 0.5 * (self.w_fast + self.w_slow)
        self.poses = np.concatenate(parts) if len(parts) > 2 or seeded.shape[0] else parts[0]
        self.log_w = np.full(n, -math.log(n))
        if n_rand:
            # the injected particles were picked by the last scan among `oversample` × more
            # candidates: they start that much lighter (the importance correction of the
            # guided draw), so one lucky fit cannot steal the estimate from a tracked pose
            self.log_w[n - n_rand:] -= math.log(GLOBAL_OVERSAMPLE)
        return n_new

    def _copies(self, poses: np.ndarray, m: int) -> np.ndarray:
        """(m, 3) poses cycling through ``poses`` (K, 3), jittered by :data:`RESEED_STD`."""
        out = poses[np.arange(m) % poses.shape[0]] + self.rng.standard_normal((m, 3)) * RESEED_STD
        out[:, 2] = wrap(out[:, 2])
        return out

    def _reseed(self, w: np.ndarray, n: int, cap: int) -> np.ndarray:
        """Particles for the distinct hypotheses the set is losing, at most ``cap``: every
        rival carried ≥ :data:`RESEED_MIN_AGE` updates with log odds ≥
        :data:`~quadd.estimation.mcl.rivals.RESEED_LOG_ODDS` (:meth:`Rivals.hypotheses`)
        is a hypothesis the filter cannot rule out, and each gets
        an equal share 1/h of the weight (h hypotheses, the track's own among them: its
        odds are a biased estimate, below 0 for a perfect twin, so they only decide
        *whether* it is a hypothesis). One whose place
        (:func:`~quadd.estimation.mcl.rivals.same_place`) holds less than half of that gets
        n/h particles. Two
        identical rooms then both keep particles until the view tells them apart
        (resampling alone lets one of two equal clusters die out by chance within a few
        updates); the particles' weights, not this floor, then judge them."""
        riv = self.rivals.hypotheses()
        if cap <= 0 or riv.shape[0] == 0:
            return np.zeros((0, 3))
        near = same_place(self.poses[None, :, :], riv[:, None, :])
        mass = near.astype(np.float64) @ w
        # the track holds most of the weight; if its own rival is not among these, it is
        # one hypothesis more
        share = 1.0 / (riv.shape[0] + (0 if mass.max() >= 0.5 else 1))
        count = np.where(mass < 0.5 * share, round(share * n), 0).astype(np.float64)
        if count.sum() > cap:
            count = np.floor(count * cap / count.sum())
        count = count.astype(np.int64)
        if not count.any():
            return np.zeros((0, 3))
        return np.concatenate([self._copies(riv[i:i + 1], int(c))
                               for i, c in enumerate(count) if c])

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
          if it wins, the jump reopens the doubt;
        - always, every carried rival farther than ``track_jump_m`` from ``mean``, with
          weight exp(min(0, its log odds)): its odds are a history of about twenty scans
          (:data:`~quadd.estimation.mcl.rivals.RIVAL_FORGET`), like the track's, so a place
          that has kept explaining the scans as well as the track (a twin room) is as likely
          as the track, settled or not.
        """
        p = self.params
        d = self.poses - mean
        d[:, 2] = wrap(d[:, 2])
        cov = (d * w[:, None]).T @ d
        if self.settled < p.converged_min_updates:
            cov = cov + np.outer(self._jump, self._jump)
        doubt = (self.settled < p.converged_min_updates
                 or self.fit < p.recovery_inlier_fraction)
        rv = self.rivals
        if rv.poses.shape[0]:
            dr = rv.poses - mean
            dr[:, 2] = wrap(dr[:, 2])
            r = np.zeros(dr.shape[0])
            if doubt:
                r = np.exp(np.minimum(0.0, p.likelihood_exponent
                                      * (rv.ll - self._best_ll)))
            far = (np.hypot(dr[:, 0], dr[:, 1]) > p.track_jump_m) \
                & (rv.age >= RESEED_MIN_AGE)
            r = np.where(far, np.maximum(r, np.exp(np.minimum(0.0, rv.odds))), r)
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
