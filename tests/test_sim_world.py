"""The world process's data source: repeatable given the seed, events on its timeline."""

from __future__ import annotations

import math

import numpy as np

from quadd.config import Config
from quadd.sim.scenario import loads_scenario
from quadd.sim.sensors import GEOMETRIES
from quadd.sim.sources import MixedControl
from quadd.sim.worldproc import WorldSim

SCENARIO = """
name = "t"
duration_s = 10
[start]
x_m = 3.0
y_m = 2.0
[[events]]
t_s = 2.0
kind = "yaw_disturbance"
duration_s = 0.5
[[events]]
t_s = 3.0
kind = "kidnap"
x_m = 9.0
y_m = 3.85
yaw_deg = 90
"""


def _drive(seed: int):
    """Feed a WorldSim the same device calls a flight makes (FC 100 Hz, IMU 100 Hz, laser
    10 Hz) with a fixed command sequence; return everything it answered."""
    sim = WorldSim(loads_scenario(SCENARIO), Config(), seed)
    angles = GEOMETRIES["URG-04LX"].angles()
    out, events = [], []
    for k in range(400):
        t = k * 0.01
        gas = 150.0 if t > 0.5 else 0.0
        sim.command(t, MixedControl(nick=10.0, roll=0.0, yaw=0.0, gas=gas,
                                    external_active=False))
        out.append(sim.imu(t).acc_mps2)
        out.append(sim.rc(t).channels)
        if k % 10 == 0:
            out.append(tuple(np.nan_to_num(sim.ranges(t, angles), nan=-1.0, posinf=-2.0)))
        if k % 2 == 0:
            tr = sim.truth()
            if tr["event"]:
                events.append((round(tr["stamp"], 2), tr["event"]))
    return out, events, sim


def test_same_seed_same_world_bit_for_bit():
    a, ev_a, sim = _drive(7)
    b, ev_b, _ = _drive(7)
    c, _, _ = _drive(8)
    assert a == b and ev_a == ev_b
    assert a != c  # other noise
    names = [e for _, e in ev_a]
    assert names == ["takeoff", "yaw_disturbance", "release", "kidnap"]
    # the kidnap moved the vehicle: it is in the corridor now, heading 90°
    s = sim.state
    assert math.hypot(s.x_m - 9.0, s.y_m - 3.85) < 0.5
    assert abs(math.remainder(s.yaw_rad - math.pi / 2, 2 * math.pi)) < 0.1
    assert sim.counters["steps"] >= 400 * 0.01 * 200  # ≥ 200 Hz dynamics


def test_dynamics_advance_only_forward_in_fixed_steps():
    sim = WorldSim(loads_scenario(SCENARIO), Config(), 0)
    sim.advance_to(1.0)
    n = sim.counters["steps"]
    assert n == round(1.0 * Config().sim.vehicle.step_hz)
    sim.advance_to(0.5)  # a late caller does not move time backwards
    assert sim.counters["steps"] == n and sim.t == 1.0
