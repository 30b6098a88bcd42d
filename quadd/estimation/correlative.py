"""A wide search for the pose of a scan in a reference scan: correlative scan matching.

Used by the scan matcher (eq. 3) when the Gauss-Newton refinement from the motion prior ends
poorly — a dropped scan, a hard yaw, a worker that skipped scans — to find the basin the
refinement then converges in.

The reference scan's points are rasterized into a likelihood grid (each cell the Gaussian of
its distance to the nearest reference point, splatted within ``SPLAT_CELLS``), as in Olson's
real-time correlative scan matching (2009). Every candidate pose within ± ``xy_window_m`` and
± ``yaw_window_rad`` of a guess is scored by the mean likelihood at the current scan's points
moved by it. The translations are searched by branch and bound over precomputed grids, as in
Cartographer's fast correlative matcher (Hess et al. 2016): grid level h holds, in each cell,
the maximum of the fine grid over the 2^h × 2^h cells that start there, so the score of a
level-h candidate bounds that of every fine candidate it covers. All rotations' top-level
candidates are scored at once, the ``DESCENTS`` best are followed greedily down to a lower
bound (the best fine score they reach), and then all surviving candidates are expanded level
by level (vectorised), those whose bound falls below the best fine score found are pruned; at
most ``max_candidates`` are kept per level, which bounds the work.

Frames: reference points in the reference scan's frame, current points in the current frame;
a pose (x, y, θ) maps the current frame into the reference: p_ref = R(θ) · p_cur + (x, y).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

# Likelihood splat radius around each reference point [cells].
SPLAT_CELLS = 2
# The grids hold the likelihood [0, 1] quantized to uint8 (steps of 1/255): a quarter of the
# memory of float32, which is what building them costs (fresh pages, max-pooled four times).
QUANT = 255
# The splat's cell offsets (K,) in x and y.
_SPLAT_X, _SPLAT_Y = (a.ravel() for a in np.meshgrid(
    np.arange(-SPLAT_CELLS, SPLAT_CELLS + 1), np.arange(-SPLAT_CELLS, SPLAT_CELLS + 1),
    indexing="ij"))


@dataclass(frozen=True, slots=True)
class LikelihoodGrid:
    """The reference scan as likelihood grids.

    Attributes:
        origin_m: (2,) world position of cell (0, 0)'s corner [m].
        resolution_m: cell size of level 0 [m].
        levels: level h is (nx, ny) uint8, the likelihood × ``QUANT``, the max of level 0 over
            [i, i + 2^h) × [j, j + 2^h) (clipped to the grid).
    """

    origin_m: np.ndarray
    resolution_m: float
    levels: tuple[np.ndarray, ...]

    def score(self, points_m: np.ndarray, pose: np.ndarray) -> float:
        """Mean fine likelihood at the (N, 2) points [m] moved by ``pose`` (x, y, θ) into the
        grid's frame; a point off the grid scores 0."""
        c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
        g = self.levels[0]
        ix = np.floor((c * points_m[:, 0] - s * points_m[:, 1] + float(pose[0])
                       - self.origin_m[0]) / self.resolution_m).astype(np.int64)
        iy = np.floor((s * points_m[:, 0] + c * points_m[:, 1] + float(pose[1])
                       - self.origin_m[1]) / self.resolution_m).astype(np.int64)
        ok = (ix >= 0) & (ix < g.shape[0]) & (iy >= 0) & (iy < g.shape[1])
        return float(g[ix[ok], iy[ok]].sum(dtype=np.int64)) / (QUANT * max(points_m.shape[0], 1))


