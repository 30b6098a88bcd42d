"""Goals → paths → references for position control (pure; the shell is
:mod:`quadd.navigation.component`).

:class:`NavigationCore` takes the user's ``control.setpoint`` (a ``goto`` with a goal starts a
go-to; any other mode ends it), plans from the vehicle's map position with
:class:`~quadd.navigation.planner.GridPlanner` (the one heavy step, which the shell runs on a
worker thread), follows the path with :class:`~quadd.navigation.follower.PathFollower` at its
rate and publishes ``nav.setpoint`` (and ``nav.path`` per plan). The speed along the path is
capped to what can still stop ``safety_distance_m`` before the nearest thing the live scan
sees ahead (collision prevention after PX4's). Each live planar scan is
checked against the path ahead: scan points within the planner's inflation of it and farther
than ``map_tolerance_m`` from the map's obstacles (something the map does not have: a person,
a box) are marked blocked in the planner and the path is
planned again around them; a vehicle farther than ``replan_off_path_m`` from its path (the
map pose corrected by a jump) plans again from where it is. An unreachable goal gives
``nav.setpoint`` state ``unreachable`` with the reason, which position control turns into a
hold where the vehicle is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadd.config.navigation import NavigationConfig
from quadd.msg.base import Message
from quadd.msg.control import NavPath, NavSetpoint, Setpoint
from quadd.msg.state import PlanarScan, Velocity
from quadd.navigation.follower import PathFollower
from quadd.navigation.planner import GridPlanner, PlanError

#: Half-angle of the cone ahead in which scan points limit the speed [rad] (45°).
CONE_RAD = math.pi / 4


@dataclass(frozen=True, slots=True)
class PlanJob:
    """A plan to make: from ``start`` to ``goal`` (map frame [m]), first marking the (N, 2)
    map-frame points ``block_m`` as obstacles (None: nothing new)."""

    start: tuple[float, float]
    goal: tuple[float, float]
    block_m: np.ndarray | None = None


class NavigationCore:
    """See the module docstring.

    Args:
        cfg: the ``[navigation]`` section.
        planner: the planner on the localization map.
    """

    def __init__(self, cfg: NavigationConfig, planner: GridPlanner) -> None:
        self.cfg = cfg
        self.planner = planner
        self.goal: tuple[float, float] | None = None
        self.follower: PathFollower | None = None
        self._want_plan = False
        self._block: np.ndarray | None = None
        self._unreachable = ""  # the reason while the goal is unreachable
        self._seq = self._path_seq = 0
        self._scan_m: np.ndarray | None = None  # the latest planar scan, map frame (N, 2)

    @property
    def unreachable(self) -> str:
        """Why the current goal is unreachable ("" if it is not)."""
        return self._unreachable

    def on_setpoint(self, sp: Setpoint) -> None:
        """A new user setpoint: ``goto`` with a goal starts a go-to, another mode ends it."""
        if sp.mode == "goto" and sp.goal_x_m is not None and sp.goal_y_m is not None:
            goal = (float(sp.goal_x_m), float(sp.goal_y_m))
            if goal != self.goal:
                self.goal, self.follower, self._want_plan = goal, None, True
                self.planner.clear_blocked()
                self._unreachable = ""
        elif sp.mode or sp.goal_x_m is not None:
            self.goal, self.follower, self._want_plan = None, None, False

    def plan_job(self, vel: Velocity | None) -> PlanJob | None:
        """The plan to make now, if one is due and the map position is known."""
        if not self._want_plan or self.goal is None or vel is None or not vel.map_converged:
            return None
        if not (math.isfinite(vel.map_x_m) and math.isfinite(vel.map_y_m)):
            return None
        self._want_plan = False
        job = PlanJob((vel.map_x_m, vel.map_y_m), self.goal, self._block)
        self._block = None
        return job

    def plan(self, job: PlanJob, stamp: float) -> list[tuple[str, Message]]:
        """Make the plan (the heavy step: a worker thread may run it); the messages to
        publish."""
        if job.block_m is not None:
            self.planner.block(job.block_m)
        try:
            path = self.planner.plan(job.start, job.goal)
        except PlanError as exc:
            if job.goal == self.goal:
                self.follower, self._unreachable = None, exc.reason
            return []
        if job.goal != self.goal:  # the goal changed while planning
            return []
        self.follower = PathFollower(path, self.cfg.decel_mps2, self.cfg.goal_tolerance_m)
        pts = path.corners_m.astype(np.float32)
        pts.setflags(write=False)
        msg = NavPath(stamp=stamp, seq=self._path_seq, goal_x_m=job.goal[0],
                      goal_y_m=job.goal[1], points_m=pts, length_m=path.length_m)
        self._path_seq += 1
        return [("nav.path", msg)]

    def step(self, now: float, vel: Velocity | None) -> NavSetpoint | None:
        """The reference now (None while there is no goal, or no path and no verdict)."""
        goal = self.goal
        if goal is None:
            return None
        if self._unreachable:
            return self._msg(now, goal, "unreachable", reason=self._unreachable)
        f = self.follower
        if f is None or vel is None or not math.isfinite(vel.map_x_m):
            return None
        ref = f.step(vel.map_x_m, vel.map_y_m, self._stoppable(vel, f))
        if ref.reached:
            self.goal, self.follower = None, None
            return self._msg(now, goal, "reached", x_m=goal[0], y_m=goal[1])
        if (vel.map_converged and math.hypot(ref.x_m - vel.map_x_m, ref.y_m - vel.map_y_m)
                > self.cfg.replan_off_path_m):  # far off the path: plan again from here
            self.follower, self._want_plan = None, True
            return None
        return self._msg(now, goal, "following", x_m=ref.x_m, y_m=ref.y_m,
                         vx_mps=ref.vx_mps, vy_mps=ref.vy_mps,
                         speed_limit_mps=ref.speed_mps, remaining_m=ref.remaining_m)

    def check_scan(self, scan: PlanarScan, vel: Velocity | None) -> bool:
        """Check a planar scan against the path ahead; True if it blocks it (a replan is then
        due, around the points that blocked it)."""
        f = self.follower
        if f is None or vel is None or not math.isfinite(vel.map_x_m) or scan.points_m.size == 0:
            return False
        c, s = math.cos(vel.map_yaw_rad), math.sin(vel.map_yaw_rad)
        p = scan.points_m
        pts = np.stack([vel.map_x_m + c * p[:, 0] - s * p[:, 1],
                        vel.map_y_m + s * p[:, 0] + c * p[:, 1]], axis=1)
        self._scan_m = pts
        ahead = f.ahead(self.cfg.lookahead_m)
        if len(ahead) == 0:
            return False
        d2 = ((pts[:, None, :] - ahead[None, :, :]) ** 2).sum(axis=2).min(axis=1)
        # what the map already explains (a door's jambs seen from slightly off) is not new
        near = (d2 < self.planner.inflation_m ** 2) & (
            self.planner.clearance_at(pts) > self.cfg.map_tolerance_m)
        if int(near.sum()) < self.cfg.blocked_points:
            return False
        self._block, self._want_plan, self.follower = pts[near], True, None
        return True

    def _stoppable(self, vel: Velocity, f: PathFollower) -> float:
        """Collision prevention (after PX4's): the speed from which the vehicle can still stop
        ``safety_distance_m`` before the nearest scan point ahead in the band it sweeps along
        the path's direction (within ±:data:`CONE_RAD` and laterally closer than the
        vehicle's radius: what the disc would hit flying on), ``√(2·a·(d − radius −
        safety))`` with ``d`` the distance along the direction (inf without a scan). Keeping
        clear of what is beside the path is the planner's inflation: walls at the
        inflation's distance (a door's jambs, a corridor's narrow places), seen a few cm off,
        must not stop the vehicle."""
        pts = self._scan_m
        ahead = f.ahead(0.5)
        if pts is None or len(pts) == 0 or len(ahead) < 2:
            return math.inf
        hx, hy = ahead[-1] - ahead[0]
        n = math.hypot(hx, hy)
        if n == 0.0:
            return math.inf
        rel = pts - (vel.map_x_m, vel.map_y_m)
        dist = np.hypot(rel[:, 0], rel[:, 1])
        along = (rel[:, 0] * hx + rel[:, 1] * hy) / n
        cross = np.abs(rel[:, 0] * hy - rel[:, 1] * hx) / n
        band = ((along > dist * math.cos(CONE_RAD))
                & (cross < self.cfg.vehicle_radius_m))
        if not band.any():
            return math.inf
        free = float(along[band].min()) - self.cfg.vehicle_radius_m - self.cfg.safety_distance_m
        return math.sqrt(2.0 * self.cfg.decel_mps2 * max(0.0, free))

    def _msg(self, now: float, goal: tuple[float, float], state: str,
             **kw: float | str) -> NavSetpoint:
        m = NavSetpoint(stamp=now, seq=self._seq, goal_x_m=goal[0], goal_y_m=goal[1],
                        state=state, **kw)  # type: ignore[arg-type]  # fields by name
        self._seq += 1
        return m
