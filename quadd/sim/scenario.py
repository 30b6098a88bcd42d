"""Scenario files: what the simulated flight does (TOML, validated like the configuration).

A scenario names its duration, the start pose in the map, what the pilot does (autonomy switch,
take-off, the gas stick he holds, waypoints he flies by sight), scenario events (pilot yaw
disturbances, a kidnap), objects that are not in the map, and optional overrides of the
daemon's configuration under ``[config.*]`` (e.g. ``[config.control.altitude] target_m = 1.0``).

Unknown keys and bad values raise :class:`ScenarioError` naming the file and the dotted key,
exactly as the configuration does; so do scenarios that validate key by key but could not fly
(:func:`check_runnable`: a map that does not load, a start or waypoint outside it, laser steps
the emulated model does not have, mirror beams beyond the scan), so every scenario that loads
also runs. The bundled scenarios live in ``quadd/sim/scenarios/``:
:func:`load_scenario` takes a bundled name (``paper``) or a path to a ``.toml`` file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from quadd.config import Config, from_table, parse_toml, requested_beams
from quadd.config.schema import ConfigError, build, param, require_order, section
from quadd.sim.world import Box, Cylinder, Obstacle, table

if TYPE_CHECKING:
    from quadd.drivers.scip2 import Geometry
    from quadd.gridmap import GridMap

#: Largest |coordinate| of anything placed in the map [m] (the map itself is checked too).
MAX_COORD_M = 10_000.0
#: Largest object extent [m] and height above the floor [m].
MAX_SIZE_M = 1_000.0
MAX_HEIGHT_M = 100.0


#: The scenario `quadd sim` runs without --scenario: the paper's §5 experiment.
DEFAULT_SCENARIO = "paper"

EVENT_KINDS = ("yaw_disturbance", "kidnap")
OBJECT_KINDS = ("box", "cylinder", "table", "person")


class ScenarioError(ConfigError):
    """A bad scenario file; ``key`` names the file and the dotted key."""


@dataclass(frozen=True)
class StartPose:
    x_m: float = param(0.0, unit="m", doc="start position in the map frame", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    y_m: float = param(0.0, unit="m", doc="start position in the map frame", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    yaw_deg: float = param(0.0, unit="deg", doc="start heading", ge=-180, le=180)


@dataclass(frozen=True)
class PilotSpec:
    """The human pilot, flying by sight (on the true state)."""

    autonomy_on_s: float = param(7.0, unit="s", doc="autonomy switch on at (in flight)", ge=0)
    autonomy_off_s: float = param(-1.0, unit="s", doc="autonomy switch off at; < 0 = never")
    takeoff_s: float = param(1.0, unit="s", doc="the pilot takes off (by hand) at", ge=0)
    takeoff_ramp_s: float = param(1.5, unit="s", doc="longest time to raise the gas stick",
                                  gt=0)
    gas_hold: float = param(0.6, doc="gas stick [0..1] held above hover (stock firmware: the "
                            "program can only reduce gas)", ge=0, le=1)
    manual_height_m: float = param(0.4, unit="m", doc="height the pilot holds by hand while the "
                                   "autonomy switch is off", gt=0)
    safety_height_m: float = param(1.6, unit="m", doc="above this the pilot takes the gas "
                                   "back and flies by hand until below manual_height_m + 0.2",
                                   gt=0)
    path_start_s: float = param(14.0, unit="s", doc="start flying the waypoints at", ge=0)
    cruise_mps: float = param(0.3, unit="m/s", doc="speed along the path", gt=0, le=2)
    position_gain_per_s: float = param(0.8, unit="1/s", doc="position → velocity gain", gt=0)
    velocity_gain_per_s: float = param(1.5, unit="1/s", doc="velocity → acceleration gain",
                                       gt=0)
    max_stick: float = param(0.4, doc="largest nick/roll stick [0..1] the pilot uses", gt=0,
                             le=1)
    reach_m: float = param(0.25, unit="m", doc="a waypoint closer than this is reached", gt=0)
    hands_off_s: float = param(-1.0, unit="s", doc="from then on the pilot leaves the nick "
                               "and roll sticks centred (the program holds position); < 0 = "
                               "never")


@dataclass(frozen=True)
class Waypoint:
    x_m: float = param(0.0, unit="m", doc="waypoint in the map frame", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    y_m: float = param(0.0, unit="m", doc="waypoint in the map frame", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    after_kidnap: bool = param(False, doc="flown only after a kidnap (from the new place)")


@dataclass(frozen=True)
class Event:
    """A scenario event at ``t_s``: a pilot yaw-stick pulse, or a kidnap (teleport)."""

    t_s: float = param(0.0, unit="s", doc="start time", ge=0)
    kind: str = param("yaw_disturbance", doc="event kind", choices=EVENT_KINDS)
    duration_s: float = param(1.0, unit="s", doc="yaw_disturbance: pulse length", gt=0)
    yaw_stick: float = param(0.5, doc="yaw_disturbance: pilot's yaw stick [-1..1]", ge=-1, le=1)
    x_m: float = param(0.0, unit="m", doc="kidnap: new position", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    y_m: float = param(0.0, unit="m", doc="kidnap: new position", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    yaw_deg: float = param(0.0, unit="deg", doc="kidnap: new heading", ge=-180, le=180)


@dataclass(frozen=True)
class Goal:
    """A go-to goal the scenario sends to the daemon (an authenticated ``control.setpoint``
    on its inbound port, mode ``goto``), in list order: the first at ``t_s``, each next one
    ``dwell_s`` after the previous was reached (or ``timeout_s`` after it was sent)."""

    x_m: float = param(0.0, unit="m", doc="goal in the map frame")
    y_m: float = param(0.0, unit="m", doc="goal in the map frame")
    t_s: float = param(0.0, unit="s", doc="sent no earlier than this", ge=0)
    dwell_s: float = param(3.0, unit="s", doc="held after reached before the next goal", ge=0)
    timeout_s: float = param(120.0, unit="s", doc="the next goal follows this long after "
                             "this one was sent, reached or not", gt=0)


@dataclass(frozen=True)
class ObjectSpec:
    """An object not in the map (boxes and tables axis-aligned, centred at x, y)."""

    kind: str = param("box", doc="object kind", choices=OBJECT_KINDS)
    x_m: float = param(0.0, unit="m", doc="centre in the map frame", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    y_m: float = param(0.0, unit="m", doc="centre in the map frame", ge=-MAX_COORD_M,
                      le=MAX_COORD_M)
    size_x_m: float = param(1.0, unit="m", doc="box/table extent along x", gt=0, le=MAX_SIZE_M)
    size_y_m: float = param(1.0, unit="m", doc="box/table extent along y", gt=0, le=MAX_SIZE_M)
    radius_m: float = param(0.25, unit="m", doc="cylinder/person radius", gt=0, le=MAX_SIZE_M)
    z_min_m: float = param(0.0, unit="m", doc="bottom above the floor", ge=0, le=MAX_HEIGHT_M)
    z_max_m: float = param(0.75, unit="m", doc="top above the floor (a person: height)", gt=0,
                           le=MAX_HEIGHT_M)

    def __post_init__(self) -> None:
        require_order(self, "z_min_m", "z_max_m", strict=True)
    name: str = param("", doc="label")
    walk_speed_mps: float = param(0.0, unit="m/s", doc="person: walking speed from (x, y) to "
                                  "(walk_to_x_m, walk_to_y_m); 0 = stands still", ge=0, le=3)
    walk_start_s: float = param(0.0, unit="s", doc="person: starts walking at", ge=0)
    walk_to_x_m: float = param(0.0, unit="m", doc="person: where the walk ends (map frame)")
    walk_to_y_m: float = param(0.0, unit="m", doc="person: where the walk ends (map frame)")
    walk_back_s: float = param(-1.0, unit="s", doc="person: walks back to (x, y) from this "
                               "time on; < 0 = stays at the walk's end")

    @property
    def walks(self) -> bool:
        return self.kind == "person" and self.walk_speed_mps > 0

    def centre_at(self, t_s: Any) -> tuple[Any, Any]:
        """Its centre [m] at time ``t_s`` [s] (a float or an array of times: arrays out): a
        walking person goes from (x, y) in a straight line at ``walk_speed_mps`` from
        ``walk_start_s`` on, stands at the walk's end, and from ``walk_back_s`` (if ≥ 0)
        walks back the same way and stands at (x, y)."""
        t = np.asarray(t_s, dtype=np.float64)
        if not self.walks:
            return np.full_like(t, self.x_m)[()], np.full_like(t, self.y_m)[()]
        dx, dy = self.walk_to_x_m - self.x_m, self.walk_to_y_m - self.y_m
        length = math.hypot(dx, dy)
        if length == 0:
            return np.full_like(t, self.x_m)[()], np.full_like(t, self.y_m)[()]
        f = np.clip((t - self.walk_start_s) * self.walk_speed_mps / length, 0.0, 1.0)
        if self.walk_back_s >= 0:
            back = np.clip((t - self.walk_back_s) * self.walk_speed_mps / length, 0.0, 1.0)
            f = np.where(t >= self.walk_back_s, np.minimum(f, 1.0 - back), f)
        return (self.x_m + f * dx)[()], (self.y_m + f * dy)[()]


@dataclass(frozen=True)
class Scenario:
    """One simulated flight."""

    name: str = param("", doc="scenario name")
    description: str = param("", doc="one line")
    duration_s: float = param(60.0, unit="s", doc="simulated duration", gt=0, le=3600)
    start: StartPose = section(StartPose)
    pilot: PilotSpec = section(PilotSpec)
    waypoints: tuple[Waypoint, ...] = param((), doc="the path the pilot flies")
    events: tuple[Event, ...] = param((), doc="scenario events")
    objects: tuple[ObjectSpec, ...] = param((), doc="objects not in the map")
    goals: tuple[Goal, ...] = param((), doc="go-to goals sent to the daemon's inbound port")
    config: dict[str, Any] = param({}, doc="overrides of the daemon's configuration")

    def obstacles(self, t_s: float = 0.0) -> list[Obstacle]:
        """The world objects of this scenario at time ``t_s`` [s] (people walk)."""
        out: list[Obstacle] = []
        for o in self.objects:
            name = o.name or o.kind
            if o.walks:
                x, y = o.centre_at(t_s)
                o = dataclasses.replace(o, x_m=float(x), y_m=float(y))
            hx, hy = o.size_x_m / 2, o.size_y_m / 2
            if o.kind == "box":
                out.append(Box(o.x_m - hx, o.x_m + hx, o.y_m - hy, o.y_m + hy, o.z_min_m,
                               o.z_max_m, name))
            elif o.kind == "table":
                out.extend(table(o.x_m, o.y_m, o.size_x_m, o.size_y_m, o.z_max_m, name=name))
            else:  # cylinder, person
                out.append(Cylinder(o.x_m, o.y_m, o.radius_m, o.z_min_m, o.z_max_m, name))
        return out

    def daemon_config(self, base: dict[str, Any] | None = None,
                      extra: dict[str, Any] | None = None) -> Config:
        """The daemon's config: ``base`` ← this scenario's ``[config]`` ← ``extra`` (deep merge).

        Raises:
            ScenarioError: an override names an unknown key or a bad value.
        """
        table_ = merge(merge(base or {}, _plain(self.config)), extra or {})
        try:
            return from_table(table_)
        except ConfigError as exc:
            raise ScenarioError(f"{self.name}: config.{exc.key}", exc.why) from None


def _plain(v: Any) -> Any:
    if hasattr(v, "items"):
        return {k: _plain(x) for k, x in v.items()}
    return v


def merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of TOML tables: ``b`` wins; sub-tables are merged, not replaced."""
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def bundled() -> list[str]:
    """Names of the bundled scenarios."""
    root = resources.files("quadd.sim") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def scenario_path(name_or_path: str) -> Path:
    """The file of a bundled scenario name, or the given path.

    Raises:
        ScenarioError: neither a file nor a bundled name.
    """
    p = Path(name_or_path)
    # A path is what looks like one (a .toml name or a directory part); a bare word is a
    # bundled name first, so a directory called "paper" in the working directory (e.g. a run
    # directory) never shadows the bundled scenario.
    if p.suffix == ".toml" or len(p.parts) > 1:
        if not p.is_file():
            raise ScenarioError(str(p), "no such scenario file")
        return p
    f = Path(str(resources.files("quadd.sim") / "scenarios" / f"{name_or_path}.toml"))
    if f.is_file():
        return f
    if p.is_file():
        return p
    raise ScenarioError(name_or_path, f"unknown scenario (bundled: {', '.join(bundled())})")


