"""Configuration of the simulator: ``[sim]`` (used by `quadd sim` only)."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import param


@dataclass(frozen=True)
class SimConfig:
    """World and vehicle of the simulator."""

    map_yaml: str = param("", doc="ROS map_server YAML of the world; empty = bundled Yujin map")
    seed: int = param(0, doc="random seed of the world, sensors and scenario", ge=0)
    speed: float = param(1.0, doc="simulated time per real time", gt=0, le=50)
    laser_model: str = param("URG-04LX", doc="emulated Hokuyo", choices=("URG-04LX", "UTM-30LX"))
