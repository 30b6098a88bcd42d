"""An occupancy map from laser scans with known poses, written as map_server YAML + PGM.

Mapping with known poses (*Probabilistic Robotics* ch. 9) in its counting form (Hähnel's
reflection map): every cell keeps how many beams ended in it (``hits``) and how many passed
through it (``misses``); its occupancy is ``hits / (hits + misses)``. A cell that no beam
touched is unknown. Beams are traced by sampling each ray every half cell, for all beams of a
batch of scans at once (one ``np.bincount`` per batch, no Python loop per beam).

The result is written the way ``map_saver`` writes a trinary map: occupied 0, free 254,
unknown 205, with ``occupied_thresh 0.65`` / ``free_thresh 0.196`` in the YAML — so
:func:`quadd.gridmap.load_map` (or any ROS tool) reads it back.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quadd.gridmap import FREE, OCCUPIED, UNKNOWN, GridMap

#: A cell is occupied when at least this fraction of the beams that reached it ended in it.
OCCUPIED_RATIO = 0.25
#: Cells around the observed area kept in the map [cells] (the likelihood field needs a margin).
MARGIN_CELLS = 20
#: Sample points traced per batch: bounds the temporaries (≈ 8 bytes each, ~100 MB).
MAX_POINTS_PER_BATCH = 12_000_000
#: map_saver's trinary pixel values.
PIX_OCCUPIED, PIX_UNKNOWN, PIX_FREE = 0, 205, 254


@dataclass(frozen=True)
class ScanWithPose:
    """One scan for mapping: (N,) ranges [m], (N,) angles [rad] in the sensor frame, the
    sensor pose (x_m, y_m, yaw_rad) in the map frame, and the "no return" range [m]."""

    ranges_m: np.ndarray
    angles_rad: np.ndarray
    pose: tuple[float, float, float]
    max_range_m: float


def select_keyframes(scans: Iterable[ScanWithPose], min_d_m: float = 0.2,
                     min_a_rad: float = math.radians(10.0)) -> list[ScanWithPose]:
    """Scans taken at least ``min_d_m`` or ``min_a_rad`` apart (a standing robot adds
    nothing but weight to the counts)."""
    out: list[ScanWithPose] = []
    for s in scans:
        if out:
            p = out[-1].pose
            d = math.hypot(s.pose[0] - p[0], s.pose[1] - p[1])
            a = abs((s.pose[2] - p[2] + math.pi) % (2 * math.pi) - math.pi)
            if d < min_d_m and a < min_a_rad:
                continue
        out.append(s)
    return out


def _beams(scans: list[ScanWithPose], max_range_m: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every valid beam of ``scans`` as (B,) arrays: its origin x, y [m], its map-frame
    bearing [rad] and its range [m] (max-range and "no return" readings dropped).

    Raises:
        ValueError: no valid beam at all.
    """
    beams = []
    for s in scans:
        r = np.asarray(s.ranges_m, dtype=np.float64)
        keep = np.isfinite(r) & (r > 0) & (r < min(max_range_m, s.max_range_m - 0.01))
        if keep.any():
            a = s.pose[2] + np.asarray(s.angles_rad)[keep]
            beams.append((np.full(a.shape, s.pose[0]), np.full(a.shape, s.pose[1]), a, r[keep]))
    if not beams:
        raise ValueError("no valid beam in the scans")
    sx, sy, ang, rng = (np.concatenate(c) for c in zip(*beams, strict=True))
    return sx, sy, ang, rng


def build_map(scans: list[ScanWithPose], resolution_m: float = 0.05,
              max_range_m: float = 30.0) -> GridMap:
    """The occupancy grid of ``scans``.

    Args:
        resolution_m: cell size [m].
        max_range_m: longer beams (and "no return" readings) are not used.

    Raises:
        ValueError: no scans, a non-positive resolution, or no valid beam at all.
    """
    if not scans:
        raise ValueError("no scans to build a map from")
    if not resolution_m > 0:
        raise ValueError("resolution_m must be > 0")
    sx, sy, ang, rng = _beams(scans, max_range_m)
    ex, ey = sx + rng * np.cos(ang), sy + rng * np.sin(ang)
    lo = np.floor(np.minimum(sx.min(), ex.min()) / resolution_m) - MARGIN_CELLS, \
        np.floor(np.minimum(sy.min(), ey.min()) / resolution_m) - MARGIN_CELLS
    hi = np.ceil(np.maximum(sx.max(), ex.max()) / resolution_m) + MARGIN_CELLS, \
        np.ceil(np.maximum(sy.max(), ey.max()) / resolution_m) + MARGIN_CELLS
    w, h = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    ox, oy = lo[0] * resolution_m, lo[1] * resolution_m

    def flat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        col = ((x - ox) / resolution_m).astype(np.int64)
        row = ((y - oy) / resolution_m).astype(np.int64)
        out: np.ndarray = row * w + col
        return out

    hits = np.bincount(flat(ex, ey), minlength=w * h)
    misses = np.zeros(w * h, dtype=np.int64)
    step = resolution_m / 2
    n_steps = np.floor((rng - resolution_m) / step).astype(np.int64).clip(min=0)
    # batch the beams so that their sample points stay within MAX_POINTS_PER_BATCH
    order_end = np.cumsum(n_steps)
    start = 0
    while start < rng.size:
        base = order_end[start - 1] if start else 0
        stop = int(np.searchsorted(order_end, base + MAX_POINTS_PER_BATCH, side="right"))
        stop = max(stop, start + 1)
        ns = n_steps[start:stop]
        idx = np.repeat(np.arange(start, stop), ns)
        # position of each sample along its beam: 0 … n−1 within the beam
        k = np.arange(idx.size) - np.repeat(np.cumsum(ns) - ns, ns)
        t = (k + 0.5) * step
        misses += np.bincount(flat(sx[idx] + t * np.cos(ang[idx]), sy[idx] + t * np.sin(ang[idx])),
                              minlength=w * h)
        start = stop
    seen = hits + misses
    occ = np.full(w * h, UNKNOWN, dtype=np.int8)
    ratio = np.divide(hits, seen, out=np.zeros(w * h), where=seen > 0)
    occ[seen > 0] = FREE
    occ[(hits > 0) & (ratio >= OCCUPIED_RATIO)] = OCCUPIED
    return GridMap(occ.reshape(h, w), resolution_m, (float(ox), float(oy), 0.0), "")


def write_map(grid: GridMap, yaml_path: str | Path) -> Path:
    """Write ``grid`` as ``yaml_path`` + a binary PGM beside it (same stem); returns the PGM.

    Raises:
        OSError: the files cannot be written.
    """
    yaml_path = Path(yaml_path)
    pgm = yaml_path.with_suffix(".pgm")
    img = np.full(grid.shape, PIX_UNKNOWN, dtype=np.uint8)
    img[grid.occupancy == FREE] = PIX_FREE
    img[grid.occupancy == OCCUPIED] = PIX_OCCUPIED
    img = img[::-1]  # image row 0 is the top of the map
    h, w = grid.shape
    pgm.write_bytes(f"P5\n{w} {h}\n255\n".encode("ascii") + img.tobytes())
    ox, oy, oyaw = grid.origin
    yaml_path.write_text(
        f"image: {pgm.name}\nresolution: {grid.resolution_m}\n"
        f"origin: [{ox!r}, {oy!r}, {oyaw!r}]\nnegate: 0\noccupied_thresh: 0.65\n"
        f"free_thresh: 0.196\nmode: trinary\n", encoding="ascii")
    return pgm
