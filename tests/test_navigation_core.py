"""Navigation core: goals to plans to references, scan-blocked paths, unreachable goals; and
a closed loop of navigation, the control core and a vehicle model through a door."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from quadd.config.control import ControlConfig, PositionControlConfig
from quadd.config.navigation import NavigationConfig
from quadd.control.core import ControlCore, ControlInputs, TickTiming
from quadd.control.mixer import Mixer
from quadd.msg.control import NavSetpoint, Setpoint
from quadd.msg.fc import FcRc, FcStatus
from quadd.msg.state import Height, Odometry, PlanarScan, Pose, Velocity
from quadd.navigation.core import NavigationCore
from quadd.navigation.planner import GridPlanner
from tests.test_control_position import _Plant
from tests.test_navigation_planner import _planner

CFG = NavigationConfig(vehicle_radius_m=0.2, margin_m=0.1)


def _vel(t: float, x: float, y: float, vx: float = 0.0, vy: float = 0.0) -> Velocity:
    return Velocity(stamp=t, seq=0, x_m=x, y_m=y, yaw_rad=0.0, vx_mps=vx, vy_mps=vy,
                    sigma_v_mps=0.01, valid=True, map_x_m=x, map_y_m=y, map_yaw_rad=0.0,
                    map_vx_mps=vx, map_vy_mps=vy, pose_age_s=0.05, map_converged=True)


def _goto(x: float, y: float, seq: int = 0) -> Setpoint:
    return Setpoint(stamp=0.0, seq=seq, mode="goto", goal_x_m=x, goal_y_m=y)


def _planned(core: NavigationCore, vel: Velocity) -> list:
    job = core.plan_job(vel)
    assert job is not None
    return core.plan(job, vel.stamp)


def test_a_goal_gives_a_path_and_references_along_it_to_the_goal():
    core = NavigationCore(CFG, _planner())
    core.on_setpoint(_goto(7.0, 3.2))
    v = _vel(0.0, 1.0, 0.8)
    assert core.step(0.0, v) is None  # no path yet
    out = _planned(core, v)
    assert [t for t, _ in out] == ["nav.path"] and out[0][1].length_m > 6.0
    ref = core.step(0.1, v)
    assert ref is not None and ref.state == "following" and ref.remaining_m > 6.0
    assert math.hypot(ref.vx_mps, ref.vy_mps) > 0.0
    ref = core.step(0.2, _vel(0.2, 7.0, 3.17))
    assert ref is not None and ref.state == "reached" and core.goal is None


def test_an_unreachable_goal_is_reported_with_its_reason():
    core = NavigationCore(CFG, _planner())
    core.on_setpoint(_goto(4.0, 0.5))  # in the wall
    v = _vel(0.0, 1.0, 0.8)
    assert _planned(core, v) == []
    ref = core.step(0.1, v)
    assert ref is not None and ref.state == "unreachable" and ref.reason == "goal_blocked"
    core.on_setpoint(Setpoint(stamp=0.0, seq=1, mode="hold"))
    assert core.step(0.2, v) is None and core.goal is None


def test_a_scan_that_blocks_the_path_ahead_replans_around_it():
    core = NavigationCore(CFG, _planner())
    core.on_setpoint(_goto(3.5, 2.0))
    v = _vel(0.0, 1.0, 2.0)
    _planned(core, v)
    first = core.follower.path  # type: ignore[union-attr]
    assert len(first.corners_m) == 2  # straight across the room
    # a person 1 m ahead, seen as an arc of points (level frame = map frame here)
    ang = np.linspace(-1.2, 1.2, 15)
    pts = np.stack([2.0 + 0.2 * np.cos(np.pi + ang), 2.0 + 0.2 * np.sin(np.pi + ang)], axis=1)
    scan = PlanarScan(stamp=0.0, seq=0, points_m=pts - (1.0, 2.0), scan_seq=0)
    assert core.check_scan(scan, v) and core.follower is None
    assert core.step(0.05, v) is None  # no reference while replanning: control holds
    _planned(core, v)
    second = core.follower.path  # type: ignore[union-attr]
    assert len(second.corners_m) > 2 and second.length_m > first.length_m
    clear = np.hypot(*(second.points_m[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    assert clear.min() > 0.3 - 0.05  # around the person, by the inflation


def _inputs(t: float, plant: _Plant, vel: Velocity, sp: Setpoint | None, gen: int,
            nav, converged: bool = True) -> ControlInputs:
    pose = Pose(stamp=t - 0.05, seq=0, x_m=plant.x, y_m=plant.y, yaw_rad=0.0,
                covariance=np.eye(3) * (1e-4 if converged else 1.0), converged=converged,
                n_particles=500)
    odom = Odometry(stamp=t - 0.05, seq=0, x_m=plant.x, y_m=plant.y, yaw_rad=0.0, dx_m=0.0,
                    dy_m=0.0, dyaw_rad=0.0, covariance=np.eye(3), degenerate=False,
                    n_points=300, iterations=3, score=1.0, scan_seq=0)
    return ControlInputs(
        rc=FcRc(stamp=t, seq=0, nick=0.0, roll=0.0, yaw=0.0, gas=0.6, autonomy=True),
        fc_status=FcStatus(stamp=t, seq=0, link_ok=True),
        height=Height(stamp=t, seq=0, z_m=0.6, vz_mps=0.0, variance_m2=1e-4),
        odom=odom, odom_gen=1, pose=pose, pose_gen=1, velocity=vel, setpoint=sp,
        setpoint_gen=gen, nav=nav)


def _nav_step(nav: NavigationCore, t: float, vel: Velocity, ref: NavSetpoint | None
              ) -> NavSetpoint | None:
    """One navigation step: the plan if one is due (inline), the newest reference."""
    job = nav.plan_job(vel)
    if job is not None:
        nav.plan(job, t)
    return nav.step(t, vel) or ref


def _door_goto() -> tuple[GridPlanner, NavigationCore, ControlCore, _Plant, Setpoint]:
    """The closed loop of the go-to tests: the plant at (1.0, 0.8) in the office room, the
    navigation given the goal (7.0, 3.2) beyond the door, position control in hold."""
    planner = _planner()
    nav = NavigationCore(CFG, planner)
    ctl = ControlCore(ControlConfig(position=PositionControlConfig(mode="hold")),
                      Mixer(engage_ramp_s=0.0))
    plant = _Plant()
    plant.x, plant.y = 1.0, 0.8
    sp = _goto(7.0, 3.2)
    nav.on_setpoint(sp)
    return planner, nav, ctl, plant, sp


def test_closed_loop_through_the_door_reaches_the_goal_with_clearance():
    planner, nav, ctl, plant, sp = _door_goto()
    gen, ref = 1, None
    dt = 0.02
    timing = TickTiming(period_s=dt, lateness_s=0.0, dt_s=dt)
    flown, clear, prev = 0.0, [], (plant.x, plant.y)
    for k in range(int(60 / dt)):
        t = k * dt
        vel = _vel(t, plant.x, plant.y, plant.vx, plant.vy)
        if k % 2 == 0:  # navigation at 25 Hz
            ref = _nav_step(nav, t, vel, ref)
        r = ctl.tick(t, _inputs(t, plant, vel, sp, gen, ref), timing)
        plant.step(r.command.nick, r.command.roll)
        flown += math.dist(prev, (plant.x, plant.y))
        prev = (plant.x, plant.y)
        clear.append(float(planner.clearance_at(np.array([[plant.x, plant.y]]))[0]))
        if r.status.position_mode == "hold" and k > 10:
            break
    assert r.status.position_mode == "hold", "the goal was not reached in 60 s"
    for _ in range(100):  # hold the goal 2 s
        t += dt
        r = ctl.tick(t, _inputs(t, plant, _vel(t, plant.x, plant.y, plant.vx, plant.vy), sp,
                                gen, ref), timing)
        plant.step(r.command.nick, r.command.roll)
    assert math.hypot(plant.x - 7.0, plant.y - 3.2) < 0.15
    assert min(clear) - CFG.vehicle_radius_m >= 0.05  # never nearer a wall than the margin/2
    shortest = planner.plan((1.0, 0.8), (7.0, 3.2)).length_m
    assert flown < 1.2 * shortest


def test_pose_lost_mid_tour_releases_nick_and_roll_on_that_tick_and_never_engages() -> None:
    """MCL loses its pose (converged → False) 4 s into a go-to through the door and finds it
    again 3 s later: on the first 20 ms tick with the lost pose the program's nick/roll part is
    zero, on every tick with it position control is off, and the go-to flies on after."""
    _, nav, ctl, plant, sp = _door_goto()
    ref, dt = None, 0.02
    timing = TickTiming(period_s=dt, lateness_s=0.0, dt_s=dt)
    lost_from, lost_until = 4.0, 7.0
    parts, engaged_on_lost, first_lost = [], 0, None
    for k in range(int(12 / dt)):
        t = k * dt
        lost = lost_from <= t < lost_until
        vel = dataclasses.replace(_vel(t, plant.x, plant.y, plant.vx, plant.vy),
                                  map_converged=not lost)
        if k % 2 == 0:  # navigation at 25 Hz
            ref = _nav_step(nav, t, vel, ref)
        r = ctl.tick(t, _inputs(t, plant, vel, sp, 1, ref, converged=not lost), timing)
        plant.step(r.command.nick, r.command.roll)
        part = math.hypot(r.command.nick, r.command.roll)
        parts.append((t, part, r.status.position_engaged))
        if lost:
            engaged_on_lost += bool(r.status.position_engaged)
            if first_lost is None:
                first_lost = part
    before = [p for t, p, _ in parts if 3.0 <= t < lost_from]
    assert max(before) > 0.01  # the program was flying nick/roll before the loss
    assert first_lost == 0.0  # released on the first tick: within 20 ms
    assert engaged_on_lost == 0
    assert max(p for t, p, _ in parts if lost_from <= t < lost_until) == 0.0
    assert any(e for t, _, e in parts if t >= lost_until)  # engages again once found


def test_collision_prevention_slows_for_what_the_scan_sees_ahead():
    core = NavigationCore(CFG, _planner())
    core.on_setpoint(_goto(3.5, 2.0))
    v = _vel(0.0, 1.0, 2.0)
    _planned(core, v)
    free = core.step(0.0, v)
    assert free is not None and free.speed_limit_mps == pytest.approx(0.5)  # the planner's
    # beside the path, 0.6 m ahead and 0.4 m to the side (a door's jamb): no limit
    jamb = PlanarScan(stamp=0.0, seq=0, points_m=np.array([[0.6, 0.4], [0.6, 0.45]]),
                      scan_seq=0)
    assert not core.check_scan(jamb, v)
    assert core.step(0.05, v).speed_limit_mps == pytest.approx(0.5)  # type: ignore[union-attr]
    # two points in the band the vehicle sweeps (0.2 m aside), 0.8 m ahead: too few to block,
    # but it slows
    scan = PlanarScan(stamp=0.0, seq=0, points_m=np.array([[0.8, 0.15], [0.8, 0.17]]),
                      scan_seq=0)
    assert not core.check_scan(scan, v)
    slow = core.step(0.1, v)
    d = 0.8 - CFG.vehicle_radius_m - CFG.safety_distance_m
    assert slow is not None and slow.speed_limit_mps == pytest.approx(
        math.sqrt(2 * CFG.decel_mps2 * d))
    behind = PlanarScan(stamp=0.0, seq=1, points_m=np.array([[-0.5, 0.0]]), scan_seq=1)
    core.check_scan(behind, v)
    assert core.step(0.2, v).speed_limit_mps == pytest.approx(0.5)  # type: ignore[union-attr]
