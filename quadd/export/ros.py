"""``quadd log export FLIGHT --format rosbag2|rosbag1``: a flight log as a ROS bag (``rosbags``).

Standard messages, REP 103 units (m, rad, s) and REP 105 frames (:mod:`quadd.export.frames`),
so ``ros2 bag play`` (or ``rosbag play``) feeds RViz or Nav2 unchanged:

| topic | type | from |
| --- | --- | --- |
| ``/scan`` | ``sensor_msgs/LaserScan`` (frame ``laser``; no echo = NaN) | ``laser.scan`` |
| ``/imu`` | ``sensor_msgs/Imu`` (frame ``base_link``) | ``imu.sample`` |
| ``/odom`` | ``nav_msgs/Odometry`` (``odom`` → ``base_link``) | ``state.odometry`` |
| ``/amcl_pose`` | ``geometry_msgs/PoseWithCovarianceStamped`` (frame ``map``) | ``state.pose`` |
| ``/particlecloud`` | ``geometry_msgs/PoseArray`` (frame ``map``) | ``mcl.particles`` |
| ``/ground_truth`` | ``nav_msgs/Odometry`` (``map`` → ``base_link_truth``) | ``sim.truth`` |
| ``/map`` | ``nav_msgs/OccupancyGrid``, once at the start (latched) | the map |
| ``/tf``, ``/tf_static`` | ``tf2_msgs/TFMessage`` | the transform tree |

Header stamps and bag times are the message stamps. ``/odom`` carries the planar pose (z = 0;
the height is in the tf tree) and, as twist, the last scan-matching increment over the time
since the previous odometry, with the matcher's increment covariance scaled to it; the pose
covariance is not estimated and left zero. ``sensor_msgs/Imu`` covariances are zero
("unknown").
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as QTime
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from quadd.export.frames import (
    BASE,
    LASER,
    MAP,
    ODOM,
    TRUTH,
    FrameTree,
    Transform,
    laser_mount,
    quat_zyx,
    stamp_ns,
)
from quadd.gridmap import GridMap
from quadd.link.flightlog import ReadStats, read_config, read_messages
from quadd.msg.base import Message
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.sim import SimTruth
from quadd.msg.state import Odometry, Particles, Pose

#: ROS 1 Noetic's store has no tf2_msgs; its definition (the same as ROS 2's).
TF_MESSAGE_DEF = "geometry_msgs/TransformStamped[] transforms\n"
#: (topic, type) of every connection of a bag, in the order they are added.
TOPICS = (("/map", "nav_msgs/msg/OccupancyGrid"), ("/tf_static", "tf2_msgs/msg/TFMessage"),
          ("/tf", "tf2_msgs/msg/TFMessage"), ("/scan", "sensor_msgs/msg/LaserScan"),
          ("/imu", "sensor_msgs/msg/Imu"), ("/odom", "nav_msgs/msg/Odometry"),
          ("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped"),
          ("/particlecloud", "geometry_msgs/msg/PoseArray"),
          ("/ground_truth", "nav_msgs/msg/Odometry"))
LATCHED = frozenset({"/map", "/tf_static"})
_ZERO = QTime(0, 0)
#: What a latched topic is recorded with (map_server's and tf_static's QoS).
LATCHED_QOS = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE,
                  QosDurability.TRANSIENT_LOCAL, _ZERO, _ZERO, QosLiveliness.AUTOMATIC,
                  _ZERO, False)


def typestore(ros1: bool) -> Any:
    """The rosbags type store of the bag's ROS version (Noetic + tf2_msgs, or Jazzy)."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    if "tf2_msgs/msg/TFMessage" not in store.types:
        store.register(get_types_from_msg(TF_MESSAGE_DEF, "tf2_msgs/msg/TFMessage"))
    return store


