"""Step 1 of the scan matcher (eq. 3), done once per scan: what a scan is made into before it is
matched, and the coarse yaw search between two such scans.

:func:`preprocess`: voxel subsampling that keeps the scan order (the points a scan is matched
*with*), and, for a scan that is matched *against* (a key scan), its :class:`ScanReference`:
surface normals on the ordered scan (:mod:`quadd.estimation.normals`: each window widened until
its *predicted* direction error is small, one-sided at corners), the reference points sorted by
bearing (projective association in :mod:`quadd.estimation.pointline`), and the histogram of
surface directions that :func:`coarse_yaw` correlates. The reference is most of a scan's
preprocessing, and in flight few scans become key scans (35 of 640 in the simulator's `paper`
flight), so a scan preprocessed alone builds it on first use.

Frames: points in the scan's level frame, whose origin is the beams' origin.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from quadd.estimation.normals import (
    NORMAL_MAX_SIGMA_RAD,
    NORMAL_MIN_SPAN_M,
    range_sigma_rows,
    surface_normals_rows,
)

# Histogram resolution of the coarse yaw search [rad] (1°).
YAW_BIN_RAD = math.pi / 180
# The coarse yaw search proposes a yaw only where the surface directions correlate this much
# (relative) better than at the guess: a flat correlation's maximum is noise.
COARSE_YAW_MIN_GAIN = 0.1


@dataclass(frozen=True, slots=True)
class ScanReference:
    """A scan's role as the reference another scan is matched against.

    Attributes:
        points, normals: (M, 2) the points that have a surface normal [m] and their unit
            normals, sorted by bearing from the scan origin.
        bearing: (M,) their bearings [rad], ascending (projective association).
        normal_sigma: (M,) each normal's predicted direction error [rad].
        range_sigma_m: the range noise the normals were judged under [m].
        z_pad: (M + 2·PAD,) complex x + i·y of the points with PAD far-away sentinels at each
            end: the bearing neighbours of any insertion index are valid indices without
            clipping.
        table: (5, M) rows x, y, normal_sigma², n_x, n_y: one gather per matching iteration.
        histogram: smoothed histogram of surface directions (coarse yaw search).
        spectrum: the histogram's real FFT (the coarse yaw search correlates spectra).
    """

    points: np.ndarray
    normals: np.ndarray
    bearing: np.ndarray
    normal_sigma: np.ndarray
    range_sigma_m: float
    z_pad: np.ndarray
    table: np.ndarray
    histogram: np.ndarray
    spectrum: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class ScanFeatures:
    """A preprocessed scan.

    Attributes:
        points: (N, 2) subsampled points [m], in scan order (the source role).
        stamp_s: the scan's stamp [s].
        px, py: (N,) contiguous components of ``points`` [m].
        pz: (N,) complex px + i·py: a rotation and translation are one product and one sum.
        scale: (3,) units that make (x, y, yaw) directions comparable
            (:func:`direction_scale`).
        reference: the scan as a reference (:class:`ScanReference`), built on first use when
            the scan was preprocessed alone (:func:`preprocess`).
    """

    points: np.ndarray
    stamp_s: float
    px: np.ndarray
    py: np.ndarray
    pz: np.ndarray
    scale: np.ndarray
    # the reference once built; until then, what builds it (one of the two is None)
    _reference: ScanReference | None = field(default=None, repr=False)
    _build: Callable[[], ScanReference] | None = field(default=None, repr=False)

    @property
    def reference(self) -> ScanReference:
        """The scan's reference role, built (once) when first asked for."""
        ref = self._reference
        if ref is None:
            assert self._build is not None
            ref = self._build()
            # frozen for its users; the cache is filled once, and the builder (which holds
            # the whole ordered scan) let go
            object.__setattr__(self, "_reference", ref)
            object.__setattr__(self, "_build", None)
        return ref


