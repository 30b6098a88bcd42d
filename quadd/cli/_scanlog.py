"""Reading a laser log for the offline commands (`quadd odom`, `quadd localize`)."""

from __future__ import annotations

import sys

from quadd.datasets.carmen import CarmenScan, LogFormatError, read_any


def read_log_scans(prog: str, path: str, fmt: str, limit: int, minimum: int
                   ) -> list[CarmenScan] | None:
    """The first ``limit`` scans (0: all) of the log at ``path``, or None after printing why
    on stderr (unreadable, malformed, or fewer than ``minimum`` scans)."""
    try:
        scans = list(read_any(path, fmt))
    except (OSError, LogFormatError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
    if limit > 0:
        scans = scans[:limit]
    if len(scans) < minimum:
        print(f"{prog}: {path}: fewer than {minimum} scans", file=sys.stderr)
        return None
    return scans
