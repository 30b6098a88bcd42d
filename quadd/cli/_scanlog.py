"""Reading a laser log for the offline commands (`quadd odom`, `quadd localize`)."""

from __future__ import annotations

import sys

from quadd.datasets.carmen import CarmenScan, LogFormatError, SkippedLines
from quadd.datasets.rosbag import guess_format, read_laser_log


def read_log_scans(prog: str, path: str, fmt: str | None, limit: int, minimum: int,
                   topic: str | None = None, poses_topic: str | None = None
                   ) -> list[CarmenScan] | None:
    """The first ``limit`` scans (0: all) of the log at ``path``, or None after printing why
    on stderr (unreadable, a malformed bag, or fewer than ``minimum`` scans). A text log is
    read leniently: its bad lines are skipped and a cut ``.gz`` is read up to the cut, and one
    warning line on stderr says so (:func:`warn_skipped`). ``fmt`` None: from the file name;
    ``topic``, ``poses_topic``: a ROS bag's laser and reference-pose topics."""
    why = bag_option_error(path, fmt, topic, poses_topic)
    if why is not None:
        print(f"{prog}: {why}", file=sys.stderr)
        return None
    skipped = SkippedLines()
    try:
        scans = list(read_laser_log(path, fmt, topic, poses_topic, skipped))
        warn_skipped(prog, path, skipped)
    except LogFormatError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
    except OSError as exc:
        print(f"{prog}: {os_error(path, exc)}", file=sys.stderr)
        return None
    if limit > 0:
        scans = scans[:limit]
    if len(scans) < minimum:
        read = ("; a CARMEN log's FLASER and ROBOTLASER1 lines are read, other lines skipped"
                if (fmt or guess_format(path)) == "carmen" else "")
        print(f"{prog}: {path}: {len(scans)} laser scans, need at least {minimum}{read}",
              file=sys.stderr)
        return None
    return scans


def warn_skipped(prog: str, path: str, skipped: SkippedLines) -> None:
    """One warning line on stderr when a lenient read of ``path`` passed something over."""
    if skipped:
        print(f"{prog}: warning: {skipped.summary(path)}", file=sys.stderr)


def os_error(path: str, exc: OSError) -> str:
    """``FILE: reason`` of an OSError met reading ``path`` (the file it names, if any)."""
    return f"{exc.filename or path}: {exc.strerror or exc}"


def bag_option_error(path: str, fmt: str | None, topic: str | None,
                     poses_topic: str | None) -> str | None:
    """Why ``--topic`` / ``--poses-topic`` do not apply to the log at ``path`` (it is not a ROS
    bag: the options would be ignored), or None."""
    given = [o for o, v in (("--topic", topic), ("--poses-topic", poses_topic)) if v is not None]
    kind = fmt or guess_format(path)
    if given and kind != "rosbag":
        verb = "applies" if len(given) == 1 else "apply"
        return (f"{path}: {' and '.join(given)} {verb} to ROS bags only; this is read as a "
                f"{kind} log")
    return None