def build_grid(points_m: np.ndarray, lo_m: np.ndarray, hi_m: np.ndarray, resolution_m: float,
               sigma_m: float, depth: int) -> LikelihoodGrid:
    """Grids of ``depth`` + 1 levels over the box [``lo_m``, ``hi_m``] (2,) [m]; each of the
    (M, 2) reference points [m] inside it splats exp(−d²/2σ²) (σ = ``sigma_m``) within
    ``SPLAT_CELLS`` cells."""
    size = np.ceil((hi_m - lo_m) / resolution_m).astype(np.int64) + 2
    nx, ny = int(size[0]), int(size[1])
    u = (points_m - lo_m) / resolution_m
    inside = np.all((u >= SPLAT_CELLS) & (u < size - 2 - SPLAT_CELLS), axis=1)
    u = u[inside]
    cell = np.floor(u).astype(np.int64)
    ox, oy = _SPLAT_X, _SPLAT_Y
    frac = u - cell - 0.5  # the point within its cell, from the cell's centre [cells]
    dx = ox[None, :] - frac[:, 0:1]
    dy = oy[None, :] - frac[:, 1:2]
    val = np.exp(-0.5 * (dx * dx + dy * dy) * (resolution_m / sigma_m) ** 2)
    flat = np.zeros(nx * ny, dtype=np.uint8)
    idx = ((cell[:, 0:1] + ox[None, :]) * ny + cell[:, 1:2] + oy[None, :]).ravel()
    np.maximum.at(flat, idx, (val.ravel() * QUANT + 0.5).astype(np.uint8))
    levels = [flat.reshape(nx, ny)]
    for h in range(1, depth + 1):
        step = 1 << (h - 1)
        prev = levels[-1]
        m = np.empty_like(prev)
        np.maximum(prev[:-step, :], prev[step:, :], out=m[:-step, :])
        m[-step:, :] = prev[-step:, :]
        m2 = np.empty_like(m)
        # along y on the flat array (one contiguous pass): within a row j + step < ny pairs
        # cell j with j + step; the last step cells of each row are set after
        flat_m, flat_m2 = m.ravel(), m2.ravel()
        np.maximum(flat_m[:-step], flat_m[step:], out=flat_m2[:-step])
        m2[:, -step:] = m[:, -step:]
        levels.append(m2)
    return LikelihoodGrid(lo_m, resolution_m, tuple(levels))


@dataclass(frozen=True, slots=True)
class SearchWindow:
    """What :func:`search` searches: ± ``xy_m`` [m] and ± ``yaw_rad`` [rad] around the guess
    in steps of ``resolution_m`` [m] and ``yaw_step_rad`` [rad]; the likelihood's σ
    ``sigma_m`` [m]; ``depth`` levels of branch and bound (the coarsest candidate spans
    2^depth cells); at most ``max_candidates`` candidates kept per level."""

    xy_m: float
    yaw_rad: float
    yaw_step_rad: float
    resolution_m: float
    sigma_m: float
    depth: int
    max_candidates: int


@dataclass(frozen=True, slots=True)
class SearchResult:
    """The best pose found: (x [m], y [m], θ [rad]) and its score (mean likelihood at the
    current points, [0, 1]), the candidates scored in all (the work done), the grid (to
    score other poses alike), and whether the score does not exceed the search's floor
    (nothing better than the caller's pose was found)."""

    pose: tuple[float, float, float]
    score: float
    evaluated: int
    grid: LikelihoodGrid
    floored: bool = False


def _half_width(window: SearchWindow) -> int:
    """The window's translation half-width in fine cells."""
    return max(1, math.ceil(window.xy_m / window.resolution_m))


def reference_grid(ref_m: np.ndarray, window: SearchWindow) -> LikelihoodGrid:
    """The likelihood grid :func:`search` scores in, for the (M, 2) reference points [m]: it
    depends on the reference and the window only, so a caller matching many scans against
    one reference builds it once."""
    res, top = window.resolution_m, 1 << window.depth
    # The grid covers the reference with a zero margin of 2w + top cells (plus the splat): a
    # point off the grid is clipped to w + top cells inside it, where every offset keeps it
    # in the margin's zeros (no index leaves the grid).
    margin = (2 * _half_width(window) + top + SPLAT_CELLS + 2) * res
    return build_grid(ref_m, ref_m.min(axis=0) - margin, ref_m.max(axis=0) + margin, res,
                      window.sigma_m, window.depth)


