"""Following a planned path: the reference point and feed-forward velocity for position
control (pure).

At each call the vehicle's position is projected on the path (searched forward from the last
projection, so a path that passes near itself is not short-cut); the reference is that
projection and the feed-forward velocity is the path's tangent times the allowed speed —
position control then corrects the cross-track error while the feed-forward carries the
vehicle along (PX4's velocity feed-forward along a path). The allowed speed is the smallest of
the path's limit there (narrow places), what can still stop at the goal with
``decel_mps2`` (``√(2·a·d)``), and a limit the caller passes (collision prevention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quadd.navigation.planner import Path

#: The projection searches this far [m] ahead of the last one (a few control periods of
#: travel, well below the length of any loop a path could make).
SEARCH_AHEAD_M = 1.0


@dataclass(frozen=True, slots=True)
class Reference:
    """The follower's output: reference point ``x_m``, ``y_m`` [m], feed-forward ``vx_mps``,
    ``vy_mps`` [m/s], ``speed_mps`` allowed, ``remaining_m`` to the goal, ``reached``."""

    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    speed_mps: float
    remaining_m: float
    reached: bool


class PathFollower:
    """Follows one :class:`~quadd.navigation.planner.Path`.

    Args:
        path: the path.
        decel_mps2: deceleration allowed towards the goal [m/s²].
        goal_tolerance_m: the goal is reached within this distance [m].
    """

    def __init__(self, path: Path, decel_mps2: float, goal_tolerance_m: float) -> None:
        self.path = path
        self.decel = decel_mps2
        self.tol = goal_tolerance_m
        pts = path.points_m
        seg = np.diff(pts, axis=0)
        self._len = np.hypot(seg[:, 0], seg[:, 1])
        self._s = np.concatenate([[0.0], np.cumsum(self._len)])  # arc length at each point
        self._i = 0  # the segment of the last projection

    def step(self, x_m: float, y_m: float, speed_cap_mps: float = math.inf) -> Reference:
        """The reference for the vehicle at (``x_m``, ``y_m``) [m]."""
        pts, s_total = self.path.points_m, float(self._s[-1])
        goal = pts[-1]
        to_goal = math.hypot(goal[0] - x_m, goal[1] - y_m)
        if len(pts) < 2 or s_total <= 0.0:
            return Reference(float(goal[0]), float(goal[1]), 0.0, 0.0, 0.0, to_goal,
                             to_goal <= self.tol)
        i, t, ref = self._project(np.array([x_m, y_m]))
        s_here = float(self._s[i] + t * self._len[i])
        remaining = max(0.0, s_total - s_here)
        limit = float(min(self.path.speed_mps[i], self.path.speed_mps[i + 1]))
        speed = max(0.0, min(limit, math.sqrt(2.0 * self.decel * remaining), speed_cap_mps))
        d = pts[i + 1] - pts[i]
        n = float(np.hypot(*d))
        tx, ty = (d[0] / n, d[1] / n) if n > 0 else (0.0, 0.0)
        reached = to_goal <= self.tol
        return Reference(float(ref[0]), float(ref[1]), speed * tx, speed * ty, speed,
                         remaining, reached)

    def ahead(self, length_m: float) -> np.ndarray:
        """(M, 2) the path's points from the last projection to ``length_m`` [m] ahead."""
        s0 = self._s[self._i]
        hi = int(np.searchsorted(self._s, s0 + length_m, side="right"))
        return self.path.points_m[self._i:max(self._i + 1, hi)]

    def _project(self, p: np.ndarray) -> tuple[int, float, np.ndarray]:
        """(segment, fraction along it, point) of the projection of ``p``, searched from the
        last projection to :data:`SEARCH_AHEAD_M` ahead of it."""
        pts = self.path.points_m
        s0 = self._s[self._i]
        hi = int(np.searchsorted(self._s, s0 + SEARCH_AHEAD_M, side="right"))
        lo, hi = self._i, max(self._i + 1, min(len(pts) - 1, hi))
        a, b = pts[lo:hi], pts[lo + 1:hi + 1]
        d = b - a
        ll = np.maximum((d ** 2).sum(axis=1), 1e-12)
        t = np.clip(((p - a) * d).sum(axis=1) / ll, 0.0, 1.0)
        proj = a + d * t[:, None]
        k = int(np.argmin(((proj - p) ** 2).sum(axis=1)))
        self._i = lo + k
        return self._i, float(t[k]), proj[k]
