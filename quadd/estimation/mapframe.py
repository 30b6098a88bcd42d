"""The map pose carried to now: T_map←odom from each pose and the odometry it came from.

A map pose (on-board MCL or the ground peer's) is behind by its own latency; it names the
odometry it was computed from (``Pose.odom_seq``), which gives the transform
T_map←odom = pose ∘ odometry⁻¹ at that instant; applied to a newer odom-frame state (the
velocity filter's at now) it gives the map position, yaw and velocity now. Pure code.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Protocol

from quadd.estimation.transforms import wrap_angle
from quadd.msg.state import Odometry, Pose

#: Odometry messages remembered to pair a map pose with the odometry it was computed from
#: (≈ 3 s at 10 Hz: longer than the ground peer's round trip).
ODOM_RING = 32
#: A pose whose odometry is no longer remembered is paired with the nearest one by stamp if it
#: is this close [s] (half a scan period at 10 Hz).
PAIR_TOLERANCE_S = 0.05


class OdomState(Protocol):
    """An odom-frame state at ``stamp``: position [m], yaw [rad], velocity [m/s]."""

    @property
    def stamp(self) -> float: ...
    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def yaw_rad(self) -> float: ...
    @property
    def vx_mps(self) -> float: ...
    @property
    def vy_mps(self) -> float: ...


@dataclass(frozen=True, slots=True)
class MapState:
    """The map pose carried to the filter's stamp: position [m], yaw [rad], velocity [m/s] in
    the map frame; ``pose_stamp`` and ``converged`` of the pose it came from."""

    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    pose_stamp: float
    converged: bool


#: T_map←odom: (x [m], y [m], yaw [rad], cos yaw, sin yaw, pose stamp [s], pose converged).
MapFrame = tuple[float, float, float, float, float, float, bool]


class MapExtrapolator:
    """T_map←odom from each pose and the odometry it was computed from (see the module
    docstring)."""

    def __init__(self) -> None:
        self._odom: collections.deque[Odometry] = collections.deque(maxlen=ODOM_RING)
        self._t: tuple[float, float, float] | None = None  # T_map←odom as (x, y, yaw)
        self._frame: MapFrame | None = None  # the same with its cosine, sine and pose
        self._pose: Pose | None = None
        self.unpaired = 0  # poses whose odometry was not found

    def add_odometry(self, odom: Odometry) -> None:
        self._odom.append(odom)

    def add_pose(self, pose: Pose) -> None:
        """Take a new map pose; one that cannot be paired with an odometry is counted."""
        if not (math.isfinite(pose.x_m) and math.isfinite(pose.y_m)
                and math.isfinite(pose.yaw_rad)):
            return
        od = self._pair(pose)
        if od is None:
            self.unpaired += 1
            return
        dyaw = wrap_angle(pose.yaw_rad - od.yaw_rad)
        c, s = math.cos(dyaw), math.sin(dyaw)
        self._t = (pose.x_m - (c * od.x_m - s * od.y_m), pose.y_m - (s * od.x_m + c * od.y_m),
                   dyaw)
        self._pose = pose
        self._frame = (*self._t, c, s, pose.stamp, pose.converged)

    def frame(self) -> MapFrame | None:
        """T_map←odom of the last paired pose (None before one) as (x [m], y [m], yaw [rad],
        cos yaw, sin yaw, the pose's stamp [s], converged): for a caller that maps every
        sample itself, in floats, as :meth:`at` does."""
        return self._frame

    def at(self, est: OdomState) -> MapState | None:
        """The map state at ``est.stamp`` (None before the first paired pose)."""
        if self._frame is None:
            return None
        tx, ty, dyaw, c, s, pose_stamp, converged = self._frame
        return MapState(
            x_m=tx + c * est.x_m - s * est.y_m, y_m=ty + s * est.x_m + c * est.y_m,
            yaw_rad=wrap_angle(est.yaw_rad + dyaw),
            vx_mps=c * est.vx_mps - s * est.vy_mps, vy_mps=s * est.vx_mps + c * est.vy_mps,
            pose_stamp=pose_stamp, converged=converged)

    def _pair(self, pose: Pose) -> Odometry | None:
        for od in reversed(self._odom):
            if od.seq == pose.odom_seq:
                return od
        best = min(self._odom, key=lambda o: abs(o.stamp - pose.stamp), default=None)
        if best is not None and abs(best.stamp - pose.stamp) <= PAIR_TOLERANCE_S:
            return best
        return None
