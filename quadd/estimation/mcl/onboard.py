"""MCL fed with scan-matching odometry and projected scans, answering with bus messages.

The same class runs on board (``estimation.mcl.onboard = true``: the estimation worker calls
:meth:`OnboardLocalizer.update` in its thread after each scan match) and off board (``quadd
ground`` feeds it the same two messages from telemetry).

The paper's rule — *a scan used to compute the odometry is not used again for the
likelihood* — is kept like this. The odometry pose O_k of scan k comes from matching scan k,
so when scan k is weighed, the motion that brought the particles to scan k must not contain
it. The particles are therefore moved from the odometry pose of the last weighed scan j to
the **constant-velocity extrapolation** of the m = ``VELOCITY_SCANS`` scans before k

    Ô_k = O_{k−1} ⊕ (O_{k−1−m}⁻¹ ⊕ O_{k−1}) · (t_k − t_{k−1}) / (t_{k−1} − t_{k−1−m}),

i.e. by Δ = O_j⁻¹ ⊕ Ô_k, and then weighed with scan k. Not the last increment alone (m = 1):
its error is in O_{k−1} and again in the step, and an update is due exactly when that step
carries Δ over ``update_min_d_m``, so the updates pick the increments that came out long
and count their error twice (the particles then run ahead of the vehicle, update after
update). Averaged over m increments, one
increment's error weighs 1/m in the step. When the caller passes the IMU's yaw
at each scan (``imu_yaw_rad``), the yaw of the extrapolated step is the IMU's yaw change
ψ_k − ψ_{k−1} instead (eq. 4's IMU part: the gyro knows when a turn starts, the
constant-velocity guess does not, and the IMU shares nothing with scan k). Δ holds scans
≤ k−1 only; scan j is in Δ but was weighed before and is never weighed again. After the
update the particles stand for the pose at scan k and are anchored at O_k, so an
extrapolation error costs one update and never accumulates. The reported pose is the
estimate carried forward from the anchor by odometry (reporting is not weighing).

A converged estimate is reported as converged only once it has a history: converged, and
explaining its scan (``recovery_inlier_fraction`` of the beams within ``inlier_distance_m``,
beams that end short on an unmapped object in front, a person, excused:
:func:`~quadd.estimation.mcl.raycast.scan_fit`),
at ``CLAIM_CONFIRM_UPDATES`` consecutive updates whose steps agree with the odometry's,
where the odometry's own covariance knows the step
(:class:`~quadd.estimation.mcl.claim.ClaimCheck`), and not while a look-alike place along a
corridor explains the last ``CLAIM_HISTORY_UPDATES`` scans as well
(:mod:`~quadd.estimation.mcl.aliases`); between updates, a scan the reported pose does not
explain withdraws the claim.

A filter update comes after ``update_min_d_m`` of travel or ``update_min_a_rad`` of turn, and
— once the filter has converged since its global initialisation — also after
``update_max_interval_s`` without one: a hovering vehicle crosses neither threshold while the
odometry that carries its reported pose random-walks, and a track lost while hovering
(position control lets go on the loss, so the vehicle hovers where it is) needs updates to
settle again: a new estimate is believed only after ``converged_min_updates`` updates, or
after one sweep of the rival pool (``rival_pool_every`` updates, motion or not) with no far
place contesting it and the look-alike search finding none at every update from then until
the claim (:mod:`~quadd.estimation.mcl.settle`: the pool alone need not hold the places a
corridor repeats; one look-alike found and the jump waits the full count). A global
initialisation waits for motion: its uniform cloud learns nothing from a repeated view.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from quadd.config.estimation import MclConfig
from quadd.estimation.mcl.aliases import Alias, AliasSearch
from quadd.estimation.mcl.claim import ClaimCheck
from quadd.estimation.mcl.estimate import Estimate
from quadd.estimation.mcl.filter import ParticleFilter, UpdateInfo
from quadd.estimation.mcl.likelihood import LikelihoodField, build_likelihood_field
from quadd.estimation.mcl.motion import between, compose, wrap
from quadd.estimation.mcl.params import FilterParams
from quadd.gridmap import GridMap
from quadd.msg.base import Message
from quadd.msg.state import Odometry, Particles, PlanarScan, Pose

#: The extrapolation uses at most this many scan periods (a dropped scan doubles dt; a long
#: gap is not a constant-velocity situation).
MAX_EXTRAPOLATION_RATIO = 3.0
#: The extrapolation's velocity is that of the odometry over this many scans (module docstring).
VELOCITY_SCANS = 5
#: Consecutive converged updates, consistent with the odometry, before a claim is reported.
CLAIM_CONFIRM_UPDATES = 3
#: Updates remembered by the look-alike search: a claim is withheld while another place
#: explains all their scans as well as the estimate.
CLAIM_HISTORY_UPDATES = 20


def _fraction(ahead_s: float, span_s: float, periods: int) -> float:
    """The share of a window of ``periods`` scan periods (``span_s`` [s]) to extrapolate by
    ``ahead_s`` [s]: at most ``MAX_EXTRAPOLATION_RATIO`` of its mean period ahead."""
    if span_s <= 0:
        return 1.0 / periods
    return min(ahead_s, MAX_EXTRAPOLATION_RATIO * span_s / periods) / span_s


def field_for(cfg: MclConfig, grid: GridMap) -> LikelihoodField:
    """The likelihood field of ``grid`` with the config's sensor model."""
    return build_likelihood_field(grid, sigma_hit_m=cfg.sigma_hit_m, z_hit=cfg.z_hit,
                                  z_rand=cfg.z_rand, max_range_m=cfg.max_beam_range_m)


