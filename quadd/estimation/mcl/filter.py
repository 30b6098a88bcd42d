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
   Rivals: distinct places that explain the scans, each with log odds against the track.
   Each update scores a slice (``recovery_pool / rival_pool_every``) of uniform free-space
   poses by the scan alone, hill-climbs the best to their peaks, judges the new ones on the
   last :data:`RIVAL_HISTORY` scans, and carries all of them with the vehicle's motion — a
   kidnap into a look-alike place keeps the likelihood up, so the averages alone never
   notice it, but a better rival does; a twin room keeps even odds until the view tells
   them apart. Injected particles start lighter by the oversampling factor.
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
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from quadd.estimation.mcl.likelihood import (
    NOT_FREE_PENALTY_PER_BEAM,
    YAW_BINS,
    LikelihoodField,
    PoseCells,
    ScanTable,
)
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
#: Rivals carried from update to update (distinct poses, best first): enough to hold every
#: look-alike place of a building and the particles of an injection, few enough that
#: re-scoring them costs little beside the weighting.
MAX_RIVALS = 256
#: Every n-th beam ranks a slice of the rival pool (the best then on all beams): the pool
#: only has to find the basins.
RIVAL_POOL_BEAM_STRIDE = 3
#: Best poses of each pool slice scored on all beams, and how many of those are climbed.
FRESH_RIVALS = 64
REFINE_FRESH = 16
#: The best particles away from the track that join the fresh rivals each update: a place the
#: particle set holds is a hypothesis before the pool finds it. Without them, a twin room that
#: held 24 % of the weight was lost to the resampling within two updates while the pool had
#: not found it yet, and the filter converged on the other room (1 of 35 twin-rooms runs with
#: the rival search's random numbers reshuffled).
HELD_RIVALS = 4
#: Carried rivals climbed per update (they move with predict(), without noise: the climb
#: keeps them at their peak as the particles' noise keeps the cloud at its own; its coarse
#: step covers the error of a turn's first extrapolated step).
REFINE_CARRIED = 16
#: Hill-climbing: trials per step, and the steps' std. dev. (x_m, y_m, yaw_rad), coarse to fine
#: (about the likelihood field's σ_hit and below).
REFINE_TRIALS = 16
REFINE_STEPS = (np.array([0.15, 0.15, math.radians(4.0)]),
                np.array([0.07, 0.07, math.radians(2.0)]),
                np.array([0.03, 0.03, math.radians(1.0)]))
#: Two rivals closer than this (m, rad) are one place (the worse is dropped): the carried list
#: stays a list of distinct places, not 200 copies of the best basin.
RIVAL_SAME_XY_M = 0.5
RIVAL_SAME_YAW_RAD = math.radians(20.0)
#: Forgetting of a rival's log odds per update: they sum the (tempered) log-likelihood
#: differences to the track of about the last 1/(1 − λ) = 20 updates (2 m at the default
#: update distance), so a twin place that keeps explaining the scans as well as the track
#: keeps odds ≈ 0, one worse by 1 nat per scan settles near 20 × (−γ), and the random walk
#: of a twin's noise stays bounded (0.9 let the mirror image of a hall end back in).
RIVAL_FORGET = 0.95
#: Most one update can take from (or, negated, add to) a rival's log odds [nat]: a carried
#: rival lags its peak for a scan now and then (a turn starts; a fresh one's climb stopped
#: short of its peak), and one such scan must not erase a twin; a place worse scan after scan
#: still falls (measured on the twin-rooms test, seeds 0–7: −3 lost two, −1.5 three, −2 none).
RIVAL_EVIDENCE_FLOOR = -2.0
#: A (tempered) log-likelihood difference below this is a miss, not a glitch: it costs half
#: of it (the old place after a kidnap falls in one or two updates, not ten; −20 cost one
#: twin-rooms seed of 0–7, −40 none; quadd sim kidnap re-localized in 6.1 s, 9.3 s without).
RIVAL_MISS_LOG_ODDS = -40.0
#: Past updates kept to judge a fresh rival by its history (about 1/(1 − λ)): its poses at
#: those scans (the rival moved back by the odometry since) are scored on them, so a place
#: that only looks like the vehicle's *current* view (a mirror image of a hall end) has the
#: track's history against it from the start, while a twin room has it for it.
RIVAL_HISTORY = 20
#: (The history ring is capped: RIVAL_HISTORY × beams × YAW_BINS int32, 4.9 MB at 60 beams.)
#: A rival whose log odds fall below this is forgotten (its covariance weight is nil; if the
#: place comes back, the pool finds it again).
RIVAL_DROP_LOG_ODDS = math.log(1e-4)
#: A rival whose log odds exceed this (1/8 as likely as the track) is a distinct hypothesis
#: the resampling must keep alive: if the particles near it hold less than half of its share,
#: it is re-seeded.
RESEED_LOG_ODDS = math.log(1 / 8)
#: Std. dev. of the particles re-seeded at a rival (x_m, y_m, yaw_rad): a tracked cloud's size.
RESEED_STD = np.array([0.05, 0.05, math.radians(2.0)])
#: Injected copies per rival that explains the scan better than every particle (jittered by
#: :data:`RESEED_STD`): a single particle would be lost in the next resampling.
COPIES_PER_BETTER_RIVAL = 16
#: Rivals (best first) around which a drop-in-likelihood injection puts half its particles.
INJECT_TOP_RIVALS = 8
#: Updates a rival must have been carried before it is re-seeded or counted in the covariance
#: by its odds (one lucky scan is not a hypothesis), and the most rivals re-seeded per
#: resampling.
RESEED_MIN_AGE = 3
MAX_RESEEDED = 4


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
    rival_pool_every: int = 4
    rivals: bool = True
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


