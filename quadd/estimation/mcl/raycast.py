"""A small vectorised ray caster in a grid map: synthetic scans, and beams that end short.

Rays are marched in steps of half a cell; the first occupied (or, optionally, unknown) cell
ends a ray. Cost is (beams × steps) array work, no Python loop per beam.

:func:`scan_fit` is the filter's test of whether a pose explains a scan: the fraction of the
beams that end within ``tol_m`` of a mapped obstacle, where a beam that ends *short* — its
endpoint farther than ``tol_m`` from every obstacle and its ray through free cells all the way,
so that the map's wall along the ray is at least ``tol_m`` beyond the measured range — counts
neither way: something unmapped stands in front (a person, a box), which says nothing against
the pose. A beam that ends in unknown space or whose ray crosses a wall or unknown cell
before its end does count against it.

A wrong pose sees beams end short too: those on the walls it misplaces. Three floors keep it
from being excused into a fit (:func:`classify`): short beams are excused only in runs that
look like an object in front of its background (narrow, and their neighbours in the scan end
clearly farther; a misplaced wall's short beams continue into the beams on the same wall), at
most ``short_max_fraction`` of the beams are excused (more: none is), and the beams that are
not excused must fit as well as a whole scan must.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from quadd.gridmap import OCCUPIED, UNKNOWN, GridMap

if TYPE_CHECKING:
    from quadd.estimation.mcl.likelihood import LikelihoodField


def cast(grid: GridMap, pose: tuple[float, float, float], angles_rad: np.ndarray,
         max_range_m: float, *, unknown_blocks: bool = True) -> np.ndarray:
    """Ranges [m] of beams from ``pose`` (x_m, y_m, yaw_rad, map frame).

    Args:
        angles_rad: (N,) beam angles in the sensor frame, counter-clockwise.
        max_range_m: a ray that hits nothing within this returns ``max_range_m``.
        unknown_blocks: unknown cells end a ray like walls (maps have unknown outside).

    Returns:
        (N,) float64 ranges; a ray leaving the map returns ``max_range_m``.
    """
    step = grid.resolution_m / 2
    r = np.arange(1, math.ceil(max_range_m / step) + 1) * step
    a = pose[2] + np.asarray(angles_rad, dtype=np.float64)
    xy = np.stack([pose[0] + np.cos(a)[:, None] * r, pose[1] + np.sin(a)[:, None] * r], -1)
    cr = np.floor(grid.world_to_cell(xy)).astype(np.int64)
    h, w = grid.shape
    inside = (cr[..., 0] >= 0) & (cr[..., 0] < w) & (cr[..., 1] >= 0) & (cr[..., 1] < h)
    occ = np.zeros(inside.shape, dtype=bool)
    cells = grid.occupancy[np.clip(cr[..., 1], 0, h - 1), np.clip(cr[..., 0], 0, w - 1)]
    hit = cells == OCCUPIED
    if unknown_blocks:
        hit |= cells == UNKNOWN
    occ[inside] = hit[inside]
    first = np.argmax(occ, axis=1)
    found = occ[np.arange(occ.shape[0]), first]
    return np.where(found, r[first], max_range_m)


def endpoints(ranges_m: np.ndarray, angles_rad: np.ndarray, max_range_m: float) -> np.ndarray:
    """(N,) ranges + angles → (M, 2) endpoints [m] in the sensor frame, max-range beams dropped."""
    keep = np.isfinite(ranges_m) & (ranges_m > 0) & (ranges_m < max_range_m)
    r, a = ranges_m[keep], angles_rad[keep]
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def clear_to_end(free: np.ndarray, grid: GridMap, pose: np.ndarray,
                 points_m: np.ndarray) -> np.ndarray:
    """Whether each beam's ray runs through free cells only, its endpoint's cell included.

    Args:
        free: (H, W) bool, the map's free cells (unknown and occupied cells are not).
        grid: the map (its frame and resolution).
        pose: (3,) x_m, y_m, yaw_rad of the vehicle in the map frame; the rays start at its
            position (the laser's lever arm, a few centimetres, is below a cell's size).
        points_m: (N, 2) beam endpoints [m] in the vehicle's level frame.

    Returns:
        (N,) bool. The rays are sampled every half cell from the vehicle to the endpoint
        (the samples past a shorter beam's end repeat its endpoint).
    """
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    wx = c * pts[:, 0] - s * pts[:, 1]
    wy = s * pts[:, 0] + c * pts[:, 1]
    r = np.hypot(wx, wy)
    step = grid.resolution_m / 2
    t = np.arange(1, math.ceil(float(r.max()) / step) + 1) * step
    frac = np.minimum(t[None, :], r[:, None]) / np.maximum(r, 1e-9)[:, None]
    xy = np.stack([pose[0] + wx[:, None] * frac, pose[1] + wy[:, None] * frac], -1)
    cr = np.floor(grid.world_to_cell(xy)).astype(np.int64)
    h, w = free.shape
    inside = (cr[..., 0] >= 0) & (cr[..., 0] < w) & (cr[..., 1] >= 0) & (cr[..., 1] < h)
    ok = free[np.clip(cr[..., 1], 0, h - 1), np.clip(cr[..., 0], 0, w - 1)] & inside
    out: np.ndarray = ok.all(axis=1)
    return out


def occluders(short: np.ndarray, points_m: np.ndarray, max_extent_m: float,
              min_step_m: float) -> np.ndarray:
    """(N,) bool: the beams of the runs of consecutive ``short`` beams ((N,) bool, in scan
    order; endpoints ``points_m`` (N, 2) [m] in the sensor's frame) that look like an object
    in front of the background: the run's endpoints span at most ``max_extent_m`` from its
    first to its last, and the beams on either side of it end farther away than the run's
    edge beams by more than ``min_step_m`` (a run at an end of the scan: the one beam beside
    it; a run that is the whole scan is not excused).

    An object that narrow, standing clear of what is behind it, is in front of the map.
    A wider run is a wall; a run that continues into a neighbour at a similar range is part
    of the surface the neighbour ends on — both what a wrong pose, shifted or turned, sees
    of the walls it misplaces, and no evidence of an obstacle."""
    n = short.shape[0]
    edges = np.diff(np.concatenate(([0], short.astype(np.int8), [0])))
    first = np.flatnonzero(edges == 1)
    last = np.flatnonzero(edges == -1) - 1
    r = np.hypot(points_m[:, 0], points_m[:, 1])
    d = points_m[last] - points_m[first]
    before = (first == 0) | (r[np.maximum(first - 1, 0)] > r[first] + min_step_m)
    after = (last == n - 1) | (r[np.minimum(last + 1, n - 1)] > r[last] + min_step_m)
    ok = ((np.hypot(d[:, 0], d[:, 1]) <= max_extent_m) & before & after
          & ((first > 0) | (last < n - 1)))
    mark = np.zeros(n + 1, dtype=np.int64)
    np.add.at(mark, first[ok], 1)
    np.add.at(mark, last[ok] + 1, -1)
    out: np.ndarray = np.cumsum(mark[:-1]) > 0
    return out


def classify(field: LikelihoodField, pose: np.ndarray, points_m: np.ndarray, tol_m: float,
             short_max_fraction: float, short_max_extent_m: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """The beams ``points_m`` seen from ``pose``: which are explained, which excused.

    Args:
        field: the map's likelihood field (its distance table and free cells).
        pose: (3,) x_m, y_m, yaw_rad in the map frame.
        points_m: (N, 2) beam endpoints [m] in the vehicle's level frame, in scan order.
        tol_m: a beam ending this near an obstacle is explained (an inlier).
        short_max_fraction: at most this fraction of the N beams is excused. When more end
            short, none is: a pose whose imagined walls most beams stop short of (a wrong
            pose, open space, a crowd) is judged on all its beams.
        short_max_extent_m: a run of consecutive short beams is excused only when its
            endpoints span at most this much, and the beams beside it end more than
            ``tol_m`` farther (:func:`occluders`).

    Returns:
        ((N,) bool inliers, (N,) bool excused short beams; never both).
    """
    inl = field.inliers(pose, points_m, tol_m)
    return inl, _excused(field, pose, points_m, ~inl, tol_m, short_max_fraction,
                         short_max_extent_m)


def _excused(field: LikelihoodField, pose: np.ndarray, points_m: np.ndarray, out: np.ndarray,
             tol_m: float, short_max_fraction: float, short_max_extent_m: float
             ) -> np.ndarray:
    """(N,) bool: the beams :func:`classify` excuses, of those not explained (``out``)."""
    n = points_m.shape[0]
    excused = np.zeros(n, dtype=bool)
    if out.any() and short_max_fraction > 0 and _may_occlude(out, points_m, tol_m):
        excused[out] = clear_to_end(field.free, field.grid, pose, points_m[out])
        excused = occluders(excused, points_m, short_max_extent_m, tol_m)
        if np.count_nonzero(excused) > short_max_fraction * n:
            excused[:] = False
    return excused


def _may_occlude(out: np.ndarray, points_m: np.ndarray, step_m: float) -> bool:
    """Whether the beams ``out`` ((N,) bool) could hold a run :func:`occluders` accepts: its
    first beam is out and starts the scan or has a neighbour before it that ends more than
    ``step_m`` farther, and so has its last beam after it. A necessary condition only, and
    cheap: a tracked pose's few stray beams seldom meet it, and then no ray is cast."""
    r = np.hypot(points_m[:, 0], points_m[:, 1])
    step = r[1:] - r[:-1]  # (N − 1,) beam i + 1's range minus beam i's
    first = np.concatenate(([True], step < -step_m))  # the beam before ends farther
    last = np.concatenate((step > step_m, [True]))  # the beam after ends farther
    return bool((out & first).any() and (out & last).any())


def scan_fit(field: LikelihoodField, pose: np.ndarray, points_m: np.ndarray, tol_m: float,
             short_max_fraction: float, short_max_extent_m: float,
             threshold: float | None = None) -> tuple[float, int]:
    """How well ``pose`` explains the beams ``points_m``, short beams excused (module docstring;
    the arguments are :func:`classify`'s).

    With a ``threshold`` (the fit is only compared with it), the beams are classified only
    when excusing could carry the fit across it: the plain inlier fraction is returned, with
    no beam excused, when it is already ≥ ``threshold`` (excusing only raises it) or when even
    the most beams that can be excused would leave it below (a lost filter's best particle:
    the ray test is most of the cost). On which side of the threshold the fit lies is the same
    either way.

    Returns:
        (fit, short): the inliers' fraction of the beams not excused (1.0 for no beams), and
        the number of beams excused.
    """
    n = points_m.shape[0]
    if n == 0:
        return 1.0, 0
    inl = field.inliers(pose, points_m, tol_m)
    k = int(np.count_nonzero(inl))
    if threshold is not None:
        most = min(n - k, math.floor(short_max_fraction * n))
        if k >= threshold * n or k < threshold * (n - most):
            return k / n, 0
    short = int(np.count_nonzero(_excused(field, pose, points_m, ~inl, tol_m,
                                          short_max_fraction, short_max_extent_m)))
    return k / (n - short), short


def unoccluded(field: LikelihoodField, pose: np.ndarray, points_m: np.ndarray, tol_m: float,
               short_max_fraction: float, short_max_extent_m: float, min_fit: float
               ) -> np.ndarray:
    """``points_m`` without the beams :func:`classify` excuses at ``pose``, when the beams
    left explain the scan (:func:`scan_fit` ≥ ``min_fit``); else all of ``points_m``.

    A beam stopped by something unmapped in front (a person) scores at the pose as badly
    as a beam into nowhere, and not at a place where a wall happens to stand there: left
    in, it makes that place a rival that explains the scan better than the pose."""
    inl, excused = classify(field, pose, points_m, tol_m, short_max_fraction,
                            short_max_extent_m)
    n_exc = int(np.count_nonzero(excused))
    if n_exc == 0 or np.count_nonzero(inl) < min_fit * (points_m.shape[0] - n_exc):
        return points_m
    out: np.ndarray = points_m[~excused]
    return out
