"""The position controller on its own: cascade, limits, anti-windup, feed-forward, frames."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.config.control import PositionControlConfig
from quadd.control.position import GRAVITY_MPS2, PositionController

TILT_FULL = 0.35
DT = 0.02


def _ctrl(limit: float = 0.2, **kw) -> PositionController:
    return PositionController.from_config(PositionControlConfig(**kw), limit)


class _Plant:
    """A hovering vehicle seen by the controller: the FlightCtrl's attitude as a 0.12 s lag
    of the stick, acceleration g·tan(tilt), linear drag, and a disturbance acceleration."""

    def __init__(self, yaw: float = 0.0) -> None:
        self.x = self.y = self.vx = self.vy = 0.0
        self.roll = self.pitch = 0.0
        self.yaw = yaw

    def step(self, nick: float, roll: float, dist=(0.0, 0.0), dt: float = DT) -> None:
        k = 1 - math.exp(-dt / 0.12)
        self.pitch += (nick * TILT_FULL - self.pitch) * k
        self.roll += (roll * TILT_FULL - self.roll) * k
        af, al = GRAVITY_MPS2 * math.tan(self.pitch), -GRAVITY_MPS2 * math.tan(self.roll)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ax = c * af - s * al - 0.6 * self.vx + dist[0]
        ay = s * af + c * al - 0.6 * self.vy + dist[1]
        self.vx += ax * dt
        self.vy += ay * dt
        self.x += self.vx * dt
        self.y += self.vy * dt


def _fly(ctrl, plant, target, seconds, dist=(0.0, 0.0), ff=lambda t: (0.0, 0.0),
         ref=None):
    errs = []
    for i in range(int(seconds / DT)):
        t = i * DT
        tx, ty = ref(t) if ref else target
        fx, fy = ff(t)
        out = ctrl.step(plant.x, plant.y, plant.vx, plant.vy, plant.yaw, tx, ty, DT, fx, fy)
        plant.step(out.nick, out.roll, dist)
        errs.append(math.hypot(tx - plant.x, ty - plant.y))
    return errs


def test_hold_against_a_steady_push_settles_on_the_target():
    ctrl, plant = _ctrl(), _Plant()
    errs = _fly(ctrl, plant, (0.0, 0.0), 20.0, dist=(0.3, -0.2))
    assert max(errs[-100:]) < 0.01  # the integral took the push
    assert max(errs) < 0.15


def test_a_far_target_is_flown_at_the_speed_limit_without_windup_overshoot():
    ctrl, plant = _ctrl(max_speed_mps=0.5), _Plant()
    peak_speed = 0.0
    xs = []
    for _ in range(int(20 / DT)):
        out = ctrl.step(plant.x, plant.y, plant.vx, plant.vy, 0.0, 5.0, 0.0, DT)
        plant.step(out.nick, out.roll)
        peak_speed = max(peak_speed, math.hypot(plant.vx, plant.vy))
        xs.append(plant.x)
        assert math.hypot(out.vx_sp, out.vy_sp) <= 0.5 + 1e-9
    assert peak_speed < 0.55
    assert max(xs) - 5.0 < 0.05  # no overshoot from an integral wound up on the way
    assert abs(xs[-1] - 5.0) < 0.01


@settings(max_examples=60, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 5), st.floats(-5, 5),
       st.floats(-math.pi, math.pi), st.floats(0.01, 0.2))
def test_the_output_never_leaves_the_limit(x, y, vx, vy, yaw, limit):
    ctrl = _ctrl(limit=limit)
    for _ in range(3):
        out = ctrl.step(x, y, vx, vy, yaw, 0.0, 0.0, DT)
        assert abs(out.nick) <= limit + 1e-12 and abs(out.roll) <= limit + 1e-12


def test_the_heading_frame_output_follows_the_yaw():
    # facing +y (yaw 90°), a target at +x is to the right: right side down = positive roll
    out = _ctrl().step(0.0, 0.0, 0.0, 0.0, math.pi / 2, 0.2, 0.0, DT)
    assert out.roll > 0.01 and abs(out.nick) < 1e-9
    out = _ctrl().step(0.0, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, DT)  # facing +x: nose down
    assert out.nick > 0.01 and abs(out.roll) < 1e-9


def test_feed_forward_removes_the_lag_behind_a_moving_reference():
    ref = lambda t: (0.3 * t, 0.0)  # noqa: E731
    ff = lambda t: (0.3, 0.0)  # noqa: E731
    lag_ff = _fly(_ctrl(), _Plant(), None, 10.0, ff=ff, ref=ref)
    lag = _fly(_ctrl(), _Plant(), None, 10.0, ref=ref)
    assert lag[-1] == pytest.approx(0.3 / 1.5, rel=0.1)  # the position P trails by v/Kp
    assert lag_ff[-1] < 0.03


def test_reset_forgets_the_integral():
    ctrl, plant = _ctrl(), _Plant()
    _fly(ctrl, plant, (0.0, 0.0), 5.0, dist=(0.3, 0.0))
    assert math.hypot(*ctrl.integral) > 0.1
    ctrl.reset()
    assert ctrl.integral == (0.0, 0.0)
