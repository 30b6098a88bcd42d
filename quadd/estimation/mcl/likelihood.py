"""The likelihood field of a grid map (eq. 5's sensor model), precomputed once.

For every cell the distance ``d`` to the nearest occupied cell is computed with a Euclidean
distance transform (``scipy.ndimage``); a beam endpoint that falls in a cell has the density

    p(z | x, m) = z_hit · N(d; 0, σ_hit) + z_rand / r_max

(Thrun, Burgard, Fox, *Probabilistic Robotics*, §6.4). The table stores ``log p`` as float32 so
that weighting a particle set is one affine transform (outer products) and one gather.
Every step is a whole-array numpy call, which releases the GIL (the weighting runs in the
estimation worker thread beside the 50 Hz loop).

The table is padded on every side by the longest beam used, so an endpoint of any particle
that lies inside the map always falls inside the table: no per-point bounds check is needed.
Particles outside the map are clamped onto its border for the
gather and penalised (see :meth:`LikelihoodField.log_likelihood`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage

from quadd.estimation.mcl.motion import wrap
from quadd.estimation.mcl.scantable import (
    MAX_BEAMS_UINT16,
    NOT_FREE_PENALTY_PER_BEAM,
    YAW_BINS,
    PoseCells,
    ScanTable,
)
from quadd.gridmap import FREE, GridMap, load_map

#: Particles weighed per block: keeps the (N, P) temporaries in cache (a global
#: initialisation weighs hundreds of thousands of candidates).
CHUNK_PARTICLES = 8192

@dataclass(frozen=True)
class LikelihoodField:
    """A precomputed log-likelihood table over a (padded) grid map.

    Attributes:
        grid: the map it was built from.
        log_p: (H + 2·pad, W + 2·pad) float32, ``log p(z | d)`` per cell [log(1/m)].
        dist_m: (H + 2·pad, W + 2·pad) float32, distance to the nearest occupied cell [m],
            capped at ``max_dist_m``.
        free: (H, W) bool, the free cells (for uniform initialisation and the pose penalty).
        pad: cells of padding on each side.
        max_range_m: endpoints farther than this from the sensor are not used.
        log_p_floor: the smallest value of ``log_p`` (a beam far from any wall).
        q_table: ``log_p`` quantised to uint8: ``log_p ≈ log_p_floor + q_scale · q_table``
            (step ≤ 0.03 nat; what the hot path reads).
        q_scale: the quantisation step [nat].
        free_cells: (rows, cols) of the free cells, for uniform sampling.
    """

    grid: GridMap
    log_p: np.ndarray
    dist_m: np.ndarray
    free: np.ndarray
    pad: int
    max_range_m: float
    log_p_floor: float
    q_table: np.ndarray
    q_scale: float
    free_cells: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    #: the free mask padded like the table, flat (derived in __post_init__)
    _free_pad: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # the free mask padded like the table, flat: pose_cells() reads it at a flat cell
        # (frozen dataclass: a derived attribute, set once)
        object.__setattr__(self, "_free_pad", np.pad(self.free, self.pad).ravel())

    @property
    def inv_res(self) -> float:
        return 1.0 / self.grid.resolution_m

    def to_cell_frame(self, poses: np.ndarray) -> np.ndarray:
        """(P, 3) map-frame poses (x_m, y_m, yaw_rad) → (P, 3) padded-cell-frame poses.

        The result is (u, v, φ): continuous column/row in the padded table (integer part = cell)
        and the heading relative to the map image's axes.
        """
        ox, oy, oyaw = self.grid.origin
        c, s = math.cos(oyaw), math.sin(oyaw)
        dx = poses[:, 0] - ox
        dy = poses[:, 1] - oy
        out = np.empty_like(poses, dtype=np.float64)
        out[:, 0] = (c * dx + s * dy) * self.inv_res + self.pad
        out[:, 1] = (-s * dx + c * dy) * self.inv_res + self.pad
        out[:, 2] = poses[:, 2] - oyaw
        return out

    def log_likelihood(self, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Sum over beams of ``log p(z_k | x_i, m)`` for every particle.

        Args:
            poses: (P, 3) float64 particle poses (x_m, y_m, yaw_rad) in the map frame.
            points: (N, 2) beam endpoints [m] in the level frame of the vehicle, already
                subsampled and limited to ``max_range_m``.

        Returns:
            (P,) float64 log-likelihood [sum of log densities], plus
            :data:`NOT_FREE_PENALTY_PER_BEAM` per beam for a particle whose cell is not free
            (one outside the map is evaluated from the nearest border cell)."""
        n = points.shape[0]
        p = poses.shape[0]
        if n == 0:
            return np.zeros(p)
        if p > CHUNK_PARTICLES:
            return np.concatenate([self.log_likelihood(poses[i:i + CHUNK_PARTICLES], points)
                                   for i in range(0, p, CHUNK_PARTICLES)])
        cp = self.to_cell_frame(poses)
        h, w = self.grid.shape
        # clamp to the map so every endpoint stays inside the padded table (pad ≥ max range)
        u = np.clip(cp[:, 0], self.pad, self.pad + w - 1e-3)
        v = np.clip(cp[:, 1], self.pad, self.pad + h - 1e-3)
        # Every endpoint's cell (u, v) = particle cell + R(φ)·beam, as float32 outer products
        # into two reused (N, P) buffers: no BLAS call (a threaded sgemm starves the control
        # loop on a loaded 2-core board, and a 3-wide product gains nothing from BLAS), no
        # Python loop. Beams run along axis 0, so the final sum over beams adds contiguous rows
        # of P values, which numpy vectorises (a (P, N) layout would reduce short rows).
        cos = np.cos(cp[:, 2]).astype(np.float32)
        sin = np.sin(cp[:, 2]).astype(np.float32)
        bx = (points[:, 0] * self.inv_res).astype(np.float32)[:, None]
        by = (points[:, 1] * self.inv_res).astype(np.float32)[:, None]
        acc = np.empty((n, p), dtype=np.float32)
        tmp = np.empty((n, p), dtype=np.float32)
        np.multiply(bx, cos, out=acc)
        np.multiply(by, sin, out=tmp)
        acc -= tmp
        acc += u.astype(np.float32)
        iu = acc.astype(np.int32)  # ≥ 0 (padding): truncation = floor
        np.multiply(bx, sin, out=acc)
        np.multiply(by, cos, out=tmp)
        acc += tmp
        acc += v.astype(np.float32)
        flat = acc.astype(np.int32)
        flat *= np.int32(self.log_p.shape[1])
        flat += iu
        # the quantised table is 4× smaller than float32: the gather stays in cache
        gathered = np.take(self.q_table, flat, mode="clip")  # (N, P) uint8
        q = gathered.sum(axis=0, dtype=np.uint16 if n <= MAX_BEAMS_UINT16 else np.uint32)
        ll = n * self.log_p_floor + self.q_scale * q.astype(np.float64)
        # the particle's own cell: a vehicle is in free space
        iu = (u - self.pad).astype(np.int64)
        iv = (v - self.pad).astype(np.int64)
        inside = (cp[:, 0] >= self.pad) & (cp[:, 0] < self.pad + w) & (cp[:, 1] >= self.pad) \
            & (cp[:, 1] < self.pad + h)
        ok = inside & self.free[iv, iu]
        ll[~ok] += NOT_FREE_PENALTY_PER_BEAM * n
        out: np.ndarray = ll
        return out

    def pose_cells(self, poses: np.ndarray) -> PoseCells:
        """(P, 3) map-frame poses → their cells, yaw bins and free flags for
        :meth:`ScanTable.score` (out-of-map poses are clamped onto the border, not ok)."""
        # to_cell_frame()'s arithmetic, column by column and in place: this runs for every
        # batch of poses weighed (about ten per update, most of them small, where the
        # temporaries cost more than the arithmetic)
        poses = np.asarray(poses, dtype=np.float64)
        ox, oy, oyaw = self.grid.origin
        h, w = self.grid.shape
        pad, inv_res = self.pad, self.inv_res
        if oyaw == 0.0:
            # an unrotated map (the usual map_server origin): cos 0 = 1 and sin 0 = 0 make
            # the rotation below the identity, bit for bit (1·x = x, x + ±0 = x up to the
            # sign of a zero, which the + pad erases), so it is skipped
            u = poses[:, 0] - ox
            u *= inv_res
            u += pad
            v = poses[:, 1] - oy
            v *= inv_res
            v += pad
            phi = poses[:, 2] * (YAW_BINS / (2.0 * math.pi))
        else:
            c, s = math.cos(oyaw), math.sin(oyaw)
            dx = poses[:, 0] - ox
            dy = poses[:, 1] - oy
            u = c * dx
            u += s * dy
            u *= inv_res
            u += pad
            v = -s * dx
            v += c * dy
            v *= inv_res
            v += pad
            phi = poses[:, 2] - oyaw
            phi *= YAW_BINS / (2.0 * math.pi)
        # clamped onto the map: to the last float below its far edge, whose truncation is
        # the last cell; a pose is inside exactly when the clamp left it alone (2 compares
        # instead of 4 and the same cells as clamping to the last cell). np.clip is
        # maximum then minimum behind a Python wrapper, and most batches here are small
        cu = np.maximum(u, pad)
        np.minimum(cu, math.nextafter(pad + w, 0.0), out=cu)
        cv = np.maximum(v, pad)
        np.minimum(cv, math.nextafter(pad + h, 0.0), out=cv)
        inside = cu == u
        inside &= cv == v
        iu = cu.astype(np.int32)
        iv = cv.astype(np.int32)
        k = np.rint(phi, out=phi).astype(np.intp)
        k &= YAW_BINS - 1  # two's complement: a negative bin wraps too
        base = iv * np.int32(self.log_p.shape[1])
        base += iu
        # the clamped cell is inside the map: the padded free mask at it is the map's
        inside &= self._free_pad.take(base)
        return PoseCells(base, k, inside)

    def scan_table(self, points: np.ndarray, out: np.ndarray | None = None) -> ScanTable:
        """The beams ``points`` ((N, 2) [m], level frame) precomputed for weighting many poses
        (the filter's hot path; see :class:`ScanTable`), in ``out`` when given (a
        (:data:`YAW_BINS`, N) C-contiguous int32 buffer)."""
        return ScanTable.build(self, points, out)

    def inliers(self, pose: np.ndarray, points: np.ndarray, tol_m: float) -> np.ndarray:
        """(N,) bool: which of the (N, 2) level-frame ``points``, seen from ``pose`` (x_m,
        y_m, yaw_rad), end within ``tol_m`` of an obstacle."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        x = pose[0] + c * points[:, 0] - s * points[:, 1]
        y = pose[1] + s * points[:, 0] + c * points[:, 1]
        out: np.ndarray = self._distance_xy(x, y) <= tol_m
        return out

    def inlier_fraction(self, pose: np.ndarray, points: np.ndarray, tol_m: float) -> float:
        """Fraction of the (N, 2) level-frame ``points`` that are :meth:`inliers` (1.0 for
        no points)."""
        if points.shape[0] == 0:
            return 1.0
        out: float = np.count_nonzero(self.inliers(pose, points, tol_m)) / points.shape[0]
        return out

    def sample_free(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) poses drawn uniformly over the free space, yaw uniform in [−π, π).

        Raises:
            ValueError: the map has no free cell.
        """
        rows, cols = self.free_cells
        if rows.size == 0:
            raise ValueError(f"map {self.grid.source or '<grid>'} has no free cell")
        k = rng.integers(0, rows.size, size=n)
        du = rng.random(n)
        dv = rng.random(n)
        yaw = rng.uniform(-math.pi, math.pi, size=n)
        cells = np.stack([cols[k] + du - 0.5, rows[k] + dv - 0.5], -1)
        return np.column_stack([self.grid.cell_to_world(cells), yaw])

    def distance_at(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) map-frame points [m] → (...,) distance to the nearest obstacle [m]."""
        xy = np.asarray(xy, dtype=np.float64)
        return self._distance_xy(xy[..., 0], xy[..., 1])

    def _distance_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`distance_at` of the points (x, y) [m] given as two arrays (no stacking:
        the fit runs it once per update on ~60 points, where each temporary costs more than
        its sums); the cell arithmetic is :meth:`GridMap.world_to_cell`'s."""
        ox, oy, oyaw = self.grid.origin
        co, so = math.cos(oyaw), math.sin(oyaw)
        res = self.grid.resolution_m
        dx = x - ox
        dy = y - oy
        u = (co * dx + so * dy) / res + self.pad
        v = (-so * dx + co * dy) / res + self.pad
        hp, wp = self.dist_m.shape
        iu = np.minimum(np.maximum(u.astype(np.int64), 0), wp - 1)  # (np.clip, cheaper)
        iv = np.minimum(np.maximum(v.astype(np.int64), 0), hp - 1)
        out: np.ndarray = self.dist_m[iv, iu]
        return out

    @cached_property
    def _free_flat(self) -> np.ndarray:
        """(F,) int32 flat index in the padded table of every free cell, in the order of
        ``free_cells`` (computed once: a frozen dataclass caches it in the instance dict)."""
        rows, cols = self.free_cells
        out: np.ndarray = ((rows + self.pad) * self.log_p.shape[1]
                           + (cols + self.pad)).astype(np.int32)
        return out

    def sample_free_cells(self, n: int, rng: np.random.Generator) -> PoseCells:
        """n poses uniform over the free space (as :meth:`sample_free`'s), reduced to what
        :meth:`ScanTable.score` reads, without making the poses: one random integer per pose
        picks a (free cell, yaw bin) pair, uniformly among all of them (a pose uniform in
        its cell and bin has that cell and bin; :meth:`free_poses` draws where in them for
        the few poses that are kept).

        Raises:
            ValueError: the map has no free cell.
        """
        rows, _ = self.free_cells
        if rows.size == 0:
            raise ValueError(f"map {self.grid.source or '<grid>'} has no free cell")
        j = rng.integers(0, rows.size * YAW_BINS, size=n)
        yaw_bin = j & (YAW_BINS - 1)
        j >>= YAW_BINS.bit_length() - 1  # the free cell (YAW_BINS is a power of two)
        return PoseCells(self._free_flat.take(j), yaw_bin, np.ones(n, dtype=bool))

    def free_poses(self, cells: PoseCells, sel: np.ndarray, rng: np.random.Generator
                   ) -> np.ndarray:
        """(m, 3) map-frame poses uniform within the cells and yaw bins ``sel`` (m,) of a
        :meth:`sample_free_cells` draw (three uniform numbers per pose from ``rng``)."""
        row, col = np.divmod(cells.base[sel], self.log_p.shape[1])
        out = rng.random((row.shape[0], 3))
        # (u, v, bin) within the cell and the bin, then the map frame (GridMap.cell_to_world's
        # arithmetic: the pose at cell coordinate c + offset lies at (c + offset)·res)
        out[:, 0] += col - self.pad
        out[:, 1] += row - self.pad
        out[:, 2] += cells.yaw_bin[sel] - 0.5
        ox, oy, oyaw = self.grid.origin
        res = self.grid.resolution_m
        u, v = out[:, 0] * res, out[:, 1] * res
        c, s = math.cos(oyaw), math.sin(oyaw)
        out[:, 0] = ox + c * u - s * v
        out[:, 1] = oy + s * u + c * v
        out[:, 2] = wrap(oyaw + out[:, 2] * (2.0 * math.pi / YAW_BINS))
        return out


