"""The 2.5-D indoor world: full-height walls from a grid map, a floor, a ceiling, and objects.

Walls come from a ROS map_server occupancy grid (:mod:`quadd.gridmap`): every *occupied* cell is
a wall from the floor to the ceiling. Objects that are not in the map — boxes, cylinders, and
tables made of both — have a height range ``z_min_m … z_max_m``, so what a laser sees depends on
the height it flies at, and the surface under the mirror beams is not always the floor.

Frames: the *map* frame of the grid, z up, z = 0 on the floor. All lengths in metres.

:meth:`World.cast` is the one ray caster: vectorised over beams, exact against the grid (a
vectorised Amanatides–Woo cell walk, so walls on cell boundaries give exact ranges) and exact
against the floor, the ceiling and every object (slab and quadratic intersections).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from quadd.gridmap import OCCUPIED, GridMap

#: Direction components below this are treated as zero (parallel to an axis or a plane).
_EPS = 1e-12
#: Sphere-tracing steps before the exact cell walk (more only helps grazing beams).
SPHERE_STEPS = 24
#: From a point in a cell to a wall cell's boundary is ≥ (centre distance − √2) cells.
SAFE_MARGIN_CELLS = 1.5


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the map frame [m]."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    z_min_m: float
    z_max_m: float
    name: str = "box"

    def __post_init__(self) -> None:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m
                and self.z_min_m < self.z_max_m):
            raise ValueError(f"object {self.name!r}: every min must be below its max")

    def covers(self, x: float, y: float) -> bool:
        return self.x_min_m <= x <= self.x_max_m and self.y_min_m <= y <= self.y_max_m


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder (a person, a table leg, a bin) in the map frame [m]."""

    x_m: float
    y_m: float
    radius_m: float
    z_min_m: float
    z_max_m: float
    name: str = "cylinder"

    def __post_init__(self) -> None:
        if not (self.radius_m > 0 and self.z_min_m < self.z_max_m):
            raise ValueError(f"object {self.name!r}: need radius > 0 and z_min < z_max")

    def covers(self, x: float, y: float) -> bool:
        return (x - self.x_m) ** 2 + (y - self.y_m) ** 2 <= self.radius_m ** 2


Obstacle = Box | Cylinder


def table(x_m: float, y_m: float, width_m: float = 1.2, depth_m: float = 0.8,
          height_m: float = 0.75, top_thickness_m: float = 0.03, leg_radius_m: float = 0.025,
          name: str = "table") -> list[Obstacle]:
    """A table centred at (x, y): a top slab ending at ``height_m`` and four legs."""
    hx, hy = width_m / 2, depth_m / 2
    top = Box(x_m - hx, x_m + hx, y_m - hy, y_m + hy, height_m - top_thickness_m, height_m,
              f"{name}.top")
    inset = 2 * leg_radius_m
    legs = [Cylinder(x_m + sx * (hx - inset), y_m + sy * (hy - inset), leg_radius_m, 0.0,
                     height_m - top_thickness_m, f"{name}.leg")
            for sx in (-1, 1) for sy in (-1, 1)]
    return [top, *legs]


