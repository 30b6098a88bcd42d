"""Position control inside the pure control core: engagement, pose loss, pilot override,
goals, and the mixer's bound on the result."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.config.control import ControlConfig, PositionControlConfig
from quadd.control.core import ControlCore, ControlInputs, TickTiming
from quadd.control.mixer import Mixer
from quadd.msg.control import NavSetpoint, Setpoint
from quadd.msg.fc import FcRc, FcStatus
from quadd.msg.state import Height, Odometry, Pose, Velocity

PERIOD = 0.02
TIMING = TickTiming(period_s=PERIOD, lateness_s=0.0, dt_s=PERIOD)


def _core(mode: str = "hold") -> ControlCore:
    cfg = ControlConfig(position=PositionControlConfig(mode=mode))
    return ControlCore(cfg, Mixer(engage_ramp_s=0.0))


def _inputs(t: float, *, x: float = 1.0, y: float = 2.0, converged: bool = True,
            nick: float = 0.0, roll: float = 0.0, pose_age: float = 0.05,
            setpoint: Setpoint | None = None, setpoint_gen: int = 0, sigma: float = 0.01,
            map_dx: float = 0.0) -> ControlInputs:
    """One tick's inputs: the vehicle at (x, y) in both frames (odom = map), the pose's σ
    ``sigma`` [m, rad]; ``map_dx`` shifts the map pose against the odometry (a filter
    jump)."""
    rc = FcRc(stamp=t, seq=0, nick=nick, roll=roll, yaw=0.0, gas=0.6, autonomy=True)
    pose = Pose(stamp=t - pose_age, seq=0, x_m=x + map_dx, y_m=y, yaw_rad=0.0,
                covariance=np.eye(3) * sigma ** 2, converged=converged, n_particles=500,
                odom_seq=0)
    odom = Odometry(stamp=t - 0.05, seq=0, x_m=x, y_m=y, yaw_rad=0.0, dx_m=0.0, dy_m=0.0,
                    dyaw_rad=0.0, covariance=np.eye(3), degenerate=False, n_points=300,
                    iterations=3, score=1.0, scan_seq=0)
    vel = Velocity(stamp=t, seq=0, x_m=x, y_m=y, yaw_rad=0.0, vx_mps=0.0, vy_mps=0.0,
                   sigma_v_mps=0.01, valid=True, map_x_m=x + map_dx, map_y_m=y, map_yaw_rad=0.0,
                   map_vx_mps=0.0, map_vy_mps=0.0, pose_age_s=pose_age,
                   map_converged=converged)
    return ControlInputs(
        rc=rc, fc_status=FcStatus(stamp=t, seq=0, link_ok=True),
        height=Height(stamp=t, seq=0, z_m=0.6, vz_mps=0.0, variance_m2=1e-4),
        odom=odom, odom_gen=1, pose=pose, pose_gen=1, velocity=vel,
        setpoint=setpoint, setpoint_gen=setpoint_gen)


def test_hold_engages_on_a_converged_pose_and_pushes_back_to_the_target():
    core = _core()
    r = core.tick(0.0, _inputs(0.0), TIMING)  # captures (1, 2)
    assert r.status.position_engaged and r.status.target_x_m == 1.0
    r = core.tick(PERIOD, _inputs(PERIOD, x=1.3), TIMING)  # blown 30 cm along +x
    assert r.command.nick < 0  # nose up: accelerate back along −x
    assert r.status.position_error_m == pytest.approx(0.3)


@pytest.mark.parametrize("sigma", [0.01, 1.0])
def test_never_engaged_on_an_unconverged_pose(sigma: float):
    """Never converged since start: neither a spread nor a tight unclaimed pose engages."""
    core = _core()
    for k in range(100):
        t = k * PERIOD
        r = core.tick(t, _inputs(t, x=1.0 + 0.01 * k, converged=False, sigma=sigma), TIMING)
        assert not r.status.position_engaged
        assert r.command.nick == 0.0 and r.command.roll == 0.0
        assert r.alarms["position_lost"]
    assert core.position.target is None  # nothing was captured from an unconverged pose


def test_pose_loss_releases_nick_and_roll_on_that_very_tick():
    core = _core()
    core.tick(0.0, _inputs(0.0), TIMING)
    for k in range(1, 20):  # engaged, pushing back against an offset
        r = core.tick(k * PERIOD, _inputs(k * PERIOD, x=1.2), TIMING)
    assert r.command.nick != 0.0 and r.status.position_engaged
    t = 20 * PERIOD
    r = core.tick(t, _inputs(t, x=1.2, converged=False, sigma=1.0), TIMING)  # MCL lost it
    assert r.command.nick == 0.0 and r.command.roll == 0.0  # within one 20 ms tick
    assert r.alarms["position_lost"] and not r.status.position_engaged
    assert r.command.active and r.status.height_target_m == 0.6  # height and yaw go on
    r = core.tick(t + PERIOD, _inputs(t + PERIOD, x=1.2, pose_age=0.8), TIMING)  # stale
    assert r.command.nick == 0.0 and r.alarms["position_lost"]
    r = core.tick(t + 2 * PERIOD, _inputs(t + 2 * PERIOD, x=1.2), TIMING)  # back: same target
    assert r.status.position_engaged and r.status.target_x_m == 1.0


def test_the_pilot_deflecting_the_sticks_flies_and_the_hold_recaptures_on_release():
    core = _core()
    core.tick(0.0, _inputs(0.0), TIMING)
    r = core.tick(PERIOD, _inputs(PERIOD, x=1.5, nick=0.3), TIMING)
    assert not r.status.position_engaged and r.command.nick == 0.0
    assert not r.alarms["position_lost"]
    r = core.tick(2 * PERIOD, _inputs(2 * PERIOD, x=2.0), TIMING)
    assert r.status.position_engaged and r.status.target_x_m == 2.0


def _ref(t: float, state: str = "following", **kw) -> NavSetpoint:
    return NavSetpoint(stamp=t, seq=0, goal_x_m=3.0, goal_y_m=2.0, state=state, **kw)


def test_goto_follows_the_path_reference_then_holds_the_goal():
    core = _core(mode="off")
    r = core.tick(0.0, _inputs(0.0), TIMING)
    assert not r.status.position_engaged and r.status.position_mode == "off"
    sp = Setpoint(stamp=0.0, seq=0, mode="goto", goal_x_m=3.0, goal_y_m=2.0)
    t = PERIOD
    r = core.tick(t, _inputs(t, setpoint=sp, setpoint_gen=1), TIMING)
    assert r.status.position_mode == "goto"  # no path yet: it holds where it is
    assert r.status.target_x_m == 1.0 and abs(r.command.nick) < 0.01
    t += PERIOD
    ref = _ref(t, x_m=1.0, y_m=2.0, vx_mps=0.3, speed_limit_mps=0.3, remaining_m=2.0)
    r = core.tick(t, dataclasses.replace(_inputs(t, setpoint=sp, setpoint_gen=1), nav=ref),
                  TIMING)
    assert r.command.nick > 0.05  # the feed-forward along +x
    assert r.status.position_error_m == pytest.approx(2.0)  # to the goal
    t += PERIOD
    old = _ref(t - 1.0, x_m=1.0, y_m=2.0, vx_mps=0.3, speed_limit_mps=0.3)
    r = core.tick(t, dataclasses.replace(_inputs(t, setpoint=sp, setpoint_gen=1), nav=old),
                  TIMING)
    assert r.status.target_x_m == 1.0  # a stale reference is not followed: hold
    t += PERIOD
    r = core.tick(t, dataclasses.replace(_inputs(t, x=2.95, setpoint=sp, setpoint_gen=1),
                                         nav=_ref(t, "reached")), TIMING)
    assert r.status.position_mode == "hold" and r.status.target_x_m == 3.0
    assert any(e.name == "control.goal_reached" for e in r.events)


def test_an_unreachable_goal_holds_where_the_vehicle_is():
    core = _core(mode="off")
    sp = Setpoint(stamp=0.0, seq=0, mode="goto", goal_x_m=3.0, goal_y_m=2.0)
    core.tick(0.0, _inputs(0.0, setpoint=sp, setpoint_gen=1), TIMING)
    r = core.tick(PERIOD, dataclasses.replace(
        _inputs(PERIOD, x=1.1, setpoint=sp, setpoint_gen=1),
        nav=_ref(PERIOD, "unreachable", reason="goal_blocked")), TIMING)
    assert r.status.position_mode == "hold" and r.status.target_x_m == 1.1
    ev = [e for e in r.events if e.name == "control.goal_unreachable"]
    assert ev and ev[0].fields["reason"] == "goal_blocked" and ev[0].level == "warning"


def test_bad_position_setpoints_are_refused_whole_and_counted():
    core = _core(mode="off")
    for gen, sp in enumerate([Setpoint(stamp=0.0, seq=0, mode="goto"),
                              Setpoint(stamp=0.0, seq=1, mode="fly"),
                              Setpoint(stamp=0.0, seq=2, goal_x_m=1.0),
                              Setpoint(stamp=0.0, seq=3, mode="goto", goal_x_m=math.nan,
                                       goal_y_m=0.0, height_m=0.9)], start=1):
        r = core.tick(gen * PERIOD, _inputs(gen * PERIOD, setpoint=sp, setpoint_gen=gen),
                      TIMING)
        assert [e.counter for e in r.events if e.counter] == ["bad_setpoints"]
        assert r.status.position_mode == "off" and r.status.height_target_m == 0.6


@settings(max_examples=80, deadline=None)
@given(st.floats(-30, 30), st.floats(-30, 30), st.floats(-1, 1), st.floats(-1, 1))
def test_the_program_part_stays_within_the_mixer_bound(x, y, nick, roll):
    core = _core()
    core.tick(0.0, _inputs(0.0, x=0.0, y=0.0), TIMING)
    for k in range(1, 4):
        t = k * PERIOD
        r = core.tick(t, _inputs(t, x=x, y=y, nick=nick, roll=roll), TIMING)
        assert abs(r.status.program_nick) <= 0.2 + 1e-9
        assert abs(r.status.program_roll) <= 0.2 + 1e-9
        assert r.status.program_fraction <= 0.2 + 1e-9


def _engaged_at(core: ControlCore, x: float, ticks: int) -> float:
    """Tick ``ticks`` times engaged on a converged pose at x; returns the next tick's time."""
    for k in range(ticks):
        r = core.tick(k * PERIOD, _inputs(k * PERIOD, x=x), TIMING)
    assert r.status.position_engaged
    return ticks * PERIOD


