"""Bad configuration and scenario input: any bytes give one ConfigError naming the file and
key (exit 2, one line, no traceback); ranges are what the devices and models can do; every
scenario that validates can be built and flown by the world and the laser emulator."""

from __future__ import annotations

import contextlib
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadd import config as cfg
from quadd.config.schema import ConfigError
from quadd.sim.scenario import ScenarioError, load_scenario, loads_scenario
from tests.conftest import REPO

SHIPPED = (REPO / "etc" / "quadd.toml").read_bytes()
PAPER = (REPO / "quadd" / "sim" / "scenarios" / "paper.toml").read_bytes()
#: The paper's flight without its objects: edits below add their own.
BASE = PAPER[:PAPER.index(b"[[objects]]")]


def _quadd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "quadd", *args], capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("text, key", [
    ("[fc]\nbaudrate = 1000000000000000000\n", "fc.baudrate"),
    ("[laser]\nbaudrate = 12345\n", "laser.baudrate"),
    ("[imu]\nbaudrate = 4000000\n", "imu.baudrate"),
    ("[estimation.projection]\nmirror_first_beam = 1000000000000000000\n",
     "estimation.projection.mirror_first_beam"),
    ("[estimation.projection]\nmirror_first_beam = 12\nmirror_last_beam = 11\n",
     "estimation.projection.mirror_first_beam"),
    ("[laser]\nstart_step = 100\nend_step = 105\n", "estimation.projection.mirror_last_beam"),
    ("[daemon]\nready_timeout_s = 1.797e308\n", "daemon.ready_timeout_s"),
    # cross-field checks in a section's __post_init__ name their own key
    ('[link]\nrates_hz = { "imu.sample" = 9999.0 }\n', "link.rates_hz.imu.sample"),
    ('[link]\npeers = ["nohost"]\n', "link.peers"),
    ("[link]\ninbound_port = 7000\n", "link.key_file"),
    ("[estimation.mcl]\nmin_particles = 900\nmax_particles = 100\n",
     "estimation.mcl.min_particles"),
    ("[imu]\nrate_hz = 0.001\n", "imu.rate_hz"),
    ("[sim]\nlockstep_step_s = 1e-9\n", "sim.lockstep_step_s"),
    ("[laser]\nstart_step = 500\nend_step = 400\n", "laser.start_step"),
    ("[laser]\ntimeout_s = 1e300\n", "laser.timeout_s"),
    # a driver's back-off needs first ≤ largest delay (else it fails at run time, keyless)
    ("[laser]\nreconnect_min_s = 1.0\n", "laser.reconnect_min_s"),
    ("[imu]\nreconnect_min_s = 1.0\n", "imu.reconnect_min_s"),
    ("[fc]\nreconnect_min_s = 1.0\n", "fc.reconnect_min_s"),
    # a window shorter than the first restarts' delays never sees a storm
    ("[daemon]\nbackoff_min_s = 5.0\nstorm_window_s = 4.0\n", "daemon.storm_window_s"),
    # a stale input must not count as fresh for ever
    ("[control.mixer]\nmax_age_rc_s = 1e9\n", "control.mixer.max_age_rc_s"),
    ("[estimation]\nimu_max_age_s = 1e9\n", "estimation.imu_max_age_s"),
    ("[imu]\nlatency_s = 1e9\n", "imu.latency_s"),
])
def test_absurd_values_are_refused_naming_the_key(text, key):
    with pytest.raises(ConfigError) as ei:
        cfg.loads(text, "f.toml")
    assert ei.value.key == key and ei.value.source == "f.toml"
    assert ei.value.line().startswith(f"f.toml: {key}: ")


@settings(max_examples=200, deadline=None)
@given(rate=st.floats(1e-3, 512.0))
def test_imu_rate_check_agrees_with_the_driver(rate):
    from quadd.drivers.xbus.framing import XbusError
    from quadd.drivers.xbus.messages import period_ticks
    try:
        period_ticks(rate)
        driver_ok = True
    except XbusError:
        driver_ok = False
    try:
        cfg.loads(f"[imu]\nrate_hz = {rate!r}\n")
        config_ok = True
    except ConfigError:
        config_ok = False
    assert config_ok == driver_ok


def test_imu_rate_is_checked_with_the_drivers_limits():
    with pytest.raises(ConfigError, match="outside 1…65535"):
        cfg.loads("[imu]\nrate_hz = 1.7\n")
    assert cfg.loads("[imu]\nrate_hz = 1.76\n").imu.rate_hz == 1.76


def test_non_utf8_names_the_file_and_line(tmp_path):
    f = tmp_path / "c.toml"
    f.write_bytes(b"# caf\xe9\n[laser]\n")
    with pytest.raises(ConfigError) as ei:
        cfg.load(f)
    assert ei.value.key == str(f) and "not UTF-8" in ei.value.why and "line 1" in ei.value.why