class World:
    """Walls, floor, ceiling and objects.

    Args:
        grid: the occupancy map; occupied cells are full-height walls.
        objects: obstacles not in the map.
        ceiling_m: ceiling height above the floor [m] (None = open sky).
    """

    def __init__(self, grid: GridMap, objects: list[Obstacle] | tuple[Obstacle, ...] = (),
                 ceiling_m: float | None = 2.6) -> None:
        self.grid = grid
        self.objects = tuple(objects)
        self.ceiling_m = ceiling_m
        self._occ = np.ascontiguousarray(grid.occupancy == OCCUPIED)
        # distance [cells] from each free cell's centre to the nearest wall cell's centre: the
        # safe step of the sphere-tracing pre-pass (a wall's boundary is ≥ D − √2/2 away)
        self._dist = (ndimage.distance_transform_edt(~self._occ).astype(np.float32)
                      if self._occ.any() else np.full(self._occ.shape, np.inf, np.float32))
        yaw = grid.origin[2]
        self._c, self._s = math.cos(yaw), math.sin(yaw)

    # -- queries -------------------------------------------------------------------------------
    def surface_below(self, x_m: float, y_m: float, z_m: float) -> float:
        """Height [m] of the highest surface under (x, y) that is below ``z_m`` (0 = floor)."""
        best = 0.0
        for ob in self.objects:
            if ob.z_max_m <= z_m and ob.z_max_m > best and ob.covers(x_m, y_m):
                best = ob.z_max_m
        return best

    def occupied_at(self, x_m: float, y_m: float) -> bool:
        """Whether the map cell containing (x, y) is a wall (False outside the map)."""
        u, v = self.grid.world_to_cell(np.array([x_m, y_m]))
        i, j = math.floor(v), math.floor(u)
        h, w = self._occ.shape
        return 0 <= i < h and 0 <= j < w and bool(self._occ[i, j])

    # -- ray casting ---------------------------------------------------------------------------
    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_range_m: float) -> np.ndarray:
        """Distance along each ray to the first surface.

        Args:
            origins: (3,) or (N, 3) ray origins in the map frame [m].
            dirs: (N, 3) unit directions in the map frame.
            max_range_m: rays that hit nothing closer return ``inf``.

        Returns:
            (N,) float64 distances [m]; ``inf`` where nothing is hit within ``max_range_m``.
        """
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
        n = d.shape[0]
        best = np.full(n, np.inf)
        # floor and ceiling
        with np.errstate(divide="ignore", invalid="ignore"):
            down = d[:, 2] < -_EPS
            best = np.where(down, -o[:, 2] / np.where(down, d[:, 2], 1.0), best)
            if self.ceiling_m is not None:
                up = d[:, 2] > _EPS
                best = np.where(up, (self.ceiling_m - o[:, 2]) / np.where(up, d[:, 2], 1.0),
                                best)
        best = np.where(best < 0, np.inf, best)  # origin outside the room's height
        best = np.minimum(best, self._cast_walls(o, d, max_range_m))
        for ob in self.objects:
            t = _cast_box(o, d, ob) if isinstance(ob, Box) else _cast_cylinder(o, d, ob)
            best = np.minimum(best, t)
        best[best > max_range_m] = np.inf
        out: np.ndarray = best
        return out

    def _cast_walls(self, o: np.ndarray, d: np.ndarray, max_range_m: float) -> np.ndarray:
        """3-D distance to full-height walls: a 2-D cell walk on the horizontal projection."""
        n = d.shape[0]
        out = np.full(n, np.inf)
        hnorm = np.hypot(d[:, 0], d[:, 1])
        idx = np.flatnonzero(hnorm > 1e-9)
        if idx.size == 0:
            return out
        res = self.grid.resolution_m
        ox, oy = self.grid.origin[0], self.grid.origin[1]
        c, s = self._c, self._s
        px, py = o[idx, 0] - ox, o[idx, 1] - oy
        u = (c * px + s * py) / res  # cell coordinates (col, row), float
        v = (-s * px + c * py) / res
        hx, hy = d[idx, 0] / hnorm[idx], d[idx, 1] / hnorm[idx]
        du, dv = c * hx + s * hy, -s * hx + c * hy
        max_t = max_range_m * hnorm[idx] / res
        t0 = _sphere_trace(self._dist, u, v, du, dv, max_t)
        t_hit = t0 + _grid_walk(self._occ, u + t0 * du, v + t0 * dv, du, dv, max_t - t0)
        out[idx] = t_hit * res / hnorm[idx]
        return out


def _sphere_trace(dist: np.ndarray, u: np.ndarray, v: np.ndarray, du: np.ndarray,
                  dv: np.ndarray, max_t: np.ndarray) -> np.ndarray:
    """How far (cells) each ray can safely go before the exact walk: steps of the distance
    to the nearest wall (minus a cell's half-diagonal) while that is more than a cell.

    A pure speed-up of :func:`_grid_walk` (the exact answer does not change): a walk of ~200
    cell crossings becomes ~20 long steps plus a few crossings near the wall.
    """
    h, w = dist.shape
    t = np.zeros(u.size)
    act = np.arange(u.size)
    for _ in range(SPHERE_STEPS):
        if act.size == 0:
            break
        pu, pv = u[act] + t[act] * du[act], v[act] + t[act] * dv[act]
        iu, iv = np.floor(pu).astype(np.int64), np.floor(pv).astype(np.int64)
        ok = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        step = np.zeros(act.size)
        step[ok] = dist[iv[ok], iu[ok]] - SAFE_MARGIN_CELLS
        go = ok & (step >= 1.0) & (t[act] + step < max_t[act])
        t[act[go]] += step[go]
        act = act[go]
    return t


