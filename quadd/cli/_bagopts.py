"""The ROS bag options of the offline laser-log commands (``odom``, ``localize``, ``map``)."""

from __future__ import annotations

import argparse


def add_bag_options(p: argparse.ArgumentParser) -> None:
    """``--topic`` and ``--poses-topic``, for a ROS 1 or ROS 2 bag as the LOG."""
    p.add_argument("--topic", default=None, metavar="TOPIC",
                   help="ROS bag: the sensor_msgs/LaserScan topic (default: the only one)")
    p.add_argument("--poses-topic", default=None, metavar="TOPIC",
                   help="ROS bag: reference poses (PoseStamped, PoseWithCovarianceStamped or "
                   "Odometry), interpolated to the scans")
