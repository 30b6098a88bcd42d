"""Scenario files (validation like the config) and the pilot's sticks."""

from __future__ import annotations

import itertools
import math

import pytest

from quadd.config.devices import FcConfig
from quadd.config.schema import ConfigError
from quadd.sim.pilot import Pilot
from quadd.sim.scenario import ScenarioError, bundled, load_scenario, loads_scenario
from quadd.sim.vehicle import VehicleState
from quadd.sim.world import Box, Cylinder


def test_every_bundled_scenario_loads():
    names = bundled()
    for n in ("takeoff_hover", "path", "yaw_disturbance", "climb_hold", "kidnap", "paper"):
        assert n in names
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n and sc.duration_s > 0
        sc.daemon_config()


def test_paper_scenario_is_the_papers_experiment():
    sc = load_scenario()  # the default
    assert sc.name == "paper"
    pts = [(sc.start.x_m, sc.start.y_m)] + [(w.x_m, w.y_m) for w in sc.waypoints]
    flown = sum(math.dist(a, b) for a, b in itertools.pairwise(pts))
    assert flown >= 5.0
    assert sum(e.kind == "yaw_disturbance" for e in sc.events) >= 2
    cfg = sc.daemon_config()
    assert cfg.control.altitude.target_m == pytest.approx(0.60)
    assert cfg.control.yaw.target_deg == 0.0


@pytest.mark.parametrize("text,key", [
    ("duration_s = 10\nbogus = 1\n", "bogus"),
    ("[pilot]\ngas_hold = 1.5\n", "pilot.gas_hold"),
    ("[[events]]\nkind = 'meteor'\n", "events[0].kind"),
    ("[[waypoints]]\nx_m = 1\nz_m = 2\n", "waypoints[0].z_m"),
    ("[config.control.altitude]\ntarget_m = -1\n", "config.control.altitude.target_m"),
    ("[config.nonsense]\na = 1\n", "config.nonsense"),
])
def test_bad_scenario_names_the_key(text, key):
    with pytest.raises(ScenarioError) as ei:
        loads_scenario(text, "x.toml")
    assert key in ei.value.key
    assert isinstance(ei.value, ConfigError)


def test_unknown_scenario_lists_the_bundled_ones():
    with pytest.raises(ScenarioError, match="paper"):
        load_scenario("no_such_scenario")


def test_objects_and_overrides():
    sc = loads_scenario("""
name = "t"
[[objects]]
kind = "box"
x_m = 1
y_m = 2
size_x_m = 0.4
size_y_m = 0.2
z_max_m = 0.3
[[objects]]
kind = "person"
x_m = 3
y_m = 3
[[objects]]
kind = "table"
x_m = 0
y_m = 0
[config.control.altitude]
target_m = 1.0
""")
    obs = sc.obstacles()
    assert obs[0] == Box(0.8, 1.2, 1.9, 2.1, 0.0, 0.3, "box")
    assert isinstance(obs[1], Cylinder)
    assert len(obs) == 2 + 5  # a table is a top and four legs
    assert sc.daemon_config({"estimation": {"mcl": {"onboard": True}}}).estimation.mcl.onboard
    assert sc.daemon_config().control.altitude.target_m == 1.0


def _pilot(text: str) -> Pilot:
    return Pilot(loads_scenario(text), FcConfig(), tilt_full_rad=0.35, rest_height_m=0.08)


def test_pilot_takeoff_gas_autonomy_and_yaw_pulses():
    p = _pilot("""
[pilot]
autonomy_on_s = 1
takeoff_s = 2
takeoff_ramp_s = 2
gas_hold = 0.6
[[events]]
t_s = 10
duration_s = 1
yaw_stick = 0.5
""")
    s = VehicleState(z_m=0.08)
    fc = FcConfig()
    log = {round(k * 0.02, 2): p.sticks(k * 0.02, s) for k in range(0, 700)}  # the FC's 50 Hz
    assert log[0.5][fc.channel_gas] == -120 and log[0.5][fc.channel_autonomy] == -120
    # autonomy on before take-off: the stick goes up with the take-off ramp, to gas_hold
    assert log[3.0][fc.channel_gas] == round(0.3 * 240 - 120)
    assert log[3.0][fc.channel_autonomy] == 120
    assert log[5.0][fc.channel_gas] == round(0.6 * 240 - 120)
    assert log[10.5][fc.channel_yaw] == 60
    assert log[11.5][fc.channel_yaw] == 0