def search(grid: LikelihoodGrid, points_m: np.ndarray, guess: tuple[float, float, float],
           window: SearchWindow, floor: float = 0.0) -> SearchResult:
    """The pose within the window around ``guess`` that best explains the (N, 2) current
    points [m] in the reference's ``grid`` (:func:`reference_grid` of the same window; see
    the module docstring). ``floor``: a score already reached elsewhere (a pose known to
    the caller): candidates whose bound does not exceed it are pruned, and a result whose
    score does not exceed it says the search found nothing better.

    Raises:
        ValueError: a point or the guess is not finite (its cell would be no cell of the
            grid: the lookups read only cells :func:`_base_cells` clipped onto it).
    """
    if not (all(math.isfinite(g) for g in guess) and np.isfinite(points_m).all()):
        raise ValueError("correlative search: a point or the guess is not finite")
    res = window.resolution_m
    depth = window.depth
    top = 1 << depth
    w = _half_width(window)
    n_yaw = max(0, math.floor(window.yaw_rad / window.yaw_step_rad))
    thetas = guess[2] + np.arange(-n_yaw, n_yaw + 1) * window.yaw_step_rad
    ny = grid.levels[0].shape[1]
    base = _base_cells(grid, points_m, guess, thetas, w, top)
    cand = _top_candidates(thetas.shape[0], w, top)
    scores = _top_scores(grid.levels[depth], base, ny, w, top)
    evaluated = cand.shape[0]
    starts = cand[np.argsort(-scores)[:DESCENTS]]
    best_c, best_s = _descend(grid, base, ny, starts, depth, w)
    evaluated += 4 * depth * starts.shape[0]
    for h in range(depth, 0, -1):
        keep = scores > max(best_s, floor)
        cand, scores = cand[keep], scores[keep]
        if cand.shape[0] == 0:
            break
        if cand.shape[0] > window.max_candidates:
            cand = cand[np.argpartition(-scores, window.max_candidates - 1)
                        [:window.max_candidates]]
        cand = _children(cand, h, w)
        scores = _score(grid.levels[h - 1], base, ny, cand)
        evaluated += cand.shape[0]
        if h == 1 and cand.shape[0]:
            i = int(np.argmax(scores))
            if scores[i] > best_s:
                best_c, best_s = cand[i], float(scores[i])
    t, ox, oy = (int(v) for v in best_c)
    pose = (guess[0] + ox * res, guess[1] + oy * res, float(thetas[t]))
    return SearchResult(pose, best_s, evaluated, grid, best_s <= floor)


# The offsets (rotation, x, y) of a candidate's four children, in units of half its width.
_QUAD = np.array([[0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 1, 1]])
# Top-level candidates followed greedily down to a fine one before the search proper: the
# best fine score among them is the first bound candidates are pruned against.
DESCENTS = 8


@functools.lru_cache(maxsize=8)
def _top_candidates(n_theta: int, w: int, top: int) -> np.ndarray:
    """(K, 3) the coarsest candidates (rotation index, x offset, y offset [cells]) covering
    ±w cells under each of ``n_theta`` rotations (read only: shared between searches)."""
    starts = np.arange(-w, w + 1, top)
    t_i, x_i, y_i = np.meshgrid(np.arange(n_theta), starts, starts, indexing="ij")
    cand = np.stack((t_i.ravel(), x_i.ravel(), y_i.ravel()), axis=1)
    cand.flags.writeable = False
    return cand


def _top_scores(level: np.ndarray, base: np.ndarray, ny: int, w: int, top: int) -> np.ndarray:
    """:func:`_score` of :func:`_top_candidates` (rotation-major, then x, then y offset): the
    B block offsets are shared by all T rotations, so the cells are the (B, T, N) sum of
    ``base`` and each offset (an outer broadcast, where a per-candidate offset would be
    broadcast along the points' axis, numpy's slow path)."""
    starts = np.arange(-w, w + 1, top)
    offsets = (starts[:, None] * ny + starts[None, :]).ravel()  # x-major, then y
    cells = base[None, :, :] + offsets[:, None, None]
    scores: np.ndarray = _mean(level, cells).T.ravel()
    return scores


def _children(cand: np.ndarray, h: int, w: int) -> np.ndarray:
    """The four level-(h−1) candidates each level-h candidate (K, 3) covers, within ±w."""
    out = (cand[:, None, :] + _quad(h)).reshape(-1, 3)
    ok = (out[:, 1] <= w) & (out[:, 2] <= w)
    kept: np.ndarray = out[ok]
    return kept