def test_cli_exits_2_with_one_line_on_non_utf8(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_bytes(b"# caf\xe9 comment\n")
    r = _quadd("config", "check", str(f))
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"config error: {f}: "), r.stderr


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pos=st.integers(0, len(SHIPPED)), junk=st.binary(min_size=1, max_size=8),
       cut=st.integers(0, 3))
def test_any_bytes_in_the_config_give_only_config_error(pos, junk, cut):
    data = SHIPPED[:pos] + junk + SHIPPED[pos + cut:]
    try:
        cfg.loads(data, "x.toml")
    except ConfigError as exc:
        assert exc.line().startswith("x.toml") and "\n" not in exc.line()


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=200))
def test_random_bytes_give_only_config_error(data):
    with contextlib.suppress(ConfigError):
        cfg.loads(data, "x.toml")


# -- scenarios ------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, key", [
    ("[[objects]]\nkind = 'cylinder'\nradius_m = 1e308\n", "objects[0].radius_m"),
    ("[config.sim]\nlockstep_step_s = 1e-9\n", "config.sim.lockstep_step_s"),
    ("[config.imu]\nrate_hz = 0.001\n", "config.imu.rate_hz"),
    ("[config.sim]\nmap_yaml = '/nonexistent/map.yaml'\n", "config.sim.map_yaml"),
    ("[config.estimation.mcl]\nmap_yaml = '/nonexistent/map.yaml'\n",
     "config.estimation.mcl.map_yaml"),
    ("[config.laser]\nstart_step = 900\n", "config.laser.start_step"),
    ("[config.laser]\nend_step = 20\n", "config.laser.end_step"),
    ("[config.laser]\nstart_step = 600\nend_step = 500\n", "config.laser.start_step"),
    ("[config.laser]\nstart_step = 720\n", "config.estimation.projection.mirror_last_beam"),
    ("[[events]]\nkind = 'kidnap'\nx_m = 5000.0\n", "events[3].x_m"),
    ("[[waypoints]]\nx_m = 1e9\n", "waypoints[3].x_m"),
    ("[[waypoints]]\nx_m = -50.0\n", "waypoints[3].x_m"),
])
def test_scenarios_that_could_not_fly_are_refused(text, key):
    with pytest.raises(ScenarioError) as ei:
        loads_scenario(BASE + b"\n" + text.encode(), "s.toml")
    assert ei.value.key == f"s.toml: {key}", ei.value


def test_non_utf8_scenario_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_bytes(PAPER + b"\n# \xff\n")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(str(f))


def test_sim_cli_exits_2_with_one_line_on_a_missing_map(tmp_path):
    f = tmp_path / "s.toml"
    f.write_bytes(BASE + b"\n[config.sim]\nmap_yaml = '/nonexistent/map.yaml'\n")
    r = _quadd("sim", "--scenario", str(f), "--out", str(tmp_path / "run"), "--no-status")
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and str(f) in lines[0] and "map_yaml" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


_keys = st.sampled_from([
    ("objects", "radius_m"), ("objects", "x_m"), ("objects", "z_max_m"), ("events", "x_m"),
    ("events", "y_m"), ("config.laser", "start_step"), ("config.laser", "end_step"),
    ("config.laser", "cluster"), ("config.sim", "lockstep_step_s"), ("config.imu", "rate_hz"),
    ("config.estimation.projection", "mirror_last_beam"), ("config.sim", "laser_model")])
_vals = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-10, 2000),
                  st.sampled_from(["URG-04LX", "UTM-30LX", "x"]), st.booleans())


def _toml(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f"'{v}'"
    return repr(v)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(_keys, _vals), min_size=1, max_size=3))
def test_every_scenario_that_validates_is_built_and_flown(edits):
    """Edited paper scenarios: refused with a ScenarioError, or the world process's model
    builds, integrates and casts rays, and the emulated laser accepts the driver's request."""
    from quadd.drivers import scip2
    from quadd.sim.emulators.hokuyo import MODELS
    from quadd.sim.worldproc import WorldSim

    text = BASE.decode()
    for (table, key), v in edits:
        if table == "objects":
            text += f"\n[[objects]]\nkind = 'cylinder'\n{key} = {_toml(v)}\n"
        elif table == "events":
            text += f"\n[[events]]\nkind = 'kidnap'\nt_s = 0.1\n{key} = {_toml(v)}\n"
        else:
            text += f"\n[{table}]\n{key} = {_toml(v)}\n"
    try:
        sc = loads_scenario(text, "e.toml")
    except ScenarioError:
        return
    config = sc.daemon_config()
    sim = WorldSim(sc, config, seed=0)
    geo = MODELS[config.sim.laser_model].geometry
    laser = config.laser
    start = geo.amin if laser.start_step < 0 else laser.start_step
    end = geo.amax if laser.end_step < 0 else laser.end_step
    req = scip2.ScanRequest("MD", start, end, laser.cluster)
    angles = geo.step_angle_rad(geo.beam_steps(start, end, laser.cluster))
    sim.advance_to(0.2)
    assert sim.ranges(0.2, angles).shape == angles.shape
    assert req.n_values == len(angles) > config.estimation.projection.mirror_last_beam
