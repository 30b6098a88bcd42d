"""Collision prevention against the pilot: push back when he drifts towards what the scan sees.

Pure code. While the pilot flies nick and roll himself, the program may still add its part
(within the mixer's ±20 %): for every live planar scan point the speed towards it that can
still stop ``safety_m`` short of it with deceleration ``decel_mps2`` is
``v_ok = √(2·a·max(0, d − radius − safety))``; where the vehicle's closing speed on a point
exceeds it, the program asks for a deceleration ``gain · (v_close − v_ok)`` away from the
point (the worst point alone: a corridor's two walls do not cancel). The result is in stick
units of the heading frame, like the position controller's (nick forward, roll right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class PushBack:
    """The push-back of one tick.

    Attributes:
        nick, roll: the offsets [stick units], 0 when nothing is approached too fast.
        excess_mps: how much faster than ``v_ok`` the vehicle closes on the worst point [m/s].
        distance_m: that point's distance from the vehicle's edge [m] (inf if none).
    """

    nick: float
    roll: float
    excess_mps: float
    distance_m: float


NONE = PushBack(0.0, 0.0, 0.0, math.inf)


class ScanMargins:
    """What the push-back needs of one scan that does not depend on the velocity: the unit
    vectors to its live points, their distances from the vehicle's edge and the closing
    speed ``v_ok`` each still allows. The control loop ticks several times per scan, so it
    builds this once per scan and :meth:`pushback` is then one product and an argmax.

    The three arrays are built when first needed (:meth:`pushback` at a speed above the
    smallest ``v_ok``): a hovering vehicle needs only the nearest live point, and ``v_ok``
    grows with the distance, so the smallest ``v_ok`` is the nearest point's (the same
    float: every step of ``v_ok`` is a correctly rounded, non-decreasing function of it).

    Args:
        points_m: (N, 2) planar scan points in the heading frame (x forward, y left) [m],
            relative to the vehicle.
        radius_m: the vehicle's radius [m]; safety_m: the distance to stop short by [m].
        decel_mps2: the deceleration the stop may use [m/s²].
    """

    __slots__ = ("_arrays", "_decel", "_ok", "_p", "_r", "_radius", "_safety", "min_edge_m",
                 "slowest_ok_mps")

    def __init__(self, points_m: np.ndarray, radius_m: float, safety_m: float,
                 decel_mps2: float) -> None:
        p = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
        r = np.hypot(p[:, 0], p[:, 1])
        ok = np.isfinite(r) & (r > 1e-6)
        self._p, self._ok, self._r = p, ok, r[ok]
        self._radius, self._safety, self._decel = radius_m, safety_m, decel_mps2
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        live = len(self._r) > 0
        # (the ufunc's reduce: ndarray.min and np.argmax go through numpy's Python wrappers)
        self.min_edge_m = float(np.minimum.reduce(self._r)) - radius_m if live else math.inf
        # no closing speed exceeds the vehicle's speed: below the smallest v_ok, nothing can
        # be approached too fast (the margin covers the rounding of the unit vectors)
        self.slowest_ok_mps = (math.sqrt(2.0 * decel_mps2 * max(0.0, self.min_edge_m - safety_m))
                               - 1e-9 if live else math.inf)

    @property
    def u(self) -> np.ndarray:
        """(M, 2) unit vectors to the live points."""
        return self._built()[0]

    @property
    def edge_m(self) -> np.ndarray:
        """(M,) the live points' distances from the vehicle's edge [m]."""
        return self._built()[1]

    @property
    def v_ok_mps(self) -> np.ndarray:
        """(M,) the closing speed each live point still allows [m/s]."""
        return self._built()[2]

    def _built(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._arrays is None:
            r = self._r
            edge = r - self._radius
            self._arrays = (self._p[self._ok] / r[:, None], edge,
                            np.sqrt(2.0 * self._decel * np.maximum(0.0, edge - self._safety)))
        return self._arrays

    def pushback(self, v_fwd_mps: float, v_left_mps: float, gain_per_s: float,
                 accel_per_stick: float, limit: float) -> PushBack:
        """The push-back at the velocity (v_fwd_mps, v_left_mps) [m/s] (heading frame); the
        other arguments as :func:`pushback`'s."""
        if not len(self._r):
            return NONE
        if math.hypot(v_fwd_mps, v_left_mps) < self.slowest_ok_mps:
            return PushBack(0.0, 0.0, 0.0, self.min_edge_m)
        u, edge_m, v_ok_mps = self._built()
        excess = u @ np.array([v_fwd_mps, v_left_mps]) - v_ok_mps
        k = int(excess.argmax())
        worst = float(excess[k])
        if worst <= 0.0:
            return PushBack(0.0, 0.0, 0.0, self.min_edge_m)
        a = gain_per_s * worst
        ux, uy = u[k].tolist()
        a_fwd, a_left = -a * ux, -a * uy
        nick, roll = a_fwd / accel_per_stick, -a_left / accel_per_stick
        big = max(abs(nick), abs(roll))
        if big > limit:
            nick, roll = nick * limit / big, roll * limit / big
        return PushBack(nick, roll, worst, float(edge_m[k]))


def pushback(points_m: np.ndarray, v_fwd_mps: float, v_left_mps: float, radius_m: float,
             safety_m: float, decel_mps2: float, gain_per_s: float, accel_per_stick: float,
             limit: float) -> PushBack:
    """The push-back against closing on the scan's points (:class:`ScanMargins` of one scan).

    Args:
        points_m: (N, 2) planar scan points in the heading frame (x forward, y left) [m],
            relative to the vehicle.
        v_fwd_mps, v_left_mps: the vehicle's velocity in the same frame [m/s].
        radius_m: the vehicle's radius [m]; safety_m: the distance to stop short by [m].
        decel_mps2: the deceleration the stop may use [m/s²].
        gain_per_s: deceleration asked per m/s of excess closing speed [1/s].
        accel_per_stick: horizontal acceleration of a full stick [m/s²] (tilt at full stick).
        limit: largest offset per axis [stick units] (the mixer's bound applies anyway).
    """
    return ScanMargins(points_m, radius_m, safety_m, decel_mps2).pushback(
        v_fwd_mps, v_left_mps, gain_per_s, accel_per_stick, limit)
