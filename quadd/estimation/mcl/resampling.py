"""Resampling of the particle filter: low-variance draws, the KLD particle count, and the
particles it adds for places the set would otherwise lose (the rivals' copies).

Pure: every random number comes from the generator passed in (the filter's own).
"""

from __future__ import annotations

import math

import numpy as np

from quadd.estimation.mcl.motion import wrap
from quadd.estimation.mcl.places import same_place

#: Std. dev. of the particles put at a rival (x_m, y_m, yaw_rad): a tracked cloud's size.
RESEED_STD = np.array([0.05, 0.05, math.radians(2.0)])
#: Injected copies per rival that explains the scan better than every particle (jittered by
#: :data:`RESEED_STD`): a single particle would be lost in the next resampling.
COPIES_PER_BETTER_RIVAL = 16
#: Rivals (best first) around which a drop-in-likelihood injection puts half its particles.
INJECT_TOP_RIVALS = 8


def kld_particle_count(k: int, err: float, z: float) -> int:
    """Fox's KLD bound: particles needed so the K-L error is < err with quantile z, k bins."""
    if k <= 1:
        return 1
    a = 2.0 / (9.0 * (k - 1))
    return math.ceil((k - 1) / (2 * err) * (1 - a + math.sqrt(a) * z) ** 3)


def kld_bins(poses: np.ndarray, bin_xy_m: float, bin_yaw_rad: float) -> int:
    """Number of occupied (x, y, yaw) KLD bins among ``poses`` (P, 3)."""
    bx = np.floor(poses[:, 0] / bin_xy_m).astype(np.int64)
    by = np.floor(poses[:, 1] / bin_xy_m).astype(np.int64)
    bt = np.floor((poses[:, 2] + math.pi) / bin_yaw_rad).astype(np.int64)
    key = (bx << 42) ^ (by << 21) ^ bt  # 21 bits each: ±1e6 bins, far beyond any map
    key.sort()  # the distinct keys as the steps of the sorted ones (no np.unique pass)
    return int(np.count_nonzero(np.diff(key))) + 1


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
    (computed as the searchsorted ones are) makes it exact."""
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
    out: np.ndarray = counts
    return out


def jittered_copies(poses: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """(m, 3) poses cycling through ``poses`` (K, 3), jittered by :data:`RESEED_STD`."""
    out: np.ndarray = poses[np.arange(m) % poses.shape[0]] \
        + rng.standard_normal((m, 3)) * RESEED_STD
    out[:, 2] = wrap(out[:, 2])
    return out


def reseeded(poses: np.ndarray, w: np.ndarray, hypotheses: np.ndarray, n: int, cap: int,
             rng: np.random.Generator) -> np.ndarray:
    """Particles for the distinct hypotheses the set ``poses`` (P, 3), weights ``w`` (P,),
    is losing, at most ``cap`` of a set of ``n``.

    Every one of ``hypotheses`` (Q, 3) (:meth:`~quadd.estimation.mcl.rivals.Rivals.hypotheses`)
    is a place the filter cannot rule out, and each gets an equal share 1/h of the weight
    (h hypotheses, the track's own among them: its odds are a biased estimate, below 0 for a
    perfect twin, so they only decide *whether* it is a hypothesis). One whose place
    (:func:`~quadd.estimation.mcl.places.same_place`) holds less than half of that gets n/h
    particles. Two identical rooms then both keep particles until the view tells them apart
    (resampling alone lets one of two equal clusters die out by chance within a few
    updates); the particles' weights, not this floor, then judge them.
    """
    if cap <= 0 or hypotheses.shape[0] == 0:
        return np.zeros((0, 3))
    near = same_place(poses[None, :, :], hypotheses[:, None, :])
    mass = near.astype(np.float64) @ w
    # the track holds most of the weight; if its own rival is not among these, it is one
    # hypothesis more
    share = 1.0 / (hypotheses.shape[0] + (0 if np.maximum.reduce(mass) >= 0.5 else 1))
    count = np.where(mass < 0.5 * share, round(share * n), 0).astype(np.float64)
    if count.sum() > cap:
        count = np.floor(count * cap / count.sum())
    counts = count.astype(np.int64)
    if not np.logical_or.reduce(counts):
        return np.zeros((0, 3))
    return np.concatenate([jittered_copies(hypotheses[i:i + 1], int(c), rng)
                           for i, c in enumerate(counts) if c])