@functools.lru_cache(maxsize=16)
def _quad(h: int) -> np.ndarray:
    """(1, 4, 3) the offsets of a level-h candidate's four children (read only: shared)."""
    d: np.ndarray = _QUAD[None, :, :] * (1 << (h - 1))
    d.flags.writeable = False
    return d


def _descend(grid: LikelihoodGrid, base: np.ndarray, ny: int, starts: np.ndarray, depth: int,
             w: int) -> tuple[np.ndarray, float]:
    """Follow the best child from each of the (P, 3) top-level ``starts`` down to level 0:
    the best fine candidate reached and its score."""
    c = starts
    rows = np.arange(c.shape[0])
    score = np.zeros(0)
    for h in range(depth, 0, -1):
        kids = (c[:, None, :] + _quad(h)).reshape(-1, 3)
        sc = _score(grid.levels[h - 1], base, ny, kids).reshape(-1, 4)
        sc[((kids[:, 1] > w) | (kids[:, 2] > w)).reshape(-1, 4)] = -1.0  # off the window
        i = np.argmax(sc, axis=1)
        c = kids.reshape(-1, 4, 3)[rows, i]
        score = sc[rows, i]
    j = int(np.argmax(score))
    return c[j], float(score[j])


def _score(level: np.ndarray, base: np.ndarray, ny: int, cand: np.ndarray) -> np.ndarray:
    """(K,) mean of ``level`` at the points of each candidate (rotation index, x offset,
    y offset [cells]); ``base`` (T, N) the points' flat cells at zero offset."""
    cells = base.take(cand[:, 0], axis=0)
    cells += (cand[:, 1] * ny + cand[:, 2])[:, None]
    return _mean(level, cells)


def _mean(level: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """The mean of ``level`` at the flat cells ``cells`` over their last axis (one value per
    candidate, shape ``cells.shape[:-1]``); every cell is on the grid (:func:`_base_cells`
    clips the cells of the finite points :func:`search` takes)."""
    # mode "wrap" never wraps an index on the grid and skips the default mode's bounds check
    # (most of a lookup's cost); a sum of at most 257 bytes fits in 16 bits
    vals = level.ravel().take(cells, mode="wrap")
    n = cells.shape[-1]
    total = np.add.reduce(vals, axis=-1, dtype=np.uint16 if n <= _U16_POINTS else np.uint32)
    mean: np.ndarray = total * (1.0 / (QUANT * max(n, 1)))
    return mean


# The most points whose sum of quantized likelihoods (≤ QUANT each) a uint16 holds.
_U16_POINTS = int(np.iinfo(np.uint16).max) // QUANT


def _base_cells(grid: LikelihoodGrid, points_m: np.ndarray, guess: tuple[float, float, float],
                thetas: np.ndarray, w: int, top: int) -> np.ndarray:
    """(T, N) intp: the flat fine cell of each of the (N, 2) points [m] under each of the
    (T,) rotations [rad], at the guess's translation, clipped so that every candidate offset
    (−w … w + top − 1 cells per axis) stays on the grid (intp: the index type of ``take``,
    which would convert any other)."""
    nx, ny = grid.levels[0].shape
    # R(θ)·p as one complex product: real c·x − s·y, imaginary c·y + s·x
    rot = np.exp(1j * thetas)[:, None] * (points_m[:, 0] + 1j * points_m[:, 1])[None, :]
    out = np.empty((thetas.shape[0], points_m.shape[0]))
    for first, u0, t, o, n_cells in ((True, rot.real, guess[0], grid.origin_m[0], nx),
                                     (False, rot.imag, guess[1], grid.origin_m[1], ny)):
        u = u0 + t
        u -= o
        u /= grid.resolution_m
        np.floor(u, out=u)
        np.clip(u, w, n_cells - 1 - w - top, out=u)
        if first:  # the x cell times the row length, then the y cell added
            np.multiply(u, ny, out=out)
        else:
            out += u
    cells: np.ndarray = out.astype(np.intp)
    return cells