def test_a_withdrawn_claim_on_a_tight_consistent_pose_keeps_holding():
    """An unmapped person makes MCL withdraw its claim; the particles stay put: the program
    keeps holding (no release) and goes on when the claim is back."""
    core = _core()
    t = _engaged_at(core, 1.0, 5)
    for _ in range(50):  # 1 s unconfirmed, the vehicle blown 10 cm off
        r = core.tick(t, _inputs(t, x=1.1, converged=False), TIMING)
        assert r.status.position_engaged and not r.alarms["position_lost"]
        assert r.status.target_x_m == 1.0 and r.command.nick < 0  # back to the held point
        t += PERIOD
    r = core.tick(t, _inputs(t, x=1.1), TIMING)  # confirmed again
    assert r.status.position_engaged and r.status.target_x_m == 1.0


def test_a_goto_flies_on_while_the_pose_is_unconfirmed():
    core = _core()
    t = _engaged_at(core, 1.0, 3)
    sp = Setpoint(stamp=t, seq=0, mode="goto", goal_x_m=3.0, goal_y_m=2.0)
    ref = NavSetpoint(stamp=t, seq=0, goal_x_m=3.0, goal_y_m=2.0, state="following", x_m=1.5,
                      y_m=2.0, vx_mps=0.3, vy_mps=0.0, speed_limit_mps=0.3)
    inp = dataclasses.replace(_inputs(t, x=1.2, setpoint=sp, setpoint_gen=1), nav=ref)
    r = core.tick(t, inp, TIMING)
    assert r.status.position_mode == "goto" and r.status.target_x_m == pytest.approx(1.5)
    t += PERIOD
    ref = dataclasses.replace(ref, stamp=t, x_m=1.6)
    inp = dataclasses.replace(_inputs(t, x=1.2, converged=False, setpoint=sp,
                                      setpoint_gen=1), nav=ref)
    r = core.tick(t, inp, TIMING)  # unconfirmed: the path's reference is still flown
    assert r.status.position_engaged and r.status.target_x_m == pytest.approx(1.6)
    assert r.command.nick > 0 and not r.alarms["position_lost"]


