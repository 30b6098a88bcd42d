"""Monte Carlo localization (eq. 4–5): a particle filter on a likelihood-field map.

Pure and vectorised: the particle set is a (P, 3) array of map-frame poses and a (P,) array
of log weights; every random number comes from the injected ``np.random.Generator``, so a run
replays bit for bit from its seed. No I/O, no clock. One cycle (the caller decides *when*):

1. :meth:`ParticleFilter.predict` — eq. 4, sample the motion model with the increment Δ.
2. :meth:`ParticleFilter.update` — eq. 5, weight by the likelihood field with ``beams``
   beams, in log space, tempered (:mod:`.tempering`: neighbouring beams are not
   independent) through the scan's yaw-binned beam table (:mod:`.scantable`); then the
   rivals are tracked (:mod:`.rivals`: distinct places that explain the scans, each with
   log odds against the track) unless ``rivals`` is off. Once converged, the beams that
   end short on an unmapped object in front of the tracked pose (:func:`.raycast.classify`)
   are left out of the update, when the pose explains the rest: they say nothing about the
   pose, and kept, they would make any place with a wall where the object stands a rival
   that explains the scan better than the track.
3. :meth:`ParticleFilter.resample` — low-variance resampling with a KLD-chosen count
   (Fox 2003) between ``min_particles`` and ``max_particles`` (:mod:`.resampling`);
   augmented MCL (Thrun et al., *Probabilistic Robotics* Table 8.3) injects a fraction
   ``max(0, 1 − w_fast / (ρ · w_slow))`` (capped; ρ = ``recovery_ratio``) while the best
   particle explains fewer than ``recovery_inlier_fraction`` of the beams (those that end
   short on an unmapped object excused, :meth:`ParticleFilter.fit_at`), every rival that
   explains the scan better than the best particle is injected too, and every distinct
   hypothesis the particles are losing is re-seeded. Injected particles start lighter by
   the oversampling factor.
4. :meth:`ParticleFilter.estimate` — the weighted mean of the best cluster with an *honest*
   covariance (:mod:`.estimate`); ``converged`` also needs ``converged_min_updates``
   estimates since the last jump (a new hypothesis has to hold before it is believed), or
   fewer on evidence (:mod:`.settle`: one uncontested sweep of the rival pool, and the
   caller's look-alike search finding none, :attr:`ParticleFilter.settling`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadd.estimation.mcl import raycast
from quadd.estimation.mcl.estimate import Estimate, best_cluster, honest_covariance
from quadd.estimation.mcl.likelihood import LikelihoodField
from quadd.estimation.mcl.motion import sample_motion, wrap
from quadd.estimation.mcl.params import FilterParams
from quadd.estimation.mcl.places import held_elsewhere
from quadd.estimation.mcl.resampling import (
    COPIES_PER_BETTER_RIVAL,
    INJECT_TOP_RIVALS,
    jittered_copies,
    kld_bins,
    kld_particle_count,
    reseeded,
    systematic_counts,
    systematic_indices,
)
from quadd.estimation.mcl.rivals import Rivals
from quadd.estimation.mcl.scantable import ScanTable
from quadd.estimation.mcl.settle import Settling
from quadd.estimation.mcl.tempering import tempered_exponent

#: Candidates per particle of a global initialisation from a scan (sensor resetting).
GLOBAL_OVERSAMPLE = 20


_EVEN_PICKS: dict[tuple[int, int], np.ndarray] = {}


def _even_picks(n: int, m: int) -> np.ndarray:
    """(m,) int64 indices of ``m`` evenly spaced items of ``n`` (> m), first and last
    included. Cached (a scan's beam count rarely changes)."""
    idx = _EVEN_PICKS.get((n, m))
    if idx is None:
        if len(_EVEN_PICKS) > 64:
            _EVEN_PICKS.clear()
        idx = _EVEN_PICKS[n, m] = np.linspace(0, n - 1, m).round().astype(np.int64)
    return idx


@dataclass(frozen=True)
class UpdateInfo:
    """What one :meth:`ParticleFilter.update` did."""

    ess: float
    resampled: bool
    injected: int
    n_particles: int
    w_fast_over_slow: float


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
        self._w: np.ndarray | None = None  # weights() of the current log_w, once computed
        self.log_w = np.zeros(0)
        self.w_slow = 0.0
        self.w_fast = 0.0
        self.last_exponent = params.likelihood_exponent
        self.converged = False  # of the last estimate(): switches the tempering off
        self._last_beams = np.zeros((0, 2))  # the last weighed beams, guide the injection
        self._last_table: ScanTable | None = None  # the same, precomputed
        self._fit: float | None = 1.0  # fit of the last beams at the best particle, once known
        self._fit_of = (np.zeros(3), np.zeros((0, 2)))  # that pose and those beams
        self._best_ll = 0.0  # log-likelihood of the last scan at the best particle
        self._forget_track()

    def _forget_track(self) -> None:
        self._track: np.ndarray | None = None  # last best-cluster mean, moved by predict()
        self._fresh = False  # an update happened since the last estimate()
        p = self.params
        # the updates since the last change of mind and the evidence for it
        self.settling = Settling(p.converged_min_updates, p.rival_pool_every if p.rivals else 0)
        # the rival search (distinct places that explain the scans), started afresh with the
        # track; it draws from self.rng
        self.rivals = Rivals(self.field, -(-p.recovery_pool // p.rival_pool_every),
                             p.likelihood_exponent, p.beams)

    @property
    def confident(self) -> bool:
        """The last estimate converged and the best particle explains at least
        ``recovery_inlier_fraction`` of the last scan's beams: the rival search runs at its
        confident share (:data:`~quadd.estimation.mcl.rivals.CONFIDENT_SHARE`)."""
        return self.converged and self.fit >= self.params.recovery_inlier_fraction

    @property
    def fit(self) -> float:
        """:meth:`fit_at` of the last update's beams at its best particle (1.0 before the
        first update): computed when first read (its ray test is the costly part of a lost
        filter's fit, and a filter that is not converged and injects nothing never reads it)."""
        if self._fit is None:
            self._fit = self.fit_at(*self._fit_of)
        return self._fit

    @property
    def n(self) -> int:
        return self.poses.shape[0]

    @property
    def log_w(self) -> np.ndarray:
        """(P,) the particles' log weights (unnormalised). Assign a new array to change
        them (the normalised weights are cached until then)."""
        return self._log_w

    @log_w.setter
    def log_w(self, value: np.ndarray) -> None:
        self._log_w = value
        self._w = None

    def weights(self) -> np.ndarray:
        """(P,) normalised weights (read-only: computed once per set of log weights, which
        the update, the estimate and the resampling all read)."""
        if self._w is None:
            w = np.subtract(self._log_w, np.maximum.reduce(self._log_w))
            np.exp(w, out=w)
            w /= np.add.reduce(w)
            w.flags.writeable = False
            self._w = w
        return self._w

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
        ll = table.log_likelihood(cand, group=False)  # uniform draws: none share a cell
        gamma = self._tempering(ll, target=float(n), base=np.zeros(cand.shape[0]))
        w = np.exp(gamma * (ll - ll.max()))
        out: np.ndarray = cand[systematic_indices(w / w.sum(), n, self.rng)]
        return out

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
        # a NaN or infinite endpoint fails the range test (comparisons with NaN are false)
        ok = r2 < self.field.max_range_m ** 2
        ok &= r2 > 0
        within = ok.nonzero()[0]
        if within.shape[0] > self.params.beams:
            within = within[_even_picks(within.shape[0], self.params.beams)]
        out: np.ndarray = pts[within]
        return out

    def fit_at(self, pose: np.ndarray, beams: np.ndarray) -> float:
        """The fraction of the selected ``beams`` ((N, 2) [m], level frame) that end within
        ``inlier_distance_m`` of a wall seen from ``pose`` (3,), the beams that end short in
        free space on something at most ``short_max_extent_m`` wide (an unmapped obstacle in
        front) excused up to ``short_max_fraction`` of them (:func:`.raycast.scan_fit`).
        The fit is only ever compared with ``recovery_inlier_fraction``: the beams are
        classified only where excusing could carry it across."""
        p = self.params
        fit, _ = raycast.scan_fit(self.field, pose, beams, p.inlier_distance_m,
                                  p.short_max_fraction, p.short_max_extent_m,
                                  p.recovery_inlier_fraction)
        return fit

    def update(self, points: np.ndarray, *, resample: bool = True) -> UpdateInfo:
        """Weight the particles by the scan ``points`` ((N, 2) [m], level frame of the vehicle);
        resample when the effective sample size is low (unless ``resample`` is False).

        A scan with no usable beam changes nothing (ess reported as the current one).
        """
        pts = self.select_beams(points)
        p = self.params
        if pts.shape[0] == 0:
            return UpdateInfo(self.ess(), False, 0, self.n, 1.0)
        if self.converged and self._track is not None:
            # beams stopped by something unmapped in front of the tracked pose say nothing
            # of the pose: kept, they would make a place with a wall there a better rival
            pts = raycast.unoccluded(self.field, self._track, pts, p.inlier_distance_m,
                                     p.short_max_fraction, p.short_max_extent_m,
                                     p.recovery_inlier_fraction)
        # built in the rival history's next slot (kept there without a copy)
        table = self.field.scan_table(pts, self.rivals.table_buffer(pts.shape[0])
                                      if p.rivals else None)
        ll, values, counts = table.score_grouped(self.field.pose_cells(self.poses))
        self._last_beams, self._last_table = pts, table
        best = int(np.argmax(ll))
        self._best_ll = float(ll[best])
        self._fit, self._fit_of = None, (self.poses[best].copy(), pts)
        self._fresh = True
        if p.rivals:
            held = held_elsewhere(self.poses, ll, best)
            self.rivals.track(table, self.poses[best], self.poses[held], ll[held],
                              self._best_ll, self.rng, confident=self.confident)
        # augmented MCL: average likelihood per beam (a geometric mean makes it independent of
        # how many beams were used)
        m = ll[best]  # the max
        e = np.subtract(ll, m)
        log_avg = (m + math.log(float(np.add.reduce(np.exp(e, out=e))) / e.shape[0])) / pts.shape[0]
        w_avg = math.exp(log_avg)
        if self.w_slow == 0.0:
            self.w_slow = self.w_fast = w_avg
        else:
            self.w_slow += p.recovery_alpha_slow * (w_avg - self.w_slow)
            self.w_fast += p.recovery_alpha_fast * (w_avg - self.w_fast)
        gamma = self._tempering(ll, groups=None if values is None or counts is None
                                else (values, counts))
        log_w = self.log_w + gamma * ll
        log_w -= np.maximum.reduce(log_w)
        self.log_w = log_w
        self.last_exponent = gamma
        ess = self.ess()
        ratio = self.w_fast / self.w_slow
        if resample and self.needs_resample(ess):
            injected = self.resample()
            return UpdateInfo(ess, True, injected, self.n, ratio)
        return UpdateInfo(ess, False, 0, self.n, ratio)

    def _tempering(self, ll: np.ndarray, target: float | None = None,
                   base: np.ndarray | None = None,
                   groups: tuple[np.ndarray, np.ndarray] | None = None) -> float:
        """The likelihood exponent of this update (:func:`.tempering.tempered_exponent`):
        ``likelihood_exponent``, lowered until the ESS after the update is at least
        ``min_ess_fraction`` × P (or ``target``). Once the filter has converged (last
        :meth:`estimate`), the full exponent applies: tracking needs every scan's
        information to hold the pose against odometry drift. ``groups`` (the distinct
        values of ``ll`` and their counts, :meth:`.ScanTable.score_grouped`): while the
        particles' own weights are all equal (after a resampling), the ESS is computed over
        those values."""
        p = self.params
        if base is None:
            if self.converged:
                return p.likelihood_exponent
            base = self.log_w
        if target is None:
            target = p.min_ess_fraction * base.shape[0]
        if groups is not None and base.shape[0] and base.min() == base.max():
            values, counts = groups
            return tempered_exponent(values, np.full(values.shape[0], base[0]),
                                     p.likelihood_exponent, target, counts)
        return tempered_exponent(ll, base, p.likelihood_exponent, target)

    def needs_resample(self, ess: float) -> bool:
        """True when ``ess`` is below ``resample_ess_ratio`` × the particle count."""
        return ess < self.params.resample_ess_ratio * self.n

    def ess(self) -> float:
        """Effective sample size 1 / Σ w² of the normalised weights."""
        w = self.weights()
        return float(1.0 / np.dot(w, w))

    # -- resampling ------------------------------------------------------------------------
    def resample(self) -> int:
        """Low-variance resampling with a KLD-chosen count and augmented-MCL injection.

        The count: a systematic draw of ``max_particles`` tells how many KLD bins the
        posterior occupies (k); the new set has ``clip(kld(k), min, max)`` particles, drawn
        by a second systematic pass. Returns the number of injected random particles.
        """
        p = self.params
        w = self.weights()
        cum = w.cumsum()  # both systematic draws read it
        probe = systematic_counts(cum, p.max_particles, self.rng)
        # the probe's distinct particles occupy the same bins as all of it
        k = kld_bins(self.poses.compress(probe > 0, axis=0), p.kld_bin_xy_m,
                     p.kld_bin_yaw_rad)
        n = min(max(kld_particle_count(k, p.kld_err, p.kld_z), p.min_particles),
                p.max_particles)
        frac = 0.0
        # inject only when lost: the likelihood fell (w_fast < w_slow) *and* the best particle
        # explains few beams — the ratio alone dips on real data while tracking well
        if p.recovery_max_fraction > 0 and self.w_slow > 0 \
                and self.fit < p.recovery_inlier_fraction:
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
        seeded = reseeded(self.poses, w, self.rivals.hypotheses(), n, cap - n_rand, self.rng)
        n_new = n_rand + seeded.shape[0]
        counts = probe if n - n_new == p.max_particles else systematic_counts(
            cum, n - n_new, self.rng)
        # the copies by row (np.repeat along axis 0, not a gather of repeated indices)
        parts = [np.repeat(self.poses, counts, axis=0), seeded]
        if n_rand:
            parts.extend(self._injected(n_rand, better))
        self.poses = np.concatenate(parts) if len(parts) > 2 or seeded.shape[0] else parts[0]
        log_w = np.full(n, -math.log(n))
        if n_rand:
            # the injected particles were picked by the last scan among `oversample` × more
            # candidates: they start that much lighter (the importance correction of the
            # guided draw), so one lucky fit cannot steal the estimate from a tracked pose
            log_w[n - n_rand:] -= math.log(GLOBAL_OVERSAMPLE)
        self.log_w = log_w
        out: int = n_new
        return out

    def _injected(self, n_rand: int, better: int) -> list[np.ndarray]:
        """The ``n_rand`` injected particles: copies of the ``better`` rivals that explain
        the scan better than every particle, and the rest (a drop in likelihood) half around
        the best rivals (the places that explain the scan best), half drawn by the scan from
        the whole free space."""
        parts = []
        n_better = min(better * COPIES_PER_BETTER_RIVAL, n_rand)
        if n_better:
            parts.append(jittered_copies(self.rivals.poses[:better], n_better, self.rng))
        rest = n_rand - n_better
        k = min(rest // 2, rest if self.rivals.poses.shape[0] else 0)
        if k:
            parts.append(jittered_copies(self.rivals.poses[:INJECT_TOP_RIVALS], k, self.rng))
        if rest > k:
            parts.append(self._scan_guided(rest - k, self._last_table))
        # the injected particles answer this drop in likelihood; do not inject again for the
        # same drop
        self.w_fast = self.w_slow = 0.5 * (self.w_fast + self.w_slow)
        return parts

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
        mean, best_w, n_clusters = best_cluster(self.poses, w, p.cluster_cell_m)
        if self._fresh or self._track is None:  # once per update
            self._follow(mean, w, best_w)
        unsettled = not self.settling.believed
        cov = self._covariance(w, mean, self.settling.jump if unsettled else None,
                               unsettled or self.fit < p.recovery_inlier_fraction)
        conv = self._tight(best_w, cov) and not unsettled
        self.converged = conv
        return Estimate(mean, cov, conv, best_w, n_clusters)

    def _covariance(self, w: np.ndarray, mean: np.ndarray, jump: np.ndarray | None,
                    doubt: bool) -> np.ndarray:
        """:func:`.estimate.honest_covariance` of the particles (weights ``w``) about
        ``mean``, with the ``jump`` and the ``doubt`` given."""
        p = self.params
        return honest_covariance(self.poses, w, mean, jump=jump, doubt=doubt,
                                 rivals=self.rivals, best_ll=self._best_ll,
                                 exponent=p.likelihood_exponent, far_m=p.track_jump_m)

    def _tight(self, best_w: float, cov: np.ndarray) -> bool:
        """The best cluster holds ``converged_weight`` and ``cov`` (3, 3) is within the
        converged bounds."""
        p = self.params
        std_xy = math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2])))
        return bool(best_w >= p.converged_weight and std_xy <= p.converged_std_xy_m
                    and math.sqrt(cov[2, 2]) <= p.converged_std_yaw_rad)

    def _follow(self, mean: np.ndarray, w: np.ndarray, best_w: float) -> None:
        """Follow the estimate's changes of mind (:attr:`settling`): a best-cluster mean more
        than ``track_jump_m`` from the previous one (moved by the predictions since) is a
        jump to another hypothesis. While the count runs (a jump not yet held
        ``converged_min_updates``), an update is uncontested when the estimate would be
        converged but for the count — the particles (normalised weights ``w``, the best
        cluster's share ``best_w``) in one tight cluster and no rival explaining the scan
        about as well (the covariance in doubt, without the jump) — and no carried rival
        farther away contests it by its history either (:meth:`.Rivals.contested`; the
        rival search ran in the update). Once per update."""
        fresh = self._fresh
        self._fresh = False
        p = self.params
        jump = None
        if self._track is not None:
            d = mean - self._track
            d[2] = wrap(d[2])
            if math.hypot(d[0], d[1]) > p.track_jump_m:
                jump = d
        # this update's rival search is evidence too (none without the search, or before
        # the first update), counted while it can shorten the wait
        clear = fresh and p.rivals and (
            jump is not None or self.settling.settled < p.converged_min_updates) \
            and self._tight(best_w, self._covariance(w, mean, None, True)) \
            and not self.rivals.contested(mean, self._best_ll, p.track_jump_m)
        self.settling.follow(jump, clear, first=self._track is None)
        self._track = mean.copy()

    def subsample(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """At most ``m`` particles for display: ((M, 3) float32 poses, (M,) float32 weights
        renormalised over the subsample)."""
        m = min(m, self.n)
        idx = np.linspace(0, self.n - 1, m).round().astype(np.int64) if m else np.zeros(0, int)
        w = self.weights()[idx]
        s = w.sum()
        return self.poses[idx].astype(np.float32), (w / s if s > 0 else w).astype(np.float32)
