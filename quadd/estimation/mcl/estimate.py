"""The particle filter's answer: the best cluster's mean and an honest covariance.

Pure functions of the particle set and the rivals (no random numbers, no state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from quadd.estimation.mcl.motion import wrap
from quadd.estimation.mcl.rivals import RESEED_MIN_AGE, Rivals

#: Covariance floor added to every estimate: particles that collapsed on a few poses after
#: resampling must not claim millimetre accuracy [m², m², rad²].
COV_FLOOR = (0.02**2, 0.02**2, math.radians(0.5) ** 2)
#: Cap on the clustering histogram (cells): a particle cloud spread over a huge map is
#: clustered with coarser cells rather than with an unbounded array.
MAX_CLUSTER_CELLS = 1 << 20
#: 8-connectivity of the clusters' cells.
_EIGHT = np.ones((3, 3), dtype=bool)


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


def best_cluster(poses: np.ndarray, w: np.ndarray, cell_m: float
                 ) -> tuple[np.ndarray, float, int]:
    """The weighted mean (3,) of the best cluster of ``poses`` (P, 3) with normalised
    weights ``w`` (P,), its weight fraction and the number of clusters. Clusters are the
    8-connected occupied cells of an x-y histogram of ``cell_m`` cells (coarser when the
    cloud spans more than :data:`MAX_CLUSTER_CELLS`)."""
    # column by column: a reduction along axis 0 of the (P, 2) view walks it row by row
    x, y = poses[:, 0], poses[:, 1]
    lo = np.array([np.minimum.reduce(x), np.minimum.reduce(y)])
    span = np.array([np.maximum.reduce(x), np.maximum.reduce(y)]) - lo
    cell = cell_m
    while np.prod(np.floor(span / cell) + 1) > MAX_CLUSTER_CELLS:
        cell *= 2
    # each particle's cell as one flat index (≥ 0: truncation is the floor)
    bx = ((x - lo[0]) / cell).astype(np.int64)
    by = ((y - lo[1]) / cell).astype(np.int64)
    shape = (int(np.maximum.reduce(bx)) + 1, int(np.maximum.reduce(by)) + 1)
    flat = bx * shape[1]
    flat += by
    occ = np.zeros(shape, dtype=bool)
    occ.ravel()[flat] = True
    labels, n_lab = ndimage.label(occ, structure=_EIGHT)
    lab = labels.take(flat)
    cw = np.bincount(lab, weights=w, minlength=n_lab + 1)
    best = int(np.argmax(cw))
    if n_lab == 1:  # one cluster (a tracked cloud): all particles, no masked copies
        wb, x, y, yaw = w / cw[best], poses[:, 0], poses[:, 1], poses[:, 2]
    else:
        m = lab == best
        wb, x, y, yaw = w[m] / cw[best], poses[m, 0], poses[m, 1], poses[m, 2]
    # the circular mean from float32 cos and sin (vectorised; error ~1e-7 rad)
    y32 = yaw.astype(np.float32)
    mean_yaw = math.atan2(float(wb @ np.sin(y32)), float(wb @ np.cos(y32)))
    return np.array([float(wb @ x), float(wb @ y), mean_yaw]), float(cw[best]), int(n_lab)


def honest_covariance(poses: np.ndarray, w: np.ndarray, mean: np.ndarray, *,
                      jump: np.ndarray | None, doubt: bool, rivals: Rivals, best_ll: float,
                      exponent: float, far_m: float) -> np.ndarray:
    """(3, 3) second moment about ``mean`` of everything the filter cannot rule out.

    - all particles ``poses`` (P, 3), weights ``w`` (P,), so a competing cluster inflates it;
    - the last jump of the estimate ``jump`` (3,) (outer product d·dᵀ), while the filter
      has not settled since (None once it has): the pose it held a moment ago is a
      competing hypothesis that the resampling has just erased;
    - while in ``doubt`` (a fresh jump, or a best particle that explains few beams), the
      rivals, each as one more hypothesis of weight exp(γ·(ℓ_rival − ℓ_best)) ≤ 1 against
      the whole particle set (γ = ``exponent``, ℓ the scan's log-likelihood, ℓ_best =
      ``best_ll``): a place that explains the scan as well as a fresh or poor track does is
      as likely as the track. A settled track that fits well has its history on its side (a
      rival judged by one scan is not), so there the rivals only compete through the
      injection: one that explains the scan better joins the particles, and if it wins, the
      jump reopens the doubt;
    - always, every carried rival farther than ``far_m`` from ``mean``, with weight
      exp(min(0, its log odds)): its odds are a history of about twenty scans
      (:data:`~quadd.estimation.mcl.rivals.RIVAL_FORGET`), like the track's, so a place that
      has kept explaining the scans as well as the track (a twin room) is as likely as the
      track, settled or not.
    """
    d = poses - mean
    d[:, 2] = wrap(d[:, 2])
    cov = (d * w[:, None]).T @ d
    if jump is not None:
        cov = cov + np.outer(jump, jump)
    if rivals.poses.shape[0]:
        dr = rivals.poses - mean
        dr[:, 2] = wrap(dr[:, 2])
        r = np.zeros(dr.shape[0])
        if doubt:
            r = np.exp(np.minimum(0.0, exponent * (rivals.ll - best_ll)))
        far = (np.hypot(dr[:, 0], dr[:, 1]) > far_m) & (rivals.age >= RESEED_MIN_AGE)
        r = np.where(far, np.maximum(r, np.exp(np.minimum(0.0, rivals.odds))), r)
        cov = (cov + (dr * r[:, None]).T @ dr) / (1.0 + r.sum())
    out: np.ndarray = cov + np.diag(COV_FLOOR)
    return out
