"""Places in the map for the rival search: when two poses are one place, the particles'
best other places, the hill-climb of a pose to its peak, and the distinct places kept.

Pure: every random number comes from the generator passed in.
"""

from __future__ import annotations

import math

import numpy as np

from quadd.estimation.mcl.motion import wrap
from quadd.estimation.mcl.scantable import ScanTable

#: Rivals carried from update to update (distinct poses, best first): enough to hold every
#: look-alike place of a building and the particles of an injection, few enough that
#: re-scoring them costs little beside the weighting.
MAX_RIVALS = 256
#: The best particles away from the track that join the fresh rivals each update: a place the
#: particle set holds is a hypothesis before the pool finds it, and the resampling alone can
#: lose a twin room within two updates.
HELD_RIVALS = 4
#: Hill-climbing: trials per step, and the steps' std. dev. (x_m, y_m, yaw_rad), coarse to fine
#: (about the likelihood field's σ_hit and below).
REFINE_TRIALS = 16
REFINE_STEPS = (np.array([0.15, 0.15, math.radians(4.0)]),
                np.array([0.07, 0.07, math.radians(2.0)]),
                np.array([0.03, 0.03, math.radians(1.0)]))
#: (S, 1, 1, 3) the steps' std. devs. as the climb scales its draws by them.
_REFINE_STD = np.asarray(REFINE_STEPS)[:, None, None, :]
#: Two rivals closer than this (m, rad) are one place (the worse is dropped): the carried list
#: stays a list of distinct places, not 200 copies of the best basin.
RIVAL_SAME_XY_M = 0.5
RIVAL_SAME_YAW_RAD = math.radians(20.0)
#: A rival whose log odds fall below this is forgotten (its covariance weight is nil; if the
#: place comes back, the pool finds it again).
RIVAL_DROP_LOG_ODDS = math.log(1e-4)


def held_elsewhere(poses: np.ndarray, ll: np.ndarray, best: int) -> np.ndarray:
    """Indices of the :data:`HELD_RIVALS` particles of best ``ll`` (P,) among ``poses``
    (P, 3) farther than 2 × :data:`RIVAL_SAME_XY_M` from the best particle ``best``: the
    places the particle set itself still holds besides the track."""
    dx = poses[:, 0] - poses[best, 0]
    dy = poses[:, 1] - poses[best, 1]
    dx *= dx
    dy *= dy
    dx += dy
    far = dx > (2 * RIVAL_SAME_XY_M) ** 2
    idx: np.ndarray = far.nonzero()[0]
    if idx.size > HELD_RIVALS:
        idx = idx[(-ll[idx]).argpartition(HELD_RIVALS - 1)[:HELD_RIVALS]]
    return idx


def same_place(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Poses ``a`` and ``b`` ((..., 3), broadcast) within 2 × :data:`RIVAL_SAME_XY_M` and
    :data:`RIVAL_SAME_YAW_RAD` of each other: the same place (bool, the broadcast shape)."""
    d = a - b
    dx, dy = d[..., 0], d[..., 1]
    r2 = dx * dx
    r2 += dy * dy
    out: np.ndarray = r2 < (2 * RIVAL_SAME_XY_M) ** 2
    out &= np.abs(wrap(d[..., 2])) < RIVAL_SAME_YAW_RAD
    return out


def climb(table: ScanTable, cand: np.ndarray, ll: np.ndarray, m: int,
           steps: tuple[np.ndarray, ...], rng: np.random.Generator) -> None:
    """Hill-climb the first ``m`` poses of ``cand`` (in place, with their ``ll``): per
    step, :data:`REFINE_TRIALS` Gaussian trials of that step's std. dev. each (drawn from
    ``rng``), the best trial replacing the pose when it scores higher."""
    if m == 0:
        return
    t = REFINE_TRIALS
    # every step's draws in one call (the generator's stream is the same as per step)
    noise = rng.standard_normal((len(steps), m, t, 3))
    noise *= _REFINE_STD if steps is REFINE_STEPS else np.asarray(steps)[:, None, None, :]
    first = np.arange(m) * t  # each pose's first trial in the flat batch
    for trial in noise:
        trial += cand[:m, None, :]
        flat = trial.reshape(-1, 3)
        # the yaw bin wraps by itself: only the trials kept are wrapped
        tll = table.log_likelihood(flat)
        j = first + tll.reshape(m, t).argmax(axis=1)
        best = tll.take(j)
        up = (best > ll[:m]).nonzero()[0]
        if up.shape[0]:
            won = flat[j.take(up)]
            won[:, 2] = wrap(won[:, 2])
            cand[up] = won
            ll[up] = best.take(up)


def distinct(riv: np.ndarray, lls: np.ndarray, odds: np.ndarray, best_ll: float
              ) -> np.ndarray:
    """Indices of the rivals to carry on, best ``lls`` first, at most :data:`MAX_RIVALS`:
    those whose log ``odds`` stay ≥ :data:`RIVAL_DROP_LOG_ODDS` or that explain this scan
    better than every particle (``best_ll``: after a kidnap the true pose's history is of
    another place, and the injection needs it), one per place (a cell of
    :data:`RIVAL_SAME_XY_M`, :data:`RIVAL_SAME_YAW_RAD`): the one with the best odds (a
    history beats one scan), ties in list order."""
    alive = ((odds >= RIVAL_DROP_LOG_ODDS) | (lls > best_ll)).nonzero()[0]
    r = riv[alive]
    key = (np.floor(r[:, 0] / RIVAL_SAME_XY_M).astype(np.int64) << 42) \
        ^ (np.floor(r[:, 1] / RIVAL_SAME_XY_M).astype(np.int64) << 21) \
        ^ np.floor((r[:, 2] + math.pi) / RIVAL_SAME_YAW_RAD).astype(np.int64)
    # by key, then by odds (best first; ties in list order: lexsort is stable), and the
    # first of each run of a key; 21 bits each, as in resampling.kld_bins
    order = np.lexsort((-odds[alive], key))
    key = key[order]
    starts = np.empty(key.shape[0], dtype=bool)  # (empty when no rival is alive)
    starts[:1] = True
    np.not_equal(key[1:], key[:-1], out=starts[1:])
    keep = alive[order[starts]]
    out: np.ndarray = keep[(-lls[keep]).argsort(kind="stable")][:MAX_RIVALS]
    return out
