"""The rival search of Monte Carlo localization: distinct places that explain the scans.

Each rival has log odds against the track. Every update (:meth:`Rivals.track`) scores a
slice (``recovery_pool / rival_pool_every``) of uniform free-space poses by the scan alone
and climbs its best, climbs the best carried rivals (the first few every time, the others
in turns, :data:`SEARCH_TURNS`), adds the particles' best other places
(:func:`.places.held_elsewhere`: the set may hold a place before the pool finds it),
hill-climbs the new ones to their peaks, judges them on the last :data:`RIVAL_HISTORY`
scans, re-scores and judges every carried rival, and carries all of them with the vehicle's
motion
(:meth:`Rivals.move`) — a kidnap into a look-alike place keeps the likelihood up, so the
averages alone never notice it, but a better rival does; a twin room keeps even odds until the
view tells them apart. The particle filter (:mod:`.filter`) reads them: it injects the rivals
that explain the scan better than its best particle, re-seeds the distinct hypotheses it is
losing (:meth:`Rivals.hypotheses`) and counts them in its honest covariance.

Pure: every random number comes from the generator the caller passes in (the filter's own, so
a run replays bit for bit from its seed). No I/O, no clock.
"""

from __future__ import annotations

import math

import numpy as np

from quadd.estimation.mcl.likelihood import LikelihoodField
from quadd.estimation.mcl.motion import compose, wrap
from quadd.estimation.mcl.places import (
    REFINE_STEPS,
    climb,
    distinct,
    same_place,
)
from quadd.estimation.mcl.scantable import (
    NOT_FREE_PENALTY_PER_BEAM,
    YAW_BINS,
    PoseCells,
    ScanTable,
)

#: Every n-th beam ranks a slice of the rival pool (the best then on all beams): the pool
#: only has to find the basins. The slice is ranked in two stages: all of it on every
#: RIVAL_POOL_FIRST_STRIDE-th beam (a subset of the former), its best POOL_SHORTLIST on every
#: RIVAL_POOL_BEAM_STRIDE-th: the poses the finer ranking keeps are near the top of the
#: coarser one too, so the shortlist loses none of them while most of the slice is ruled
#: out on half the beams.
RIVAL_POOL_BEAM_STRIDE = 3
RIVAL_POOL_FIRST_STRIDE = 2 * RIVAL_POOL_BEAM_STRIDE
POOL_SHORTLIST = 256
#: Best poses of each pool slice scored on all beams, and how many of those are climbed.
FRESH_RIVALS = 64
REFINE_FRESH = 8
#: While the filter is confident (converged, its best particle explaining the scan), the
#: search for new places runs at 1/CONFIDENT_SHARE of its size (the pool slice, the fresh
#: poses scored on all beams and those climbed) and only the best CONFIDENT_CARRIED carried
#: rivals (the track's own among them) are climbed: a converged filter has no rival that
#: counts (its honest covariance would say so), and a kidnap or a lost track costs the fit,
#: which brings the full search back at the next update.
CONFIDENT_SHARE = 8
CONFIDENT_CARRIED = 2
#: The carried rivals' climbs take turns: every update climbs the CONFIDENT_CARRIED best,
#: and of the rest of the best REFINE_CARRIED every SEARCH_TURNS-th (those at ranks
#: CONFIDENT_CARRIED + turn, + turn + SEARCH_TURNS, …): each is climbed every
#: SEARCH_TURNS updates, and every update climbs about as many poses (its fresh ones
#: and its share of the carried), so no step pays for more of the search than another.
SEARCH_TURNS = 2
#: The best carried rivals climbed, in turns (they move with predict(), without noise: the
#: climb keeps them at their peak as the particles' noise keeps the cloud at its own; its
#: coarse step covers the error of a turn's first extrapolated steps).
REFINE_CARRIED = 16
#: Forgetting of a rival's log odds per update: they sum the (tempered) log-likelihood
#: differences to the track of about the last 1/(1 − λ) = 20 updates (2 m at the default
#: update distance), so a twin place that keeps explaining the scans as well as the track
#: keeps odds ≈ 0, one worse by 1 nat per scan settles near 20 × (−γ), and the random walk
#: of a twin's noise stays bounded.
RIVAL_FORGET = 0.95
#: Most one update can take from (or, negated, add to) a rival's log odds [nat]: a carried
#: rival lags its peak for a scan now and then (a turn starts; a fresh one's climb stopped
#: short of its peak), and one such scan must not erase a twin; a place worse scan after scan
#: still falls.
RIVAL_EVIDENCE_FLOOR = -2.0
#: A (tempered) log-likelihood difference below this is a miss, not a glitch: it costs half
#: of it, so the old place after a kidnap falls in one or two updates, not ten.
RIVAL_MISS_LOG_ODDS = -40.0
#: Past updates kept to judge a fresh rival by its history (about 1/(1 − λ)): its poses at
#: those scans (the rival moved back by the odometry since) are scored on them, so a place
#: that only looks like the vehicle's *current* view (a mirror image of a hall end) has the
#: track's history against it from the start, while a twin room has it for it. The ring of
#: their beam tables is (RIVAL_HISTORY + 1) × YAW_BINS × beams int32 (5.2 MB at 60 beams).
RIVAL_HISTORY = 20
#: A rival whose log odds exceed this (1/8 as likely as the track) is a distinct hypothesis
#: the resampling must keep alive: if the particles near it hold less than half of its share,
#: it is re-seeded.
RESEED_LOG_ODDS = math.log(1 / 8)
#: Updates a rival must have been carried before it is re-seeded or counted in the covariance
#: by its odds (one lucky scan is not a hypothesis), and the most rivals re-seeded per
#: resampling.
RESEED_MIN_AGE = 3
MAX_RESEEDED = 4


