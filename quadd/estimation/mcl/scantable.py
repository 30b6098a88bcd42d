"""One scan's beams precomputed for weighting many poses (the filter's hot path).

:class:`ScanTable` holds, for every beam and every one of :data:`YAW_BINS` headings, the
offset of the beam's endpoint cell from the pose's cell in the padded likelihood table
(:class:`~quadd.estimation.mcl.likelihood.LikelihoodField`); :class:`PoseCells` is a batch of
poses reduced to what the table reads (cell, yaw bin, free flag). Weighting a pose is then
two gathers and a sum.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from quadd.estimation.mcl.likelihood import LikelihoodField

#: Log-density penalty per beam for a particle whose own cell is not free (inside a wall or in
#: unknown space): a vehicle cannot be there, but a hard zero would let one bad map cell kill
#: the true hypothesis.
NOT_FREE_PENALTY_PER_BEAM = math.log(0.2)

#: Most beams whose quantised sum (≤ 255 per beam) fits a uint16 accumulator: 65535 // 255.
MAX_BEAMS_UINT16 = 257
#: Most beams whose quantised sum a float32 holds exactly (every integer below 2²⁴).
MAX_BEAMS_FLOAT32_SUM = (1 << 24) // 255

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

#: Pose × beam entries per block of :meth:`ScanTable.sums`: the int32 offsets of a block
#: (4096 poses × 60 beams × 4 B ≈ 1 MB) stay in the L2 cache beside the table they index; a
#: table with fewer beams takes more poses per block.
TABLE_CHUNK = 4096 * 60


#: Batches of at least this many poses are scored once per distinct (cell, yaw bin, free)
#: (:func:`distinct_cells`) when that at least halves the work: the grouping costs a few
#: passes over the batch, a pose's score 60 gathers.
DISTINCT_MIN_POSES = 1024
#: The grouping uses flags in the box of rows × columns × bins that holds the batch when it is
#: at most this large (a tracked cloud), else a sort of the batch's keys (a set collapsed on
#: places all over the map).
DISTINCT_MAX_BOX = 1 << 16


#: Bits below a cell's index in :func:`distinct_cells`'s key: the yaw bin and the free flag.
_KEY_SHIFT = YAW_BINS.bit_length()


def _stable_order(key: np.ndarray) -> np.ndarray:
    """``key.argsort(kind="stable")`` of (P,) non-negative int64 keys: below 2³² as two
    passes of a 16-bit radix sort (numpy sorts ≤ 16-bit integers by radix, wider ones by
    timsort: two radix passes cost about half of one timsort here), the low half first (an
    LSD radix sort: the same order)."""
    out: np.ndarray
    if key.shape[0] == 0 or int(np.maximum.reduce(key)) >> 32:
        out = key.argsort(kind="stable")
        return out
    first: np.ndarray = (key & 0xFFFF).astype(np.uint16).argsort(kind="stable")
    high: np.ndarray = (key >> 16).astype(np.uint16).take(first)
    out = first.take(high.argsort(kind="stable"))  # (P,) intp
    return out


def distinct_cells(cells: PoseCells, width: int) -> tuple[PoseCells, np.ndarray]:
    """The distinct (cell, yaw bin, free) triples of ``cells`` (P poses, cells of a padded
    table of ``width`` columns) and each pose's index among them ((P,) intp)."""
    if np.logical_and.reduce(cells.ok):
        box = _box_groups(cells, width)
        if box is not None:
            return box
    key = cells.base.astype(np.int64) << _KEY_SHIFT
    key |= cells.yaw_bin << 1
    key |= cells.ok
    order = _stable_order(key)
    sk = key.take(order)
    new = np.empty(sk.shape[0], dtype=bool)
    new[:1] = True
    np.not_equal(sk[1:], sk[:-1], out=new[1:])
    which = np.empty(sk.shape[0], dtype=np.intp)
    which[order] = new.cumsum() - 1
    rep = order[new]  # one pose of each triple
    return PoseCells(cells.base.take(rep), cells.yaw_bin.take(rep), cells.ok.take(rep)), which


