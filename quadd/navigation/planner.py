"""Grid path planning on the localization map: Dijkstra on the inflated free space, a smoothed
path, and a speed limit from the clearance along it.

Pure code (numpy/scipy). Steps of :meth:`GridPlanner.plan`:

1. *Traversable cells*: free cells of the map (unknown counts as an obstacle) whose distance to
   the nearest non-free cell — the Euclidean distance transform, the same for every plan of a
   map — exceeds the vehicle radius plus the safety margin; cells marked blocked by the live
   scan (:meth:`GridPlanner.block`) are obstacles too.
2. *Shortest path*: Dijkstra (``scipy.sparse.csgraph``) over the 8-connected traversable cells
   from the goal; an edge costs its length times ``1 + wall_cost · max(0, 1 − d/d_pref)``, so
   among paths of about the same length the one along the middle of a passage wins.
3. *Smoothing*: the cell path is shortened to the waypoints between which a straight segment
   stays on traversable cells (line of sight, sampled at half a cell) *and* keeps the
   clearance the cell path had there: a shortcut from cell path point i to j may come no
   closer to an obstacle than ``min(d_pref, min d(i..j))`` less half a cell, so the centring
   that the wall cost bought in doors and corridors is not cut away at their corners.
4. *Speed limit*: on points every :data:`RESAMPLE_M` along the path,
   ``v = v_max · clamp((d − inflation)/(d_pref − inflation))``, at least ``v_min``: slower
   where the passage is narrow (doors).

An unreachable goal (outside the map, in an obstacle, or no connection) raises
:class:`PlanError` with the reason; the caller tells the sender and keeps holding.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from quadd.gridmap import GridMap

#: Half of the 8 neighbour offsets (drow, dcol): the graph is undirected.
_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))
#: Spacing of the path's points [m]: the speed limit and clearance are known this densely.
RESAMPLE_M = 0.1


class PlanError(ValueError):
    """No path: ``reason`` is ``outside_map``, ``start_blocked``, ``goal_blocked`` or
    ``unreachable``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True, slots=True)
class Path:
    """A planned path in the map frame.

    Attributes:
        points_m: (K, 2) float64 points along the path [m], at most :data:`RESAMPLE_M`
            apart, the start first, the goal last.
        speed_mps: (K,) float64 speed limit at each point [m/s].
        clearance_m: (K,) float64 distance from each point to the nearest obstacle [m].
        length_m: total length [m].
        corners_m: (C, 2) float64 the smoothed path's corners [m] (start and goal included).
    """

    points_m: np.ndarray
    speed_mps: np.ndarray
    clearance_m: np.ndarray
    length_m: float
    corners_m: np.ndarray


