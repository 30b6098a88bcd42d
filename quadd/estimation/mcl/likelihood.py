"""The likelihood field of a grid map (eq. 5's sensor model), precomputed once.

For every cell the distance ``d`` to the nearest occupied cell is computed with a Euclidean
distance transform (``scipy.ndimage``); a beam endpoint that falls in a cell has the density

    p(z | x, m) = z_hit · N(d; 0, σ_hit) + z_rand / r_max

(Thrun, Burgard, Fox, *Probabilistic Robotics*, §6.4). The table stores ``log p`` as float32 so
that weighting a particle set is one affine transform (outer products) and one gather.
Every step is a whole-array numpy call, which releases the GIL (the weighting runs in the
estimation worker thread beside the 50 Hz loop).

The table is padded on every side by the longest beam used, so an endpoint of any particle
that lies inside the map always falls inside the table: no per-point bounds check is needed
(DESIGN: hot paths vectorised). Particles outside the map are clamped onto its border for the
gather and penalised (see :meth:`LikelihoodField.log_likelihood`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage

from quadd.gridmap import FREE, GridMap, load_map

#: Log-density penalty per beam for a particle whose own cell is not free (inside a wall or in
#: unknown space): a vehicle cannot be there, but a hard zero would let one bad map cell kill
#: the true hypothesis.
NOT_FREE_PENALTY_PER_BEAM = math.log(0.2)

#: Particles weighed per block: keeps the (N, P) temporaries in cache (a 200k-candidate global
#: initialisation in one block is 20× slower than in blocks).
CHUNK_PARTICLES = 8192

#: Most beams whose quantised sum (≤ 255 per beam) fits a uint16 accumulator: 65535 // 255.
MAX_BEAMS_UINT16 = 257

#: Yaw bins of a :class:`ScanTable` (a power of two: the bin index wraps with a bit mask).
#: 2π/1024 = 0.35°: within a bin a 5.6 m beam's endpoint moves ≤ 1.7 cm, a third of a 5 cm
#: cell, and building the table (bins × beams) costs a fraction of one weighting.
YAW_BINS = 1024

_BIN_ANGLES = np.arange(YAW_BINS) * (2.0 * math.pi / YAW_BINS)
_COS_BINS = np.cos(_BIN_ANGLES).astype(np.float32)
_SIN_BINS = np.sin(_BIN_ANGLES).astype(np.float32)
#: A quarter of the yaw bins: :meth:`ScanTable.build` rotates the beams by these only (the
#: other three quarters are the same cells turned by 90°, 180°, 270°: exact integer swaps
#: and negations of the first quarter's).
_QUARTER = YAW_BINS // 4


def _turned_bins() -> np.ndarray:
    """The yaw bins whose float32 (cos, sin) is *not* exactly the first quarter's turned by
    a multiple of 90° ((−sin, cos), then negated): where cos or sin is ±1e−16 instead of 0
    (bins 256, 512, 768). ScanTable.build computes these columns directly, so its table is
    bit for bit the one of rotating by every bin."""
    c = np.empty(YAW_BINS, np.float32)
    s = np.empty(YAW_BINS, np.float32)
    q = _QUARTER
    c[:q], s[:q] = _COS_BINS[:q], _SIN_BINS[:q]
    c[q:2 * q], s[q:2 * q] = -_SIN_BINS[:q], _COS_BINS[:q]
    c[2 * q:], s[2 * q:] = -c[:2 * q], -s[:2 * q]
    return np.flatnonzero((c != _COS_BINS) | (s != _SIN_BINS))


_UNTURNED_BINS = _turned_bins()

#: Particles per block of :meth:`ScanTable.log_likelihood`: the (P, N) int32 offsets of a
#: block (4096 × 60 × 4 B ≈ 1 MB) stay in the L2 cache beside the table they index.
TABLE_CHUNK = 4096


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
            (P,) float64 log-likelihood [sum of log densities]. A particle whose cell is not
            free gets :data:`NOT_FREE_PENALTY_PER_BEAM` per beam added; one outside the map is
            evaluated from the nearest border cell and penalised the same way.
        """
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
        # of P values, which numpy vectorises (the (P, N) layout reduced 60-long rows: slower).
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
        return ll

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
        # maximum then minimum, through a Python wrapper that costs 2 µs a call (most
        # batches here are small)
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
        inside &= np.take(self._free_pad, base)
        return PoseCells(base, k, inside)

    def scan_table(self, points: np.ndarray) -> ScanTable:
        """The beams ``points`` ((N, 2) [m], level frame) precomputed for weighting many poses
        (the filter's hot path; see :class:`ScanTable`)."""
        return ScanTable.build(self, points)

    def inlier_fraction(self, pose: np.ndarray, points: np.ndarray, tol_m: float) -> float:
        """Fraction of the (N, 2) level-frame ``points`` that, seen from ``pose`` (x_m, y_m,
        yaw_rad), end within ``tol_m`` of an obstacle (1.0 for no points)."""
        if points.shape[0] == 0:
            return 1.0
        c, s = math.cos(pose[2]), math.sin(pose[2])
        x = pose[0] + c * points[:, 0] - s * points[:, 1]
        y = pose[1] + s * points[:, 0] + c * points[:, 1]
        return np.count_nonzero(self._distance_xy(x, y) <= tol_m) / points.shape[0]

    def sample_free(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) poses drawn uniformly over the free space, yaw uniform in [−π, π).

        Raises:
            ValueError: the map has no free cell.
        """
        return self.free_poses(self._free_draws(n, rng), slice(None))

    def _free_draws(self, n: int, rng: np.random.Generator) -> tuple[
            np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The random numbers of n uniform free-space poses, in the order drawn: (n,) free
        cell indices into ``free_cells``, the two in-cell offsets (u, v) in [0, 1), yaw [rad]
        uniform in [−π, π) (see :meth:`free_poses`)."""
        rows, _ = self.free_cells
        if rows.size == 0:
            raise ValueError(f"map {self.grid.source or '<grid>'} has no free cell")
        k = rng.integers(0, rows.size, size=n)
        du = rng.random(n)
        dv = rng.random(n)
        return k, du, dv, rng.uniform(-math.pi, math.pi, size=n)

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
        return self.dist_m[iv, iu]

    @cached_property
    def _free_flat(self) -> np.ndarray:
        """(F,) int32 flat index in the padded table of every free cell, in the order of
        ``free_cells`` (computed once: a frozen dataclass caches it in the instance dict)."""
        rows, cols = self.free_cells
        return ((rows + self.pad) * self.log_p.shape[1] + (cols + self.pad)).astype(np.int32)

    def sample_free_cells(self, n: int, rng: np.random.Generator) -> tuple[
            PoseCells, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`sample_free`'s n poses reduced to what :meth:`ScanTable.score` reads,
        without making the poses: the same draws in the same order (the generator ends in
        the same state), each pose's cell is the free cell drawn (the pose lies inside it;
        only an offset within round-off of a cell border could put :meth:`pose_cells` in
        the neighbour: none in 2·10⁶ draws on the bundled map) and its yaw bin is computed
        as :meth:`pose_cells` does. :meth:`free_poses` makes the few poses that are kept,
        bit for bit those :meth:`sample_free` returns. (5000 poses: 0.22 → 0.07 ms.)

        Returns:
            the (n) cells, and the draws (cell index into ``free_cells``, the two in-cell
            offsets, the yaw) for :meth:`free_poses`.

        Raises:
            ValueError: the map has no free cell.
        """
        draws = self._free_draws(n, rng)
        k, yaw = draws[0], draws[3]
        phi = yaw - self.grid.origin[2]
        phi *= YAW_BINS / (2.0 * math.pi)
        yaw_bin = np.rint(phi, out=phi).astype(np.intp)
        yaw_bin &= YAW_BINS - 1
        cells = PoseCells(np.take(self._free_flat, k), yaw_bin, np.ones(n, dtype=bool))
        return cells, draws

    def free_poses(self, draws: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                   sel: np.ndarray) -> np.ndarray:
        """(m, 3) the poses ``sel`` (m,) of a :meth:`sample_free_cells` draw: :meth:`sample_free`'s
        arithmetic on those draws only."""
        k, du, dv, yaw = draws
        rows, cols = self.free_cells
        ks = k[sel]
        cells = np.stack([cols[ks] + du[sel] - 0.5, rows[ks] + dv[sel] - 0.5], -1)
        return np.column_stack([self.grid.cell_to_world(cells), yaw[sel]])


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
    lo, hi = float(log_p.min()), float(log_p.max())
    scale = max(hi - lo, 1e-6) / 255.0
    q = np.round((log_p - lo) / scale).astype(np.uint8)
    return LikelihoodField(grid=grid, log_p=log_p, dist_m=dist,
                           free=grid.occupancy == FREE, pad=pad, max_range_m=max_range_m,
                           log_p_floor=lo, q_table=q, q_scale=scale,
                           free_cells=np.nonzero(grid.occupancy == FREE))


def load_likelihood_field(map_yaml: str | Path | GridMap | None = None,
                          **kwargs: float) -> LikelihoodField:
    """The likelihood field of a map_server YAML (None/"" → the bundled map) or a GridMap.

    Keyword arguments are those of :func:`build_likelihood_field`.

    Raises:
        quadd.gridmap.MapError: the map cannot be read.
    """
    grid = map_yaml if isinstance(map_yaml, GridMap) else load_map(map_yaml)
    return build_likelihood_field(grid, **kwargs)


def _rotated_cells(bx: np.ndarray, by: np.ndarray, cos: np.ndarray, sin: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The beams (bx, by) ((N, 1) float32 [cells]) rotated by the headings (cos, sin) ((K,)
    float32) and rounded to cells: (Δu, Δv), each (N, K) int32."""
    du = bx * cos
    du -= by * sin
    dv = bx * sin
    dv += by * cos
    return np.rint(du, out=du).astype(np.int32), np.rint(dv, out=dv).astype(np.int32)

