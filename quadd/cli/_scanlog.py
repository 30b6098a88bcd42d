"""Reading a laser log for the offline commands (`quadd odom`, `quadd localize`)."""

from __future__ import annotations

import sys

from quadd.datasets.carmen import CarmenScan, LogFormatError
from quadd.datasets.rosbag import read_laser_log


def read_log_scans(prog: str, path: str, fmt: str | None, limit: int, minimum: int,
                   topic: str | None = None, poses_topic: str | None = None
                   ) -> list[CarmenScan] | None:
    """The first ``limit`` scans (0: all) of the log at ``path``, or None after printing why
    on stderr (unreadable, malformed, or fewer than ``minimum`` scans). ``fmt`` None: from the
    file name; ``topic``, ``poses_topic``: a ROS bag's laser and reference-pose topics."""
    try:
        scans = list(read_laser_log(path, fmt, topic, poses_topic))
    except (OSError, LogFormatError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
    if limit > 0:
        scans = scans[:limit]
    if len(scans) < minimum:
        print(f"{prog}: {path}: fewer than {minimum} scans", file=sys.stderr)
        return None
    return scans