def _box_groups(cells: PoseCells, width: int) -> tuple[PoseCells, np.ndarray] | None:
    """:func:`distinct_cells` of free poses by flags in the box of rows × columns × bins (the
    bins counted from the first pose's, half a turn either side) that holds them, or None
    when that box exceeds :data:`DISTINCT_MAX_BOX`."""
    base = cells.base
    lo, hi = int(np.minimum.reduce(base)), int(np.maximum.reduce(base))
    b = cells.yaw_bin - (cells.yaw_bin[0] - YAW_BINS // 2)
    b &= YAW_BINS - 1
    b0 = int(np.minimum.reduce(b))
    nb = int(np.maximum.reduce(b)) - b0 + 1
    # rows spanned × bins bounds the box from below: a set spread over the map and its
    # headings (a lost filter) is turned away before the division by the width
    if (hi // width - lo // width + 1) * nb > DISTINCT_MAX_BOX:
        return None
    row, col = np.divmod(base, width)
    row -= lo // width  # rows from the first one's
    c0 = int(np.minimum.reduce(col))
    nc = int(np.maximum.reduce(col)) - c0 + 1
    box = (int(np.maximum.reduce(row)) + 1) * nc * nb
    if box > DISTINCT_MAX_BOX:
        return None
    idx = row * nc
    idx += col
    idx -= c0
    idx *= nb
    idx += b
    idx -= b0
    lut = np.zeros(box, dtype=np.intp)
    lut[idx] = 1
    first = lut.nonzero()[0]  # the occupied box entries
    lut[first] = np.arange(first.shape[0])
    which = lut.take(idx)  # each pose's triple
    rep = np.empty(first.shape[0], dtype=np.intp)
    rep[which] = np.arange(base.shape[0])  # one pose of each triple
    return PoseCells(base.take(rep), cells.yaw_bin.take(rep),
                     np.ones(rep.shape[0], dtype=bool)), which


def _rotated_cells(bx: np.ndarray, by: np.ndarray, cos: np.ndarray, sin: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The beams (bx, by) ((1, N) float32 [cells]) rotated by the headings (cos, sin) ((K, 1)
    float32) and rounded to cells: (Δu, Δv), each (K, N) int32."""
    du = cos * bx
    du -= sin * by
    dv = sin * bx
    dv += cos * by
    return np.rint(du, out=du).astype(np.int32), np.rint(dv, out=dv).astype(np.int32)


class ScanTable:
    """One scan's beam endpoints precomputed as flat offsets into the padded table, per yaw.

    For every beam b_n and yaw bin φ_k = 2πk/:data:`YAW_BINS` the offset of the endpoint cell
    from the pose's cell, ``round(R(φ_k)·b_n / res)`` as ``Δv·W + Δu`` (W the padded width),
    is computed once per scan, as a (:data:`YAW_BINS`, N) table: a yaw bin's offsets are one
    contiguous row. Weighting a pose is then one copy of its bin's row, one add of its own
    flat cell index, one gather from the quantised table and the sum: 4 array passes instead
    of the 14 of :meth:`LikelihoodField.log_likelihood`.

    The value is exactly the log-likelihood of the pose **snapped to its cell centre and yaw
    bin** (cell 5 cm, bin 0.35° on the bundled map): the endpoint cell of the centre
    c + ½ is floor(c + ½ + Δ) = c + round(Δ). Two poses in one cell and bin weigh the same;
    far below the σ_hit = 10 cm of the sensor model, and the particle cloud averages it out.
    Poses outside the map are clamped and penalised as in the exact kernel.

    Build with :meth:`LikelihoodField.scan_table`. Immutable after construction.
    """

    def __init__(self, field: LikelihoodField, offsets: np.ndarray) -> None:
        if offsets.shape[1] > MAX_BEAMS_FLOAT32_SUM:
            raise ValueError(f"a scan table holds at most {MAX_BEAMS_FLOAT32_SUM} beams, "
                             f"not {offsets.shape[1]}")
        self.field = field
        self.offsets = offsets  # (YAW_BINS, N) int32
        self.n_beams = int(offsets.shape[1])
        self._ones = np.ones(self.n_beams, dtype=np.float32)  # the beam sums' vector

    @classmethod
    def build(cls, field: LikelihoodField, points: np.ndarray,
              out: np.ndarray | None = None) -> ScanTable:
        """Table of the (N, 2) level-frame endpoints ``points`` [m], its offsets written into
        ``out`` ((:data:`YAW_BINS`, N) C-contiguous int32, which the table then holds) when
        given."""
        # float32 is exact enough (offsets < 2¹⁰ cells, error < 10⁻⁴ cell) and halves the
        # memory traffic of the (YAW_BINS, N) passes
        pts = (np.asarray(points, dtype=np.float64).reshape(-1, 2)
               * field.inv_res).astype(np.float32)
        bx, by = pts[None, :, 0], pts[None, :, 1]
        q = _QUARTER
        # the first quarter of the bins rotated in float32 and rounded to cells (Δu, Δv)
        iu, iv = _rotated_cells(bx, by, _COS_BINS[:q, None], _SIN_BINS[:q, None])
        # the rest by symmetry, exactly: at φ + 90° (cos, sin) = (−sin φ, cos φ), so the
        # rotated beam is (−Δv, Δu) — IEEE products and sums are odd in each factor and
        # rint is symmetric, so these are the very floats the rotation would give — and
        # at φ + 180° it is negated (4 passes over the table instead of 11)
        w = np.int32(field.log_p.shape[1])
        off = np.empty((YAW_BINS, pts.shape[0]), dtype=np.int32) if out is None else out
        first, second = off[:q], off[q:2 * q]
        np.multiply(iv, w, out=first)
        first += iu
        np.multiply(iu, w, out=second)
        second -= iv
        np.negative(off[:2 * q], out=off[2 * q:])
        if _UNTURNED_BINS.size:  # the few bins where the float tables are not symmetric
            fu, fv = _rotated_cells(bx, by, _COS_BINS[_UNTURNED_BINS, None],
                                    _SIN_BINS[_UNTURNED_BINS, None])
            fv *= w
            fv += fu
            off[_UNTURNED_BINS] = fv
        return cls(field, off)

    def subset(self, stride: int) -> ScanTable:
        """Every ``stride``-th beam (a cheaper, coarser score)."""
        return ScanTable(self.field, np.ascontiguousarray(self.offsets[:, ::stride]))

    def log_likelihood(self, poses: np.ndarray, *, group: bool = True) -> np.ndarray:
        """(P, 3) map-frame poses (x_m, y_m, yaw_rad) → (P,) float64 log-likelihood of the
        snapped poses (sum over beams, plus :data:`NOT_FREE_PENALTY_PER_BEAM` per beam for a
        pose whose cell is not free or that lies outside the map)."""
        return self.score(self.field.pose_cells(poses), group=group)

    def score_grouped(self, cells: PoseCells) -> tuple[np.ndarray, np.ndarray | None,
                                                       np.ndarray | None]:
        """:meth:`score` (grouped) and, when the batch was scored per distinct cell and bin,
        those scores (G,) and how many of the poses share each (G,) int64; else
        ``(ll, None, None)``. A function of the scores alone (the ESS of the tempering)
        can then be evaluated over G values instead of P."""
        if cells.base.shape[0] >= DISTINCT_MIN_POSES and self.n_beams:
            few, which = distinct_cells(cells, self.field.log_p.shape[1])
            if few.base.shape[0] <= cells.base.shape[0] // 2:
                values = self._score(few)
                return values.take(which), values, np.bincount(which,
                                                                    minlength=values.shape[0])
        return self._score(cells), None, None

    def score(self, cells: PoseCells, *, group: bool = True) -> np.ndarray:
        """(P,) float64 log-likelihood of poses already reduced to cells (one reduction serves
        several scans). With ``group``, a large batch that crowds into few cells and bins (a
        tracked particle cloud: thousands of particles in a hundred or so) is scored once
        per distinct cell and bin (:func:`distinct_cells`); without, pose by pose (for
        uniform draws, which never crowd)."""
        if group and cells.base.shape[0] >= DISTINCT_MIN_POSES and self.n_beams:
            few, which = distinct_cells(cells, self.field.log_p.shape[1])
            if few.base.shape[0] <= cells.base.shape[0] // 2:
                return self._score(few).take(which)
        return self._score(cells)

    def _score(self, cells: PoseCells) -> np.ndarray:
        """:meth:`score` pose by pose."""
        f = self.field
        n = self.n_beams
        p = cells.base.shape[0]
        if n == 0:
            return np.zeros(p)
        ll = self.sums(cells).astype(np.float64)
        ll *= f.q_scale
        ll += n * f.log_p_floor
        if not np.logical_and.reduce(cells.ok):  # (nearly always all are: no mask then)
            ll[~cells.ok] += NOT_FREE_PENALTY_PER_BEAM * n
        return ll

    def sums(self, cells: PoseCells) -> np.ndarray:
        """(P,) float32 sums of the poses' quantised beam values (integers; the
        log-likelihood is ``log_p_floor · N + q_scale · sum`` plus the not-free penalty, an
        increasing function of the sum for poses all free: ranking them needs no more)."""
        table = self.field.q_table
        p = cells.base.shape[0]
        q = np.empty(p, dtype=np.float32)
        ones = self._ones
        rows = max(1, TABLE_CHUNK // max(1, self.n_beams))
        for i in range(0, p, rows):
            j = min(i + rows, p)
            # (B, N): each pose's row of offsets is copied whole (a gather of columns of a
            # (N, YAW_BINS) table reads 4 bytes per cache line)
            flat = self.offsets.take(cells.yaw_bin[i:j], axis=0)
            flat += cells.base[i:j, None]
            # ≥ 0 and inside by the padding (pad ≥ max range); "wrap" skips the clip pass
            g = table.take(flat, mode="wrap")
            # the row sums as a float32 matrix-vector product: exact (integers below 2²⁴,
            # :data:`MAX_BEAMS_FLOAT32_SUM`), and a row reduction over a few dozen beams
            # per pose costs numpy's reduce loop set-up per row, 2–4× the product
            np.matmul(g.astype(np.float32), ones, out=q[i:j])
        return q


class PoseCells(NamedTuple):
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
