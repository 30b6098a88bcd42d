"""ROS 1 and ROS 2 bags as the input of `quadd odom` and `quadd map build`: a shared CARMEN
log written to bags with `rosbags` (here, in the test) gives the CARMEN log's trajectory, byte
for byte: every reader yields a scan as a sensor_msgs/LaserScan carries it."""

from __future__ import annotations

import gzip
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the ros extra is not installed")

from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from quadd.cli import main
from quadd.datasets.carmen import CarmenScan, LogFormatError, read_scans
from quadd.datasets.rosbag import interpolate_poses, read_bag
from quadd.gridmap import load_map
from tests.conftest import data_file

N_SCANS = 300
LOG = "fr079/freiburg-079-corrected.log.gz"


def _head(path: Path, n: int = N_SCANS) -> Path:
    """The shared log's own lines up to its ``n``-th FLASER, as a plain CARMEN log."""
    with gzip.open(data_file(LOG), "rt", encoding="ascii") as f, open(path, "w") as g:
        k = 0
        for line in f:
            g.write(line)
            k += line.startswith("FLASER")
            if k == n:
                break
    return path


def _geometry(s: CarmenScan) -> tuple[float, float]:
    """(angle_min, angle_increment) of a scan as a LaserScan holds them (float32)."""
    a = s.angles_rad
    return float(np.float32(a[0])), float(np.float32((a[-1] - a[0]) / max(len(a) - 1, 1)))