def loads_scenario(text: str | bytes, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML ``text`` (bytes must be UTF-8), and check that it can
    fly (:func:`check_runnable`).

    Raises:
        ScenarioError: naming ``source`` and the dotted key.
    """
    try:
        table_ = parse_toml(text, source)
    except ConfigError as exc:
        raise ScenarioError(exc.key, exc.why) from None
    try:
        sc: Scenario = build(Scenario, table_)
        if not sc.name:
            sc = build(Scenario, {**table_, "name": Path(source).stem})
    except ConfigError as exc:
        raise ScenarioError(f"{source}: {exc.key}", exc.why) from None
    try:
        config = from_table(_plain(sc.config))  # the overrides must be a valid configuration
    except ConfigError as exc:
        raise ScenarioError(f"{source}: config.{exc.key}", exc.why) from None
    try:
        check_runnable(sc, config)
    except ConfigError as exc:
        raise ScenarioError(f"{source}: {exc.key}", exc.why) from None
    return sc


def load_scenario(name_or_path: str = DEFAULT_SCENARIO) -> Scenario:
    """Load a bundled scenario by name, or a scenario file by path."""
    p = scenario_path(name_or_path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(str(p), f"cannot read: {exc.strerror}") from None
    return loads_scenario(data, str(p))


def check_runnable(sc: Scenario, config: Config) -> None:
    """Raise :class:`ConfigError` (dotted key) unless the world and the emulators can fly
    ``sc`` with ``config``: the maps load, the start pose, waypoints, kidnap places and objects
    lie within the world map, and the laser request fits the emulated model's steps."""
    from quadd.gridmap import MapError, load_map
    from quadd.sim.emulators.hokuyo_scip import MODELS

    for key, path in (("config.sim.map_yaml", config.sim.map_yaml),
                      ("config.estimation.mcl.map_yaml", config.estimation.mcl.map_yaml)):
        try:
            grid = load_map(path or None)
        except (MapError, ValueError, OSError) as exc:
            raise ConfigError(key, str(exc)) from None
        if key == "config.sim.map_yaml":
            world = grid
    x0, y0, x1, y1 = _extent(world)
    places = [("start", sc.start.x_m, sc.start.y_m)]
    places += [(f"waypoints[{i}]", w.x_m, w.y_m) for i, w in enumerate(sc.waypoints)]
    places += [(f"events[{i}]", e.x_m, e.y_m) for i, e in enumerate(sc.events)
               if e.kind == "kidnap"]
    places += [(f"objects[{i}]", o.x_m, o.y_m) for i, o in enumerate(sc.objects)]
    for key, x, y in places:
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            raise ConfigError(f"{key}.x_m", f"({x}, {y}) m is outside the world map "
                              f"[{x0:.2f}, {x1:.2f}] × [{y0:.2f}, {y1:.2f}] m")
    _check_laser(config, MODELS[config.sim.laser_model].geometry)


def _extent(grid: GridMap) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) of a grid map in the map frame [m] (its origin's yaw, 0 in every
    map_server map we fly, is not applied)."""
    ox, oy = float(grid.origin[0]), float(grid.origin[1])
    w, h = grid.size_m
    return ox, oy, ox + w, oy + h


def _check_laser(config: Config, geo: Geometry) -> None:
    laser = config.laser
    for name in ("start_step", "end_step"):
        step = getattr(laser, name)
        if step >= 0 and not geo.amin <= step <= geo.amax:
            raise ConfigError(f"config.laser.{name}", f"step {step} is outside the "
                              f"{config.sim.laser_model}'s {geo.amin}…{geo.amax}")
    start, end = laser.steps(geo.amin, geo.amax)
    if start > end:
        raise ConfigError("config.laser.start_step", f"step {start} is after end step {end}")
    beams = requested_beams(laser, geo.amin, geo.amax)
    last = config.estimation.projection.mirror_last_beam
    if beams is not None and last >= beams:
        raise ConfigError("config.estimation.projection.mirror_last_beam",
                          f"beam {last} is beyond the {beams} beams of the "
                          f"{config.sim.laser_model}'s scan")