def _odom_pose(o: Odometry) -> np.ndarray:
    return np.array([o.x_m, o.y_m, o.yaw_rad])


class OnboardLocalizer:
    """Global localization from a uniform start over the map's free space.

    Args:
        cfg: the ``[estimation.mcl]`` section.
        grid: the map.
        source: the ``Pose.source`` to report (``"onboard"`` or ``"ground"``).
        field: a prebuilt likelihood field of ``grid`` (to share one between instances).

    Call :meth:`update` once per scan, in scan order, with the odometry and projected scan of
    the same laser scan. Not thread-safe: one caller thread.
    """

    def __init__(self, cfg: MclConfig, grid: GridMap, *, source: str = "onboard",
                 field: LikelihoodField | None = None) -> None:
        self.cfg = cfg
        self.source = source
        self.field = field or field_for(cfg, grid)
        self.filter = ParticleFilter(self.field, FilterParams.from_config(cfg),
                                     np.random.default_rng(cfg.seed))
        self.filter.init_global(cfg.max_particles)
        fp = self.filter.params
        self._claims = ClaimCheck(CLAIM_CONFIRM_UPDATES, fp.converged_std_xy_m,
                                 fp.converged_std_yaw_rad,
                                 AliasSearch(self.field, fp.likelihood_exponent,
                                             fp.inlier_distance_m),
                                 CLAIM_HISTORY_UPDATES)
        self._claimed = False  # the claim check's verdict at the last update
        # (stamp, O) of the last scans: the velocity of the extrapolation
        self._prev: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            maxlen=VELOCITY_SCANS + 1)
        self._prev_imu_yaw: float | None = None
        self._anchor: np.ndarray | None = None  # O of the last weighed scan
        self._anchor_stamp = -math.inf  # stamp of the last weighed scan [s]
        self._cov_since = np.zeros((3, 3))  # summed increment covariance since the anchor
        self._estimate: Estimate | None = None
        self._tracked = False  # an estimate converged since the last global initialisation
        self._pose_seq = 0
        self._particles_seq = 0
        self._last_particles_stamp = -math.inf
        self.last_info: UpdateInfo | None = None
        self.updates = 0

    @property
    def estimate(self) -> Estimate | None:
        """The last filter estimate (at the last weighed scan), or None."""
        return self._estimate

    @property
    def lookalike(self) -> Alias | None:
        """The look-alike place that withheld the claim at the last update, or None."""
        return self._claims.alias

    def reset_global(self) -> None:
        """Forget everything and restart from a uniform distribution."""
        self.filter.init_global(self.cfg.max_particles)
        self._anchor = None
        self._estimate = None
        self._tracked = False
        self._claims.reset()
        self._claimed = False

    def _extrapolated(self, stamp: float, imu_dyaw: float | None) -> np.ndarray | None:
        """Ô_k: the last odometry pose moved on at the velocity of the last
        ``VELOCITY_SCANS`` increments (the yaw step from the IMU when known, else from the
        last increment), or None."""
        if len(self._prev) < 2:
            return None
        (t2, o2), (t3, o3), (t1, o1) = self._prev[0], self._prev[-2], self._prev[-1]
        ahead = max(stamp - t1, 0.0)
        # the window's displacement in O_{k−1}'s frame (the vehicle may have turned in it):
        # −(where O_{k−1−m} is seen from O_{k−1})
        frac = _fraction(ahead, t1 - t2, len(self._prev) - 1)
        step = np.zeros(3)
        step[:2] = -between(o1, o2)[:2] * frac
        # the yaw step: the IMU's when known, else the last increment's (a turn starts and
        # stops within a few scans, which a window's mean yaw rate smears, and the matcher's
        # yaw errs little)
        step[2] = imu_dyaw if imu_dyaw is not None else \
            float(wrap(o1[2] - o3[2])) * _fraction(ahead, t1 - t3, 1)
        return compose(o1, step)

    def update(self, odom: Odometry, planar: PlanarScan, imu_yaw_rad: float | None = None
               ) -> list[tuple[str, Message]]:
        """Feed the odometry and projected scan of one laser scan.

        Args:
            imu_yaw_rad: the IMU's yaw [rad] at the scan's stamp, if known (any fixed offset:
                only its change between consecutive scans is used).

        Returns:
            ``[("state.pose", Pose)]`` once the filter has an estimate, plus
            ``("mcl.particles", Particles)`` at most every ``particles_period_s``.

        Raises:
            ValueError: ``odom`` and ``planar`` come from different scans.
        """
        if odom.scan_seq != planar.scan_seq:
            raise ValueError(f"odometry of scan {odom.scan_seq} with planar scan "
                             f"{planar.scan_seq}")
        stamp = planar.stamp
        o_k = _odom_pose(odom)
        imu_dyaw = None
        if imu_yaw_rad is not None and self._prev_imu_yaw is not None:
            imu_dyaw = float(wrap(imu_yaw_rad - self._prev_imu_yaw))
        self._prev_imu_yaw = imu_yaw_rad
        o_hat = self._extrapolated(stamp, imu_dyaw)
        cov_k = np.asarray(odom.covariance, dtype=np.float64)
        weighed = o_hat is not None and self._step(planar, o_k, o_hat, cov_k)
        if not weighed:
            # the increment's covariance joins the *next* prediction (it came from scan k,
            # which is then past)
            self._cov_since = self._cov_since + cov_k
        self._prev.append((stamp, o_k))
        out: list[tuple[str, Message]] = []
        if self._estimate is None or self._anchor is None:
            return out
        pose = compose(self._estimate.pose, between(self._anchor, o_k))
        converged = self._estimate.converged and self._claimed
        if converged and not weighed:
            # between updates (a hovering vehicle makes none) a kidnap would go unnoticed:
            # a scan the reported pose does not explain withdraws the claim (reporting only,
            # the scan is not weighed)
            converged = self._explains(pose, planar.points_m)
        out.append(("state.pose", Pose(
            stamp=stamp, seq=self._pose_seq, x_m=float(pose[0]), y_m=float(pose[1]),
            yaw_rad=float(pose[2]), covariance=self._estimate.covariance,
            converged=converged, n_particles=self.filter.n, odom_seq=odom.seq,
            source=self.source)))
        self._pose_seq += 1
        if stamp - self._last_particles_stamp >= self.cfg.particles_period_s:
            poses, weights = self.filter.subsample(self.cfg.particles_shown)
            out.append(("mcl.particles", Particles(stamp=stamp, seq=self._particles_seq,
                                                   poses=poses, weights=weights)))
            self._particles_seq += 1
            self._last_particles_stamp = stamp
        return out

    def _step(self, planar: PlanarScan, o_k: np.ndarray, o_hat: np.ndarray,
              cov_k: np.ndarray) -> bool:
        """Weigh scan k (odometry pose ``o_k``, extrapolated pose ``o_hat``, its increment's
        covariance ``cov_k``) if an update is due; True if it was weighed."""
        stamp = planar.stamp
        if self._anchor is None:
            # first weighed scan: the global set is drawn from candidates scored by it
            self.filter.init_global(self.cfg.max_particles, points=planar.points_m)
            self._estimate = self.filter.estimate()
            self._tracked = self._estimate.converged
            self._claimed = self._claims.update(self._estimate.pose, self._estimate.converged,
                                                o_k, self.filter.select_beams(planar.points_m))
            self._anchor = o_k
            self._anchor_stamp = stamp
            self._cov_since = np.zeros((3, 3))
            return True
        delta = between(self._anchor, o_hat)
        max_dt = self.cfg.update_max_interval_s
        if (math.hypot(delta[0], delta[1]) >= self.cfg.update_min_d_m
                or abs(delta[2]) >= self.cfg.update_min_a_rad
                or (max_dt > 0 and stamp - self._anchor_stamp >= max_dt and self._tracked)):
            self.filter.predict(delta, self._cov_since)
            self._weigh(planar, o_k, cov_k)
            self._anchor_stamp = stamp
            return True
        return False

    def _explains(self, pose: np.ndarray, points_m: np.ndarray) -> bool:
        """Whether ``pose`` explains the scan: at least ``recovery_inlier_fraction`` of its
        selected beams end within ``inlier_distance_m`` of an obstacle, those that end short
        of the map's walls in free space excused (:meth:`ParticleFilter.fit_at`;
        ``points_m`` is reduced to the selected beams, beams already selected stay as they
        are)."""
        fit = self.filter.fit_at(pose, self.filter.select_beams(points_m))
        return fit >= self.cfg.recovery_inlier_fraction

    def _weigh(self, planar: PlanarScan, o_k: np.ndarray, cov_k: np.ndarray) -> None:
        """Weigh ``planar`` (scan k) and anchor the particles at O_k (only kept for the next
        prediction, which starts from scan k: O_k is not in this update's motion)."""
        # estimate between weighing and resampling: particles injected by the resampling
        # are judged by the next scan before they can move the estimate
        info = self.filter.update(planar.points_m, resample=False)
        self._estimate = self.filter.estimate()
        beams = self.filter.select_beams(planar.points_m)
        settling = self.filter.settling
        if settling.pending and not self._claimed:
            # a jump the rival pool has not contested in a sweep is believed early only while
            # the look-alike search, which knows the places the pool may never hold, finds none
            believed = settling.believed
            settling.looked(self._claims.lookalike(self._estimate.pose, o_k, beams) is not None)
            if settling.believed != believed:  # a verdict either way changes the estimate's
                self._estimate = self.filter.estimate()
        self._tracked = self._tracked or self._estimate.converged
        # a claim also needs its scan explained (as between updates, below)
        self._claimed = self._claims.update(
            self._estimate.pose,
            self._estimate.converged and self._explains(self._estimate.pose, beams), o_k,
            beams, self._cov_since + cov_k)  # the odometry's step: increments j+1 … k
        if self._claims.alias is not None:
            settling.looked(True)  # the claim's own search found one: no early belief
        resampled = self.filter.needs_resample(info.ess)
        injected = self.filter.resample() if resampled else 0
        self.last_info = UpdateInfo(info.ess, resampled, injected, self.filter.n,
                                    info.w_fast_over_slow)
        self._anchor = o_k
        self._cov_since = np.zeros((3, 3))
        self.updates += 1
