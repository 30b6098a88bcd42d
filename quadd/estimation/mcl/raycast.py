"""A small vectorised ray caster in a grid map: synthetic scans for tests and benchmarks.

Rays are marched in steps of half a cell; the first occupied (or, optionally, unknown) cell
ends a ray. Cost is (beams × steps) array work, no Python loop per beam.
"""

from __future__ import annotations

import math

import numpy as np

from quadd.gridmap import OCCUPIED, UNKNOWN, GridMap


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