def test_a_withdrawn_claim_that_lasts_or_jumps_is_a_loss():
    hold_s = PositionControlConfig().unconfirmed_max_s
    core = _core()
    t = _engaged_at(core, 1.0, 5)
    t0 = t - PERIOD  # the last converged pose's tick
    while t - t0 <= hold_s + 0.1:
        r = core.tick(t, _inputs(t, converged=False), TIMING)
        lost = r.alarms["position_lost"]
        assert lost == (t - 0.05 - (t0 - 0.05) > hold_s) and r.status.position_engaged != lost
        t += PERIOD
    assert lost and r.command.nick == 0.0
    r = core.tick(t, _inputs(t, converged=False), TIMING)  # a loss ends only with a claim
    assert r.alarms["position_lost"]
    core = _core()
    t = _engaged_at(core, 1.0, 5)
    r = core.tick(t, _inputs(t, converged=False, map_dx=0.15), TIMING)
    assert r.status.position_engaged  # within unconfirmed_jump_m of the odometry
    r = core.tick(t + PERIOD, _inputs(t + PERIOD, converged=False, map_dx=0.5), TIMING)
    assert r.alarms["position_lost"] and r.command.nick == 0.0 and r.command.roll == 0.0


def test_a_goto_faces_its_path_and_waits_for_the_turn_before_flying_blind():
    """A path behind the vehicle: the yaw target turns to the path's direction and the
    feed-forward waits until the laser's field of view looks that way."""
    from quadd.control.position import seen_ahead

    assert seen_ahead(1.0, 0.0, 0.0) == 1.0 and seen_ahead(0.5, 0.5, 0.0) == 1.0
    assert seen_ahead(0.0, 1.0, 0.0) == pytest.approx(0.5)  # 90°: half
    assert seen_ahead(-1.0, 0.0, 0.0) == 0.0 and seen_ahead(-1.0, 0.0, math.pi) == 1.0
    core = _core()
    t = _engaged_at(core, 1.0, 3)
    sp = Setpoint(stamp=t, seq=0, mode="goto", goal_x_m=-3.0, goal_y_m=2.0, goal_yaw_rad=0.5)
    ref = NavSetpoint(stamp=t, seq=0, goal_x_m=-3.0, goal_y_m=2.0, state="following", x_m=1.0,
                      y_m=2.0, vx_mps=-0.3, vy_mps=0.0, speed_limit_mps=0.3)
    r = core.tick(t, dataclasses.replace(_inputs(t, setpoint=sp, setpoint_gen=1), nav=ref),
                  TIMING)
    assert abs(core.yaw.target_rad) == pytest.approx(math.pi)  # facing the path (−x)
    assert r.command.nick == pytest.approx(0.0, abs=1e-9)  # no feed-forward while blind
    t += PERIOD
    done = NavSetpoint(stamp=t, seq=1, goal_x_m=-3.0, goal_y_m=2.0, state="reached",
                       x_m=-3.0, y_m=2.0)
    core.tick(t, dataclasses.replace(_inputs(t, x=-3.0, setpoint=sp, setpoint_gen=1),
                                     nav=done), TIMING)
    assert core.yaw.target_rad == pytest.approx(0.5)  # the goal's own yaw at the goal