def _grid_walk(occ: np.ndarray, u: np.ndarray, v: np.ndarray, du: np.ndarray, dv: np.ndarray,
               max_t: np.ndarray) -> np.ndarray:
    """Vectorised Amanatides–Woo walk: distance (cells) to the first occupied cell, or inf.

    Rays start at (u, v) (cell coordinates, float) with unit direction (du, dv); rays leaving
    the grid or going past ``max_t`` cells are misses. A ray starting inside a wall returns 0.
    """
    h, w = occ.shape
    n = u.size
    out = np.full(n, np.inf)
    iu = np.floor(u).astype(np.int64)
    iv = np.floor(v).astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        su = np.where(du >= 0, 1, -1)
        sv = np.where(dv >= 0, 1, -1)
        tdu = np.where(np.abs(du) > _EPS, 1.0 / np.abs(du), np.inf)
        tdv = np.where(np.abs(dv) > _EPS, 1.0 / np.abs(dv), np.inf)
        tmu = np.where(np.abs(du) > _EPS, np.where(du > 0, iu + 1 - u, u - iu) * tdu, np.inf)
        tmv = np.where(np.abs(dv) > _EPS, np.where(dv > 0, iv + 1 - v, v - iv) * tdv, np.inf)
    inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    start_hit = np.zeros(n, dtype=bool)
    start_hit[inside] = occ[iv[inside], iu[inside]]
    out[start_hit] = 0.0
    act = np.flatnonzero(inside & ~start_hit)
    iu, iv, su, sv = iu[act], iv[act], su[act], sv[act]
    tdu, tdv, tmu, tmv, mt = tdu[act], tdv[act], tmu[act], tmv[act], max_t[act]
    # every step crosses one cell boundary; a ray within max_t crosses at most 2·max_t + 2
    limit = int(np.ceil(2 * float(mt.max()))) + 2 if act.size else 0
    for _ in range(limit):
        if act.size == 0:
            break
        step_u = tmu < tmv
        t = np.where(step_u, tmu, tmv)
        iu = iu + np.where(step_u, su, 0)
        iv = iv + np.where(step_u, 0, sv)
        tmu = np.where(step_u, tmu + tdu, tmu)
        tmv = np.where(step_u, tmv, tmv + tdv)
        ok = (t <= mt) & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        hit = np.zeros(act.size, dtype=bool)
        hit[ok] = occ[iv[ok], iu[ok]]
        out[act[hit]] = t[hit]
        keep = ok & ~hit
        if not keep.all():
            act, iu, iv, su, sv = act[keep], iu[keep], iv[keep], su[keep], sv[keep]
            tdu, tdv, tmu, tmv, mt = tdu[keep], tdv[keep], tmu[keep], tmv[keep], mt[keep]
    return out


def _slab(o: np.ndarray, d: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances of rays through the slab lo ≤ o + t·d ≤ hi (one axis)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        par = np.abs(d) <= _EPS
        dd = np.where(par, 1.0, d)
        t1, t2 = (lo - o) / dd, (hi - o) / dd
        tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
        inside = (o >= lo) & (o <= hi)
        tn = np.where(par, np.where(inside, -np.inf, np.inf), tn)
        tf = np.where(par, np.where(inside, np.inf, -np.inf), tf)
    return tn, tf


def _first_hit(tn: np.ndarray, tf: np.ndarray) -> np.ndarray:
    """Distance of the first surface of the interval [tn, tf] in front of the origin, or inf."""
    hit = (tn <= tf) & (tf >= 0)
    return np.where(hit, np.maximum(tn, 0.0), np.inf)


def _cast_box(o: np.ndarray, d: np.ndarray, b: Box) -> np.ndarray:
    xn, xf = _slab(o[:, 0], d[:, 0], b.x_min_m, b.x_max_m)
    yn, yf = _slab(o[:, 1], d[:, 1], b.y_min_m, b.y_max_m)
    zn, zf = _slab(o[:, 2], d[:, 2], b.z_min_m, b.z_max_m)
    return _first_hit(np.maximum(np.maximum(xn, yn), zn), np.minimum(np.minimum(xf, yf), zf))


def _cast_cylinder(o: np.ndarray, d: np.ndarray, cy: Cylinder) -> np.ndarray:
    px, py = o[:, 0] - cy.x_m, o[:, 1] - cy.y_m
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (d[:, 0] * px + d[:, 1] * py)
    c = px ** 2 + py ** 2 - cy.radius_m ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        vertical = a <= _EPS
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        aa = np.where(vertical, 1.0, a)
        sn, sf = (-b - sq) / (2 * aa), (-b + sq) / (2 * aa)
        miss = disc < 0
        sn = np.where(miss, np.inf, sn)
        sf = np.where(miss, -np.inf, sf)
        sn = np.where(vertical, np.where(c <= 0, -np.inf, np.inf), sn)
        sf = np.where(vertical, np.where(c <= 0, np.inf, -np.inf), sf)
    zn, zf = _slab(o[:, 2], d[:, 2], cy.z_min_m, cy.z_max_m)
    return _first_hit(np.maximum(sn, zn), np.minimum(sf, zf))