def direction_scale(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """(3,) units that make (x, y, yaw) directions comparable for the points (px, py) [m]
    ((N,) each): yaw scaled by their RMS radius [m] (a rotation moves the points by about
    that much per radian), read only."""
    n = px.shape[0]
    if n == 0:
        out = np.ones(3)
    else:
        rho = max(float(np.sqrt((px @ px + py @ py) / n)), 1e-3)
        out = np.array([1.0, 1.0, 1.0 / rho])
    out.flags.writeable = False
    return out


def _direction_histograms(normals: np.ndarray, rows: np.ndarray, n_scans: int) -> np.ndarray:
    """(S, bins) histograms of the surface directions of the (M, 2) ``normals`` of the scans
    ``rows`` (M,), each smoothed by one bin each side (circularly) so that a 1° misalignment
    still correlates."""
    ang = np.arctan2(normals[:, 1], normals[:, 0]) % math.pi  # a line's direction is mod π
    nb = round(math.pi / YAW_BIN_RAD)
    b = (ang / YAW_BIN_RAD).astype(np.int64) % nb
    h = np.bincount(rows * nb + b, minlength=n_scans * nb).astype(np.float64).reshape(-1, nb)
    prev, nxt = _circular_neighbours(nb)
    return h + 0.5 * (h[:, prev] + h[:, nxt])


@functools.lru_cache(maxsize=4)
def _circular_neighbours(nb: int) -> tuple[np.ndarray, np.ndarray]:
    """The indices (nb,) of each bin's previous and next bin on a circle of ``nb`` bins (read
    only: shared between calls)."""
    i = np.arange(nb)
    prev, nxt = (i - 1) % nb, (i + 1) % nb
    prev.flags.writeable = nxt.flags.writeable = False
    return prev, nxt


# Sentinels at each end of the padded reference coordinates, and their position [m].
PAD = 2
_FAR_M = 1e6


# Voxel keys are packed into one int64: x and y cell indices offset into [0, 2**31).
_KEY_OFFSET = 1 << 30
_NO_KEY = np.iinfo(np.int64).max  # padding: sorts after every real key


def preprocess(points_m: np.ndarray, stamp_s: float, voxel_m: float,
               max_points: int, normal_span_m: float = NORMAL_MIN_SPAN_M,
               range_sigma_m: float = 0.0,
               normal_max_sigma_rad: float = NORMAL_MAX_SIGMA_RAD) -> ScanFeatures:
    """Voxel subsampling of the (N, 2) scan [m] (scan order kept) now, its reference when first
    used: normals on the ordered scan (:func:`~quadd.estimation.normals.surface_normals`:
    windows spanning ≥ ``normal_span_m`` [m] widened until their predicted direction error is
    ≤ ``normal_max_sigma_rad`` under range noise ``range_sigma_m`` [m], 0: estimated from the
    scan) at the kept points, sorted by bearing. The same features as :func:`preprocess_many`
    of the one scan, bit for bit."""
    pts, n, valid = _padded([points_m])
    rows, at = _voxel_keep(pts, valid, voxel_m, max_points)
    build = functools.partial(_first_reference, pts, n, rows, at, normal_span_m, range_sigma_m,
                              normal_max_sigma_rad)
    return _features(pts, rows, at, [stamp_s], [build])[0]


def preprocess_many(points_m: Sequence[np.ndarray], stamps_s: Sequence[float],
                    voxel_m: float, max_points: int,
                    normal_span_m: float = NORMAL_MIN_SPAN_M, range_sigma_m: float = 0.0,
                    normal_max_sigma_rad: float = NORMAL_MAX_SIGMA_RAD) -> list[ScanFeatures]:
    """:func:`preprocess` of each of the scans ``points_m`` ((N_s, 2) [m] each), references
    included, computed together: the scans are rows of one padded array, so each step is a
    few array operations for all of them rather than per scan (an offline log's scans are all
    known up front)."""
    pts, n, valid = _padded(points_m)
    rows, at = _voxel_keep(pts, valid, voxel_m, max_points)
    refs = _references(pts, n, rows, at, normal_span_m, range_sigma_m, normal_max_sigma_rad)
    return _features(pts, rows, at, stamps_s, refs)


def _padded(points_m: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pts (S, W, 2) [m], n (S,), valid (S, W)): the S scans as rows of one zero-padded array,
    scan s in its first ``n[s]`` entries."""
    n = np.array([np.shape(p)[0] for p in points_m], dtype=np.int64).reshape(-1)
    width = max(int(n.max(initial=0)), 1)
    valid = np.arange(width) < n[:, None]
    pts = np.zeros((n.shape[0], width, 2))
    if n.shape[0]:
        pts[valid] = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2)
                                     for p in points_m])
    return pts, n, valid


def _features(pts: np.ndarray, rows: np.ndarray, at: np.ndarray, stamps_s: Sequence[float],
              refs: Sequence[ScanReference | Callable[[], ScanReference]]
              ) -> list[ScanFeatures]:
    """The scans' features from their kept points (``rows``, ``at``: :func:`_voxel_keep`),
    each with its reference in ``refs``, or what builds it when it is first used."""
    s_n = pts.shape[0]
    kept = pts[rows, at]
    ends = np.zeros(s_n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=s_n), out=ends[1:])
    c = np.ascontiguousarray
    px, py = c(kept[:, 0]), c(kept[:, 1])
    pz = kept[:, 0] + 1j * kept[:, 1]
    out = []
    for i in range(s_n):
        a, b = int(ends[i]), int(ends[i + 1])
        ref = refs[i]
        cached, build = (ref, None) if isinstance(ref, ScanReference) else (None, ref)
        out.append(ScanFeatures(kept[a:b], float(stamps_s[i]), px[a:b], py[a:b], pz[a:b],
                                direction_scale(px[a:b], py[a:b]), cached, build))
    return out


def _first_reference(pts: np.ndarray, n: np.ndarray, rows: np.ndarray, at: np.ndarray,
                     normal_span_m: float, range_sigma_m: float,
                     normal_max_sigma_rad: float) -> ScanReference:
    """The reference of the first (for :func:`preprocess`: the only) scan of :func:`_references`."""
    return _references(pts, n, rows, at, normal_span_m, range_sigma_m, normal_max_sigma_rad)[0]


def _references(pts: np.ndarray, n: np.ndarray, rows: np.ndarray, at: np.ndarray,
                normal_span_m: float, range_sigma_m: float,
                normal_max_sigma_rad: float) -> list[ScanReference]:
    """The references of the scans of ``pts`` (:func:`_padded`) at their kept points (``rows``,
    ``at``): normals on the ordered scans evaluated at the kept points, those with a normal
    sorted by bearing, the direction histograms."""
    s_n = pts.shape[0]
    sigma = (np.full(s_n, range_sigma_m) if range_sigma_m > 0
             else range_sigma_rows(pts, n))
    nrm, nsig = surface_normals_rows(pts, n, sigma, normal_span_m, normal_max_sigma_rad,
                                     rows, at)
    has = np.isfinite(nrm[:, 0])
    ref_rows, ref_p, ref_n, ref_s = rows[has], pts[rows[has], at[has]], nrm[has], nsig[has]
    bearing = np.arctan2(ref_p[:, 1], ref_p[:, 0])
    order = np.lexsort((bearing, ref_rows))  # by scan, then by bearing (stable)
    ref_rows, ref_p, ref_n, ref_s = ref_rows[order], ref_p[order], ref_n[order], ref_s[order]
    bearing = bearing[order]
    hist = _direction_histograms(ref_n, ref_rows, s_n)
    spectra = np.fft.rfft(hist, axis=1)
    ref_ends = np.zeros(s_n + 1, np.int64)
    np.cumsum(np.bincount(ref_rows, minlength=s_n), out=ref_ends[1:])
    # each scan's reference coordinates with PAD far-away sentinels at either end
    pad = np.full(ref_rows.shape[0] + 2 * PAD * s_n, complex(_FAR_M, _FAR_M))
    pad[np.arange(ref_rows.shape[0]) + PAD * (2 * ref_rows + 1)] = ref_p[:, 0] + 1j * ref_p[:, 1]
    table = np.empty((5, ref_rows.shape[0]))
    table[0:2] = ref_p.T
    np.multiply(ref_s, ref_s, out=table[2])
    table[3:5] = ref_n.T
    out = []
    for i in range(s_n):
        ra, rb = int(ref_ends[i]), int(ref_ends[i + 1])
        pa, pb = ra + 2 * PAD * i, rb + 2 * PAD * (i + 1)
        out.append(ScanReference(ref_p[ra:rb], ref_n[ra:rb], bearing[ra:rb], ref_s[ra:rb],
                                 float(sigma[i]), pad[pa:pb], table[:, ra:rb], hist[i],
                                 spectra[i]))
    return out


def _voxel_keep(pts: np.ndarray, valid: np.ndarray, voxel_m: float, max_points: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(rows (C,), at (C,)): the points each scan keeps after voxel subsampling — the first
    point in scan order of each occupied voxel, thinned by an even stride to at most
    ``max_points`` (keeps the coverage of the scan) — by scan, in scan order. ``pts``
    (S, W, 2) [m], ``valid`` (S, W) its real entries."""
    cells = np.floor(pts / voxel_m).astype(np.int64) + _KEY_OFFSET
    key = np.where(valid, (cells[..., 0] << 31) | cells[..., 1], _NO_KEY)
    order = np.argsort(key, axis=1, kind="stable")
    sk = key.ravel().take(order + (np.arange(key.shape[0]) * key.shape[1])[:, None])
    first = sk != _NO_KEY
    first[:, 1:] &= sk[:, 1:] != sk[:, :-1]
    keep = np.zeros(valid.shape, dtype=bool)
    fr = np.nonzero(first)
    keep[fr[0], order[fr]] = True
    count = keep.sum(axis=1)
    for r in np.flatnonzero(count > max_points):  # even stride over the scan's kept points
        idx = np.flatnonzero(keep[r])
        keep[r] = False
        keep[r, idx[np.linspace(0, idx.shape[0] - 1, max_points).astype(np.int64)]] = True
    rows, at = np.nonzero(keep)
    return rows, at


def coarse_yaw(ref: ScanFeatures, cur: ScanFeatures, guess_rad: float,
               window_rad: float) -> float:
    """The yaw within guess ± window that best aligns the scans' surface directions [rad]."""
    r_ref, r_cur = ref.reference, cur.reference
    nb = r_ref.histogram.shape[0]
    # c[s] = Σ_k hr[k] · hc[k − s]: current directions rotated by s bins onto the reference.
    corr = np.fft.irfft(r_ref.spectrum * np.conj(r_cur.spectrum), n=nb)
    lo = math.floor((guess_rad - window_rad) / YAW_BIN_RAD)
    hi = math.ceil((guess_rad + window_rad) / YAW_BIN_RAD)
    shifts = np.arange(lo, hi + 1)
    c = corr[shifts % nb]
    i = int(np.argmax(c))
    at_guess = float(corr[round(guess_rad / YAW_BIN_RAD) % nb])
    if not c[i] > (1.0 + COARSE_YAW_MIN_GAIN) * at_guess:
        return guess_rad  # no direction clearly better aligned than the guess's
    return float(shifts[i] * YAW_BIN_RAD)
