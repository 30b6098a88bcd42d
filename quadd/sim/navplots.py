"""Figures of position control and go-to flights, from a flight log alone (matplotlib, drawn
through :mod:`quadd.sim.plots`' figure helpers).

* ``nav_paths.png`` — the map around the flight, every path the planner made (``nav.path``:
  the first plan to each goal dashed, replans dotted), the true path flown (``sim.truth``)
  from the first goal on, the goals numbered in the order sent, and where position control
  let go of nick/roll (a pose loss).
* ``hold_error.png`` — the horizontal distance from the true position to the target the
  daemon held (``control.status``), over time from the pilot's ``hands_off`` on, with
  position control's engagement.

A figure is drawn only when the flight has what it shows: paths need a ``goto`` setpoint,
the hold error a position target.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np

#: Margin around the flown and planned paths in ``nav_paths.png`` [m].
MARGIN_M = 1.5
#: Size of the map figure [in].
MAP_SIZE_IN = (11.0, 6.5)


def _map_image(config: dict[str, Any]) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """The map as grey levels (occupied black, free white, unknown light grey) and its
    extent (x0, x1, y0, y1) [m]."""
    from quadd.gridmap import load_map
    from quadd.sim.plots import FREE, OCCUPIED, UNKNOWN_GREY

    grid = load_map(config.get("sim", {}).get("map_yaml") or None)
    h, w = grid.shape
    ox, oy, _ = grid.origin
    r = grid.resolution_m
    img = np.where(grid.occupancy == OCCUPIED, 0.0,
                   np.where(grid.occupancy == FREE, 1.0, UNKNOWN_GREY))
    return img, (ox, ox + w * r, oy, oy + h * r)


def _goals(setpoints: list[Any]) -> list[tuple[float, float, float]]:
    """(stamp, x, y) of each ``goto`` setpoint whose goal differs from the one before."""
    out: list[tuple[float, float, float]] = []
    for sp in setpoints:
        if sp.mode == "goto" and sp.goal_x_m is not None and sp.goal_y_m is not None:
            g = (float(sp.goal_x_m), float(sp.goal_y_m))
            if not out or out[-1][1:] != g:
                out.append((float(sp.stamp), *g))
    return out


def _releases(statuses: list[Any]) -> list[Any]:
    """The control ticks on which position control stopped commanding while its mode stayed
    on (a pose loss or the pilot taking over)."""
    return [b for a, b in itertools.pairwise(statuses)
            if a.position_engaged and not b.position_engaged and b.position_mode != "off"]


def fig_nav_paths(by: dict[str, list[Any]], config: dict[str, Any], path: Path) -> Path | None:
    """``nav_paths.png`` (None when the flight had no go-to goal)."""
    from quadd.sim.plots import _figure

    goals = _goals(by.get("control.setpoint", []))
    if not goals:
        return None
    truth = [m for m in by.get("sim.truth", []) if m.stamp >= goals[0][0]]
    plans = by.get("nav.path", [])
    img, extent = _map_image(config)
    xy = [np.array([[m.x_m, m.y_m] for m in truth])] if truth else []
    xy += [np.asarray(p.points_m, dtype=float) for p in plans]
    xy += [np.array([[g[1], g[2]] for g in goals])]
    allp = np.concatenate(xy)
    with _figure(path, figsize=MAP_SIZE_IN) as ax:
        ax.imshow(img, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
        seen: set[tuple[float, float]] = set()
        for p in plans:
            pts = np.asarray(p.points_m, dtype=float)
            first = (p.goal_x_m, p.goal_y_m) not in seen
            seen.add((p.goal_x_m, p.goal_y_m))
            ax.plot(pts[:, 0], pts[:, 1], color="tab:orange" if first else "tab:red",
                    ls="--" if first else ":", lw=1.3)
        ax.plot([], [], color="tab:orange", ls="--", label="planned path (first plan)")
        if len(seen) < len(plans):
            ax.plot([], [], color="tab:red", ls=":", label="planned again (blocked)")
        if truth:
            ax.plot([m.x_m for m in truth], [m.y_m for m in truth], color="tab:blue", lw=1.0,
                    label="flown (true)")
        for i, (_, gx, gy) in enumerate(goals, start=1):
            ax.plot(gx, gy, "o", color="tab:green", ms=6)
            ax.annotate(str(i), (gx, gy), textcoords="offset points", xytext=(4, 4),
                        fontsize=9, color="tab:green")
        ax.plot([], [], "o", color="tab:green", label="goals (in order)")
        tr_t = np.array([m.stamp for m in truth]) if truth else np.zeros(0)
        rel = [s for s in _releases(by.get("control.status", [])) if s.stamp >= goals[0][0]]
        for k, s in enumerate(rel):
            if tr_t.size:
                m = truth[min(int(np.searchsorted(tr_t, s.stamp)), len(truth) - 1)]
                ax.plot(m.x_m, m.y_m, "x", color="tab:red", ms=9, mew=2,
                        label="nick/roll given back" if k == 0 else None)
        ax.set_xlim(allp[:, 0].min() - MARGIN_M, allp[:, 0].max() + MARGIN_M)
        ax.set_ylim(allp[:, 1].min() - MARGIN_M, allp[:, 1].max() + MARGIN_M)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title("Go-to: planned and flown paths")
        ax.legend(loc="best", fontsize=8)
    return path


def fig_hold_error(by: dict[str, list[Any]], config: dict[str, Any], path: Path
                   ) -> Path | None:
    """``hold_error.png`` (None when position control never had a target)."""
    from quadd.sim.plots import _time_plot

    truth = by.get("sim.truth", [])
    # from the moment the pilot lets go (before it he flies and the target is re-captured)
    t0 = next((m.stamp for m in truth if m.event == "hands_off"), -math.inf)
    st = [s for s in by.get("control.status", [])
          if math.isfinite(s.target_x_m) and s.stamp >= t0]
    if not st or not truth:
        return None
    st_t = np.array([s.stamp for s in st])
    tr = [m for m in truth if m.stamp >= st_t[0]]
    idx = np.searchsorted(st_t, [m.stamp for m in tr], side="right") - 1
    err = [math.hypot(m.x_m - st[i].target_x_m, m.y_m - st[i].target_y_m)
           for m, i in zip(tr, idx, strict=True)]
    with _time_plot(path, "error [m]", "Position hold: true position against the target") as ax:
        ax.plot([m.stamp for m in tr], err, color="tab:blue", lw=0.8,
                label="|true − target|")
        eng = np.array([s.position_engaged for s in st], dtype=float)
        ax.fill_between(st_t, 0, eng * max(err, default=0.1), color="tab:green", alpha=0.1,
                        lw=0, step="post", label="position control engaged")
    return path