class ScanTable:
    """One scan's beam endpoints precomputed as flat offsets into the padded table, per yaw.

    For every beam b_n and yaw bin φ_k = 2πk/:data:`YAW_BINS` the offset of the endpoint cell
    from the pose's cell, ``round(R(φ_k)·b_n / res)`` as ``Δv·W + Δu`` (W the padded width),
    is computed once per scan. Weighting a pose is then one gather from its bin's column, one
    add of its own flat cell index, one gather from the quantised table and the sum: 4 array
    passes instead of the 14 of :meth:`LikelihoodField.log_likelihood`.

    The value is exactly the log-likelihood of the pose **snapped to its cell centre and yaw
    bin** (cell 5 cm, bin 0.35° on the bundled map): the endpoint cell of the centre
    c + ½ is floor(c + ½ + Δ) = c + round(Δ). Two poses in one cell and bin weigh the same;
    far below the σ_hit = 10 cm of the sensor model, and the particle cloud averages it out.
    Poses outside the map are clamped and penalised as in the exact kernel.

    Build with :meth:`LikelihoodField.scan_table`. Immutable after construction.
    """

    def __init__(self, field: LikelihoodField, offsets: np.ndarray) -> None:
        self.field = field
        self.offsets = offsets  # (N, YAW_BINS) int32
        self.n_beams = int(offsets.shape[0])

    @classmethod
    def build(cls, field: LikelihoodField, points: np.ndarray) -> ScanTable:
        """Table of the (N, 2) level-frame endpoints ``points`` [m]."""
        # float32 is exact enough (offsets < 2¹⁰ cells, error < 10⁻⁴ cell) and halves the
        # memory traffic of the (N, YAW_BINS) passes
        pts = (np.asarray(points, dtype=np.float64).reshape(-1, 2)
               * field.inv_res).astype(np.float32)
        bx, by = pts[:, :1], pts[:, 1:]
        q = _QUARTER
        # the first quarter of the bins rotated in float32 and rounded to cells (Δu, Δv)
        iu, iv = _rotated_cells(bx, by, _COS_BINS[:q], _SIN_BINS[:q])
        # the rest by symmetry, exactly: at φ + 90° (cos, sin) = (−sin φ, cos φ), so the
        # rotated beam is (−Δv, Δu) — IEEE products and sums are odd in each factor and
        # rint is symmetric, so these are the very floats the rotation would give — and
        # at φ + 180° it is negated (4 passes over the table instead of 11: 156 → 86 µs
        # for 60 beams)
        w = np.int32(field.log_p.shape[1])
        off = np.empty((pts.shape[0], YAW_BINS), dtype=np.int32)
        first, second = off[:, :q], off[:, q:2 * q]
        np.multiply(iv, w, out=first)
        first += iu
        np.multiply(iu, w, out=second)
        second -= iv
        np.negative(off[:, :2 * q], out=off[:, 2 * q:])
        if _UNTURNED_BINS.size:  # the few bins where the float tables are not symmetric
            fu, fv = _rotated_cells(bx, by, _COS_BINS[_UNTURNED_BINS], _SIN_BINS[_UNTURNED_BINS])
            fv *= w
            fv += fu
            off[:, _UNTURNED_BINS] = fv
        return cls(field, off)

    def subset(self, stride: int) -> ScanTable:
        """Every ``stride``-th beam (a cheaper, coarser score)."""
        return ScanTable(self.field, np.ascontiguousarray(self.offsets[::stride]))

    def log_likelihood(self, poses: np.ndarray) -> np.ndarray:
        """(P, 3) map-frame poses (x_m, y_m, yaw_rad) → (P,) float64 log-likelihood of the
        snapped poses (sum over beams, plus :data:`NOT_FREE_PENALTY_PER_BEAM` per beam for a
        pose whose cell is not free or that lies outside the map)."""
        return self.score(self.field.pose_cells(poses))

    def score(self, cells: PoseCells) -> np.ndarray:
        """(P,) float64 log-likelihood of poses already reduced to cells (one reduction serves
        several scans)."""
        f = self.field
        n = self.n_beams
        p = cells.base.shape[0]
        if n == 0:
            return np.zeros(p)
        q = np.empty(p, dtype=np.uint16 if n <= MAX_BEAMS_UINT16 else np.uint32)
        for i in range(0, p, TABLE_CHUNK):
            j = min(i + TABLE_CHUNK, p)
            # (N, B): beams along axis 0, so the sum adds contiguous rows (fast), where
            # a (B, N) layout would reduce rows of N values (4× slower for N = 20)
            flat = np.take(self.offsets, cells.yaw_bin[i:j], axis=1)
            flat += cells.base[i:j]
            # ≥ 0 and inside by the padding (pad ≥ max range); "wrap" skips the clip pass
            g = np.take(f.q_table, flat, mode="wrap")
            g.sum(axis=0, dtype=q.dtype, out=q[i:j])
        ll = n * f.log_p_floor + f.q_scale * q.astype(np.float64)
        ll[~cells.ok] += NOT_FREE_PENALTY_PER_BEAM * n
        return ll


@dataclass(frozen=True)
class PoseCells:
    """Poses reduced to what a :class:`ScanTable` reads (see
    :meth:`LikelihoodField.pose_cells`).

    Attributes:
        base: (P,) int32 flat index of each pose's cell in the padded table (clamped).
        yaw_bin: (P,) intp yaw bin in [0, :data:`YAW_BINS`).
        ok: (P,) bool, the pose is inside the map on a free cell.
    """

    base: np.ndarray
    yaw_bin: np.ndarray
    ok: np.ndarray