_FORGET_WEIGHTS: dict[int, np.ndarray] = {}


def _climbed(n: int, turn: int, confident: bool) -> np.ndarray:
    """Indices among ``n`` carried rivals (best first) climbed at this update: the
    :data:`CONFIDENT_CARRIED` best, and unless ``confident`` those of the best
    :data:`REFINE_CARRIED` whose turn (of :data:`SEARCH_TURNS`) it is."""
    first = np.arange(min(CONFIDENT_CARRIED, n))
    if confident:
        return first
    rest = np.arange(CONFIDENT_CARRIED + turn, min(REFINE_CARRIED, n), SEARCH_TURNS)
    return np.concatenate([first, rest])


def _forget_weights(h: int) -> np.ndarray:
    """(h,) :data:`RIVAL_FORGET` ** (h, h − 1, …, 1): the weights of h remembered scans,
    oldest first. Cached."""
    if h not in _FORGET_WEIGHTS:
        _FORGET_WEIGHTS[h] = RIVAL_FORGET ** np.arange(h, 0, -1)
    return _FORGET_WEIGHTS[h]


class Rivals:
    """The rival search of one filter (see the module docstring): its state and the steps
    the filter calls (:meth:`move` in its prediction, :meth:`track` in its update).

    Attributes (best first, by the last scan's log-likelihood; read by the filter):
        poses: (R, 3) the rivals' map-frame poses (x_m, y_m, yaw_rad), carried by :meth:`move`.
        ll: (R,) their log-likelihood of the last scan.
        odds: (R,) their log odds against the track (forgetful sum of γ·(ℓ_rival − ℓ_ref),
            ≤ 0).
        age: (R,) int64 updates survived.

    Args:
        field: the map's precomputed likelihood field.
        pool: uniform free-space poses scored per update (``recovery_pool /
            rival_pool_every``, rounded up).
        exponent: the likelihood exponent γ (``likelihood_exponent``).
        beams: the beams per scan the history ring is sized for (``beams``).
    """

    def __init__(self, field: LikelihoodField, pool: int, exponent: float, beams: int) -> None:
        self.field = field
        self.pool = pool
        self.exponent = exponent
        self.beams = beams
        # rivals: distinct places that explain the scans, carried by move(), best first:
        # poses (R, 3), log-likelihood of the last scan (R,), log odds against the track
        # (forgetful sum of γ·(ℓ_rival − ℓ_ref), ≤ 0, (R,)), updates survived (R,)
        self.poses = np.zeros((0, 3))
        self.ll = np.zeros(0)
        self.odds = np.zeros(0)
        self.age = np.zeros(0, dtype=np.int64)
        # the last RIVAL_HISTORY updates, oldest first: their scans and (H, 3) the vehicle's
        # motion since each (moved by move())
        self._past: list[int] = []  # ring slots of the remembered scans, oldest first
        self._past_motion = np.zeros((0, 3))
        # the remembered scans' beam tables in a ring (slot, yaw bin, beam: a pose reads one
        # contiguous row per scan), the beams each uses (a scan with fewer beams masks the
        # rest) and the next slot to write; one slot more than the history, so that the next
        # scan's table can be built in it (:meth:`table_buffer`) while the history is read
        self._ring = np.zeros((RIVAL_HISTORY + 1, YAW_BINS, 0), dtype=np.int32)
        self._ring_beams = np.zeros((RIVAL_HISTORY + 1, 0), dtype=np.uint8)
        self._ring_next = 0
        self._lent: np.ndarray | None = None  # the slot table_buffer() lent out, if any
        self._updates = 0  # track() calls: whose turn it is to be climbed (SEARCH_TURNS)

    def move(self, delta: np.ndarray, track: np.ndarray | None = None) -> np.ndarray | None:
        """Carry the rivals and the motions since the remembered scans by the increment
        ``delta`` (dx_m, dy_m, dyaw_rad; the vehicle's previous level frame), without noise
        (a rival is a hypothesis too: it moves like the vehicle), and with them the filter's
        ``track`` (3,) or None; returns the track moved (None stays None)."""
        # the track, the rivals and the motions since the remembered scans, moved in one
        # compose (row by row the same arithmetic; three small calls cost three times the
        # overhead)
        nr, nm = self.poses.shape[0], self._past_motion.shape[0]
        rows = [self.poses, self._past_motion]
        if track is not None:
            rows.append(track[None, :])
        if len(rows) > 2 or nr + nm:
            moved = compose(np.concatenate(rows), delta)
            self.poses, self._past_motion = moved[:nr], moved[nr:nr + nm]
            if track is not None:
                track = moved[nr + nm]
        return track

    def table_buffer(self, n_beams: int) -> np.ndarray | None:
        """The ring slot the next remembered scan's table goes to, as a (:data:`YAW_BINS`,
        ``n_beams``) buffer to build that table in (:meth:`ScanTable.build`'s ``out``: the
        history then keeps it without a copy), or None when the scan does not fill a slot
        (fewer beams than the ring's, or more: :meth:`track` copies it in then). Valid until
        the next :meth:`track`; the table built in it stays valid :data:`RIVAL_HISTORY`
        updates more."""
        nb = self._ring.shape[2]
        if nb == 0 and n_beams <= self.beams:  # the first scan: the ring is sized now
            nb = self._resize(self.beams)
        if n_beams != nb:
            return None
        out: np.ndarray = self._ring[self._ring_next]
        self._lent = out
        return out

    def _resize(self, nb: int) -> int:
        """A ring of ``nb`` beams per scan, the history emptied; returns nb."""
        self._ring = np.zeros((RIVAL_HISTORY + 1, YAW_BINS, nb), dtype=np.int32)
        self._ring_beams = np.zeros((RIVAL_HISTORY + 1, nb), dtype=np.uint8)
        self._past, self._past_motion = [], np.zeros((0, 3))
        return nb

    def hypotheses(self) -> np.ndarray:
        """(Q, 3) the rivals the resampling must keep alive, best first: carried ≥
        :data:`RESEED_MIN_AGE` updates with log odds ≥ :data:`RESEED_LOG_ODDS`, at most
        :data:`MAX_RESEEDED`."""
        q = ((self.age >= RESEED_MIN_AGE)
             & (self.odds >= RESEED_LOG_ODDS)).nonzero()[0][:MAX_RESEEDED]
        return self.poses[q]

    def contested(self, mean: np.ndarray, best_ll: float, far_m: float) -> bool:
        """Whether a carried rival farther than ``far_m`` [m] from the estimate ``mean`` (3,)
        is at least :data:`RESEED_LOG_ODDS` as likely as the track, by its history (its log
        odds, once carried :data:`RESEED_MIN_AGE` updates, as the covariance counts them) or
        by the last scan alone (γ·(ℓ_rival − ``best_ll``), the best particle's
        log-likelihood): another place the search cannot yet rule out."""
        # the likely ones first (few), then whether one of them is far
        likely = self.ll >= best_ll + RESEED_LOG_ODDS / self.exponent
        likely |= (self.odds >= RESEED_LOG_ODDS) & (self.age >= RESEED_MIN_AGE)
        if not np.logical_or.reduce(likely):  # (np.any's wrapper costs more than the test)
            return False
        d = self.poses[likely, :2] - mean[:2]
        d *= d
        return bool(np.logical_or.reduce(d[:, 0] + d[:, 1] > far_m * far_m))

    def track(self, table: ScanTable, track_pose: np.ndarray, held: np.ndarray | None,
              held_ll: np.ndarray | None, best_ll: float, rng: np.random.Generator, *,
              confident: bool = False) -> None:
        """Carry the rivals to this scan and look for new ones (best first, distinct places).

        Each update re-scores the carried rivals, scores a fresh slice of
        ``recovery_pool / rival_pool_every`` uniform free-space poses (:meth:`_scored`; the
        best :data:`REFINE_FRESH` climbed to their peaks) and climbs the carried rivals whose
        turn it is (:meth:`_climbed`): a wide pool is what finds a narrow basin, and spread
        over updates it costs a slice each while the rivals it found stay.
        The places the particle set holds besides the track, ``held`` ((K, 3), their
        log-likelihoods ``held_ll`` (K,), from :func:`.places.held_elsewhere`), join the
        fresh poses where no carried rival is (the resampling alone could lose a twin room first).
        The best particle ``track_pose`` (x_m, y_m, yaw_rad) joins the fresh poses unless a
        carried rival is already there, so the track has one rival of its own, carried and
        climbed like the others: its log-likelihood ℓ_ref is the fair reference (the best of
        hundreds of particles beats any single climbed pose by luck).
        A rival's log odds against the track forget the past by :data:`RIVAL_FORGET` per
        update and add γ·(ℓ_rival − ℓ_ref) of this scan (:meth:`_judged`); a fresh rival
        starts with the odds it would have had if carried through the last
        :data:`RIVAL_HISTORY` updates (:meth:`_history_odds`). A rival that explains this
        scan better than the best particle (its log-likelihood ``best_ll``) stays whatever
        its odds. While the filter is ``confident`` the search is smaller (see
        :data:`CONFIDENT_SHARE`). Every random number comes from ``rng`` (the filter's
        generator).
        """
        share = CONFIDENT_SHARE if confident else 1
        turn = self._updates % SEARCH_TURNS
        self._updates += 1
        by_ll, old, old_ll, cand, cand_ll, track_ll = self._scored(table, track_pose, rng,
                                                                   share)
        if held is not None and held_ll is not None and held.shape[0]:  # scored already
            # only places no carried rival holds: a tracked place keeps its odds (a fresh copy
            # judged on the history alone would outlive them while the view refutes it)
            new = ~same_place(held[:, None, :], self.poses[None, :, :]).any(axis=1)
            cand = np.concatenate([cand, held[new]])
            cand_ll = np.concatenate([cand_ll, held_ll[new]])
        near = same_place(old, track_pose).nonzero()[0]
        if near.size:
            ref_i = int(near[0])  # the best carried rival at the track
        else:
            ref_i = old.shape[0]
            cand = np.concatenate([track_pose[None, :], cand])
            cand_ll = np.concatenate([track_ll, cand_ll])
        # a pool pose lies somewhere in its basin: climb the best fresh and carried rivals
        # to their peaks (one batch), so all are compared fairly
        ci = _climbed(old.shape[0], turn, confident)
        mo = ci.shape[0]
        top = np.concatenate([old[ci], cand])
        top_ll = np.concatenate([old_ll[ci], cand_ll])
        climb(table, top, top_ll, top.shape[0], REFINE_STEPS, rng)
        old[ci], old_ll[ci] = top[:mo], top_ll[:mo]
        cand = top[mo:]
        riv, lls = np.concatenate([old, cand]), np.concatenate([old_ll, top_ll[mo:]])
        ref = float(lls[ref_i])
        odds = self._judged(lls, ref, self.odds[by_ll],
                            self._history_odds(cand, riv[ref_i])
                            if self._may_live(top_ll[mo:], ref, best_ll)
                            else np.zeros(cand.shape[0]))
        # a fresh rival was judged on the remembered scans as if carried through them
        ages = np.concatenate([self.age[by_ll] + 1,
                               np.full(cand.shape[0], len(self._past), dtype=np.int64)])
        keep = distinct(riv, lls, odds, best_ll)
        self.poses, self.ll = riv[keep], lls[keep]
        self.odds, self.age = odds[keep], ages[keep]
        # this scan joins the history (its motion since: none yet)
        self._remember(table)

    def _scored(self, table: ScanTable, track_pose: np.ndarray, rng: np.random.Generator,
                share: int = 1) -> tuple[np.ndarray, ...]:
        """This scan's scores: the carried rivals re-scored and sorted best first, and the
        best :data:`REFINE_FRESH` of a fresh pool slice as poses (each count divided by
        ``share``, rounded up).

        Returns:
            (by_ll (R,) the carried rivals' order, their poses (R, 3) and log-likelihoods
            (R,) in that order, the fresh poses (F, 3) and log-likelihoods (F,), and the
            track pose's log-likelihood (1,)).
        """
        n_old = self.poses.shape[0]
        # the pool slice as cells and yaw bins (all the score reads of a pose): only its
        # best become poses
        known = self.field.pose_cells(np.concatenate([self.poses, track_pose[None, :]]))
        pool = self.field.sample_free_cells(-(-self.pool // share), rng)
        # ranked by the beam sums (all free: the same order as the log-likelihood's), in
        # two stages (RIVAL_POOL_FIRST_STRIDE)
        first = table.subset(RIVAL_POOL_FIRST_STRIDE).sums(pool)
        k = min(-(-POOL_SHORTLIST // share), first.shape[0])
        short = np.negative(first, out=first).argpartition(k - 1)[:k]
        coarse = table.subset(RIVAL_POOL_BEAM_STRIDE).sums(
            PoseCells(pool.base[short], pool.yaw_bin[short], pool.ok[short]))
        k = min(-(-FRESH_RIVALS // share), k)
        sel = short[np.negative(coarse, out=coarse).argpartition(k - 1)[:k]]
        # the carried rivals, the track and the pool's best on all beams: one score call,
        # the pool's as the cells drawn: only the few climbed become poses
        every = table.score(PoseCells(np.concatenate([known.base, pool.base[sel]]),
                                      np.concatenate([known.yaw_bin, pool.yaw_bin[sel]]),
                                      np.concatenate([known.ok, pool.ok[sel]])))
        by_ll = (-every[:n_old]).argsort(kind="stable")
        by_fresh = (-every[n_old + 1:]).argsort(kind="stable")[:-(-REFINE_FRESH // share)]
        # scored once: the climb starts there
        cand = self.field.free_poses(pool, sel[by_fresh], rng)
        return (by_ll, self.poses[by_ll], every[by_ll], cand, every[n_old + 1 + by_fresh],
                every[n_old:n_old + 1])

    def _may_live(self, fresh_ll: np.ndarray, ref: float, best_ll: float) -> bool:
        """Whether a fresh rival of log-likelihood ``fresh_ll`` (F,) can outlive this update
        whatever its history (:meth:`distinct`'s test): one that explains the scan better
        than every particle (``best_ll``) stays, and one within :data:`RIVAL_MISS_LOG_ODDS`
        of the track's ``ref`` may have the odds to. Every other one misses this scan, which
        costs it more than :data:`~.places.RIVAL_DROP_LOG_ODDS` (its history only lowers
        that): none of them needs its history scored."""
        return bool(np.logical_or.reduce((self.exponent * (fresh_ll - ref) >= RIVAL_MISS_LOG_ODDS)
                                         | (fresh_ll > best_ll)))

    def _judged(self, lls: np.ndarray, ref: float, carried_odds: np.ndarray,
                fresh_odds: np.ndarray) -> np.ndarray:
        """(R + F,) log odds after this scan of the rivals of log-likelihoods ``lls``
        (carried first, their previous odds ``carried_odds`` (R,), then the fresh ones with
        their history's ``fresh_odds`` (F,)) against the track's rival's ``ref``: the
        past forgotten by :data:`RIVAL_FORGET`, plus γ·(ℓ − ℓ_ref) within ±
        :data:`RIVAL_EVIDENCE_FLOOR` (half of it below :data:`RIVAL_MISS_LOG_ODDS`), at most
        0 in all."""
        odds = np.concatenate([RIVAL_FORGET * carried_odds, fresh_odds])
        dll = self.exponent * (lls - ref)
        # a glitch costs at most the floor; a scan the place cannot explain at all
        # (a kidnap's old place) costs more: it is not a lag behind its peak
        odds += np.where(dll < RIVAL_MISS_LOG_ODDS, RIVAL_MISS_LOG_ODDS / 2,
                         np.minimum(np.maximum(dll, RIVAL_EVIDENCE_FLOOR),
                                    -RIVAL_EVIDENCE_FLOOR))
        # at most even odds: a rival that explains the scans better than the track is no
        # likelier than it by this measure (the injection lets the particles judge it)
        np.minimum(odds, 0.0, out=odds)
        return odds

    def _remember(self, table: ScanTable) -> None:
        """Put this scan's beam table into the history ring (its motion since: none yet);
        a table built in :meth:`table_buffer` is there already."""
        nb = max(self.beams, table.n_beams)
        if self._ring.shape[2] < nb:  # first scan (or more beams than configured): resize
            self._resize(nb)
        slot = self._ring_next
        self._ring_next = (slot + 1) % (RIVAL_HISTORY + 1)
        if table.offsets is not self._lent:
            self._ring[slot, :, :table.n_beams] = table.offsets
        self._lent = None
        self._ring_beams[slot] = 0
        self._ring_beams[slot, :table.n_beams] = 1
        # the history drops its oldest scan (the free slot is the next one to write)
        self._past = [*self._past[-(RIVAL_HISTORY - 1):], slot]
        self._past_motion = np.concatenate([self._past_motion[-(RIVAL_HISTORY - 1):],
                                            np.zeros((1, 3))])

    def _history_odds(self, cand: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """(K,) log odds the (K, 3) poses ``cand`` would have gathered, carried through the
        remembered updates: each moved back by the vehicle's motion since that scan and
        scored on it against the track's rival ``ref`` (3,) moved back the same way (both
        as carried, neither climbed on the old scans: a fair comparison; forgetting and
        floor as for a carried rival). One batch over all remembered scans."""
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
        flat = self._ring.reshape(-1, nr).take(rows, axis=0)
        flat += cells.base.reshape(h, c + 1, 1)
        g = f.q_table.take(flat, mode="wrap").astype(np.float32)
        used = self._ring_beams[slots]  # (H, N)
        # (H, C+1): each scan's used beams summed as a float32 product (exact: integers
        # below 2²⁴), as ScanTable.sums does
        q = np.matmul(g, used.astype(np.float32)[:, :, None])[:, :, 0].astype(np.float64)
        nb = used.sum(axis=1, dtype=np.int64)[:, None]
        ll = nb * f.log_p_floor + f.q_scale * q
        ll += np.where(cells.ok.reshape(h, c + 1), 0.0, NOT_FREE_PENALTY_PER_BEAM * nb)
        # no credit for beating the reference on an old scan (the reference is not climbed
        # there, and a small yaw error of it costs much over a few metres)
        dll = np.subtract(ll[:, :c], ll[:, c:])
        dll *= self.exponent
        np.minimum(dll, 0.0, out=dll)  # (np.clip's wrapper costs more than the clip)
        np.maximum(dll, RIVAL_EVIDENCE_FLOOR, out=dll)
        out: np.ndarray = _forget_weights(h) @ dll
        return out
