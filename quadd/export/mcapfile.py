"""``quadd log export FLIGHT --format mcap``: a flight log as an MCAP file for Foxglove.

The file is written by ``foxglove-sdk``'s MCAP writer through the channels of
:mod:`quadd.export.fxg`; each message's log time is its stamp. A layout for Foxglove
(:func:`quadd.export.layout.write_layout`) can be written beside it.
"""

from __future__ import annotations

import os
from pathlib import Path

import foxglove

from quadd.export.frames import laser_mount
from quadd.export.fxg import FoxgloveChannels
from quadd.gridmap import GridMap
from quadd.link.flightlog import ReadStats, read_config, read_messages


def export_mcap(log_path: str | os.PathLike[str], out: str | os.PathLike[str], grid: GridMap | None,
                stats: ReadStats | None = None) -> dict[str, int]:
    """Write the flight log at ``log_path`` to the MCAP file ``out`` (replaced if it exists).

    Returns:
        messages written per channel.

    Raises:
        OSError: the log cannot be read or the file cannot be written.
        quadd.link.flightlog.FlightLogError: the log has no configuration record.
    """
    config = read_config(log_path)
    ctx = foxglove.Context()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    writer = foxglove.open_mcap(Path(out), allow_overwrite=True, context=ctx)
    try:
        channels = FoxgloveChannels(ctx, grid, laser_mount(config))
        for topic, msg in read_messages(log_path, stats):
            channels.publish(topic, msg)
    finally:
        writer.close()
    return channels.counts
