"""The transform tree of a flight, REP 105 style: ``map → odom → base_link → laser``.

Frames:

* ``map``: the grid map's frame (``state.pose``, ``mcl.particles``, ``sim.truth``).
* ``odom``: scan matching's origin (``state.odometry``).
* ``base_link``: the vehicle's body at the IMU origin (x forward, y left, z up), at the
  odometry's planar pose, the altitude filter's height and the IMU's roll and pitch.
* ``laser``: the Hokuyo, fixed to ``base_link`` by ``estimation.projection.imu_to_laser``.
* ``base_link_truth``: the simulator's true body pose in ``map`` (simulated flights only).

The odometry tracks the level laser frame, so ``odom → base_link`` takes its (x, y, yaw) as
the body's: exact for a laser mounted above the IMU without a yaw offset (the default
calibration, ``imu_to_laser = (0, 0, 0.05, 0, 0, 0)``), off by the mount's lever arm otherwise.
``map → odom`` is the estimate composed with the inverse of the odometry pose it was computed
from (``Pose.odom_seq``), so the chain map → odom → base_link puts the body at the estimate.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from quadd.estimation.transforms import quaternion_zyx, se2_between, se2_compose
from quadd.msg.base import Message
from quadd.msg.sensors import ImuSample
from quadd.msg.sim import SimTruth
from quadd.msg.state import Height, Odometry, Pose

MAP, ODOM, BASE, LASER, TRUTH = "map", "odom", "base_link", "laser", "base_link_truth"
#: Odometry messages kept to find the one a ``state.pose`` names (10 Hz: several seconds).
ODOM_HISTORY = 128
#: The default calibration of ``estimation.projection.imu_to_laser`` (x, y, z, r, p, y).
DEFAULT_MOUNT = (0.0, 0.0, 0.05, 0.0, 0.0, 0.0)


def quat_zyx(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of Z-Y-X Euler angles [rad] (R = Rz(yaw) · Ry(pitch) · Rx(roll)): the
    ROS / Foxglove component order of :func:`~quadd.estimation.transforms.quaternion_zyx`."""
    w, x, y, z = quaternion_zyx(roll, pitch, yaw)
    return x, y, z, w


@dataclass(frozen=True, slots=True)
class Transform:
    """Pose of frame ``child`` in frame ``parent`` at ``stamp`` [s].

    Attributes:
        translation: (x, y, z) [m] of the child's origin in the parent frame.
        rotation: (qx, qy, qz, qw), the child's orientation in the parent frame.
    """

    stamp: float
    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


def laser_mount(config_table: Mapping[str, Any] | None, stamp: float = 0.0) -> Transform:
    """The static ``base_link → laser`` transform from a configuration table (the flight
    log's ``_config`` record), or the default calibration when the table has none."""
    proj = ((config_table or {}).get("estimation") or {}).get("projection") or {}
    return mount_transform(proj.get("imu_to_laser", DEFAULT_MOUNT), stamp)


def mount_transform(imu_to_laser: Sequence[float], stamp: float = 0.0) -> Transform:
    """``base_link → laser`` from T_IMU←laser as (x, y, z, roll, pitch, yaw) [m, rad]."""
    x, y, z, roll, pitch, yaw = (float(v) for v in imu_to_laser)
    return Transform(stamp, BASE, LASER, (x, y, z), quat_zyx(roll, pitch, yaw))


def planar(stamp: float, parent: str, child: str, pose: tuple[float, float, float],
           z: float = 0.0, roll: float = 0.0, pitch: float = 0.0) -> Transform:
    """A transform from a planar pose (x, y, yaw) plus height and attitude."""
    x, y, yaw = pose
    return Transform(stamp, parent, child, (x, y, z), quat_zyx(roll, pitch, yaw))


class FrameTree:
    """Follows a flight's messages in bus order and returns the transforms they define.

    :meth:`update` returns ``odom → base_link`` on every ``state.odometry``, ``map → odom`` on
    every ``state.pose`` whose odometry it has seen, ``map → base_link_truth`` on every
    ``sim.truth``; ``state.height`` and ``imu.sample`` only set the height and attitude used.
    """

    def __init__(self) -> None:
        self._odom: collections.OrderedDict[int, tuple[float, float, float]] = \
            collections.OrderedDict()
        self._height = 0.0
        self._roll = self._pitch = 0.0

    def update(self, topic: str, msg: Message) -> list[Transform]:
        if topic == "state.height" and isinstance(msg, Height):
            if math.isfinite(msg.z_m):
                self._height = msg.z_m
        elif topic == "imu.sample" and isinstance(msg, ImuSample):
            self._roll, self._pitch = msg.roll_rad, msg.pitch_rad
        elif topic == "state.odometry" and isinstance(msg, Odometry):
            pose = (msg.x_m, msg.y_m, msg.yaw_rad)
            self._odom[msg.seq] = pose
            while len(self._odom) > ODOM_HISTORY:
                self._odom.popitem(last=False)
            return [planar(msg.stamp, ODOM, BASE, pose, self._height, self._roll, self._pitch)]
        elif topic == "state.pose" and isinstance(msg, Pose):
            odom = self._odom.get(msg.odom_seq)
            if odom is None and self._odom:
                odom = next(reversed(self._odom.values()))  # no seq named: the newest
            if odom is not None:
                est = (msg.x_m, msg.y_m, msg.yaw_rad)
                return [planar(msg.stamp, MAP, ODOM,
                               se2_compose(est, se2_between(odom, (0.0, 0.0, 0.0))))]
        elif topic == "sim.truth" and isinstance(msg, SimTruth):
            return [Transform(msg.stamp, MAP, TRUTH, (msg.x_m, msg.y_m, msg.z_m),
                              quat_zyx(msg.roll_rad, msg.pitch_rad, msg.yaw_rad))]
        return []


def stamp_ns(stamp_s: float) -> int:
    """A stamp [s] as integer nanoseconds (negative stamps clamp to 0)."""
    return max(0, round(stamp_s * 1e9))
