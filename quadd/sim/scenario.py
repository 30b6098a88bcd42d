"""Scenario files: what the simulated flight does (TOML, validated like the configuration).

A scenario names its duration, the start pose in the map, what the pilot does (autonomy switch,
take-off, the gas stick he holds, waypoints he flies by sight), scenario events (pilot yaw
disturbances, a kidnap), objects that are not in the map, and optional overrides of the
daemon's configuration under ``[config.*]`` (e.g. ``[config.control.altitude] target_m = 1.0``).

Unknown keys and bad values raise :class:`ScenarioError` naming the file and the dotted key,
exactly as the configuration does. The bundled scenarios live in ``quadd/sim/scenarios/``:
:func:`load_scenario` takes a bundled name (``paper``) or a path to a ``.toml`` file.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from quadd.config import Config, from_table
from quadd.config.schema import ConfigError, build, param, section
from quadd.sim.world import Box, Cylinder, Obstacle, table

#: The scenario `quadd sim` runs without --scenario: the paper's §5 experiment.
DEFAULT_SCENARIO = "paper"

EVENT_KINDS = ("yaw_disturbance", "kidnap")
OBJECT_KINDS = ("box", "cylinder", "table", "person")


class ScenarioError(ConfigError):
    """A bad scenario file; ``key`` names the file and the dotted key."""


@dataclass(frozen=True)
class StartPose:
    x_m: float = param(0.0, unit="m", doc="start position in the map frame")
    y_m: float = param(0.0, unit="m", doc="start position in the map frame")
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
    x_m: float = param(0.0, unit="m", doc="waypoint in the map frame")
    y_m: float = param(0.0, unit="m", doc="waypoint in the map frame")
    after_kidnap: bool = param(False, doc="flown only after a kidnap (from the new place)")


@dataclass(frozen=True)
class Event:
    """A scenario event at ``t_s``: a pilot yaw-stick pulse, or a kidnap (teleport)."""

    t_s: float = param(0.0, unit="s", doc="start time", ge=0)
    kind: str = param("yaw_disturbance", doc="event kind", choices=EVENT_KINDS)
    duration_s: float = param(1.0, unit="s", doc="yaw_disturbance: pulse length", gt=0)
    yaw_stick: float = param(0.5, doc="yaw_disturbance: pilot's yaw stick [-1..1]", ge=-1, le=1)
    x_m: float = param(0.0, unit="m", doc="kidnap: new position")
    y_m: float = param(0.0, unit="m", doc="kidnap: new position")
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
    x_m: float = param(0.0, unit="m", doc="centre in the map frame")
    y_m: float = param(0.0, unit="m", doc="centre in the map frame")
    size_x_m: float = param(1.0, unit="m", doc="box/table extent along x", gt=0)
    size_y_m: float = param(1.0, unit="m", doc="box/table extent along y", gt=0)
    radius_m: float = param(0.25, unit="m", doc="cylinder/person radius", gt=0)
    z_min_m: float = param(0.0, unit="m", doc="bottom above the floor", ge=0)
    z_max_m: float = param(0.75, unit="m", doc="top above the floor (a person: height)", gt=0)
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
    config: dict = param({}, doc="overrides of the daemon's configuration")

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


def loads_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML ``text``."""
    try:
        table_ = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, f"not valid TOML: {exc}") from None
    try:
        sc = build(Scenario, table_)
    except ConfigError as exc:
        raise ScenarioError(f"{source}: {exc.key}", exc.why) from None
    if not sc.name:
        sc = build(Scenario, {**table_, "name": Path(source).stem})
    sc.daemon_config()  # the overrides must be a valid configuration
    return sc


def load_scenario(name_or_path: str = DEFAULT_SCENARIO) -> Scenario:
    """Load a bundled scenario by name, or a scenario file by path."""
    p = scenario_path(name_or_path)
    return loads_scenario(p.read_text(encoding="utf-8"), str(p))
