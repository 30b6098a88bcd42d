"""Synthetic 2-D worlds for the estimation tests (helpers, no tests): an exact ray caster."""

from __future__ import annotations

import math

import numpy as np

from quadd.benchmarks.scanmatch import cast_segments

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
    return cast_segments(segs, pose, angles, max_range_m)


def scan_points(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(K, 2) endpoints of the valid beams in the sensor frame."""
    ok = ranges > 0
    return np.stack((ranges[ok] * np.cos(angles[ok]), ranges[ok] * np.sin(angles[ok])), axis=1)


def door_corridor_segments(door_x_m: float = 4.5, half_width_m: float = 0.7,
                           depth_m: float = 0.3, opening_m: float = 0.9) -> np.ndarray:
    """(M, 4) a long featureless corridor along x with one doorway in its +y wall whose far
    jamb (the one a sensor at x < ``door_x_m`` sees) is at ``door_x_m`` [m] (the Yujin
    corridor: x is fixed only by the door frame ahead)."""
    w, d, o = half_width_m, depth_m, opening_m
    x0, x1 = door_x_m - o, door_x_m
    segs = [(-100.0, -w, 100.0, -w), (-100.0, w, x0, w), (x0, w, x0, w + d),
            (x0, w + d, x1, w + d), (x1, w + d, x1, w), (x1, w, 100.0, w)]
    return np.array(segs, dtype=np.float64)
