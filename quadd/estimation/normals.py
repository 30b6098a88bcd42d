"""Surface normals of an ordered 2-D scan, each with its predicted direction error.

The scan matcher's point-to-line residuals (eq. 3) need the reference scan's surface normals,
and its information matrix is only as honest as they are. A normal is fitted by PCA over a
window of scan-order neighbours. A short window beside the sensor holds many points only
millimetres apart, where range noise tilts the fitted line at random — and a flatness test
keeps exactly the windows that look straight by chance, so the window's own residual cannot be
trusted to say so. Hence: the scan's range noise σ is pooled over the whole scan
(:func:`range_sigma`), each point takes the narrowest window whose *predicted* direction error
σ·sqrt(12/n)/L is small enough (:func:`surface_normals`), one-sided at corners and segment
ends, and that predicted error travels with the normal.

Frames: points in the sensor's (level) frame, whose origin is the beams' origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Normals come from windows of 2h + 1 neighbours in scan order (centred on the point, or ending
# at it on either side for corners and segment ends), h one of these.
NORMAL_HALF_WINDOWS = (2, 3, 4, 6, 8, 11, 16, 22, 32)
# The shortest window [m] (end point to end point) a normal is fitted over; windows are widened
# beyond it by their predicted error (the config's estimation.scanmatch.normal_span_m).
NORMAL_MIN_SPAN_M = 0.05
# A window longer than this [m] spans a depth jump, not one surface: no normal.
NORMAL_MAX_SPAN_M = 0.5
# Smallest/largest eigenvalue of a window above this is not a line: no normal.
NORMAL_MAX_FLATNESS = 0.1
# A window is widened until its normal's predicted direction error σ·sqrt(12/n)/L is below
# this [rad] (3°, the config's estimation.scanmatch.normal_max_sigma_rad; 2° cost fr079's RPE):
# at 0.05 m spans, 1 cm of range noise tilts normals beside the sensor by ~14°.
NORMAL_MAX_SIGMA_RAD = math.radians(3.0)
# Range noise [m] assumed below this is not believed (a noise-free synthetic scan would make
# every 5-point window exact): 1 mm.
RANGE_SIGMA_FLOOR_M = 0.001
# Windows seen at incidence angles above 60° (cos below this) do not estimate the range noise.
RANGE_SIGMA_MIN_COS = 0.5
# A window is straight while its residual χ² stays below mean + this many standard deviations.
STRAIGHT_CHI2_SIGMAS = 5.0
# Median of |z| for a standard Gaussian z (turns a median absolute deviation into σ).
GAUSS_MEDIAN_ABS = 0.6745


def range_sigma(p: np.ndarray) -> float:
    """The scan's range noise σ [m], pooled over the whole scan from each point's distance to
    the chord of its two scan neighbours: on a straight surface that distance is noise across
    the surface, of σ·cos α·sqrt(1.5) (α the angle between the beam and the surface normal,
    the neighbours' noise counting half each). The median of |distance| / cos α over the
    points seen at α < 60°, divided by 0.6745·sqrt(1.5) (the median absolute value of a unit
    Gaussian), floored at ``RANGE_SIGMA_FLOOR_M``; corners and jumps are a minority the median
    ignores. No flatness test selects the points (it would keep the ones straight by chance).
    ``p``: (N, 2) points [m] in the sensor's frame (its origin is the beams' origin)."""
    return float(range_sigma_rows(p[None], np.array([p.shape[0]]))[0])


def _length(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The lengths √(x² + y²) of the vectors (x, y) [m] (any shape): within an ulp of
    ``np.hypot``, without its overflow-safe libm path (lengths here are metres: no
    overflow)."""
    out: np.ndarray = x * x
    out += y * y
    np.sqrt(out, out=out)
    return out


