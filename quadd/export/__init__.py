"""Flight logs for robotics tools: MCAP for Foxglove, ROS 1 and ROS 2 bags.

The ground-side extras: ``pip install 'quadd[foxglove]'`` (MCAP, live view) and
``'quadd[ros]'`` (bags). :mod:`quadd.export.frames` is the transform tree both share;
:mod:`quadd.export.fxg` the Foxglove channels; :mod:`quadd.export.ros` the ROS messages.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from quadd.gridmap import GridMap, load_map


def flight_map(config_table: Mapping[str, Any] | None, override: str | None = None) -> GridMap:
    """The map a flight localized in: ``override``, else the log configuration's
    ``estimation.mcl.map_yaml``, else its ``sim.map_yaml``, else the bundled map.

    Raises:
        quadd.gridmap.MapError: the map cannot be read.
    """
    table = config_table or {}
    mcl = ((table.get("estimation") or {}).get("mcl") or {}).get("map_yaml") or ""
    sim = (table.get("sim") or {}).get("map_yaml") or ""
    return load_map(override or mcl or sim or None)