class RosMessages:
    """Builds the ROS messages of a flight's bus messages (one type store's classes)."""

    def __init__(self, store: Any, ros1: bool) -> None:
        self.t = store.types
        self.ros1 = ros1
        self._seq: dict[str, int] = {}
        self._last_odom: float | None = None

    def header(self, stamp_s: float, frame: str) -> Any:
        ns = stamp_ns(stamp_s)
        time = self.t["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000,
                                                     nanosec=ns % 1_000_000_000)
        if self.ros1:
            seq = self._seq[frame] = self._seq.get(frame, -1) + 1
            return self.t["std_msgs/msg/Header"](seq=seq, stamp=time, frame_id=frame)
        return self.t["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    def pose(self, xyz: tuple[float, float, float], q: tuple[float, float, float, float]) -> Any:
        return self.t["geometry_msgs/msg/Pose"](
            position=self.t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
            orientation=self.quat(q))

    def quat(self, q: tuple[float, float, float, float]) -> Any:
        return self.t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])

    def vec(self, x: float, y: float, z: float) -> Any:
        return self.t["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def tf(self, transforms: list[Transform]) -> Any:
        return self.t["tf2_msgs/msg/TFMessage"](transforms=[
            self.t["geometry_msgs/msg/TransformStamped"](
                header=self.header(tr.stamp, tr.parent), child_frame_id=tr.child,
                transform=self.t["geometry_msgs/msg/Transform"](
                    translation=self.vec(*tr.translation), rotation=self.quat(tr.rotation)))
            for tr in transforms])

    def grid(self, grid: GridMap, stamp_s: float) -> Any:
        h, w = grid.shape
        ox, oy, oyaw = grid.origin
        ns = stamp_ns(stamp_s)
        info = self.t["nav_msgs/msg/MapMetaData"](
            map_load_time=self.t["builtin_interfaces/msg/Time"](
                sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
            resolution=grid.resolution_m, width=w, height=h,
            origin=self.pose((ox, oy, 0.0), quat_zyx(0.0, 0.0, oyaw)))
        return self.t["nav_msgs/msg/OccupancyGrid"](
            header=self.header(stamp_s, MAP), info=info,
            data=np.ascontiguousarray(grid.occupancy, dtype=np.int8).ravel())

    def scan(self, msg: LaserScan) -> Any:
        a = np.asarray(msg.angles_rad, dtype=np.float64)
        r = np.asarray(msg.ranges_m, dtype=np.float32)
        r = np.where((r > 0) & np.isfinite(r), r, np.float32(np.nan)).astype(np.float32)
        inc = float((a[-1] - a[0]) / (len(a) - 1)) if len(a) > 1 else 0.0
        inten = (np.zeros(0, np.float32) if msg.intensity is None
                 else np.asarray(msg.intensity, dtype=np.float32))
        return self.t["sensor_msgs/msg/LaserScan"](
            header=self.header(msg.stamp, LASER), angle_min=float(a[0]) if len(a) else 0.0,
            angle_max=float(a[-1]) if len(a) else 0.0, angle_increment=inc,
            # a rotating scanner: one step's share of the revolution's time
            time_increment=msg.scan_time_s * abs(inc) / (2 * math.pi),
            scan_time=msg.scan_time_s, range_min=msg.range_min_m, range_max=msg.range_max_m,
            ranges=r, intensities=inten)

    def imu(self, msg: ImuSample) -> Any:
        return self.t["sensor_msgs/msg/Imu"](
            header=self.header(msg.stamp, BASE),
            orientation=self.quat(quat_zyx(msg.roll_rad, msg.pitch_rad, msg.yaw_rad)),
            orientation_covariance=np.zeros(9), angular_velocity=self.vec(*msg.gyro_radps),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=self.vec(*msg.acc_mps2),
            linear_acceleration_covariance=np.zeros(9))

    def odometry(self, msg: Odometry) -> Any:
        dt = msg.stamp - self._last_odom if self._last_odom is not None else 0.0
        self._last_odom = msg.stamp
        k = 1.0 / dt if dt > 0 else 0.0
        twist_cov = np.zeros((6, 6))
        twist_cov[np.ix_((0, 1, 5), (0, 1, 5))] = np.asarray(msg.covariance) * k * k
        twist = self.t["geometry_msgs/msg/Twist"](linear=self.vec(msg.dx_m * k, msg.dy_m * k, 0.0),
                                                  angular=self.vec(0.0, 0.0, msg.dyaw_rad * k))
        return self._odometry(msg.stamp, ODOM, BASE, (msg.x_m, msg.y_m, 0.0),
                              quat_zyx(0.0, 0.0, msg.yaw_rad), twist, twist_cov)

    def truth(self, msg: SimTruth) -> Any:
        c, s = math.cos(msg.yaw_rad), math.sin(msg.yaw_rad)
        # ROS twists are in the child frame: the map-frame velocity rotated into the heading
        twist = self.t["geometry_msgs/msg/Twist"](
            linear=self.vec(c * msg.vx_mps + s * msg.vy_mps, -s * msg.vx_mps + c * msg.vy_mps,
                            msg.vz_mps), angular=self.vec(0.0, 0.0, 0.0))
        return self._odometry(msg.stamp, MAP, TRUTH, (msg.x_m, msg.y_m, msg.z_m),
                              quat_zyx(msg.roll_rad, msg.pitch_rad, msg.yaw_rad), twist,
                              np.zeros((6, 6)))

    def _odometry(self, stamp: float, frame: str, child: str, xyz: tuple[float, float, float],
                  q: tuple[float, float, float, float], twist: Any, twist_cov: np.ndarray) -> Any:
        return self.t["nav_msgs/msg/Odometry"](
            header=self.header(stamp, frame), child_frame_id=child,
            pose=self.t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self.pose(xyz, q), covariance=np.zeros(36)),
            twist=self.t["geometry_msgs/msg/TwistWithCovariance"](
                twist=twist, covariance=twist_cov.ravel()))

    def amcl_pose(self, msg: Pose) -> Any:
        cov = np.zeros((6, 6))
        cov[np.ix_((0, 1, 5), (0, 1, 5))] = np.asarray(msg.covariance)
        return self.t["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=self.header(msg.stamp, MAP),
            pose=self.t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self.pose((msg.x_m, msg.y_m, 0.0), quat_zyx(0.0, 0.0, msg.yaw_rad)),
                covariance=cov.ravel()))

    def particles(self, msg: Particles) -> Any:
        return self.t["geometry_msgs/msg/PoseArray"](
            header=self.header(msg.stamp, MAP),
            poses=[self.pose((float(x), float(y), 0.0), quat_zyx(0.0, 0.0, float(th)))
                   for x, y, th in np.asarray(msg.poses, dtype=np.float64)])