def build_likelihood_field(grid: GridMap, *, sigma_hit_m: float = 0.1, z_hit: float = 0.9,
                           z_rand: float = 0.1, max_range_m: float = 10.0,
                           max_dist_m: float = 2.0) -> LikelihoodField:
    """Precompute the likelihood field of ``grid``.

    Args:
        sigma_hit_m: std. dev. of the endpoint around the nearest obstacle [m].
        z_hit, z_rand: mixture weights of the hit and random components (sum need not be 1).
        max_range_m: longest beam used [m]; sets the padding and the random density 1/r_max.
        max_dist_m: distances are capped here [m] (beyond, the hit term is ≈ 0 anyway).

    Raises:
        ValueError: non-positive parameters, or a map without any occupied cell.
    """
    if not (sigma_hit_m > 0 and max_range_m > 0 and max_dist_m > 0 and z_rand > 0
            and z_hit >= 0):
        raise ValueError("sigma_hit_m, max_range_m, max_dist_m, z_rand must be > 0, z_hit ≥ 0")
    occ = grid.occupied_mask()
    if not occ.any():
        raise ValueError(f"map {grid.source or '<grid>'} has no occupied cell")
    res = grid.resolution_m
    pad = math.ceil(max_range_m / res) + 2
    padded = np.pad(occ, pad, mode="constant", constant_values=False)
    dist = ndimage.distance_transform_edt(~padded) * res
    dist = np.minimum(dist, max_dist_m).astype(np.float32)
    hit = z_hit / (math.sqrt(2 * math.pi) * sigma_hit_m) * np.exp(
        -0.5 * (dist.astype(np.float64) / sigma_hit_m) ** 2)
    log_p = np.log(hit + z_rand / max_range_m).astype(np.float32)
    rows, cols = np.nonzero(grid.occupancy == FREE)
    lo, hi = float(log_p.min()), float(log_p.max())
    scale = max(hi - lo, 1e-6) / 255.0
    q = np.round((log_p - lo) / scale).astype(np.uint8)
    return LikelihoodField(grid=grid, log_p=log_p, dist_m=dist,
                           free=grid.occupancy == FREE, pad=pad, max_range_m=max_range_m,
                           log_p_floor=lo, q_table=q, q_scale=scale,
                           free_cells=(rows, cols))


def load_likelihood_field(map_yaml: str | Path | GridMap | None = None,
                          **kwargs: float) -> LikelihoodField:
    """The likelihood field of a map_server YAML (None/"" → the bundled map) or a GridMap.

    Keyword arguments are those of :func:`build_likelihood_field`.

    Raises:
        quadd.gridmap.MapError: the map cannot be read.
    """
    grid = map_yaml if isinstance(map_yaml, GridMap) else load_map(map_yaml)
    return build_likelihood_field(grid, **kwargs)
