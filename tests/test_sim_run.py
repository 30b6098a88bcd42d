"""End to end: `quadd sim` — world process, emulators over ptys, the daemon, log, report."""

from __future__ import annotations

import asyncio
import json
import sys

import pytest

from quadd.logsetup import configure
from quadd.sim.report import report_from_log
from quadd.sim.runner import SimOptions, run_sim

#: A short flight at 4× real time: take off, hover (about 4 s of real time).
SHORT_S = 14.0
SPEED = 4.0


@pytest.fixture(autouse=True)
def _quiet_logging():
    """Log to the real stderr (an earlier test may have left structlog on a closed capture)."""
    configure(level="warning", fmt="console", stream=sys.__stderr__)


async def _fly(tmp_path, name: str, seed: int = 0, **kw):
    opts = SimOptions(scenario="takeoff_hover", out_dir=tmp_path / name, duration_s=SHORT_S,
                      speed=SPEED, seed=seed, handle_signals=False, **kw)
    async with asyncio.timeout(120):
        return await run_sim(opts)


@pytest.mark.slow
async def test_sim_runs_and_report_recomputes_from_the_log(tmp_path):
    res = await _fly(tmp_path, "a", report_path=tmp_path / "r.json", plots_dir=tmp_path / "p")
    assert res.exit_code == 0
    written = json.loads((tmp_path / "r.json").read_text())
    for key in ("scenario", "seed", "duration_s", "speed", "altitude", "yaw", "localization",
                "control", "mixer", "cpu"):
        assert key in written
    for key in ("target_m", "settle_time_s", "rms_error_m", "max_abs_error_m"):
        assert key in written["altitude"]
    assert written["scenario"] == "takeoff_hover" and written["speed"] == SPEED
    # the truth and the sensors made it through the emulators, drivers and the flight log
    # (rates depend on the shared machine's load: only that data flowed, not how regularly)
    assert written["rates"]["truth_hz"] > 0
    assert written["rates"]["laser_hz"] > 0
    assert written["rates"]["imu_hz"] > 0
    assert written["cpu"]["process_cpu_percent"] > 0
    # the vehicle flew: the pilot took off and the truth reached the log through sim.truth
    from quadd.sim.report import load_messages
    msgs, config = load_messages(res.log_path)
    zs = [m.z_m for t, m in msgs if t == "sim.truth"]
    assert max(zs) > 0.3
    assert config["estimation"]["mcl"]["onboard"] is True  # the sim's base config
    assert config["laser"]["url"].endswith("laser")  # the daemon flew on the emulators' ptys
    # recomputed from the flight log alone (plus the run's metadata file), it matches
    meta = json.loads((res.out_dir / "run.json").read_text())
    assert report_from_log(res.log_path, meta) == written
    # and two figures recomputed here from the raw records, not by the report's own code:
    # the control period from the ticks' stamps, the mixer bound from the per-axis parts
    import numpy as np

    status = [m for t, m in msgs if t == "control.status"]
    periods_ms = np.diff([m.stamp for m in status]) * 1e3
    assert written["control"]["period_p50_ms"] == pytest.approx(np.percentile(periods_ms, 50),
                                                                abs=0.5)
    parts = max(max(abs(m.program_nick), abs(m.program_roll), abs(m.program_yaw),
                    abs(m.program_gas)) for m in status)
    assert written["mixer"]["max_program_fraction"] == pytest.approx(parts, abs=0.01)
    assert parts <= 0.2 + 1e-9
    # `quadd replay` re-runs the estimators over this simulated flight: bit for bit
    import subprocess

    r = subprocess.run([sys.executable, "-m", "quadd", "replay", str(res.log_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "state.odometry" in r.stdout and "state.height" in r.stdout
    assert sorted(p.name for p in res.plots) == ["fig3_localization.png", "fig4_height.png",
                                                 "fig4_yaw.png"]
    assert all(p.stat().st_size > 10_000 for p in res.plots)


@pytest.mark.slow
async def test_offboard_peer_on_loopback_sends_poses(tmp_path):
    sc = tmp_path / "hover_offboard.toml"
    sc.write_text('name = "hover_offboard"\nduration_s = 14\n[start]\nx_m = 3.0\ny_m = 2.0\n'
                  '[config.estimation.mcl]\nonboard = false\n')
    # real time, three processes (world, daemon, ground peer): at 4× a loaded 2-core host
    # starves the world and the device links time out
    opts = SimOptions(scenario=str(sc), out_dir=tmp_path / "g", speed=1.0,
                      handle_signals=False)
    async with asyncio.timeout(180):
        res = await run_sim(opts)
    assert res.exit_code == 0
    from quadd.sim.report import load_messages
    msgs, _ = load_messages(res.log_path)
    poses = [m for t, m in msgs if t == "state.pose"]
    assert poses and all(p.source == "ground" for p in poses)  # authenticated, from the peer
    inbound = [m for t, m in msgs if t == "health"][-1].components["inbound"]
    assert 0 < inbound["accepted"] <= len(poses)  # (health is a 1 Hz snapshot)
    assert res.report["cpu"]["ground_cpu_percent"] > 0