_FORGET_WEIGHTS: dict[int, np.ndarray] = {}


def _forget_weights(h: int) -> np.ndarray:
    """(h,) :data:`RIVAL_FORGET` ** (h, h − 1, …, 1): the weights of h remembered scans,
    oldest first. Cached."""
    if h not in _FORGET_WEIGHTS:
        _FORGET_WEIGHTS[h] = RIVAL_FORGET ** np.arange(h, 0, -1)
    return _FORGET_WEIGHTS[h]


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
        self._last_table: ScanTable | None = None  # the same, precomputed
        self.fit = 1.0  # fraction of the last beams within inlier_distance_m at the best particle
        self._best_ll = 0.0  # log-likelihood of the last scan at the best particle
        self._updates = 0  # filter updates so far (paces the rival pool)
        self._forget_track()

    def _forget_track(self) -> None:
        self._track: np.ndarray | None = None  # last best-cluster mean, moved by predict()
        self._jump = np.zeros(3)  # the last change of mind (new mean − tracked mean)
        self.settled = 0  # estimates since the last change of mind
        self._fresh = False  # an update happened since the last estimate()
        # rivals: distinct places that explain the scans, carried by predict(), best first:
        # poses (R, 3), log-likelihood of the last scan (R,), log odds against the track
        # (forgetful sum of γ·(ℓ_rival − ℓ_ref), ≤ 0, (R,)), updates survived (R,)
        self._rivals = np.zeros((0, 3))
        self._rival_ll = np.zeros(0)
        self._rival_odds = np.zeros(0)
        self._rival_age = np.zeros(0, dtype=np.int64)
        # the last RIVAL_HISTORY updates, oldest first: their scans and (H, 3) the vehicle's
        # motion since each (moved by predict())
        self._past: list[int] = []  # ring slots of the remembered scans, oldest first
        self._past_motion = np.zeros((0, 3))
        # the remembered scans' beam tables in a ring (slot, yaw bin, beam: a pose reads one
        # contiguous row per scan), the beams each uses (a scan with fewer beams masks the
        # rest) and the next slot to write
        self._ring = np.zeros((RIVAL_HISTORY, YAW_BINS, 0), dtype=np.int32)
        self._ring_beams = np.zeros((RIVAL_HISTORY, 0), dtype=np.uint8)
        self._ring_next = 0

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
        # the track, the rivals (a rival is a hypothesis too: it moves like the vehicle) and
        # the motions since the remembered scans, moved in one compose (row by row the same
        # arithmetic; three small calls cost three times the overhead)
        nr, nm = self._rivals.shape[0], self._past_motion.shape[0]
        rows = [self._rivals, self._past_motion]
        if self._track is not None:
            rows.append(self._track[None, :])
        if len(rows) > 2 or nr + nm:
            moved = compose(np.concatenate(rows), delta)
            self._rivals, self._past_motion = moved[:nr], moved[nr:nr + nm]
            if self._track is not None:
                self._track = moved[nr + nm]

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
            held = self._held_elsewhere(ll, best)
            self._track_rivals(table, self.poses[best], self.poses[held], ll[held])
        self._updates += 1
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

    def _held_elsewhere(self, ll: np.ndarray, best: int) -> np.ndarray:
        """Indices of the :data:`HELD_RIVALS` particles of best ``ll`` (P,) farther than
        2 × :data:`RIVAL_SAME_XY_M` from the best particle ``best``: the places the particle
        set itself still holds besides the track."""
        d = self.poses[:, :2] - self.poses[best, :2]
        far = np.einsum("ij,ij->i", d, d) > (2 * RIVAL_SAME_XY_M) ** 2
        idx = np.flatnonzero(far)
        if idx.size > HELD_RIVALS:
            idx = idx[np.argpartition(-ll[idx], HELD_RIVALS - 1)[:HELD_RIVALS]]
        return idx

    def _track_rivals(self, table: ScanTable, track: np.ndarray,
                      held: np.ndarray | None = None, held_ll: np.ndarray | None = None
                      ) -> None:
        """Carry the rivals to this scan and look for new ones (best first, distinct places).

        Each update re-scores and climbs the carried rivals and scores a fresh slice of
        ``recovery_pool / rival_pool_every`` uniform free-space poses (on every
        :data:`RIVAL_POOL_BEAM_STRIDE`-th beam; the best :data:`FRESH_RIVALS` on all beams,
        the best :data:`REFINE_FRESH` of those climbed to their peaks): a wide pool is what
        finds a narrow basin (in the Yujin corridor 100 000 candidates put 6–12 within
        0.3 m / 8° of the true pose), and spread over updates it costs a slice each while the
        rivals it found stay.

        The best particles of the places the particle set holds besides the track, ``held``
        ((K, 3), their log-likelihoods ``held_ll`` (K,), from :meth:`_held_elsewhere`), join
        the fresh poses where no carried rival is: a twin room the particles hold is a rival
        before the pool finds it, and the resampling alone could lose it first.

        The best particle ``track`` (x_m, y_m, yaw_rad) joins the fresh poses unless a
        carried rival is already there, so the track has one rival of its own, carried and
        climbed like the others: its log-likelihood ℓ_ref is the fair reference (the best of
        hundreds of particles beats any single climbed pose by luck, about 1 nat a scan).
        A rival's log odds against the track forget the past by :data:`RIVAL_FORGET` per
        update and add γ·(ℓ_rival − ℓ_ref) of this scan (within ±
        :data:`RIVAL_EVIDENCE_FLOOR`, and at most 0 in all); a fresh rival starts with the
        odds it would have had if carried through the last :data:`RIVAL_HISTORY` updates
        (:meth:`_history_odds`).
        """
        p = self.params
        gamma = p.likelihood_exponent
        n_old = self._rivals.shape[0]
        # the pool slice as cells and yaw bins (all the score reads of a pose): only its
        # best become poses (sample_free's draws and poses, without making 5000 of them)
        pool, draws = self.field.sample_free_cells(-(-p.recovery_pool // p.rival_pool_every),
                                                   self.rng)
        coarse = table.subset(RIVAL_POOL_BEAM_STRIDE).score(pool)
        k = min(FRESH_RIVALS, coarse.shape[0])
        sel = np.argpartition(-coarse, k - 1)[:k]
        # the carried rivals, the track and the pool's best on all beams: one score call,
        # the pool's as the cells drawn (those of their poses, see sample_free_cells): only
        # the few climbed become poses
        known = self.field.pose_cells(np.concatenate([self._rivals, track[None, :]]))
        every = table.score(PoseCells(np.concatenate([known.base, pool.base[sel]]),
                                      np.concatenate([known.yaw_bin, pool.yaw_bin[sel]]),
                                      np.concatenate([known.ok, pool.ok[sel]])))
        by_ll = np.argsort(-every[:n_old], kind="stable")
        old, old_ll = self._rivals[by_ll], every[by_ll]
        by_fresh = np.argsort(-every[n_old + 1:], kind="stable")[:REFINE_FRESH]
        # scored once: the climb starts there
        cand = self.field.free_poses(draws, sel[by_fresh])
        cand_ll = every[n_old + 1 + by_fresh]
        if held is not None and held_ll is not None and held.shape[0]:  # scored already
            # only places no carried rival holds: a tracked place keeps its odds (a fresh copy
            # judged on the history alone would outlive them while the view refutes it)
            new = np.array([not self._near(self._rivals, h).any() for h in held], dtype=bool)
            cand = np.concatenate([cand, held[new]])
            cand_ll = np.concatenate([cand_ll, held_ll[new]])
        near = np.flatnonzero(self._near(old, track))
        if near.size:
            ref_i = int(near[0])  # the best carried rival at the track
        else:
            ref_i = n_old
            cand = np.concatenate([track[None, :], cand])
            cand_ll = np.concatenate([every[n_old:n_old + 1], cand_ll])
        # a pool pose lies somewhere in its basin, the tracked particles near their peak:
        # climb the best fresh and carried rivals to their peaks (one batch), so all are
        # compared fairly
        mo = min(REFINE_CARRIED, n_old)
        top = np.concatenate([old[:mo], cand])
        top_ll = np.concatenate([old_ll[:mo], cand_ll])
        self._climb(table, top, top_ll, top.shape[0], REFINE_STEPS)
        old[:mo], old_ll[:mo] = top[:mo], top_ll[:mo]
        cand = top[mo:]
        riv, lls = np.concatenate([old, cand]), np.concatenate([old_ll, top_ll[mo:]])
        ref = float(lls[ref_i])
        odds = np.concatenate([RIVAL_FORGET * self._rival_odds[by_ll],
                               self._history_odds(cand, riv[ref_i])])
        dll = gamma * (lls - ref)
        # a glitch costs at most the floor; a scan the place cannot explain at all
        # (a kidnap's old place) costs more: it is not a lag behind its peak
        odds += np.where(dll < RIVAL_MISS_LOG_ODDS, RIVAL_MISS_LOG_ODDS / 2,
                         np.minimum(np.maximum(dll, RIVAL_EVIDENCE_FLOOR),
                                    -RIVAL_EVIDENCE_FLOOR))  # (np.clip's wrapper: 2 µs)
        # at most even odds: a rival that explains the scans better than the track is no
        # likelier than it by this measure (the injection lets the particles judge it)
        np.minimum(odds, 0.0, out=odds)
        # a fresh rival was judged on the remembered scans as if carried through them
        ages = np.concatenate([self._rival_age[by_ll] + 1,
                               np.full(cand.shape[0], len(self._past), dtype=np.int64)])
        # a place that explains this scan better than every particle stays whatever its
        # history (after a kidnap the true pose's history is of another place): the
        # injection needs it
        alive = np.flatnonzero((odds >= RIVAL_DROP_LOG_ODDS) | (lls > self._best_ll))
        # one rival per place: the one with the best odds (a history beats one scan); the
        # bookkeeping on indices into the alive ones, the rows gathered once at the end
        r = riv[alive]
        key = (np.floor(r[:, 0] / RIVAL_SAME_XY_M).astype(np.int64) << 42) \
            ^ (np.floor(r[:, 1] / RIVAL_SAME_XY_M).astype(np.int64) << 21) \
            ^ np.floor((r[:, 2] + math.pi) / RIVAL_SAME_YAW_RAD).astype(np.int64)
        # by key, then by odds (best first; ties in list order: lexsort is stable), and the
        # first of each run of a key — the stable sort by odds, then by key, and the first
        # of each run as before in one sort; 21 bits each, as in kld_bins
        order = np.lexsort((-odds[alive], key))
        key = key[order]
        starts = np.empty(key.shape[0], dtype=bool)  # (empty when no rival is alive)
        starts[:1] = True
        np.not_equal(key[1:], key[:-1], out=starts[1:])
        keep = alive[order[starts]]
        keep = keep[np.argsort(-lls[keep], kind="stable")][:MAX_RIVALS]
        self._rivals, self._rival_ll = riv[keep], lls[keep]
        self._rival_odds, self._rival_age = odds[keep], ages[keep]
        # this scan joins the history (its motion since: none yet)
        self._remember(table)

    @staticmethod
    def _near(poses: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """(K,) bool: ``poses`` (K, 3) within 2 × :data:`RIVAL_SAME_XY_M` and
        :data:`RIVAL_SAME_YAW_RAD` of ``pose`` (3,) (the same place)."""
        d = poses - pose
        return (np.hypot(d[:, 0], d[:, 1]) < 2 * RIVAL_SAME_XY_M) \
            & (np.abs(wrap(d[:, 2])) < RIVAL_SAME_YAW_RAD)

    def _remember(self, table: ScanTable) -> None:
        """Put this scan's beam table into the history ring (its motion since: none yet)."""
        nb = max(self.params.beams, table.n_beams)
        if self._ring.shape[2] < nb:  # first scan (or more beams than configured): resize
            self._ring = np.zeros((RIVAL_HISTORY, YAW_BINS, nb), dtype=np.int32)
            self._ring_beams = np.zeros((RIVAL_HISTORY, nb), dtype=np.uint8)
            self._past, self._past_motion = [], np.zeros((0, 3))
        slot = self._ring_next
        self._ring_next = (slot + 1) % RIVAL_HISTORY
        self._ring[slot, :, :table.n_beams] = table.offsets.T
        self._ring_beams[slot] = 0
        self._ring_beams[slot, :table.n_beams] = 1
        # the slot written is the oldest one (or a free one): both lists drop it together
        self._past = [*self._past[-(RIVAL_HISTORY - 1):], slot]
        self._past_motion = np.concatenate([self._past_motion[-(RIVAL_HISTORY - 1):],
                                            np.zeros((1, 3))])

    def _history_odds(self, cand: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """(K,) log odds the (K, 3) poses ``cand`` would have gathered, carried through the
        remembered updates: each moved back by the vehicle's motion since that scan and
        scored on it against the track's rival ``ref`` (3,) moved back the same way (both
        as carried, neither climbed on the old scans: a fair comparison; forgetting and
        floor as for a carried rival). One batch over all remembered scans."""
        p = self.params
        f = self.field
        c, h = cand.shape[0], len(self._past)
        if h == 0 or c == 0:
            return np.zeros(c)
        both = np.concatenate([cand, ref[None, :]])  # the reference last
        # compose(both, between(motion, 0)) broadcast by hand, the same arithmetic in the
        # same order (the cos/sin once per pose, not once per pose and scan)
        m = self._past_motion
        cm, sm = np.cos(m[:, 2]), np.sin(m[:, 2])
        ix = (cm * -m[:, 0] + sm * -m[:, 1])[:, None]  # between(m, 0): m⁻¹
        iy = (-sm * -m[:, 0] + cm * -m[:, 1])[:, None]
        iyaw = wrap(-m[:, 2])[:, None]
        cb, sb = np.cos(both[:, 2]), np.sin(both[:, 2])
        back = np.empty((h, c + 1, 3))
        bx = back[..., 0]
        np.multiply(cb, ix, out=bx)
        bx += both[:, 0]
        bx -= sb * iy
        by = back[..., 1]
        np.multiply(sb, ix, out=by)
        by += both[:, 1]
        by += cb * iy
        back[..., 2] = wrap(both[:, 2] + iyaw)
        cells = f.pose_cells(back.reshape(-1, 3))
        slots = np.asarray(self._past)
        nr = self._ring.shape[2]
        # (H, C+1, N): the endpoint cell of every beam of every scan for every pose (one
        # gather of rows from the ring)
        rows = slots[:, None] * YAW_BINS + cells.yaw_bin.reshape(h, c + 1)
        flat = np.take(self._ring.reshape(-1, nr), rows, axis=0)
        flat += cells.base.reshape(h, c + 1, 1)
        g = np.take(f.q_table, flat, mode="wrap")
        used = self._ring_beams[slots]  # (H, N)
        g *= used[:, None, :]
        q = g.sum(axis=2, dtype=np.uint32)  # (H, C+1)
        nb = used.sum(axis=1, dtype=np.int64)[:, None]
        ll = nb * f.log_p_floor + f.q_scale * q
        ll += np.where(cells.ok.reshape(h, c + 1), 0.0, NOT_FREE_PENALTY_PER_BEAM * nb)
        # no credit for beating the reference on an old scan (the reference is not climbed
        # there, and a small yaw error of it costs much over a few metres)
        dll = np.subtract(ll[:, :c], ll[:, c:])
        dll *= p.likelihood_exponent
        np.minimum(dll, 0.0, out=dll)  # (np.clip's wrapper costs more than the clip)
        np.maximum(dll, RIVAL_EVIDENCE_FLOOR, out=dll)
        return _forget_weights(h) @ dll

    def _climb(self, table: ScanTable, cand: np.ndarray, ll: np.ndarray, m: int,
               steps: tuple[np.ndarray, ...]) -> None:
        """Hill-climb the first ``m`` poses of ``cand`` (in place, with their ``ll``): per
        step, :data:`REFINE_TRIALS` Gaussian trials of that step's std. dev. each, the best
        trial replacing the pose when it scores higher."""
        if m == 0:
            return
        t = REFINE_TRIALS
        # every step's draws in one call (the generator's stream is the same as per step)
        noise = self.rng.standard_normal((len(steps), m, t, 3))
        noise *= np.asarray(steps)[:, None, None, :]
        first = np.arange(m) * t  # each pose's first trial in the flat batch
        for trial in noise:
            trial += cand[:m, None, :]
            trial[..., 2] = wrap(trial[..., 2])
            flat = trial.reshape(-1, 3)
            tll = table.log_likelihood(flat)
            j = first + tll.reshape(m, t).argmax(axis=1)
            up = np.flatnonzero(tll[j] > ll[:m])
            cand[up] = flat[j[up]]
            ll[up] = tll[j[up]]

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
        buf = np.empty(ll.shape[0])  # one scratch array for all the trials

        def ess_at(gamma: float) -> float:  # the ESS of base + γ·ll, in buf
            np.multiply(ll, gamma, out=buf)
            np.add(buf, base, out=buf)
            return self._ess_of(buf, out=buf)

        e_hi = ess_at(hi)
        if e_hi >= target:
            return hi
        # The bisection's answer without most of its 12 ESS evaluations (each an exp over
        # the set): a secant search (Illinois) brackets the root [a, b] — ESS(a) ≥ target >
        # ESS(b) — to within one cell of the bisection's grid (hi·2⁻¹²), stepping on grid
        # points; the bisection is then replayed and evaluates only a midpoint inside the
        # bracket. Like the bisection this takes the ESS to fall with γ (so a midpoint ≤ a
        # passes and one ≥ b fails; it does for a uniform base — where it does not, the
        # two may settle on different crossings): the same exponent bit for bit, with 4–8
        # evaluations instead of 13 (mean 6 on 90 bench updates that temper; 143 → 78 µs).
        top, lt = hi, math.log(target)
        cell = top * 2.0 ** -TEMPERING_STEPS
        b, fb = hi, math.log(e_hi) - lt
        # the secant's left end: γ = 0 with the ESS of a uniform set, P (the base is uniform
        # after a resampling; else this only steers the first step — no midpoint is ≤ 0, so
        # the bracket's a = 0 never answers for the bisection, and it needs no evaluation)
        a: float | None = 0.0
        fa = math.log(base.shape[0]) - lt
        if fa < 0:
            a = None  # a target above P: nothing reaches it, the bisection returns 0
        else:
            side = 0
            for _ in range(TEMPERING_STEPS):  # a cap; it takes 2–6
                ka, kb = math.floor(a / cell), math.ceil(b / cell)
                if kb - ka <= 1:
                    break
                r = b - fb * (b - a) / (fb - fa)
                g = min(max(round(r / cell), ka + 1), kb - 1) * cell
                e = ess_at(g)
                fg = math.log(e) - lt if e > 0 else -math.inf
                if fg >= 0:
                    a, fa = g, fg
                    if side == 1:
                        fb *= 0.5  # Illinois: the stale end's weight halves
                    side = 1
                else:
                    b, fb = g, fg
                    if side == -1:
                        fa *= 0.5
                    side = -1
        lo = 0.0
        for _ in range(TEMPERING_STEPS):
            mid = 0.5 * (lo + hi)
            if a is not None and mid <= a:
                ok = True
            elif mid >= b:
                ok = False
            else:
                ok = ess_at(mid) >= target
                if ok:
                    a = mid
                else:
                    b = mid
            if ok:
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
        better = int(np.count_nonzero(self._rival_ll > self._best_ll))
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
                parts.append(self._copies(self._rivals[:better], n_better))
            # the rest (a drop in likelihood): half around the best rivals (the places that
            # explain the scan best), half drawn by the scan from the whole free space
            rest = n_rand - n_better
            k = min(rest // 2, rest if self._rivals.shape[0] else 0)
            if k:
                parts.append(self._copies(self._rivals[:INJECT_TOP_RIVALS], k))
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
        :data:`RESEED_LOG_ODDS` is a hypothesis the filter cannot rule out, and each gets
        an equal share 1/h of the weight (h hypotheses, the track's own among them: its
        odds are a biased estimate, below 0 for a perfect twin, so they only decide
        *whether* it is a hypothesis). One whose neighbourhood (2 × :data:`RIVAL_SAME_XY_M`,
        :data:`RIVAL_SAME_YAW_RAD`) holds less than half of that gets n/h particles. Two
        identical rooms then both keep particles until the view tells them apart
        (resampling alone lets one of two equal clusters die out by chance within a few
        updates); the particles' weights, not this floor, then judge them."""
        q = np.flatnonzero((self._rival_age >= RESEED_MIN_AGE)
                           & (self._rival_odds >= RESEED_LOG_ODDS))[:MAX_RESEEDED]
        if cap <= 0 or q.size == 0:
            return np.zeros((0, 3))
        riv = self._rivals[q]
        d = self.poses[None, :, :] - riv[:, None, :]
        near = (np.hypot(d[..., 0], d[..., 1]) < 2 * RIVAL_SAME_XY_M) \
            & (np.abs(wrap(d[..., 2])) < RIVAL_SAME_YAW_RAD)
        mass = near.astype(np.float64) @ w
        # the track holds most of the weight; if its own rival is not among these, it is
        # one hypothesis more
        share = 1.0 / (q.size + (0 if mass.max() >= 0.5 else 1))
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
          weight exp(min(0, its log odds)): its odds are a history of about ten scans
          (:data:`RIVAL_FORGET`), like the track's, so a place that has kept explaining the
          scans as well as the track (a twin room) is as likely as the track, settled or not.
        """
        p = self.params
        d = self.poses - mean
        d[:, 2] = wrap(d[:, 2])
        cov = (d * w[:, None]).T @ d
        if self.settled < p.converged_min_updates:
            cov = cov + np.outer(self._jump, self._jump)
        doubt = (self.settled < p.converged_min_updates
                 or self.fit < p.recovery_inlier_fraction)
        if self._rivals.shape[0]:
            dr = self._rivals - mean
            dr[:, 2] = wrap(dr[:, 2])
            r = np.zeros(dr.shape[0])
            if doubt:
                r = np.exp(np.minimum(0.0, p.likelihood_exponent
                                      * (self._rival_ll - self._best_ll)))
            far = (np.hypot(dr[:, 0], dr[:, 1]) > p.track_jump_m) \
                & (self._rival_age >= RESEED_MIN_AGE)
            r = np.where(far, np.maximum(r, np.exp(np.minimum(0.0, self._rival_odds))), r)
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
