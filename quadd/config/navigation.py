"""Configuration of goal navigation: ``[navigation]`` (planner, path follower, scan checks)."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import param


@dataclass(frozen=True)
class NavigationConfig:
    """Goals → paths on the localization map → references for position control."""

    enabled: bool = param(True, doc="plan and follow paths to go-to goals (the map is "
                          "estimation.mcl.map_yaml's)")
    rate_hz: float = param(20.0, unit="Hz", doc="path-following rate", gt=0, le=100)
    vehicle_radius_m: float = param(0.25, unit="m", doc="the vehicle's radius (rotor tips)",
                                    gt=0, le=2)
    margin_m: float = param(0.10, unit="m", doc="clearance kept beyond the radius: the "
                            "planner's inflation is radius + margin", ge=0, le=2)
    preferred_clearance_m: float = param(0.75, unit="m", doc="clearance from which on the "
                                         "path has no wall cost and the full speed", gt=0,
                                         le=5)
    wall_cost: float = param(2.0, doc="extra path cost near walls (0: shortest path only)",
                             ge=0, le=50)
    max_speed_mps: float = param(0.4, unit="m/s", doc="speed along the path in the open",
                                 gt=0, le=3)
    min_speed_mps: float = param(0.15, unit="m/s", doc="speed in the narrowest passages",
                                 gt=0, le=3)
    decel_mps2: float = param(0.3, unit="m/s²", doc="deceleration towards the goal", gt=0,
                              le=5)
    goal_tolerance_m: float = param(0.08, unit="m", doc="a goal closer than this is reached",
                                    gt=0, le=2)
    safety_distance_m: float = param(0.3, unit="m", doc="collision prevention: the speed "
                                     "towards what the scan sees ahead is what can still stop "
                                     "this far from it (beyond the radius)", ge=0, le=5)
    blocked_points: int = param(3, doc="scan points within the inflation of the path ahead "
                                "that make it blocked (replan around them)", ge=1)
    map_tolerance_m: float = param(0.15, unit="m", doc="scan points this close to the map's "
                                   "obstacles (or cells already blocked) are the map's, never "
                                   "a new blockage (localization and range error)", ge=0,
                                   le=1)
    replan_off_path_m: float = param(0.5, unit="m", doc="the vehicle this far from its path "
                                     "(the map pose corrected, a gust) plans again from where "
                                     "it is", gt=0, le=20)
    lookahead_m: float = param(2.0, unit="m", doc="path length ahead checked against the scan",
                               gt=0, le=20)
