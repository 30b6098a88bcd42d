"""Report figures of position control, from the flight log against the ground truth.

* **hold** — over the window from the ``hands_off`` event + :data:`HOLD_SETTLE_S` to the end of
  the flight: the horizontal distance from the true position (``sim.truth``) to the position
  target the daemon held at that instant (``control.status`` ``target_x_m``/``target_y_m``,
  the latest status at or before each truth sample), its RMS and maximum, and the fraction
  of the window's control ticks in which position control was engaged. The error therefore
  includes the localization's own error: it is where the vehicle really was.
* **clearance** — the vehicle as a disc of ``navigation.vehicle_radius_m`` against the map's
  walls and the scenario's objects at the vehicle's height (see :func:`clearance_figures`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy import ndimage

from quadd.gridmap import GridMap
from quadd.sim.world import Cylinder, Obstacle

#: Time after the pilot lets go before the hold is judged [s]: the vehicle was flying by
#: sight a moment before and the captured target must first be reached.
HOLD_SETTLE_S = 3.0
#: Above its resting height by this much [m] the vehicle is airborne (standing on the floor
#: between walls is no collision).
AIRBORNE_M = 0.1


def _r(v: float, nd: int = 4) -> float | None:
    return round(float(v), nd) if math.isfinite(v) else None


def hold_figures(truth: list[Any], statuses: list[Any], events: list[tuple[float, str]]
                 ) -> dict[str, Any] | None:
    """The ``hold`` section (None when the flight has no ``hands_off`` event)."""
    starts = [t for t, e in events if e == "hands_off"]
    if not starts or not statuses or not truth:
        return None
    t0 = starts[0] + HOLD_SETTLE_S
    st_t = np.array([s.stamp for s in statuses])
    tx = np.array([s.target_x_m for s in statuses])
    ty = np.array([s.target_y_m for s in statuses])
    eng = np.array([s.position_engaged for s in statuses])
    win = st_t >= t0
    out: dict[str, Any] = {"window_s": _r(st_t[-1] - t0, 2) if win.any() else None,
                           "engaged_fraction": _r(float(eng[win].mean()), 4)
                           if win.any() else None,
                           "rms_error_m": None, "max_error_m": None}
    tr = [m for m in truth if m.stamp >= t0]
    if not tr or not win.any():
        return out
    idx = np.searchsorted(st_t, [m.stamp for m in tr], side="right") - 1
    ok = idx >= 0
    err = np.array([math.hypot(m.x_m - tx[i], m.y_m - ty[i])
                    for m, i, good in zip(tr, idx, ok, strict=True) if good])
    err = err[np.isfinite(err)]
    if err.size:
        out["rms_error_m"] = _r(float(np.sqrt(np.mean(err ** 2))))
        out["max_error_m"] = _r(float(err.max()))
    return out


def clearance_figures(truth: list[Any], grid: GridMap, obstacles: list[Obstacle],
                      radius_m: float, min_height_m: float, walkers: Sequence[Any] = ()
                      ) -> dict[str, Any]:
    """The ``clearance`` section: over the airborne truth samples (``z_m`` above
    ``min_height_m``), the distance from the vehicle's edge (a disc of ``radius_m``) to the
    nearest wall (occupied map cell) or object whose height range contains the vehicle's;
    ``collisions`` counts the contacts (clearance < 0) begun, ``contact_s`` their total time.
    Walls are measured from the vehicle's cell to the nearest occupied cell's centre (the
    map's Euclidean distance transform), so to ± half a cell. ``walkers`` are the walking
    people (:class:`~quadd.sim.scenario.ObjectSpec`), each where it was at each sample's time.
    """
    air = [m for m in truth if m.z_m > min_height_m]
    out: dict[str, Any] = {"radius_m": radius_m, "min_clearance_m": None, "collisions": None,
                           "contact_s": None}
    if not air:
        return out
    xy = np.array([[m.x_m, m.y_m] for m in air])
    z = np.array([m.z_m for m in air])
    wall = ndimage.distance_transform_edt(~grid.occupied_mask()) * grid.resolution_m
    cells = np.floor(grid.world_to_cell(xy)).astype(np.int64)
    h, w = wall.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
    d = np.zeros(len(xy))
    d[inside] = wall[cells[inside, 1], cells[inside, 0]]
    for ob in obstacles:
        level = (z >= ob.z_min_m) & (z <= ob.z_max_m)
        if isinstance(ob, Cylinder):
            do = np.hypot(xy[:, 0] - ob.x_m, xy[:, 1] - ob.y_m) - ob.radius_m
        else:
            dx = np.maximum(np.maximum(ob.x_min_m - xy[:, 0], xy[:, 0] - ob.x_max_m), 0.0)
            dy = np.maximum(np.maximum(ob.y_min_m - xy[:, 1], xy[:, 1] - ob.y_max_m), 0.0)
            do = np.hypot(dx, dy)
        d = np.where(level, np.minimum(d, do), d)
    t = np.array([m.stamp for m in air])
    for w_ in walkers:
        wx, wy = w_.centre_at(t)
        level = (z >= w_.z_min_m) & (z <= w_.z_max_m)
        d = np.where(level, np.minimum(d, np.hypot(xy[:, 0] - wx, xy[:, 1] - wy)
                                       - w_.radius_m), d)
    clear = d - radius_m
    contact = clear < 0
    dt = np.diff(t, append=t[-1])
    out["min_clearance_m"] = _r(float(clear.min()))
    out["collisions"] = int(contact[0]) + int((contact[1:] & ~contact[:-1]).sum())
    out["contact_s"] = _r(float(dt[contact].sum()), 2)
    return out


def person_clearance(truth: list[Any], walkers: Sequence[Any], radius_m: float,
                     min_height_m: float) -> float | None:
    """The least distance [m] from the vehicle's disc to a walking person at its height, over
    the airborne truth samples (None if none)."""
    air = [m for m in truth if m.z_m > min_height_m]
    if not air or not walkers:
        return None
    t = np.array([m.stamp for m in air])
    x, y, z = (np.array([getattr(m, k) for m in air]) for k in ("x_m", "y_m", "z_m"))
    best = math.inf
    for w in walkers:
        wx, wy = w.centre_at(t)
        level = (z >= w.z_min_m) & (z <= w.z_max_m)
        if level.any():
            d = np.hypot(x - wx, y - wy)[level] - w.radius_m - radius_m
            best = min(best, float(d.min()))
    return _r(best)


def clearance_section(truth: list[Any], config: dict[str, Any], meta: dict[str, Any]
                      ) -> dict[str, Any]:
    """:func:`clearance_figures` with the log's map, radius and the run's objects."""
    from quadd.config.schema import build
    from quadd.gridmap import load_map
    from quadd.sim.scenario import Scenario

    grid = load_map(config.get("sim", {}).get("map_yaml") or None)
    scenario = build(Scenario, {"objects": meta.get("objects", [])})
    still = dataclasses.replace(scenario, objects=tuple(o for o in scenario.objects
                                                        if not o.walks))
    walkers = [o for o in scenario.objects if o.walks]
    radius = float(config.get("navigation", {}).get("vehicle_radius_m", 0.25))
    rest = float(config.get("sim", {}).get("vehicle", {}).get("rest_height_m", 0.08))
    out = clearance_figures(truth, grid, still.obstacles(), radius, rest + AIRBORNE_M, walkers)
    if walkers:  # the people alone: how close the vehicle came to one
        out["min_person_clearance_m"] = person_clearance(truth, walkers, radius,
                                                         rest + AIRBORNE_M)
    out["objects_known"] = "objects" in meta
    return out


def _goals(setpoints: list[Any]) -> list[tuple[float, tuple[float, float]]]:
    """(first stamp, goal) of each ``goto`` setpoint whose goal differs from the one before."""
    out: list[tuple[float, tuple[float, float]]] = []
    for sp in setpoints:
        if sp.mode != "goto" or sp.goal_x_m is None or sp.goal_y_m is None:
            continue
        goal = (float(sp.goal_x_m), float(sp.goal_y_m))
        if not out or out[-1][1] != goal:
            out.append((float(sp.stamp), goal))
    return out


def _flown_m(truth: list[Any], t0: float, t1: float) -> float:
    xy = np.array([[m.x_m, m.y_m] for m in truth if t0 <= m.stamp <= t1])
    return float(np.hypot(*np.diff(xy, axis=0).T).sum()) if len(xy) > 1 else 0.0


Shortest = Callable[[tuple[float, float], tuple[float, float]], float]


def shortest_from_config(config: dict[str, Any]) -> Shortest:
    """The length [m] of the shortest path a disc of ``navigation.vehicle_radius_m`` can fly
    on the log's map between two points (the planner without margin and wall cost, smoothed;
    NaN where there is none): the reference of ``flown_over_shortest``."""
    from quadd.gridmap import load_map
    from quadd.navigation.planner import GridPlanner, PlanError

    grid = load_map(config.get("sim", {}).get("map_yaml") or None)
    radius = float(config.get("navigation", {}).get("vehicle_radius_m", 0.25))
    planner = GridPlanner(grid, radius, radius + grid.resolution_m, 0.0, 1.0, 1.0)

    def length(a: tuple[float, float], b: tuple[float, float]) -> float:
        try:
            return planner.plan(a, b).length_m
        except PlanError:
            return math.nan
    return length


def _one_goal(truth: list[Any], navs: list[Any], paths: list[Any], t0: float, t1: float,
              goal: tuple[float, float], shortest: Shortest | None) -> dict[str, Any]:
    reached = next((m.stamp for m in navs if t0 <= m.stamp < t1 and m.state == "reached"
                    and (m.goal_x_m, m.goal_y_m) == goal), None)
    plan = next((p for p in paths if p.stamp >= t0 and (p.goal_x_m, p.goal_y_m) == goal), None)
    last = [m for m in truth if m.stamp < t1]
    err = math.hypot(last[-1].x_m - goal[0], last[-1].y_m - goal[1]) if last else math.nan
    first = next((m for m in truth if m.stamp >= t0), None)
    short = (shortest((first.x_m, first.y_m), goal) if shortest is not None
             and first is not None else math.nan)
    return {"goal_m": [goal[0], goal[1]], "sent_s": _r(t0, 2),
            "reached_after_s": _r(reached - t0, 2) if reached is not None else None,
            "final_error_m": _r(err), "planned_m": _r(plan.length_m, 3) if plan else None,
            "shortest_m": _r(short, 3),
            "flown_m": _r(_flown_m(truth, t0, reached if reached is not None else t1), 3)}


def goto_figures(truth: list[Any], setpoints: list[Any], navs: list[Any], paths: list[Any],
                 shortest: Shortest | None = None) -> dict[str, Any] | None:
    """The ``goto`` section (None when no go-to goal reached the daemon).

    Each goal's window runs from the first ``control.setpoint`` naming it (as the daemon
    received it) to the next goal's, or to the flight's end. Per goal: the time until the
    daemon's ``nav.setpoint`` said ``reached``; ``final_error_m``, the true position's
    distance to the goal at the window's end (after the dwell at the goal); ``planned_m``,
    the length of the planner's first path to it (from where the vehicle was, with its
    margin and wall cost); ``shortest_m``, ``shortest``'s length from the true position at
    the goal's arrival; ``flown_m``, the true path length from the goal's arrival to its
    reaching. The totals over the reached goals: ``flown_over_planned`` is Σ flown /
    Σ planned, ``flown_over_shortest`` Σ flown / Σ shortest and ``max_flown_over_shortest``
    the largest per goal.
    """
    goals = _goals(setpoints)
    if not goals or not truth:
        return None
    ends = [t for t, _ in goals[1:]] + [float(truth[-1].stamp) + 1e-9]
    per = [_one_goal(truth, navs, paths, t0, t1, g, shortest)
           for (t0, g), t1 in zip(goals, ends, strict=True)]
    done = [g for g in per if g["reached_after_s"] is not None and g["planned_m"]]
    flown = sum(g["flown_m"] for g in done)
    planned = sum(g["planned_m"] for g in done)
    short = [g for g in done if g["shortest_m"]]
    over = [g["flown_m"] / g["shortest_m"] for g in short]
    s_total = sum(g["shortest_m"] for g in short)
    errs = [g["final_error_m"] for g in per if g["final_error_m"] is not None]
    return {"goals": len(per), "reached": sum(g["reached_after_s"] is not None for g in per),
            "max_final_error_m": max(errs) if errs else None,
            "flown_m": _r(flown, 3), "planned_m": _r(planned, 3),
            "flown_over_planned": _r(flown / planned, 4) if planned > 0 else None,
            "shortest_m": _r(s_total, 3) if short else None,
            "flown_over_shortest": _r(sum(g["flown_m"] for g in short) / s_total, 4)
            if short else None,
            "max_flown_over_shortest": _r(max(over), 4) if over else None,
            "per_goal": per}