class GridPlanner:
    """Plans on one map (see the module docstring).

    Args:
        grid: the occupancy grid (the MCL map).
        inflation_m: vehicle radius + safety margin [m]; cells nearer an obstacle are not
            traversable.
        preferred_clearance_m: clearance at and beyond which there is no wall cost and the
            full speed [m] (> inflation_m).
        wall_cost: extra cost factor at the inflation border (0: plain shortest path).
        max_speed_mps, min_speed_mps: the speed limit's range [m/s].
    """

    def __init__(self, grid: GridMap, inflation_m: float, preferred_clearance_m: float,
                 wall_cost: float, max_speed_mps: float, min_speed_mps: float) -> None:
        if not preferred_clearance_m > inflation_m > 0:
            raise ValueError("need preferred_clearance_m > inflation_m > 0")
        self.grid = grid
        self.res = grid.resolution_m
        self.inflation_m = inflation_m
        self.pref_m = preferred_clearance_m
        self.wall_cost = wall_cost
        self.vmax, self.vmin = max_speed_mps, min(min_speed_mps, max_speed_mps)
        free = grid.free_mask()
        self.static_dist_m: np.ndarray = ndimage.distance_transform_edt(free) * self.res
        self.blocked: np.ndarray = np.zeros(free.shape, dtype=bool)
        self._update()

    def block(self, points_m: np.ndarray) -> int:
        """Mark the cells under (N, 2) map-frame points [m] as obstacles (what the live scan
        sees that the map does not); returns how many cells were newly blocked."""
        cells = self._cells(points_m)
        h, w = self.blocked.shape
        ok = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
        cells = cells[ok]
        new = ~self.blocked[cells[:, 1], cells[:, 0]]
        n = int(new.sum())
        if n:
            self.blocked[cells[:, 1], cells[:, 0]] = True
            self._update()
        return n

    def clear_blocked(self) -> None:
        """Forget every cell marked by :meth:`block`."""
        if self.blocked.any():
            self.blocked[:] = False
            self._update()

    def clearance_at(self, points_m: np.ndarray) -> np.ndarray:
        """(N,) distance [m] from (N, 2) map-frame points to the nearest obstacle (0 outside
        the map), blocked cells included."""
        cells = self._cells(points_m)
        h, w = self.dist_m.shape
        ok = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
        out = np.zeros(len(cells))
        out[ok] = self.dist_m[cells[ok, 1], cells[ok, 0]]
        return out

    def traversable_segment(self, a: np.ndarray, b: np.ndarray, keep_m: float = 0.0) -> bool:
        """A straight segment from ``a`` to ``b`` (map frame [m]) stays on traversable
        cells and at least ``keep_m`` [m] from every obstacle (sampled at half a cell)."""
        n = max(2, math.ceil(float(np.hypot(*(b - a))) / (0.5 * self.res)) + 1)
        pts = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
        clear = self.clearance_at(pts)
        return bool((clear > self.inflation_m).all() and (clear >= keep_m).all())

    def plan(self, start_m: tuple[float, float], goal_m: tuple[float, float]) -> Path:
        """The smoothed path from ``start_m`` to ``goal_m`` (map frame [m]).

        Raises:
            PlanError: the goal cannot be reached (the reason says why).
        """
        h, w = self.dist_m.shape
        idx = {}
        for name, p in (("start", start_m), ("goal", goal_m)):
            c = self._cells(np.array([p]))[0]
            if not (0 <= c[0] < w and 0 <= c[1] < h):
                raise PlanError("outside_map", f"{name} {p} is outside the map")
            node = self._node[c[1], c[0]]
            if node < 0:
                if name == "start":  # a start inside the inflation: leave by the nearest cell
                    node = self._nearest_node(c)
                if node < 0:
                    raise PlanError(f"{name}_blocked",
                                    f"{name} {p} is within {self.inflation_m:.2f} m of an "
                                    f"obstacle")
            idx[name] = node
        _, pred = dijkstra(self._graph, directed=False, indices=idx["goal"],
                           return_predecessors=True)
        if idx["start"] != idx["goal"] and pred[idx["start"]] < 0:
            raise PlanError("unreachable", f"no traversable connection from {start_m} to "
                            f"{goal_m}")
        chain = [idx["start"]]
        while chain[-1] != idx["goal"]:
            chain.append(int(pred[chain[-1]]))
        rows, cols = np.divmod(self._nodes[chain], w)
        pts = self.grid.cell_to_world(np.stack([cols, rows], axis=1))
        pts[0], pts[-1] = start_m, goal_m
        return self._finish(self._smooth(pts))

    # -- internals ---------------------------------------------------------------------------
    def _update(self) -> None:
        """Distance map and graph of the traversable cells (static map + blocked cells)."""
        if self.blocked.any():
            dyn = ndimage.distance_transform_edt(~self.blocked) * self.res
            self.dist_m = np.minimum(self.static_dist_m, dyn)
        else:
            self.dist_m = self.static_dist_m
        trav = self.dist_m > self.inflation_m
        h, w = trav.shape
        self._nodes = np.flatnonzero(trav)
        node = np.full(h * w, -1, dtype=np.int64)
        node[self._nodes] = np.arange(len(self._nodes))
        self._node = node.reshape(h, w)
        penalty = 1.0 + self.wall_cost * np.clip(1.0 - self.dist_m / self.pref_m, 0.0, 1.0)
        src, dst, wgt = [], [], []
        for dr, dc in _NEIGHBOURS:
            r0, r1 = max(0, -dr), h - max(0, dr)
            c0, c1 = max(0, -dc), w - max(0, dc)
            a = trav[r0:r1, c0:c1] & trav[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
            ra, ca = np.nonzero(a)
            ra, ca = ra + r0, ca + c0
            rb, cb = ra + dr, ca + dc
            step = self.res * math.hypot(dr, dc)
            src.append(node[ra * w + ca])
            dst.append(node[rb * w + cb])
            wgt.append(step * 0.5 * (penalty[ra, ca] + penalty[rb, cb]))
        n = len(self._nodes)
        self._graph = csr_matrix((np.concatenate(wgt), (np.concatenate(src),
                                                        np.concatenate(dst))), shape=(n, n))

    def _cells(self, points_m: np.ndarray) -> np.ndarray:
        """(N, 2) int (col, row) of map-frame points."""
        cells: np.ndarray = np.floor(self.grid.world_to_cell(np.asarray(points_m, dtype=float)))
        return cells.astype(np.int64)

    def _nearest_node(self, cell: np.ndarray) -> int:
        """The traversable node nearest ``cell`` within one inflation radius, or −1."""
        r = math.ceil(self.inflation_m / self.res) + 1
        h, w = self._node.shape
        r0, r1 = max(0, cell[1] - r), min(h, cell[1] + r + 1)
        c0, c1 = max(0, cell[0] - r), min(w, cell[0] + r + 1)
        win = self._node[r0:r1, c0:c1]
        rr, cc = np.nonzero(win >= 0)
        if rr.size == 0:
            return -1
        k = int(np.argmin((rr + r0 - cell[1]) ** 2 + (cc + c0 - cell[0]) ** 2))
        return int(win[rr[k], cc[k]])

    def _smooth(self, pts: np.ndarray) -> np.ndarray:
        """Line-of-sight shortening of a dense cell path (N, 2) that keeps its clearance
        (see the module docstring)."""
        floor = np.minimum(self.clearance_at(pts), self.pref_m) - 0.5 * self.res
        out = [pts[0]]
        i, n = 0, len(pts)
        while i < n - 1:
            j, keep = i + 1, min(floor[i], floor[i + 1])
            while j + 1 < n:
                k = min(keep, floor[j + 1])
                if not self.traversable_segment(pts[i], pts[j + 1], k):
                    break
                j, keep = j + 1, k
            out.append(pts[j])
            i = j
        return np.array(out)

    def _finish(self, corners: np.ndarray) -> Path:
        pts = _resample(corners, RESAMPLE_M)
        clear = self.clearance_at(pts)
        frac = np.clip((clear - self.inflation_m) / (self.pref_m - self.inflation_m), 0.0, 1.0)
        speed = np.maximum(self.vmin, self.vmax * frac)
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0
        return Path(points_m=pts, speed_mps=speed, clearance_m=clear, length_m=length,
                    corners_m=corners)


def _resample(corners: np.ndarray, step_m: float) -> np.ndarray:
    """The polyline through ``corners`` (K, 2) with points at most ``step_m`` apart (the
    corners kept)."""
    out = [corners[:1]]
    for a, b in itertools.pairwise(corners):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / step_m))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)
