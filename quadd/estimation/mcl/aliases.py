"""Look-alike places of a corridor: poses along its axis, or turned by 180°, that explain the
recent scans as well as the estimate does.

A scan of a straight corridor constrains the pose across the corridor and its yaw modulo
180°, and along the axis only where a door or a junction is in range; a long corridor of
repeating doors seen over tens of metres (scan after scan, chained by the odometry) can look
the same from a place tens of metres further along, or from the other end walking the other
way. The particle filter's cloud can collapse on one of those places while the others hold
no particle, and its global rival search (:mod:`.rivals`), a random pool over the whole map,
need not have found them: the cloud's spread then says nothing about the ambiguity. This
search looks for them where the geometry puts them.

:meth:`AliasSearch.best` takes the estimate and the recent updates (each weighed scan's
beams and its odometry pose) and

1. finds the corridor's axis: the principal axis of the recent scans' endpoints, placed in
   the map from the estimate by the odometry (a straight corridor's walls lie along it);
2. puts candidate poses on a grid of :data:`GRID_M` over the free space within a cone of
   half-angle :data:`CONE_RAD` (plus :data:`CONE_BASE_M`) around that axis through the
   estimate, each with the estimate's yaw and with it turned by 180° (not the estimate's
   own place unless turned);
3. scores them on the last scan, keeps the best of each 1 m cell and yaw (at most
   :data:`TOP_ALIASES`), refines them and the estimate on that scan (a fixed grid of small
   steps: no random numbers);
4. judges each on the remembered scans as the rivals are judged: the candidate and the
   estimate, refined alike, are both moved back by the odometry to each scan's pose, and
   each scan adds γ·(ℓ_candidate − ℓ_estimate) within ±``floor`` (one scan, a glitch of
   either, decides nothing: neither is refined on the old scans) — but a scan the candidate
   misses by more than the rivals' :data:`~.rivals.RIVAL_MISS_LOG_ODDS` costs half of that,
   as it costs a rival (a miss is not a glitch) —, the sum at most 0 (a
   place that explains the scans better than the estimate is at least as likely). A scan
   credits a candidate (a positive term) only where the candidate explains it: at least
   :data:`CREDIT_FIT` of its beams end within ``inlier_m`` of a wall. Where it does not,
   the candidate and the estimate moved back to that scan are both wrong places (the
   remembered scans span a kidnap, or the odometry failed), and one beating the other
   there by chance says nothing of the candidate.

A candidate whose log odds stay at or above :data:`ALIAS_LOG_ODDS` (1/8 as likely as the
estimate, the rivals' threshold of a distinct hypothesis) has explained every remembered
scan about as well as the estimate: the estimate is ambiguous.

Pure: no random numbers, no state but the candidate grid of the map (built once).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadd.estimation.mcl.likelihood import LikelihoodField
from quadd.estimation.mcl.motion import between, compose, wrap
from quadd.estimation.mcl.places import RIVAL_SAME_XY_M
from quadd.estimation.mcl.rivals import (
    RESEED_LOG_ODDS,
    RIVAL_EVIDENCE_FLOOR,
    RIVAL_MISS_LOG_ODDS,
)

#: Spacing of the candidate positions [m] (within the refinement's reach).
GRID_M = 0.25
#: The cone around the corridor's axis: half-angle [rad] and half-width at the estimate [m]
#: (the axis from the endpoints errs by a degree or two, a map's long corridor bends as much).
CONE_RAD = math.radians(5.0)
CONE_BASE_M = 1.0
#: Log odds at or above which a candidate is a look-alike place.
ALIAS_LOG_ODDS = RESEED_LOG_ODDS
#: A remembered scan credits a candidate only where at least this fraction of its beams,
#: seen from the candidate, end within ``inlier_m`` of a wall.
CREDIT_FIT = 0.5
#: Candidates refined and judged on the history (the best distinct places of the last scan).
TOP_ALIASES = 64
#: A candidate this close to the estimate with the same heading is the estimate's own place.
SAME_PLACE_M = 2 * RIVAL_SAME_XY_M
#: The refinement: a 3 × 3 × 3 grid of these steps (x_m, y_m, yaw_rad), coarse to fine, down
#: to a quarter of a 5 cm cell (a likelihood field is sharp: σ_hit is 10 cm).
REFINE_GRID = tuple(np.array([0.1, 0.1, math.radians(2.0)]) / 2 ** k for k in range(4))
_OFFSETS = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)],
                    dtype=np.float64)


@dataclass(frozen=True)
class Alias:
    """A look-alike place: its pose (3,) x, y [m], yaw [rad] in the map frame and its log
    odds against the estimate over the remembered scans."""

    pose: np.ndarray
    log_odds: float


def corridor_axis(points_xy: np.ndarray) -> np.ndarray | None:
    """(2,) unit principal axis of (M, 2) map-frame points, or None for fewer than 2."""
    if points_xy.shape[0] < 2:
        return None
    d = points_xy - points_xy.mean(axis=0)
    _, vec = np.linalg.eigh(d.T @ d)
    out: np.ndarray = vec[:, 1]
    return out


def scan_evidence(dll: np.ndarray, fit: np.ndarray, floor: float) -> np.ndarray:
    """(K,) what one remembered scan adds to the log odds of K candidates: their tempered
    log-likelihood differences to the estimate ``dll`` (K,) within ±``floor``, half of it
    for a miss (below :data:`~.rivals.RIVAL_MISS_LOG_ODDS`), and no credit (at most 0)
    where the candidate explains less than :data:`CREDIT_FIT` of the scan's beams (its
    ``fit`` (K,))."""
    term = np.where(dll < RIVAL_MISS_LOG_ODDS, RIVAL_MISS_LOG_ODDS / 2,
                    np.clip(dll, floor, -floor))
    out: np.ndarray = np.where(fit >= CREDIT_FIT, term, np.minimum(term, 0.0))
    return out


def _in_map(pose: np.ndarray, beams: np.ndarray) -> np.ndarray:
    """(N, 2) level-frame ``beams`` seen from ``pose`` (3,): map-frame endpoints."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.column_stack([pose[0] + c * beams[:, 0] - s * beams[:, 1],
                            pose[1] + s * beams[:, 0] + c * beams[:, 1]])


