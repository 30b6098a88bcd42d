"""Synthetic 2-D worlds for the estimation tests (helpers, no tests): an exact ray caster."""

from __future__ import annotations

import math

import numpy as np

URG_ANGLES = (np.arange(682) + 44 - 384) * (2 * math.pi / 1024)  # URG-04LX geometry


def room_segments() -> np.ndarray:
    """(M, 4) segments (x0, y0, x1, y1) [m]: an 8 × 5 m room with a pillar and a cabinet."""
    segs = [
        (-4, -2.5, 4, -2.5), (4, -2.5, 4, 2.5), (4, 2.5, -4, 2.5), (-4, 2.5, -4, -2.5),
        (1.0, 0.5, 1.4, 0.5), (1.4, 0.5, 1.4, 0.9), (1.4, 0.9, 1.0, 0.9), (1.0, 0.9, 1.0, 0.5),
        (-3.0, -2.5, -3.0, -1.8), (-3.0, -1.8, -2.2, -1.8), (-2.2, -1.8, -2.2, -2.5),
        (2.5, 2.5, 3.2, 1.6),
    ]
    return np.array(segs, dtype=np.float64)


def corridor_segments(length_m: float = 200.0, half_width_m: float = 1.0) -> np.ndarray:
    """Two parallel featureless walls along x."""
    h, w = length_m / 2, half_width_m
    return np.array([(-h, -w, h, -w), (-h, w, h, w)], dtype=np.float64)


def raycast(segs: np.ndarray, pose: tuple[float, float, float], angles: np.ndarray,
            max_range_m: float = 5.6) -> np.ndarray:
    """(N,) ranges [m] from ``pose`` (x, y, yaw) along ``angles``; 0 where nothing is hit."""
    x, y, th = pose
    d = np.stack((np.cos(angles + th), np.sin(angles + th)), axis=1)  # (N, 2)
    a = segs[:, :2]
    e = segs[:, 2:] - a  # (M, 2)
    ao = a - np.array([x, y])
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (N, M)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ao[None, :, 0] * e[None, :, 1] - ao[None, :, 1] * e[None, :, 0]) / den
        u = (ao[None, :, 0] * d[:, None, 1] - ao[None, :, 1] * d[:, None, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.where(t < max_range_m, t, 0.0)


def scan_points(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(K, 2) endpoints of the valid beams in the sensor frame."""
    ok = ranges > 0
    return np.stack((ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])), axis=1)
