"""ROS 1 and ROS 2 bags as the input of `quadd odom` and `quadd map build`: a shared CARMEN
log written to bags with `rosbags` (here, in the test) gives the CARMEN log's trajectory."""

from __future__ import annotations

import gzip
import math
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

N_SCANS = 100
LOG = "fr079/freiburg-079-corrected.log.gz"


def _scans(n: int = N_SCANS) -> list[CarmenScan]:
    out = []
    for s in read_scans(data_file(LOG)):
        out.append(s)
        if len(out) == n:
            break
    return out


def _geometry(s: CarmenScan) -> tuple[float, float]:
    """(angle_min, angle_increment) of a scan as a LaserScan holds them (float32)."""
    a = s.angles_rad
    return float(np.float32(a[0])), float(np.float32((a[-1] - a[0]) / (len(a) - 1)))


def write_bag(scans: list[CarmenScan], path: Path, ros1: bool, ranges=None) -> None:
    """/scan (sensor_msgs/LaserScan) and /pose (geometry_msgs/PoseStamped) of ``scans``."""
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
    t = store.types
    writer = Writer1(path) if ros1 else Writer2(path, version=8)
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    with writer:
        scan_c = writer.add_connection("/scan", "sensor_msgs/msg/LaserScan", typestore=store)
        pose_c = writer.add_connection("/pose", "geometry_msgs/msg/PoseStamped", typestore=store)
        for i, s in enumerate(scans):
            ns = round(s.stamp_s * 1e9)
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
            x, y, th = s.pose
            body = t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(th / 2),
                                                              w=math.cos(th / 2)))
            pose = t["geometry_msgs/msg/PoseStamped"](header=header, pose=body)
            writer.write(pose_c, ns, ser(pose, "geometry_msgs/msg/PoseStamped"))


def write_robotlaser(scans: list[CarmenScan], path: Path) -> None:
    """The scans as CARMEN ROBOTLASER1 lines at a LaserScan's precision (float32 ranges and
    geometry, nanosecond stamps), every number printed exactly."""
    with open(path, "w", encoding="ascii") as f:
        for s in scans:
            amin, inc = _geometry(s)
            n = len(s.ranges_m)
            ranges = " ".join(repr(float(v)) for v in s.ranges_m.astype(np.float32))
            maxr = repr(float(np.float32(s.max_range_m)))
            ns = round(s.stamp_s * 1e9)
            stamp = repr(float(ns // 10**9) + float(ns % 10**9) * 1e-9)
            x, y, th = s.pose
            f.write(f"ROBOTLASER1 0 {amin!r} {inc * (n - 1)!r} {inc!r} {maxr} 0.01 0 {n} "
                    f"{ranges} 0 {x!r} {y!r} {th!r} {x!r} {y!r} {th!r} 0 0 0 0 0 {stamp} "
                    f"host {stamp}\n")


def _odom(log: Path, tmp: Path, name: str, *extra: str) -> tuple[str, str]:
    out = tmp / f"{name}.tum"
    assert main(["odom", str(log), "--out", str(out), *extra]) == 0
    return out.read_text(), name


def test_carmen_log_as_ros1_and_ros2_bags_gives_the_same_odometry(tmp_path, capsys):
    scans = _scans()
    write_bag(scans, tmp_path / "fr079_ros2", ros1=False)
    write_bag(scans, tmp_path / "fr079.bag", ros1=True)
    write_robotlaser(scans, tmp_path / "fr079_f32.log")
    capsys.readouterr()
    carmen, _ = _odom(tmp_path / "fr079_f32.log", tmp_path, "carmen")
    carmen_rpe = capsys.readouterr().out.splitlines()[1:]
    for bag in ("fr079_ros2", "fr079.bag"):
        traj, _ = _odom(tmp_path / bag, tmp_path, bag, "--poses-topic", "/pose")
        rpe = capsys.readouterr().out.splitlines()[1:]
        assert traj == carmen, f"{bag}: not the CARMEN log's trajectory"
        assert rpe == carmen_rpe and len(rpe) == 2, rpe
    assert len(carmen.splitlines()) == N_SCANS

    # against the shared log at full float64 precision: float32 ranges and beam angles move
    # the trajectory by millimetres, and the drift figures by a few hundredths of a percent
    head = tmp_path / "fr079_head.log"
    with gzip.open(data_file(LOG), "rt", encoding="ascii") as f, open(head, "w") as g:
        n = 0
        for line in f:  # the shared log's own lines, up to its N-th scan
            g.write(line)
            n += line.startswith("FLASER")
            if n == N_SCANS:
                break
    orig, _ = _odom(head, tmp_path, "orig")
    orig_rpe = capsys.readouterr().out.splitlines()[1:]
    assert _numbers(orig_rpe) == pytest.approx(_numbers(carmen_rpe), rel=0.01)
    a, b = (np.array([[float(v) for v in line.split()[1:3]] for line in t.splitlines()])
            for t in (orig, carmen))
    assert np.abs(a - b).max() < 0.02


def _numbers(lines: list[str]) -> list[float]:
    """The numbers of `quadd odom`'s RPE lines."""
    return [float(w) for line in lines for w in line.replace("(s)", "").split()
            if w.replace(".", "").isdigit()]


def test_map_build_from_a_bag_with_poses(tmp_path):
    scans = _scans(60)
    write_bag(scans, tmp_path / "b", ros1=False)
    carmen = tmp_path / "c.log"
    write_robotlaser(scans, carmen)
    assert main(["map", "build", str(carmen), "--out", str(tmp_path / "c.yaml")]) == 0
    assert main(["map", "build", str(tmp_path / "b"), "--poses-topic", "/pose",
                 "--out", str(tmp_path / "b.yaml")]) == 0
    assert main(["map", "build", str(tmp_path / "b"), "--out", str(tmp_path / "n.yaml")]) == 1
    mc, mb = load_map(tmp_path / "c.yaml"), load_map(tmp_path / "b.yaml")
    assert mc.shape == mb.shape and mc.origin == pytest.approx(mb.origin)
    # the yaw went through a quaternion: a few cells on the edges may differ
    assert np.mean(mc.occupancy == mb.occupancy) > 0.999


def test_beam_geometry_and_no_echo_come_from_the_message(tmp_path):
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


def test_pose_interpolation():
    t = np.array([0.0, 1.0, 2.0])
    p = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [2.0, 2.0, 0.0]])
    assert interpolate_poses(t, p, 1.0) == (1.0, 2.0, -3.0)
    x, y, th = interpolate_poses(t, p, 0.5)
    assert (x, y) == (0.5, 1.0)
    assert th == pytest.approx(math.pi, abs=1e-9) or th == pytest.approx(-math.pi, abs=1e-9)
    assert interpolate_poses(t, p, -0.1) is None and interpolate_poses(t, p, 2.1) is None