class AliasSearch:
    """The look-alike places of one map (module docstring).

    Args:
        field: the map's likelihood field.
        exponent: the likelihood exponent γ (``likelihood_exponent``).
        inlier_m: a beam ending this near a wall is explained [m] (``inlier_distance_m``).
        floor: the most one scan takes from a candidate's log odds [nat].
    """

    def __init__(self, field: LikelihoodField, exponent: float, inlier_m: float,
                 floor: float = RIVAL_EVIDENCE_FLOOR) -> None:
        self.field = field
        self.exponent = exponent
        self.inlier_m = inlier_m
        self.floor = floor
        rows, cols = field.free_cells
        step = max(1, round(GRID_M / field.grid.resolution_m))
        on = (rows % step == 0) & (cols % step == 0)
        # (G, 2) map-frame centres of the free cells on the candidate grid
        self.grid_xy = field.grid.cell_to_world(np.column_stack([cols[on], rows[on]]))

    def candidates(self, estimate: np.ndarray, axis: np.ndarray) -> np.ndarray:
        """(C, 3) candidate poses: the grid's free positions in the cone around ``axis``
        (2,) through ``estimate`` (3,), with its yaw and turned by 180°."""
        d = self.grid_xy - estimate[:2]
        along = d @ axis
        across = d @ np.array([-axis[1], axis[0]])
        cone = np.abs(across) <= CONE_BASE_M + np.abs(along) * math.tan(CONE_RAD)
        xy = self.grid_xy[cone]
        elsewhere = np.hypot(d[cone, 0], d[cone, 1]) >= SAME_PLACE_M
        same = np.column_stack([xy[elsewhere], np.full(int(elsewhere.sum()), estimate[2])])
        turned = np.column_stack([xy, np.full(xy.shape[0], float(wrap(estimate[2] + math.pi)))])
        return np.concatenate([same, turned])

    def refine(self, beams: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) ``poses`` moved to the best of a 3 × 3 × 3 grid around each, coarse then
        fine (:data:`REFINE_GRID`), on the scan ``beams`` (N, 2); and their (P,)
        log-likelihoods."""
        p = poses.shape[0]
        rows = np.arange(p)
        ll = self.field.log_likelihood(poses, beams)
        for step in REFINE_GRID:
            trial = np.concatenate([poses[:, None, :], poses[:, None, :] + _OFFSETS * step],
                                   axis=1)
            trial[..., 2] = wrap(trial[..., 2])
            tl = self.field.log_likelihood(trial.reshape(-1, 3), beams).reshape(p, -1)
            j = tl.argmax(axis=1)
            poses, ll = trial[rows, j], tl[rows, j]
        return poses, ll

    def _fits(self, poses: np.ndarray, beams: np.ndarray) -> np.ndarray:
        """(P,) the fraction of ``beams`` (N, 2), level frame, that end within ``inlier_m``
        of a wall seen from each of ``poses`` (P, 3)."""
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        xy = np.stack([poses[:, 0:1] + c * beams[:, 0] - s * beams[:, 1],
                       poses[:, 1:2] + s * beams[:, 0] + c * beams[:, 1]], axis=-1)
        out: np.ndarray = (self.field.distance_at(xy) <= self.inlier_m).mean(axis=1)
        return out

    def _distinct_best(self, cand: np.ndarray, ll: np.ndarray, yaw: float) -> np.ndarray:
        """Indices of the best candidate of each cell of :data:`SAME_PLACE_M` and heading
        (``yaw`` [rad] or turned), best first, at most :data:`TOP_ALIASES`."""
        key = (np.floor(cand[:, 0] / SAME_PLACE_M).astype(np.int64) * 1_000_003
               + np.floor(cand[:, 1] / SAME_PLACE_M).astype(np.int64)) * 2 \
            + (np.abs(wrap(cand[:, 2] - yaw)) > math.pi / 2)
        order = np.argsort(-ll, kind="stable")
        _, first = np.unique(key[order], return_index=True)
        best = order[first]
        out: np.ndarray = best[np.argsort(-ll[best], kind="stable")][:TOP_ALIASES]
        return out

    def best(self, estimate: np.ndarray, history: Sequence[tuple[np.ndarray, np.ndarray]],
             carried: np.ndarray | None = None) -> Alias | None:
        """The best look-alike place of ``estimate`` (3,) at the last of ``history`` (the
        remembered updates, oldest first: each weighed scan's (N, 2) level-frame beams and
        its (3,) odometry pose), or None when none has log odds ≥ :data:`ALIAS_LOG_ODDS`.
        ``carried`` (K, 3) are look-alikes found before, moved to this scan: judged with
        the fresh candidates, so a place once found stays until the scans rule it out."""
        if not history or history[-1][0].shape[0] == 0:
            return None
        beams, o_k = history[-1]
        est = np.asarray(estimate, dtype=np.float64)
        pts = np.concatenate([_in_map(compose(est, between(o_k, o_j)), b) for b, o_j in history])
        axis = corridor_axis(pts)
        if axis is None:
            return None
        cand = self.candidates(est, axis)
        cand = cand[self.field.pose_cells(cand).ok]
        if carried is not None:
            cand = np.concatenate([np.asarray(carried, dtype=np.float64).reshape(-1, 3), cand])
        if cand.shape[0] == 0:
            return None
        top = self._distinct_best(cand, self.field.scan_table(beams).log_likelihood(cand),
                                  float(est[2]))
        if carried is not None:  # the carried ones whatever their score on this scan
            top = np.union1d(top, np.arange(len(carried)))
        # the candidates and the estimate refined alike on the last scan (the reference last)
        poses, _ = self.refine(beams, np.concatenate([cand[top], est[None, :]]))
        odds = np.zeros(top.shape[0])
        for b, o_j in history:
            if b.shape[0]:
                back = compose(poses, between(o_k, o_j))
                ll = self.field.log_likelihood(back, b)
                odds += scan_evidence(self.exponent * (ll[:-1] - ll[-1]),
                                      self._fits(back[:-1], b), self.floor)
        np.minimum(odds, 0.0, out=odds)  # a place better than the estimate: even odds
        i = int(np.argmax(odds))
        if odds[i] < ALIAS_LOG_ODDS:
            return None
        return Alias(poses[i], float(odds[i]))
