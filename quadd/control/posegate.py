"""Whether the map pose may steer position control: the filter's state, not one scan's fit.

MCL reports a pose as ``converged`` only while its scan is explained (most beams end near a
mapped wall). A person walking in front of the laser, a door swung open, a box: unmapped
things make that claim drop although the filter's particles stay where they were. Such a
drop is no reason to hand a hovering vehicle back to the pilot; a pose that is really lost
is. Pure code. Each tick, with the latest ``state.pose`` and ``state.velocity``:

* ``lost`` (nick/roll back to the pilot on this tick) — no pose, or one older than
  ``max_pose_age_s``; its best cluster's σ_xy above ``lost_std_xy_m`` or σ_yaw above
  ``lost_std_yaw_rad``; no converged pose since the last loss; a claim withdrawn for longer
  than ``unconfirmed_max_s``; or, while withdrawn, the map pose no longer agrees with the
  odometry carried from the last converged one (T_map←odom moved by more than
  ``unconfirmed_jump_m`` at the vehicle, or its yaw by more than ``lost_std_yaw_rad``): the
  filter has jumped elsewhere.
* ``unconfirmed`` — the claim is withdrawn, but the pose is fresh, tight and consistent with
  the odometry, within ``unconfirmed_max_s`` of the last converged pose: position control
  steers on it as before (a go-to flies on past what hid the map, no new plan is made).
* ``ok`` — a fresh converged pose within the σ limits.
"""

from __future__ import annotations

import math

import numpy as np

from quadd.config.control import PositionControlConfig
from quadd.msg.state import Pose, Velocity

OK, UNCONFIRMED, LOST = "ok", "unconfirmed", "lost"


def pose_sigmas(pose: Pose) -> tuple[float, float]:
    """(σ_xy, σ_yaw) of a pose's covariance [m, rad]: the larger of the x and y deviations."""
    cov = np.asarray(pose.covariance, dtype=np.float64).reshape(3, 3)
    return (math.sqrt(max(0.0, float(cov[0, 0]), float(cov[1, 1]))),
            math.sqrt(max(0.0, float(cov[2, 2]))))


def _map_from_odom(v: Velocity) -> tuple[float, float, float]:
    """T_map←odom (x, y, yaw) from a velocity estimate's odom and map poses."""
    dyaw = v.map_yaw_rad - v.yaw_rad
    c, s = math.cos(dyaw), math.sin(dyaw)
    return v.map_x_m - (c * v.x_m - s * v.y_m), v.map_y_m - (s * v.x_m + c * v.y_m), dyaw


class PoseGate:
    """The engagement test of position control (see the module docstring).

    Args:
        cfg: the ``[control.position]`` section.
    """

    def __init__(self, cfg: PositionControlConfig) -> None:
        self.cfg = cfg
        self._confirmed: float | None = None  # stamp of the last converged pose
        # the velocity at it whose T_map←odom is the frame (taken when a withdrawn claim
        # needs it, not every tick)
        self._frame_vel: Velocity | None = None
        self._sig_pose: Pose | None = None  # the pose whose pose_sigmas are _sigmas
        self._sigmas = (math.inf, math.inf)

    def check(self, now: float, pose: Pose | None, vel: Velocity | None) -> str:
        """:data:`OK`, :data:`UNCONFIRMED` or :data:`LOST` for this tick."""
        state = self._state(now, pose, vel)
        if state == LOST:
            self._confirmed = self._frame_vel = None  # a loss needs a converged pose to end
        return state

    def _state(self, now: float, pose: Pose | None, vel: Velocity | None) -> str:
        cfg = self.cfg
        if pose is None or not 0.0 <= now - pose.stamp <= cfg.max_pose_age_s:
            return LOST
        if pose is not self._sig_pose:  # once per pose, not per tick
            self._sig_pose, self._sigmas = pose, pose_sigmas(pose)
        s_xy, s_yaw = self._sigmas
        if not (s_xy <= cfg.lost_std_xy_m and s_yaw <= cfg.lost_std_yaw_rad):
            return LOST
        usable = vel is not None and all(map(math.isfinite, (
            vel.map_x_m, vel.map_y_m, vel.map_yaw_rad, vel.x_m, vel.y_m, vel.yaw_rad)))
        if pose.converged:
            self._confirmed = pose.stamp
            if usable and vel is not None and vel.map_converged:
                self._frame_vel = vel
            return OK
        if (self._confirmed is None or self._frame_vel is None or not usable
                or pose.stamp - self._confirmed > cfg.unconfirmed_max_s):
            return LOST
        assert vel is not None
        frame = _map_from_odom(self._frame_vel)
        return UNCONFIRMED if self._agrees(vel, frame) else LOST

    def _agrees(self, vel: Velocity, frame: tuple[float, float, float]) -> bool:
        """The map pose now agrees with the odometry carried from the last converged pose."""
        tx, ty, dyaw = frame
        c, s = math.cos(dyaw), math.sin(dyaw)
        dx = vel.map_x_m - (tx + c * vel.x_m - s * vel.y_m)
        dy = vel.map_y_m - (ty + s * vel.x_m + c * vel.y_m)
        dpsi = math.remainder(vel.map_yaw_rad - vel.yaw_rad - dyaw, math.tau)
        return (math.hypot(dx, dy) <= self.cfg.unconfirmed_jump_m
                and abs(dpsi) <= self.cfg.lost_std_yaw_rad)