def range_sigma_rows(pts: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(S,) :func:`range_sigma` of each of S scans held as rows of ``pts`` ((S, N, 2) [m],
    scan s in its first ``n[s]`` entries, the rest padding)."""
    out = np.full(pts.shape[0], RANGE_SIGMA_FLOOR_M)
    if pts.shape[1] < 3:
        return out
    a, m, b = pts[:, :-2], pts[:, 1:-1], pts[:, 2:]
    chord = b - a
    cx, cy = chord[..., 0], chord[..., 1]
    length = np.maximum(_length(cx, cy), 1e-9)
    dist = np.abs(cx * (m[..., 1] - a[..., 1]) - cy * (m[..., 0] - a[..., 0])) / length
    # cos α = |normal · beam| = |chord × beam| / (|chord| |beam|)
    beam = np.maximum(_length(m[..., 0], m[..., 1]), 1e-9)
    cos = np.abs(cx * m[..., 1] - cy * m[..., 0]) / (length * beam)
    use = (cos > RANGE_SIGMA_MIN_COS) & (np.arange(pts.shape[1] - 2) < n[:, None] - 2)
    # the median of each row's used values: unused ones sort last
    v = np.where(use, dist / np.maximum(cos, RANGE_SIGMA_MIN_COS), np.inf)
    v.sort(axis=1)
    k = np.count_nonzero(use, axis=1)
    has = k > 0
    rows = np.arange(pts.shape[0])[has]
    med = 0.5 * (v[rows, (k[has] - 1) // 2] + v[rows, k[has] // 2])
    out[has] = np.maximum(med / (GAUSS_MEDIAN_ABS * math.sqrt(1.5)), RANGE_SIGMA_FLOOR_M)
    return out


def surface_normals(p: np.ndarray, min_span_m: float, sigma_m: float,
                    max_sigma_rad: float = NORMAL_MAX_SIGMA_RAD,
                    at: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) unit normals of ordered points and (M,) their predicted direction errors σ_θ
    [rad] (NaN where no normal), from a sliding-window PCA, at the points ``at`` ((M,)
    indices into ``p``; None: all).

    A window of n points whose ends are L [m] apart fits a line direction to
    σ_θ ≈ σ·sqrt(12/n)/L under range noise ``sigma_m`` [m] (the slope error of a least-squares
    line over evenly spread points). Each point takes the narrowest window centred on it that
    spans ≥ ``min_span_m`` and predicts σ_θ ≤ ``max_sigma_rad``; where every such centred
    window bends (a corner, a segment's end) the narrowest one ending at the point on either
    side; where none reaches the bound, the straight window with the smallest σ_θ. A window
    is straight if its scatter's eigenvalue ratio is ≤ ``NORMAL_MAX_FLATNESS``, the noise
    explains its residual and its span is < ``NORMAL_MAX_SPAN_M``. The error is predicted,
    not read from the window's own residual: under 1 cm of noise the windows that pass a
    flatness test by chance are the tilted ones."""
    n = p.shape[0]
    at = np.arange(n) if at is None else np.asarray(at, dtype=np.int64)
    return surface_normals_rows(p[None], np.array([n]), np.array([sigma_m]), min_span_m,
                                max_sigma_rad, np.zeros(at.shape[0], np.int64), at)


def surface_normals_rows(pts: np.ndarray, n: np.ndarray, sigma_m: np.ndarray,
                         min_span_m: float, max_sigma_rad: float, rows: np.ndarray,
                         at: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`surface_normals` of S scans at once: scan s is the first ``n[s]`` entries of row
    s of ``pts`` ((S, N, 2) [m]), its range noise ``sigma_m[s]`` [m]; the normals are
    evaluated at the (C,) points ``at`` (indices within their scans) of the scans ``rows``
    (C,). Returns (C, 2) normals and (C,) σ_θ [rad], NaN where none."""
    s_n, width = pts.shape[:2]
    out = np.full((at.shape[0], 2), np.nan)
    sig = np.full(at.shape[0], np.nan)
    hs = np.asarray([h for h in NORMAL_HALF_WINDOWS if 2 * h + 1 <= width], dtype=np.int64)
    if not hs.size or at.shape[0] == 0:
        return out, sig
    # Window sums from cumulative sums of coordinates relative to each scan's mean (exact
    # enough: |p − mean| ≤ a few metres, windows of ≤ 2·32 + 1 points); padding is never
    # inside a window.
    q = pts - (pts.sum(axis=1) / np.maximum(n, 1)[:, None])[:, None, :]
    x, y = q[..., 0], q[..., 1]
    sums = np.zeros((5, s_n, width + 1))
    np.cumsum(np.stack((x, y, x * x, y * y, x * y)), axis=2, out=sums[:, :, 1:])
    win = _Windows(sums.reshape(5, -1), np.ascontiguousarray(pts.transpose(2, 0, 1)).reshape(
        2, -1), rows, n[rows], sigma_m[rows], width, min_span_m, max_sigma_rad)
    # first the windows centred on the points: most points have a good one (the narrowest
    # wins), and only the others need the one-sided windows
    nk = hs.shape[0]
    every = np.arange(at.shape[0])
    centred = win.fit(hs, np.broadcast_to(at, (nk, at.shape[0])), every)
    has = centred.good.any(axis=0)
    done = np.flatnonzero(has)
    picks = [(done, centred, centred.good.argmax(axis=0)[done], done)]
    rest = np.flatnonzero(~has)
    if rest.size == 0:
        _put(out, sig, picks)
        return out, sig
    # the others: the windows ending at (centre i − h) and starting at (centre i + h) the
    # point, a good one of them the narrowest (then the smaller σ_θ), else any straight
    # window of the three kinds (smallest σ_θ)
    side = win.fit(np.concatenate((hs, hs)), np.concatenate(
        (at[rest] - hs[:, None], at[rest] + hs[:, None])), rest)
    key_s = np.where(side.good, 1e4 + side.m + np.minimum(side.s_theta, 1.0), side.fallback())
    key = np.concatenate((centred.fallback(rest), key_s))
    best = np.argmin(key, axis=0)
    ok = np.isfinite(key[best, np.arange(rest.size)])  # inf: no straight window at all
    c = ok & (best < nk)
    picks.append((rest[c], centred, best[c], rest[c]))
    s = ok & (best >= nk)
    picks.append((rest[s], side, best[s] - nk, np.flatnonzero(s)))
    _put(out, sig, picks)
    return out, sig


@dataclass(frozen=True)
class _Fits:
    """Line fits of a (K, C) batch of windows: one half width per row, a centre per entry.

    Attributes:
        m: (K, 1) points per window.
        dxx, cxy: (K, C) the scatter's cxx − cyy and cxy [m²] (the line's direction).
        straight, good: (K, C) bool, see :func:`surface_normals`.
        s_theta: (K, C) predicted direction error σ_θ [rad].
    """

    m: np.ndarray
    dxx: np.ndarray
    cxy: np.ndarray
    straight: np.ndarray
    s_theta: np.ndarray
    good: np.ndarray

    def fallback(self, cols: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(K, C') preference key of the windows at columns ``cols`` when no good one is left:
        any straight window, the smaller σ_θ first (after every good one's); inf: bent."""
        return np.where(self.straight[:, cols], 2e4 + np.minimum(self.s_theta[:, cols], 10.0),
                        np.inf)


def _put(out: np.ndarray, sig: np.ndarray,
         picks: list[tuple[np.ndarray, _Fits, np.ndarray, np.ndarray]]) -> None:
    """Write the normals of the picked windows into ``out`` and ``sig``: each pick is (the
    points (P,) written, the fits, their windows' rows (P,) and columns (P,) in them)."""
    rows = np.concatenate([p[0] for p in picks])
    cxy = np.concatenate([f.cxy[k, col] for _, f, k, col in picks])
    dxx = np.concatenate([f.dxx[k, col] for _, f, k, col in picks])
    th = 0.5 * np.arctan2(2 * cxy, dxx)
    out[rows, 0] = -np.sin(th)
    out[rows, 1] = np.cos(th)
    sig[rows] = np.concatenate([f.s_theta[k, col] for _, f, k, col in picks])


class _Windows:
    """Window fits over S scans from their cumulative sums ((5, S·(W + 1)): x, y, x², y², xy
    about each scan's mean, row by row) and points ((2, S·W) [m]), W the rows' width, for C
    evaluation points: their scans ``rows``, those scans' point counts ``n`` and range noise
    ``sigma_m`` [m] (each (C,))."""

    def __init__(self, sums: np.ndarray, pt: np.ndarray, rows: np.ndarray, n: np.ndarray,
                 sigma_m: np.ndarray, width: int, min_span_m: float,
                 max_sigma_rad: float) -> None:
        self.sums, self.pt, self.n, self.sigma_m = sums, pt, n, sigma_m
        self.sum_base, self.pt_base = rows * (width + 1), rows * width
        self.min_span_m, self.max_sigma_rad = min_span_m, max_sigma_rad

    def fit(self, h: np.ndarray, centre: np.ndarray, cols: np.ndarray) -> _Fits:
        """The windows of half width ``h`` ((K,), one per row) centred at ``centre`` ((K, C')
        point indices within the scans of the evaluation points ``cols`` (C,); a window that
        does not fit in its scan is not straight). Only the windows that fit and span less
        than ``NORMAL_MAX_SPAN_M`` (the others are not straight) are fitted."""
        hc = h[:, None]
        shape = centre.shape
        inside = (centre >= hc) & (centre < self.n[cols] - hc)
        lo = np.where(inside, centre - hc, 0)
        hi = np.where(inside, centre + hc + 1, 1)  # any window inside the row, then unused
        pb = self.pt_base[cols]
        ends = np.take(self.pt, hi - 1 + pb, axis=1)
        ends -= np.take(self.pt, lo + pb, axis=1)  # the vector between the window's ends [m]
        span = _length(ends[0], ends[1])
        fit = np.flatnonzero(inside & (span < NORMAL_MAX_SPAN_M))
        row, col = np.divmod(fit, shape[1])  # the fitted windows' half width and point
        m_row = (2 * h + 1).astype(np.float64)
        m = m_row[row]
        sb = self.sum_base[cols][col]
        mom = np.take(self.sums, hi.ravel()[fit] + sb, axis=1)
        mom -= np.take(self.sums, lo.ravel()[fit] + sb, axis=1)  # sums of x, y, x², y², xy
        np.divide(mom, m, out=mom)  # window means, in place
        sx, sy, cxx, cyy, cxy = mom
        # the scatter, in place of the second moments: cxx = mean(x²) − mean(x)², …
        np.subtract(cxx, sx * sx, out=cxx)
        np.subtract(cyy, sy * sy, out=cyy)
        np.subtract(cxy, sx * sy, out=cxy)
        half_diff = (cxx - cyy) * 0.5
        disc = np.sqrt(np.maximum(half_diff * half_diff + cxy * cxy, 0.0))
        half_tr = (cxx + cyy) * 0.5
        lmin, lmax = half_tr - disc, half_tr + disc
        # straight: thin (eigenvalue ratio) and no wider than the noise explains — m·λ_min/σ²
        # is χ² with m − 2 degrees of freedom on a line; beyond mean + 5 σ of it the window
        # bends (a corner point's window with one point on the other wall looks thin, but
        # not noise-thin).
        sigma = self.sigma_m[cols][col]
        dof = m - 2.0
        thin_max = (sigma * sigma) * ((dof + STRAIGHT_CHI2_SIGMAS * np.sqrt(2 * dof)) / m)
        sp = span.ravel()[fit]
        st = (lmax > 0) & (lmin <= NORMAL_MAX_FLATNESS * lmax) & (lmin <= thin_max)
        s_th = (sigma * np.sqrt(12.0 / m)) / np.maximum(sp, 1e-9)
        straight = np.zeros(shape, dtype=bool)
        straight.ravel()[fit] = st
        s_theta = np.full(shape, np.inf)
        s_theta.ravel()[fit] = s_th
        good = np.zeros(shape, dtype=bool)
        good.ravel()[fit] = st & (s_th <= self.max_sigma_rad) & (sp >= self.min_span_m)
        dxx = np.zeros(shape)
        dxx.ravel()[fit] = cxx - cyy
        cxy_all = np.zeros(shape)
        cxy_all.ravel()[fit] = cxy
        return _Fits(m_row[:, None], dxx, cxy_all, straight, s_theta, good)