#: Bus topic → (bag topic, builder method of :class:`RosMessages`).
_BUILDERS = {"laser.scan": ("/scan", "scan"), "imu.sample": ("/imu", "imu"),
             "state.odometry": ("/odom", "odometry"), "state.pose": ("/amcl_pose", "amcl_pose"),
             "mcl.particles": ("/particlecloud", "particles"),
             "sim.truth": ("/ground_truth", "truth")}


def export_bag(log_path: str | os.PathLike[str], out: str | os.PathLike[str], grid: GridMap | None,
               ros1: bool, stats: ReadStats | None = None) -> dict[str, int]:
    """Write the flight log at ``log_path`` as a ROS 2 bag directory (``ros1=False``, sqlite3
    storage) or a ROS 1 ``.bag`` file at ``out``; returns the messages written per topic.

    Raises:
        FileExistsError: ``out`` exists (rosbags never overwrites a bag).
        OSError: the log cannot be read.
        quadd.link.flightlog.FlightLogError: the log has no configuration record.
    """
    config = read_config(log_path)
    store = typestore(ros1)
    build = RosMessages(store, ros1)
    frames = FrameTree()
    counts: dict[str, int] = {}
    if Path(out).exists():
        raise FileExistsError(f"{out} exists")
    writer = _open(out, ros1)
    conns: dict[str, Any] = {}
    with writer:
        for topic, kind in TOPICS:
            if topic == "/map" and grid is None:
                continue
            if ros1:
                conns[topic] = writer.add_connection(topic, kind, typestore=store,
                                                     latching=1 if topic in LATCHED else None)
            else:
                qos = (LATCHED_QOS,) if topic in LATCHED else ()
                conns[topic] = writer.add_connection(topic, kind, typestore=store,
                                                     offered_qos_profiles=qos)

        def put(topic: str, stamp: float, ros_msg: Any) -> None:
            kind = conns[topic].msgtype
            data = (store.serialize_ros1(ros_msg, kind) if ros1
                    else store.serialize_cdr(ros_msg, kind))
            writer.write(conns[topic], stamp_ns(stamp), data)
            counts[topic] = counts.get(topic, 0) + 1

        started = False
        for topic, msg in read_messages(log_path, stats):
            if not started:
                started = True
                if grid is not None:
                    put("/map", msg.stamp, build.grid(grid, msg.stamp))
                mount = laser_mount(config, msg.stamp)
                put("/tf_static", msg.stamp, build.tf([mount]))
            _write_one(topic, msg, build, frames, put)
    return counts


def _write_one(topic: str, msg: Message, build: RosMessages, frames: FrameTree, put: Any) -> None:
    target = _BUILDERS.get(topic)
    if target is not None:
        put(target[0], msg.stamp, getattr(build, target[1])(msg))
    tfs = frames.update(topic, msg)
    if tfs:
        put("/tf", msg.stamp, build.tf(tfs))


def _open(out: str | os.PathLike[str], ros1: bool) -> Any:
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        return Writer1(Path(out))
    from rosbags.rosbag2 import Writer as Writer2

    return Writer2(Path(out), version=8)
