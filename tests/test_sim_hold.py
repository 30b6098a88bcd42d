"""Simulator pieces of position hold: gusts, the hands-off pilot, the hold report figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.config.devices import FcConfig
from quadd.config.sim import VehicleSimConfig
from quadd.msg.control import ControlStatus
from quadd.msg.sim import SimTruth
from quadd.sim.navreport import HOLD_SETTLE_S, hold_figures
from quadd.sim.pilot import Pilot
from quadd.sim.scenario import load_scenario
from quadd.sim.vehicle import NEUTRAL, Gusts, VehicleModel, VehicleState


def test_gusts_have_the_configured_rms_and_correlation():
    g = Gusts(0.3, 2.0, np.random.default_rng(0))
    dt = 0.02
    vals = np.array([g.step(dt) for _ in range(60_000)])  # 1200 s, 600 correlation times
    assert math.sqrt((vals ** 2).sum(axis=1).mean()) == pytest.approx(0.3, rel=0.1)
    lag = int(2.0 / dt)  # the autocorrelation at one correlation time is 1/e
    x = vals[:, 0]
    rho = float(np.corrcoef(x[:-lag], x[lag:])[0, 1])
    assert rho == pytest.approx(math.exp(-1.0), abs=0.1)
    assert Gusts(0.0, 2.0, np.random.default_rng(0)).step(dt) == (0.0, 0.0)


def test_a_gust_pushes_the_vehicle():
    cfg = VehicleSimConfig()
    still = VehicleModel(cfg, VehicleState(z_m=1.0))
    pushed = VehicleModel(cfg, VehicleState(z_m=1.0))
    for _ in range(100):
        still.step(0.0025, NEUTRAL)
        pushed.step(0.0025, NEUTRAL, (0.3, -0.2))
    assert pushed.state.vx_mps - still.state.vx_mps == pytest.approx(0.3 * 0.25, rel=0.15)
    assert pushed.state.vy_mps - still.state.vy_mps == pytest.approx(-0.2 * 0.25, rel=0.15)


def test_the_hold_pilot_lets_go_of_nick_and_roll():
    sc = load_scenario("hold")
    assert sc.pilot.hands_off_s > sc.pilot.path_start_s
    pilot = Pilot(sc, FcConfig(), 0.35, 0.08)
    far = VehicleState(x_m=sc.start.x_m + 1.0, y_m=sc.start.y_m, z_m=0.6)
    assert pilot.nick_roll(sc.pilot.hands_off_s - 1.0, far) != (0.0, 0.0)
    assert pilot.nick_roll(sc.pilot.hands_off_s + 0.1, far) == (0.0, 0.0)


def _truth(t: float, x: float, event: str = "") -> SimTruth:
    return SimTruth(stamp=t, seq=0, x_m=x, y_m=0.0, z_m=0.6, roll_rad=0.0, pitch_rad=0.0,
                    yaw_rad=0.0, event=event)


def _status(t: float, engaged: bool = True) -> ControlStatus:
    return ControlStatus(stamp=t, seq=0, period_s=0.02, lateness_s=0.0, overruns=0,
                         engaged=True, position_engaged=engaged, target_x_m=1.0,
                         target_y_m=0.0)


def test_hold_figures_measure_the_truth_against_the_held_target():
    t0 = 10.0 + HOLD_SETTLE_S
    truth = [_truth(t, 1.0 + (0.03 if int(t * 50) % 2 else -0.03)) for t in
             np.arange(0.0, 30.0, 0.02)]
    truth.append(_truth(t0 + 5.0, 1.1))  # one sample 10 cm off
    truth.sort(key=lambda m: m.stamp)
    statuses = [_status(t, engaged=t < 25.0) for t in np.arange(0.0, 30.0, 0.02)]
    fig = hold_figures(truth, statuses, [(10.0, "hands_off")])
    assert fig is not None
    assert fig["max_error_m"] == pytest.approx(0.1)
    assert fig["rms_error_m"] == pytest.approx(0.03, abs=0.002)
    assert fig["engaged_fraction"] == pytest.approx((25.0 - t0) / (30.0 - t0), abs=0.01)
    assert hold_figures(truth, statuses, []) is None  # no hands_off: not a hold flight


def test_clearance_counts_contacts_with_walls_and_objects_at_the_vehicle_height():
    from quadd.gridmap import FREE, OCCUPIED, GridMap
    from quadd.sim.navreport import clearance_figures
    from quadd.sim.world import Box, Cylinder

    occ = np.full((40, 80), FREE, dtype=np.int8)
    occ[:, 0] = OCCUPIED  # a wall along x = 0
    grid = GridMap(occupancy=occ, resolution_m=0.05, origin=(0.0, 0.0, 0.0))
    person = Cylinder(2.0, 1.0, 0.2, 0.0, 1.8, "person")
    table = Box(3.0, 3.5, 0.5, 1.5, 0.0, 0.75, "table")  # below a vehicle flying at 0.9 m
    xs = [1.0, 1.2, 1.45, 1.7, 1.2, 0.2, 1.0]  # into the person (x 1.55 … 1.8 is contact)
    truth = [SimTruth(stamp=0.1 * i, seq=i, x_m=x, y_m=1.0, z_m=0.9, roll_rad=0.0,
                      pitch_rad=0.0, yaw_rad=0.0) for i, x in enumerate(xs)]
    truth.append(SimTruth(stamp=1.0, seq=9, x_m=3.2, y_m=1.0, z_m=0.9, roll_rad=0.0,
                          pitch_rad=0.0, yaw_rad=0.0))
    fig = clearance_figures(truth, grid, [person, table], 0.25, 0.2)
    assert fig["collisions"] == 2  # the person once, the wall once (x 0.2), not the table
    assert fig["min_clearance_m"] == pytest.approx(-0.15)  # 0.1 m from the person at x 1.7
    assert fig["contact_s"] == pytest.approx(0.2, abs=1e-6)
    grounded = [SimTruth(stamp=0.0, seq=0, x_m=0.1, y_m=1.0, z_m=0.08, roll_rad=0.0,
                         pitch_rad=0.0, yaw_rad=0.0)]
    assert clearance_figures(grounded, grid, [], 0.25, 0.2)["collisions"] is None
