"""ROS 1 and ROS 2 bags as laser logs (the ``ros`` extra: ``rosbags``).

A bag is read with ``rosbags``' ``AnyReader``: a ROS 1 ``.bag`` file, or a ROS 2 bag
directory (``metadata.yaml`` with sqlite3 or MCAP storage) or its ``.db3``/``.mcap`` file.
The scans are the ``sensor_msgs/LaserScan`` messages of one topic, and their beam geometry is
the message's own: beam ``i`` at ``angle_min + i · angle_increment``, ranges outside
``[range_min, range_max]`` or not finite (REP 117: ±inf, NaN) become 0, "no echo".
``max_range_m`` is ``range_max``; the stamp is the header's, ``sec · 10⁹ + nanosec``
nanoseconds in seconds. This is how the CARMEN and BreezySLAM readers yield their scans too
(float32 ranges and geometry, :func:`quadd.datasets.carmen.beam_angles`, nanosecond stamps), so
a CARMEN log written to a bag reads back as the same scans, bit for bit.

Reference poses, where the bag has them (``--poses-topic``: ``geometry_msgs/PoseStamped``,
``PoseWithCovarianceStamped`` or ``nav_msgs/Odometry``), are interpolated to each scan's
stamp (linear in x, y, shortest way in yaw); a scan outside the poses' time span has none.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from quadd.datasets.carmen import (
    CarmenScan,
    LogFormatError,
    SkippedLines,
    beam_angles,
    stamp_s_of_ns,
)
from quadd.estimation.transforms import yaw_of_quaternion

SCAN_TYPE = "sensor_msgs/msg/LaserScan"
POSE_TYPES = frozenset({"geometry_msgs/msg/PoseStamped",
                        "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry"})
#: File names that are bags (a directory with ``metadata.yaml`` is a ROS 2 bag too).
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` looks like a ROS bag (by name, or a directory with metadata.yaml)."""
    p = Path(path)
    return p.suffix in BAG_SUFFIXES or (p.is_dir() and (p / "metadata.yaml").exists())


def _bag_root(path: Path) -> Path:
    """A ROS 2 bag's directory for a ``.db3``/``.mcap`` file inside one; else ``path``."""
    if path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").exists():
        return path.parent
    return path


def _stamp(header: Any) -> float:
    return stamp_s_of_ns(int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec))


def _yaw(q: Any) -> float:
    return yaw_of_quaternion(q.x, q.y, q.z, q.w)


def _planar_pose(msg: Any) -> tuple[float, float, float]:
    """(x, y, yaw) of a PoseStamped / PoseWithCovarianceStamped / Odometry."""
    pose = msg.pose
    while hasattr(pose, "pose"):  # PoseWithCovariance, Odometry.pose
        pose = pose.pose
    return float(pose.position.x), float(pose.position.y), _yaw(pose.orientation)


def _pick(connections: list[Any], topic: str | None, kinds: frozenset[str], what: str,
          path: Path) -> Any:
    matching = [c for c in connections if c.msgtype in kinds]
    if topic is not None:
        named = [c for c in connections if c.topic == topic]
        if not named:
            raise LogFormatError(f"{path}: no topic {topic!r} (topics: "
                                 f"{', '.join(sorted({c.topic for c in connections}))})")
        if named[0].msgtype not in kinds:
            raise LogFormatError(f"{path}: {topic} is {named[0].msgtype}, not {what}")
        return named
    topics = sorted({c.topic for c in matching})
    if len(topics) != 1:
        raise LogFormatError(f"{path}: {len(topics)} {what} topics ({', '.join(topics)}); "
                             "name one with --topic")
    return [c for c in matching if c.topic == topics[0]]


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, t: float
                      ) -> tuple[float, float, float] | None:
    """The pose at ``t`` from (N,) sorted ``stamps`` and (N, 3) ``poses``; None outside."""
    if len(stamps) == 0 or t < stamps[0] or t > stamps[-1]:
        return None
    k = int(np.searchsorted(stamps, t, side="left"))
    if stamps[k] == t:
        x, y, th = poses[k]
        return float(x), float(y), float(th)
    a, b = poses[k - 1], poses[k]
    w = (t - stamps[k - 1]) / (stamps[k] - stamps[k - 1])
    dth = (b[2] - a[2] + math.pi) % (2 * math.pi) - math.pi
    return (float(a[0] + w * (b[0] - a[0])), float(a[1] + w * (b[1] - a[1])),
            float((a[2] + w * dth + math.pi) % (2 * math.pi) - math.pi))


