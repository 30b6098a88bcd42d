"""Collision prevention against the pilot: the pure push-back."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from quadd.control.pushback import PushBack, ScanMargins, pushback

ARGS = {"radius_m": 0.25, "safety_m": 0.3, "decel_mps2": 0.5, "gain_per_s": 1.5,
        "accel_per_stick": 3.5, "limit": 0.2}


def _wall_ahead(d: float) -> np.ndarray:
    """A wall across the heading ``d`` m ahead, seen from -2 m to +2 m to the side."""
    y = np.linspace(-2.0, 2.0, 81)
    return np.stack([np.full_like(y, d), y], axis=1)


def test_drifting_into_a_wall_is_pushed_back_harder_the_nearer_and_faster() -> None:
    far = pushback(_wall_ahead(1.5), 0.3, 0.0, **ARGS)
    assert far.nick == 0.0 and far.roll == 0.0  # 0.3 m/s can still stop: √(2·0.5·0.95)
    near = pushback(_wall_ahead(0.8), 0.6, 0.0, **ARGS)
    nearer = pushback(_wall_ahead(0.7), 0.7, 0.0, **ARGS)
    assert near.nick < 0.0 and abs(near.roll) < 1e-9  # backwards, not sideways
    assert nearer.nick < near.nick  # more push back
    v_ok = math.sqrt(2 * 0.5 * (0.8 - 0.25 - 0.3))
    assert near.excess_mps == pytest.approx(0.6 - v_ok, abs=1e-9)
    assert near.nick == pytest.approx(-1.5 * (0.6 - v_ok) / 3.5, abs=1e-9)


def test_flying_away_or_along_a_wall_is_left_alone_and_the_offset_is_bounded() -> None:
    assert pushback(_wall_ahead(0.6), -0.5, 0.0, **ARGS).nick == 0.0  # leaving it
    # along a wall 0.6 m to the left: no closing speed on the wall's nearest point
    y = np.linspace(-3.0, 3.0, 121)
    left = np.stack([y, np.full_like(y, 0.6)], axis=1)
    along = pushback(left, 0.3, 0.0, **ARGS)
    assert abs(along.roll) < 0.02 and along.nick <= 0.0
    # straight into the left wall, fast: push right (roll +), at most the limit
    into = pushback(left, 0.0, 2.0, **ARGS)
    assert into.roll == pytest.approx(0.2) and abs(into.nick) <= 0.2
    assert pushback(np.empty((0, 2)), 1.0, 0.0, **ARGS).nick == 0.0


def test_the_control_core_pushes_back_a_pilot_flying_at_a_wall() -> None:
    from quadd.config.control import ControlConfig
    from quadd.control.core import ControlCore, ControlInputs, TickTiming
    from quadd.control.mixer import Mixer
    from quadd.msg.fc import FcRc, FcStatus
    from quadd.msg.state import Height, PlanarScan, Velocity

    def inputs(t: float, scan: np.ndarray) -> ControlInputs:
        vel = Velocity(stamp=t, seq=0, x_m=0.0, y_m=0.0, yaw_rad=0.0, vx_mps=0.6, vy_mps=0.0,
                       sigma_v_mps=0.01, valid=True)
        return ControlInputs(
            rc=FcRc(stamp=t, seq=0, nick=0.3, roll=0.0, yaw=0.0, gas=0.6, autonomy=True),
            fc_status=FcStatus(stamp=t, seq=0, link_ok=True),
            height=Height(stamp=t, seq=0, z_m=0.6, vz_mps=0.0, variance_m2=1e-4),
            velocity=vel, scan=PlanarScan(stamp=t, seq=0, points_m=scan, scan_seq=0))

    timing = TickTiming(period_s=0.02, lateness_s=0.0, dt_s=0.02)
    near = ControlCore(ControlConfig(), Mixer(engage_ramp_s=0.0))
    far = ControlCore(ControlConfig(), Mixer(engage_ramp_s=0.0))
    a = near.tick(1.0, inputs(1.0, _wall_ahead(0.7)), timing)
    b = far.tick(1.0, inputs(1.0, _wall_ahead(3.0)), timing)
    assert a.command.nick < 0.0 and a.command.nick >= -0.2  # against the pilot, within ±20 %
    assert b.command.nick == 0.0  # nothing near: the pilot alone

    # one core over a sequence of scans (each scan's margins are built once and kept for
    # the ticks until the next scan): each tick sees its own scan
    one = ControlCore(ControlConfig(), Mixer(engage_ramp_s=0.0))
    far1, near1, far2 = (inputs(t, _wall_ahead(d)).scan
                         for t, d in ((2.0, 3.0), (2.04, 0.7), (2.08, 3.0)))
    nicks = [one.tick(t, dataclasses.replace(inputs(t, _wall_ahead(3.0)), scan=scan),
                      timing).command.nick
             for t, scan in ((2.0, far1), (2.02, far1), (2.04, near1), (2.06, near1),
                             (2.08, far2))]
    assert nicks[0] == nicks[1] == nicks[4] == 0.0
    assert nicks[2] == pytest.approx(a.command.nick, abs=1e-9) and nicks[3] < 0.0


def test_margins_shortcut_below_the_slowest_v_ok_agrees_with_the_full_product():
    """Below every point's v_ok no closing speed can exceed it: the shortcut must give what
    the product and argmax give, on both sides of the bound."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        pts = rng.uniform(-4.0, 4.0, size=(int(rng.integers(1, 50)), 2))
        m = ScanMargins(pts, 0.3, 0.2, 1.0)
        speed = m.slowest_ok_mps * float(rng.uniform(0.5, 1.5))
        ang = float(rng.uniform(-np.pi, np.pi))
        v = (speed * np.cos(ang), speed * np.sin(ang))
        got = m.pushback(v[0], v[1], 2.0, 4.0, 0.2)
        excess = m.u @ np.array(v) - m.v_ok_mps
        if excess.max() <= 0.0:
            assert got == PushBack(0.0, 0.0, 0.0, float(m.edge_m.min()))
        else:
            assert got.excess_mps == pytest.approx(float(excess.max()))


def test_margins_nearest_point_gives_the_arrays_minima_exactly():
    """The margins kept for the shortcut are the minima of the arrays built later, to the bit
    (scans with dead beams: NaN, infinite, at the origin; several radii and decelerations)."""
    rng = np.random.default_rng(11)
    for i in range(300):
        pts = rng.uniform(-6.0, 6.0, size=(int(rng.integers(1, 80)), 2))
        dead = rng.random(len(pts)) < 0.2
        pts[dead] = rng.choice([np.nan, np.inf, 0.0], size=(int(dead.sum()), 1))
        radius, safety, decel = (float(x) for x in rng.uniform([0.0, 0.0, 0.1], [0.6, 0.5, 3.0]))
        m = ScanMargins(pts, radius, safety, decel)
        if not len(m.edge_m):
            assert m.min_edge_m == m.slowest_ok_mps == np.inf
            continue
        assert m.min_edge_m == float(m.edge_m.min())
        assert m.slowest_ok_mps == float(m.v_ok_mps.min()) - 1e-9
        if i % 3 == 0:  # the near points' v_ok is zero: within the safety distance
            near = ScanMargins(pts * 0.01, radius, safety, decel)
            if len(near.edge_m):
                assert near.slowest_ok_mps == float(near.v_ok_mps.min()) - 1e-9
