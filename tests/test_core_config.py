"""Configuration: defaults, the shipped file, and refusal of bad input naming the key."""

from __future__ import annotations

import subprocess
import sys

import pytest

from quadd import config as cfg
from tests.conftest import REPO


def test_shipped_config_is_valid_and_equals_defaults():
    assert cfg.load(REPO / "etc" / "quadd.toml") == cfg.Config()


def test_paper_values_are_the_defaults():
    c = cfg.Config()
    assert c.control.rate_hz == 50.0
    assert c.control.altitude.target_m == pytest.approx(0.60)
    assert c.control.mixer.max_fraction == pytest.approx(0.20)
    assert c.estimation.mcl.max_particles == 5000
    assert c.imu.rate_hz == 100.0


def test_dump_round_trips():
    c = cfg.Config()
    assert cfg.loads(cfg.dump(c)) == c


@pytest.mark.parametrize(
    ("text", "key", "why"),
    [
        ("[laser]\nbaud = 3\n", "laser.baud", "unknown key"),
        ("[nonsense]\nx = 1\n", "nonsense", "unknown key"),
        ("[control]\nrate_hz = -50\n", "control.rate_hz", "must be > 0"),
        ("[control.altitude]\nkp = \"fast\"\n", "control.altitude.kp", "expected a number"),
        ("[control.mixer]\nmax_fraction = 0.3\n", "control.mixer.max_fraction", "≤ 0.2"),
        ("[imu]\norientation = \"matrix\"\n", "imu.orientation", "must be one of"),
        ("[estimation.projection]\nimu_to_laser = [1, 2]\n", "estimation.projection.imu_to_laser",
         "array of 6"),
        ("[laser]\nintensity = 1\n", "laser.intensity", "true or false"),
        ("[laser]\nbaudrate = 1.5\n", "laser.baudrate", "integer"),
    ],
)
def test_bad_values_name_the_key(text, key, why):
    with pytest.raises(cfg.ConfigError) as e:
        cfg.loads(text)
    assert e.value.key == key
    assert why in e.value.why


def test_not_toml():
    with pytest.raises(cfg.ConfigError, match="not valid TOML"):
        cfg.loads("[laser\n", "x.toml")


def _quadd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "quadd", *args], capture_output=True,
                          text=True, timeout=60)


def test_cli_check_ok():
    r = _quadd("config", "check", str(REPO / "etc" / "quadd.toml"))
    assert r.returncode == 0, r.stderr
    assert "[control.altitude]" in r.stdout
    assert cfg.loads(r.stdout) == cfg.Config()


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[laser]\nbaudratee = 115200\n", "laser.baudratee"),
        ("[imu]\nrate_hz = -100\n", "imu.rate_hz"),
        ("[control.yaw]\nkp = \"one\"\n", "control.yaw.kp"),
    ],
)
@pytest.mark.parametrize("command", [("config", "check"), ("run", "--config")])
def test_cli_bad_config_exits_2_with_one_line(tmp_path, text, key, command):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    r = _quadd(*command, str(f))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"config error: {f}: {key}: ")
    assert "Traceback" not in r.stderr
    assert r.stdout == ""