def write_bag(scans: list[CarmenScan], path: Path, ros1: bool,
              ranges: list[np.ndarray] | None = None) -> None:
    """/scan (sensor_msgs/LaserScan) and /pose (geometry_msgs/PoseStamped) of ``scans``."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    t = store.types
    writer = Writer1(path) if ros1 else Writer2(path, version=8)
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    with writer:
        scan_c = writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        pose_c = writer.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=store)
        for i, s in enumerate(scans):
            ns = round(Fraction(s.stamp_s) * 10**9)
            stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            kw = {"seq": i} if ros1 else {}
            header = t["std_msgs/msg/Header"](stamp=stamp, frame_id="laser", **kw)
            amin, inc = _geometry(s)
            r = s.ranges_m if ranges is None else ranges[i]
            msg = t["sensor_msgs/msg/LaserScan"](
                header=header, angle_min=amin, angle_max=amin + inc * (len(r) - 1),
                angle_increment=inc, time_increment=0.0, scan_time=0.0, range_min=0.0,
                range_max=s.max_range_m, ranges=np.asarray(r, dtype=np.float32),
                intensities=np.zeros(0, np.float32))
            writer.write(scan_c, ns, ser(msg, "sensor_msgs/msg/LaserScan"))
            assert s.pose is not None
            x, y, th = s.pose
            body = t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2),
                                                              w=math.cos(th / 2)))
            pose = t["geometry_msgs/msg/PoseStamped"](header=header, pose=body)
            writer.write(pose_c, ns, ser(pose, "geometry_msgs/msg/PoseStamped"))


def _odom(log: Path, tmp: Path, name: str, *extra: str) -> str:
    out = tmp / f"{name}.tum"
    assert main(["odom", str(log), "--out", str(out), *extra]) == 0
    return out.read_bytes().decode("ascii")


def test_carmen_log_as_ros1_and_ros2_bags_gives_the_same_odometry(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    head = _head(tmp_path / "fr079_head.log")
    scans = list(read_scans(head))
    bag_scans = list(read_bag(_bag(scans, tmp_path / "fr079_ros2", ros1=False)))
    for a, b in zip(scans, bag_scans, strict=True):  # the same input, bit for bit
        # no echo: CARMEN's 81.91 m above the log's max range, the bag's 0 (outside range_max)
        np.testing.assert_array_equal(_echoes(a), _echoes(b))
        np.testing.assert_array_equal(a.angles_rad, b.angles_rad)
        assert (a.stamp_s, a.max_range_m) == (b.stamp_s, b.max_range_m)
    write_bag(scans, tmp_path / "fr079.bag", ros1=True)
    capsys.readouterr()
    carmen = _odom(head, tmp_path, "carmen")
    carmen_rpe = capsys.readouterr().out.splitlines()[1:]
    assert len(carmen.splitlines()) == N_SCANS and len(carmen_rpe) == 2
    for bag in ("fr079_ros2", "fr079.bag"):
        traj = _odom(tmp_path / bag, tmp_path, bag, "--poses-topic", "/pose")
        rpe = capsys.readouterr().out.splitlines()[1:]
        assert traj == carmen, f"{bag}: not the CARMEN log's trajectory"
        assert rpe == carmen_rpe, rpe


def _echoes(s: CarmenScan) -> np.ndarray:
    return np.where(s.ranges_m < s.max_range_m, s.ranges_m, 0.0)


def _bag(scans: list[CarmenScan], path: Path, ros1: bool) -> Path:
    write_bag(scans, path, ros1)
    return path


def test_map_build_from_a_bag_with_poses(tmp_path: Path) -> None:
    carmen = _head(tmp_path / "c.log", 60)
    write_bag(list(read_scans(carmen)), tmp_path / "b", ros1=False)
    assert main(["map", "build", str(carmen), "--out", str(tmp_path / "c.yaml")]) == 0
    assert main(["map", "build", str(tmp_path / "b"), "--poses-topic", "/pose",
                 "--out", str(tmp_path / "b.yaml")]) == 0
    assert main(["map", "build", str(tmp_path / "b"), "--out", str(tmp_path / "n.yaml")]) == 1
    mc, mb = load_map(tmp_path / "c.yaml"), load_map(tmp_path / "b.yaml")
    assert mc.shape == mb.shape and mc.origin == pytest.approx(mb.origin)
    # the yaw went through a quaternion: a few cells on the edges may differ
    assert np.mean(mc.occupancy == mb.occupancy) > 0.999


def test_beam_geometry_and_no_echo_come_from_the_message(tmp_path: Path) -> None:
    ranges = [np.array([np.inf, 0.01, 2.0, np.nan, 9.0])]
    scan = CarmenScan(12.5, ranges[0], np.array([-0.2, -0.1, 0.0, 0.1, 0.2]), (1.0, 2.0, 0.5),
                      4.5, 1)
    write_bag([scan], tmp_path / "g", ros1=False, ranges=ranges)
    (got,) = list(read_bag(tmp_path / "g", poses_topic="/pose"))
    amin, inc = _geometry(scan)
    np.testing.assert_array_equal(got.angles_rad, amin + np.arange(5) * inc)
    # +inf (no return), NaN and 9 m > range_max are no echo (0); 0.01 ≥ range_min stays
    np.testing.assert_array_equal(got.ranges_m, [0.0, np.float32(0.01), 2.0, 0.0, 0.0])
    assert got.max_range_m == 4.5 and got.stamp_s == 12.5
    assert got.pose == pytest.approx((1.0, 2.0, 0.5))
    with pytest.raises(LogFormatError, match="no topic '/laser'"):
        list(read_bag(tmp_path / "g", topic="/laser"))
    with pytest.raises(LogFormatError, match="not sensor_msgs/LaserScan"):
        list(read_bag(tmp_path / "g", topic="/pose"))


def test_pose_interpolation() -> None:
    t = np.array([0.0, 1.0, 2.0])
    p = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 2.0, 0.0]])
    assert interpolate_poses(t, p, 1.0) == (1.0, 2.0, -3.0)
    got = interpolate_poses(t, p, 0.5)
    assert got is not None
    x, y, th = got
    assert (x, y) == (0.5, 1.0)
    assert th == pytest.approx(math.pi, abs=1e-9) or th == pytest.approx(-math.pi, abs=1e-9)
    assert interpolate_poses(t, p, -0.1) is None and interpolate_poses(t, p, 2.1) is None
