"""The map pose carried to now: T_map←odom from each pose and the odometry it came from.

A map pose (on-board MCL or the ground peer's) is behind by its own latency; it names the
odometry it was computed from (``Pose.odom_seq``), which gives the transform
T_map←odom = pose ∘ odometry⁻¹ at that instant; applied to a newer odom-frame state (the
velocity filter's at now) it gives the map position, yaw and velocity now. Pure code.
"""

from __future__ import annotations

import collections
import math

from quadd.estimation.transforms import wrap_angle
from quadd.msg.state import Odometry, Pose

#: Odometry messages remembered to pair a map pose with the odometry it was computed from
#: (≈ 3 s at 10 Hz: longer than the ground peer's round trip).
ODOM_RING = 32
#: A pose whose odometry is no longer remembered is paired with the nearest one by stamp if it
#: is this close [s] (half a scan period at 10 Hz).
PAIR_TOLERANCE_S = 0.05


#: A state carried into the map frame: (x [m], y [m], yaw [rad], vx [m/s], vy [m/s]) in the
#: map frame, then the stamp [s] and ``converged`` of the pose it came from.
MapState = tuple[float, float, float, float, float, float, bool]


class MapExtrapolator:
    """T_map←odom from each pose and the odometry it was computed from (see the module
    docstring)."""

    def __init__(self) -> None:
        self._odom: collections.deque[Odometry] = collections.deque(maxlen=ODOM_RING)
        #: T_map←odom of the last paired pose: (x [m], y [m], yaw [rad], cos yaw, sin yaw, the
        #: pose's stamp [s], converged)
        self._frame: tuple[float, float, float, float, float, float, bool] | None = None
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
        self._frame = (pose.x_m - (c * od.x_m - s * od.y_m), pose.y_m - (s * od.x_m + c * od.y_m),
                       dyaw, c, s, pose.stamp, pose.converged)

    def carry(self, x_m: float, y_m: float, yaw_rad: float, vx_mps: float,
              vy_mps: float) -> MapState | None:
        """The odom-frame state (position [m], yaw [rad], velocity [m/s]) in the map frame by
        the last paired pose's T_map←odom, with that pose's stamp and ``converged`` (None
        before the first paired pose). In floats: it runs for every IMU sample."""
        fr = self._frame
        if fr is None:
            return None
        tx, ty, dyaw, c, s, pose_stamp, converged = fr
        return (tx + c * x_m - s * y_m, ty + s * x_m + c * y_m, wrap_angle(yaw_rad + dyaw),
                c * vx_mps - s * vy_mps, s * vx_mps + c * vy_mps, pose_stamp, converged)

    def _pair(self, pose: Pose) -> Odometry | None:
        for od in reversed(self._odom):
            if od.seq == pose.odom_seq:
                return od
        best = min(self._odom, key=lambda o: abs(o.stamp - pose.stamp), default=None)
        if best is not None and abs(best.stamp - pose.stamp) <= PAIR_TOLERANCE_S:
            return best
        return None
