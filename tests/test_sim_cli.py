"""`quadd sim` command line: listing, bad scenarios, the summary table."""

from __future__ import annotations

import sys

import pytest

from quadd.cli import main
from quadd.cli.sim import summary
from quadd.logsetup import configure


@pytest.fixture(autouse=True)
def _logging_back_to_real_stderr():
    """main() points structlog at capsys's stream, which closes after the test."""
    yield
    configure(level="warning", fmt="console", stream=sys.__stderr__)


def test_list_scenarios(capsys):
    assert main(["sim", "--list"]) == 0
    names = capsys.readouterr().out.split()
    assert "paper" in names and "kidnap" in names


def test_unknown_scenario_is_a_config_error(capsys, tmp_path):
    assert main(["sim", "--scenario", "no_such", "--out", str(tmp_path / "o")]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_bad_scenario_file_names_the_key(capsys, tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[pilot]\ncruise_mps = 9\n")
    assert main(["sim", "--scenario", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "pilot.cruise_mps" in capsys.readouterr().err


def test_summary_table_shows_nulls_as_dashes():
    text = summary({"scenario": "paper", "seed": 0, "duration_s": 60.0, "speed": 1.0,
                    "altitude": {"rms_error_m": 0.0123, "settle_time_s": None}})
    assert "altitude.rms_error_m" in text and "0.0123" in text
    assert "altitude.settle_time_s" in text and "—" in text


def test_status_line_from_the_bus():
    import numpy as np

    from quadd.bus import Bus
    from quadd.msg.sim import SimTruth
    from quadd.msg.state import Height, Pose
    from quadd.sim.runner import _status_line
    from quadd.topics import TOPICS

    bus = Bus(TOPICS)
    assert _status_line(bus, 1.0, 60.0).startswith("t    1.0/60 s")
    bus.publish("sim.truth", SimTruth(stamp=1.0, seq=0, x_m=1.0, y_m=2.0, z_m=0.6, roll_rad=0.0,
                                      pitch_rad=0.0, yaw_rad=0.1))
    bus.publish("state.height", Height(stamp=1.0, seq=0, z_m=0.59, vz_mps=0.0, variance_m2=0.0))
    bus.publish("state.pose", Pose(stamp=1.0, seq=0, x_m=1.3, y_m=2.4, yaw_rad=0.1,
                                   covariance=np.eye(3), converged=True, n_particles=500))
    line = _status_line(bus, 1.0, 60.0)
    assert "z 0.60 m" in line and "pose err  0.50 m ✓" in line and "z est 0.59" in line