def _scan(msg: Any, pose: tuple[float, float, float] | None, index: int) -> CarmenScan:
    r = np.asarray(msg.ranges, dtype=np.float64)
    angles = beam_angles(float(msg.angle_min), float(msg.angle_increment), len(r))
    lo, hi = float(msg.range_min), float(msg.range_max)
    ranges = np.where(np.isfinite(r) & (r >= lo) & (r <= hi), r, 0.0)
    return CarmenScan(_stamp(msg.header), ranges, angles, pose, hi, index)


def read_bag(path: str | Path, topic: str | None = None, poses_topic: str | None = None
             ) -> Iterator[CarmenScan]:
    """The laser scans of the bag at ``path`` in the bag's time order (``line`` = the scan's
    index), with reference poses from ``poses_topic`` when given.

    Raises:
        LogFormatError: not a readable bag, no such topic, the wrong message type, or
            several laser topics and none named.
        OSError: the bag cannot be read.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    try:
        reader = AnyReader([_bag_root(p)], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except AnyReaderError as exc:
        raise LogFormatError(f"{p}: not a readable ROS bag: {exc}") from None
    try:
        conns = list(reader.connections)
        scans = _pick(conns, topic, frozenset({SCAN_TYPE}), "sensor_msgs/LaserScan", p)
        ref_t, ref_p = np.empty(0), np.empty((0, 3))
        if poses_topic is not None:
            pconns = _pick(conns, poses_topic, POSE_TYPES, "pose", p)
            pmsgs: list[Any] = [reader.deserialize(raw, c.msgtype)
                                for c, _, raw in reader.messages(connections=pconns)]
            pairs = sorted((_stamp(m.header), _planar_pose(m)) for m in pmsgs)
            ref_t = np.array([t for t, _ in pairs])
            ref_p = np.array([q for _, q in pairs]).reshape(-1, 3)
        for i, (c, _, raw) in enumerate(reader.messages(connections=scans)):
            msg: Any = reader.deserialize(raw, c.msgtype)
            pose = interpolate_poses(ref_t, ref_p, _stamp(msg.header)) \
                if poses_topic is not None else None
            yield _scan(msg, pose, i)
    finally:
        reader.close()


def guess_format(path: str | Path) -> str:
    """``rosbag`` for a bag (:func:`is_bag`), ``breezyslam`` for ``.dat``, else ``carmen``."""
    if is_bag(path):
        return "rosbag"
    return "breezyslam" if str(path).endswith(".dat") else "carmen"


def read_laser_log(path: str | Path, fmt: str | None = None, topic: str | None = None,
                   poses_topic: str | None = None,
                   skipped: SkippedLines | None = None) -> Iterator[CarmenScan]:
    """The scans of a laser log of format ``fmt`` (``carmen``, ``breezyslam``, ``rosbag``;
    None: :func:`guess_format`); ``topic`` and ``poses_topic`` apply to bags; ``skipped``
    makes a text log's read lenient (:func:`quadd.datasets.carmen.read_scans`; a bag's
    messages are checked by its reader).

    Raises:
        LogFormatError: unreadable content, or a bag without the ``ros`` extra installed.
        OSError: the file cannot be read.
    """
    fmt = fmt or guess_format(path)
    if fmt != "rosbag":
        from quadd.datasets.carmen import read_any

        return read_any(path, fmt, skipped)
    try:
        import rosbags  # noqa: F401 - only to say what is missing
    except ImportError:
        raise LogFormatError(f"{path}: reading ROS bags needs the ros extra: "
                             "pip install 'quadd[ros]'") from None
    return read_bag(path, topic, poses_topic)
