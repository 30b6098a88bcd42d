"""Step 1 of the scan matcher (eq. 3), done once per scan: what a scan is made into before it is
matched, and the coarse yaw search between two such scans.

:func:`preprocess`: surface normals on the ordered scan (:mod:`quadd.estimation.normals`: each
window widened until its *predicted* direction error is small, one-sided at corners), voxel
subsampling that keeps the scan order, the reference points sorted by bearing (projective
association in :mod:`quadd.estimation.scanmatch`), and the histogram of surface directions that
:func:`coarse_yaw` correlates.

Frames: points in the scan's level frame, whose origin is the beams' origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadd.estimation.normals import (
    NORMAL_MAX_SIGMA_RAD,
    NORMAL_MIN_SPAN_M,
    range_sigma,
    surface_normals,
)

# Histogram resolution of the coarse yaw search [rad] (1°).
YAW_BIN_RAD = math.pi / 180
# The coarse yaw search proposes a yaw only where the surface directions correlate this much
# (relative) better than at the guess: a flat correlation's maximum is noise.
COARSE_YAW_MIN_GAIN = 0.1


@dataclass(frozen=True, slots=True)
class ScanFeatures:
    """A preprocessed scan.

    Attributes:
        points: (N, 2) subsampled points [m] (the source role).
        ref_points, ref_normals: (M, 2) the points that have a surface normal and their unit
            normals, sorted by bearing from the scan origin (the reference role).
        ref_bearing: (M,) their bearings [rad], ascending (projective association).
        histogram: smoothed histogram of surface directions (coarse yaw search).
        stamp_s: the scan's stamp [s].
    """

    points: np.ndarray
    ref_points: np.ndarray
    ref_normals: np.ndarray
    ref_bearing: np.ndarray
    histogram: np.ndarray
    stamp_s: float
    # contiguous components of points / ref_points / ref_normals for the inner loop
    px: np.ndarray
    py: np.ndarray
    rx: np.ndarray
    ry: np.ndarray
    rnx: np.ndarray
    rny: np.ndarray
    ref_normal_sigma: np.ndarray  # (M,) each normal's predicted direction error [rad]
    range_sigma_m: float  # the range noise the normals were judged under [m]
    # (M + 2·PAD,) rx and ry with PAD far-away sentinels at each end: the bearing neighbours
    # of any insertion index are valid indices without clipping
    rx_pad: np.ndarray
    ry_pad: np.ndarray
    # (5, M) rows rnx, rny, rx, ry and ref_normal_sigma²: one gather per matching iteration
    ref_table: np.ndarray


def _direction_histogram(normals: np.ndarray) -> np.ndarray:
    ang = np.arctan2(normals[:, 1], normals[:, 0]) % math.pi  # a line's direction is mod π
    nb = round(math.pi / YAW_BIN_RAD)
    h = np.bincount((ang / YAW_BIN_RAD).astype(np.int64) % nb, minlength=nb).astype(np.float64)
    # Smooth by one bin each side (circularly) so a 1° misalignment still correlates.
    return h + 0.5 * (np.concatenate((h[-1:], h[:-1])) + np.concatenate((h[1:], h[:1])))


# Sentinels at each end of the padded reference coordinates, and their position [m].
PAD = 2
_FAR_M = 1e6


# Voxel keys are packed into one int64: x and y cell indices offset into [0, 2**31).
_KEY_OFFSET = 1 << 30


def preprocess(points_m: np.ndarray, stamp_s: float, voxel_m: float,
               max_points: int, normal_span_m: float = NORMAL_MIN_SPAN_M,
               range_sigma_m: float = 0.0,
               normal_max_sigma_rad: float = NORMAL_MAX_SIGMA_RAD) -> ScanFeatures:
    """Normals on the ordered scan (:func:`~quadd.estimation.normals.surface_normals`: windows
    spanning ≥ ``normal_span_m`` [m] widened until their predicted direction error is
    ≤ ``normal_max_sigma_rad`` under range noise ``range_sigma_m`` [m], 0: estimated from the
    scan), then voxel subsampling (scan order kept) and the bearing-sorted reference."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    sigma = range_sigma_m if range_sigma_m > 0 else range_sigma(p)
    keep = None
    if p.shape[0]:
        cells = np.floor(p / voxel_m).astype(np.int64) + _KEY_OFFSET
        _, first = np.unique((cells[:, 0] << 31) | cells[:, 1], return_index=True)
        keep = np.sort(first)
        if keep.shape[0] > max_points:  # even stride keeps the coverage of the scan
            keep = keep[np.linspace(0, keep.shape[0] - 1, max_points).astype(np.int64)]
    # normals on the ordered scan, evaluated at the kept points only
    nrm, nsig = surface_normals(p, normal_span_m, sigma, normal_max_sigma_rad, keep)
    if keep is not None:
        p = p[keep]
    has = np.isfinite(nrm[:, 0])
    ref_p, ref_n, ref_s = p[has], nrm[has], nsig[has]
    bearing = np.arctan2(ref_p[:, 1], ref_p[:, 0])
    order = np.argsort(bearing, kind="stable")
    ref_p, ref_n, ref_s = ref_p[order], ref_n[order], ref_s[order]
    c = np.ascontiguousarray
    far = np.full(PAD, _FAR_M)
    pad_x, pad_y = (np.concatenate((far, ref_p[:, i], far)) for i in (0, 1))
    table = np.vstack((ref_n.T, ref_p.T, ref_s * ref_s))
    return ScanFeatures(p, ref_p, ref_n, bearing[order], _direction_histogram(ref_n), stamp_s,
                        c(p[:, 0]), c(p[:, 1]), c(ref_p[:, 0]), c(ref_p[:, 1]), c(ref_n[:, 0]),
                        c(ref_n[:, 1]), c(ref_s), sigma, pad_x, pad_y, table)


def coarse_yaw(ref: ScanFeatures, cur: ScanFeatures, guess_rad: float,
               window_rad: float) -> float:
    """The yaw within guess ± window that best aligns the scans' surface directions [rad]."""
    hr, hc = ref.histogram, cur.histogram
    nb = hr.shape[0]
    # c[s] = Σ_k hr[k] · hc[k − s]: current directions rotated by s bins onto the reference.
    corr = np.fft.irfft(np.fft.rfft(hr) * np.conj(np.fft.rfft(hc)), n=nb)
    lo = math.floor((guess_rad - window_rad) / YAW_BIN_RAD)
    hi = math.ceil((guess_rad + window_rad) / YAW_BIN_RAD)
    shifts = np.arange(lo, hi + 1)
    c = corr[shifts % nb]
    i = int(np.argmax(c))
    at_guess = float(corr[round(guess_rad / YAW_BIN_RAD) % nb])
    if not c[i] > (1.0 + COARSE_YAW_MIN_GAIN) * at_guess:
        return guess_rad  # no direction clearly better aligned than the guess's
    return float(shifts[i] * YAW_BIN_RAD)