def test_pilot_takes_off_by_hand_then_raises_gas_when_autonomy_goes_on():
    p = _pilot("[pilot]\ntakeoff_s = 1\nautonomy_on_s = 7\ngas_hold = 0.6\n")
    fc = FcConfig()
    # hovering by hand at his manual height, the stick sits at hover (0.5)
    gas = [p.sticks(k * 0.02, VehicleState(z_m=0.4))[fc.channel_gas] for k in range(350)]
    assert gas[-1] == 0
    # the switch goes on: within GAS_RAISE_S the stick is at gas_hold, not before
    ch = [p.sticks(7.0 + k * 0.02, VehicleState(z_m=0.4)) for k in range(60)]
    assert ch[0][fc.channel_autonomy] == 120 and ch[0][fc.channel_gas] < 24
    assert ch[-1][fc.channel_gas] == 24
    # a runaway climb: the pilot takes the gas back
    assert p.sticks(9.0, VehicleState(z_m=2.0))[fc.channel_gas] < 0


def test_pilot_flies_towards_waypoint_in_body_frame():
    p = _pilot("""
[pilot]
path_start_s = 0
[[waypoints]]
x_m = 5
y_m = 0
""")
    fc = FcConfig()
    # heading 0: waypoint ahead → nick forward (+), no roll
    ch = p.sticks(1.0, VehicleState(z_m=0.6))
    assert ch[fc.channel_nick] > 0 and ch[fc.channel_roll] == 0
    # heading +90°: the waypoint (+x map) is on the right → roll right (+), no nick
    ch = p.sticks(1.0, VehicleState(z_m=0.6, yaw_rad=math.pi / 2))
    assert ch[fc.channel_roll] > 0 and abs(ch[fc.channel_nick]) <= 1
    # on the floor the pilot does not push sticks
    ch = p.sticks(1.0, VehicleState(z_m=0.08))
    assert ch[fc.channel_nick] == 0 and ch[fc.channel_roll] == 0


def test_pilot_after_kidnap_flies_the_after_kidnap_waypoints():
    p = _pilot("""
[pilot]
path_start_s = 0
[[waypoints]]
x_m = 5
y_m = 0
[[waypoints]]
x_m = 0
y_m = 5
after_kidnap = true
""")
    fc = FcConfig()
    assert p.sticks(1.0, VehicleState(z_m=0.6))[fc.channel_nick] > 0  # towards (5, 0)
    p.kidnapped(0.0, 0.0)
    ch = p.sticks(2.0, VehicleState(z_m=0.6))  # now towards (0, 5): to the left → roll −
    assert ch[fc.channel_roll] < 0 and abs(ch[fc.channel_nick]) <= 1


def test_a_directory_named_like_a_scenario_does_not_shadow_it(tmp_path, monkeypatch):
    from quadd.sim.scenario import ScenarioError, scenario_path

    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper").mkdir()  # e.g. a run directory `quadd sim --out paper`
    assert scenario_path("paper").name == "paper.toml"
    assert scenario_path("paper").parent.name == "scenarios"
    (tmp_path / "mine.toml").write_text("")
    assert scenario_path("mine.toml") == tmp_path.joinpath("mine.toml").relative_to(tmp_path)
    import pytest

    with pytest.raises(ScenarioError, match="no such scenario file"):
        scenario_path("nope/x.toml")
    with pytest.raises(ScenarioError, match="unknown scenario"):
        scenario_path("nope")
