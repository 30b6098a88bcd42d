"""Scenario goals: sent over the authenticated inbound link in order; the ``goto`` report."""

from __future__ import annotations

import asyncio
import math
import os

import numpy as np
import pytest

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.config.link import LinkConfig
from quadd.daemon import Daemon
from quadd.link.inbound import Inbound
from quadd.msg.control import NavPath, NavSetpoint, Setpoint
from quadd.msg.sim import SimTruth
from quadd.sim.goals import GoalSender
from quadd.sim.navreport import goto_figures, person_clearance
from quadd.sim.scenario import Goal, load_scenario
from quadd.topics import TOPICS

KEY = os.urandom(32)


def _reached(bus: Bus, clock: SimClock, goal: tuple[float, float]) -> None:
    bus.publish("nav.setpoint", NavSetpoint(stamp=clock.now(), seq=0, goal_x_m=goal[0],
                                            goal_y_m=goal[1], state="reached"))


async def test_goals_cross_the_inbound_link_in_order_after_the_dwell() -> None:
    clock = SimClock(speed=5.0)
    bus = Bus(TOPICS)
    inbound = Inbound(LinkConfig(inbound_host="127.0.0.1"), KEY, port=0)
    daemon = Daemon([inbound], bus, clock, handle_signals=False)
    sps = bus.queue("control.setpoint", maxsize=100, msg_type=Setpoint)
    goals = [Goal(x_m=1.0, y_m=2.0, t_s=0.5, dwell_s=1.0), Goal(x_m=3.0, y_m=4.0, dwell_s=0.0)]
    async with asyncio.timeout(30):
        run = asyncio.create_task(daemon.run())
        await daemon.ready.wait()
        await daemon.contexts["inbound"].ready_event.wait()
        assert inbound.bound_port is not None
        sender = GoalSender(goals, KEY, inbound.bound_port, clock, bus)
        task = asyncio.create_task(sender.run())
        first = await sps.get()
        assert isinstance(first, Setpoint) and first.mode == "goto"
        assert (first.goal_x_m, first.goal_y_m) == (1.0, 2.0) and first.stamp >= 0.5
        _reached(bus, clock, (1.0, 2.0))
        t_reached = clock.now()
        second = await sps.get()
        assert (second.goal_x_m, second.goal_y_m) == (3.0, 4.0)
        assert clock.now() - t_reached >= 1.0 - 1e-6  # the dwell at the first goal
        _reached(bus, clock, (3.0, 4.0))
        await task
        daemon.request_stop()
        await run
    assert daemon.contexts["inbound"].counters.get("accepted") == 2
    assert sps.get_nowait() is None  # answered goals are not sent again


def _truth(t: float, x: float, y: float) -> SimTruth:
    return SimTruth(stamp=t, seq=0, x_m=x, y_m=y, z_m=0.6, roll_rad=0.0, pitch_rad=0.0,
                    yaw_rad=0.0)


def test_goto_figures_per_goal_and_totals() -> None:
    # straight along x from 0 to 2 m in 2 s (goal 1 at 2, 0), then up y to (2, 1) (goal 2)
    truth = [_truth(t, min(t, 2.0), max(0.0, t - 3.0)) for t in np.arange(0.0, 5.01, 0.01)]
    sps = [Setpoint(stamp=0.0, seq=0, mode="goto", goal_x_m=2.0, goal_y_m=0.0),
           Setpoint(stamp=0.5, seq=1, mode="goto", goal_x_m=2.0, goal_y_m=0.0),  # resend
           Setpoint(stamp=3.0, seq=2, mode="goto", goal_x_m=2.0, goal_y_m=1.0)]
    navs = [NavSetpoint(stamp=2.0, seq=0, goal_x_m=2.0, goal_y_m=0.0, state="reached"),
            NavSetpoint(stamp=4.0, seq=1, goal_x_m=2.0, goal_y_m=1.0, state="reached")]
    paths = [NavPath(stamp=0.1, seq=0, goal_x_m=2.0, goal_y_m=0.0,
                     points_m=np.zeros((2, 2), np.float32), length_m=1.6),
             NavPath(stamp=3.1, seq=1, goal_x_m=2.0, goal_y_m=1.0,
                     points_m=np.zeros((2, 2), np.float32), length_m=1.0)]
    out = goto_figures(truth, sps, navs, paths)
    assert out is not None and out["goals"] == 2 and out["reached"] == 2
    a, b = out["per_goal"]
    assert a["reached_after_s"] == pytest.approx(2.0) and b["reached_after_s"] == 1.0
    assert a["flown_m"] == pytest.approx(2.0, abs=0.02)
    assert b["flown_m"] == pytest.approx(1.0, abs=0.02)
    assert a["final_error_m"] == pytest.approx(0.0, abs=0.01)
    assert b["final_error_m"] == pytest.approx(1.0, abs=0.02)  # at 5 s it is at (2, 2)
    assert out["flown_over_planned"] == pytest.approx(3.0 / 2.6, rel=0.01)
    assert goto_figures(truth, [], navs, paths) is None


def test_the_goto_tour_goes_through_a_door_and_along_the_corridor() -> None:
    sc = load_scenario("goto")
    assert len(sc.goals) >= 4
    assert sc.pilot.hands_off_s < sc.goals[0].t_s
    room = [g for g in sc.goals if g.y_m < 3.2]  # the office room lies below the corridor
    corridor = [g for g in sc.goals if g.y_m > 3.5]
    assert room and len(corridor) >= 2
    assert max(math.dist((a.x_m, a.y_m), (b.x_m, b.y_m))
               for a in corridor for b in corridor) >= 5.0


def test_a_walking_person_is_where_the_schedule_says_and_the_report_follows() -> None:
    sc = load_scenario("avoid")
    (p,) = [o for o in sc.objects if o.walks]
    at = {t: sc.obstacles(t)[0] for t in (0.0, p.walk_start_s + 1.0, p.walk_back_s - 1.0,
                                          p.walk_back_s + 60.0)}
    ys = [o.y_m for o in at.values()]  # type: ignore[union-attr]  # a person is a Cylinder
    assert ys[0] == p.y_m and p.y_m < ys[1] < p.walk_to_y_m
    assert ys[2] == pytest.approx(p.walk_to_y_m) and ys[3] == pytest.approx(p.y_m)
    # a vehicle hovering 0.6 m beside the person's stand: clearance 0.6 − 0.2 − 0.25
    t = p.walk_back_s - 1.0
    truth = [_truth(t, p.walk_to_x_m + 0.6, p.walk_to_y_m)]
    assert person_clearance(truth, [p], 0.25, 0.1) == pytest.approx(0.15, abs=1e-6)
    start = person_clearance([_truth(0.0, p.walk_to_x_m + 0.6, p.walk_to_y_m)], [p], 0.25, 0.1)
    assert start is not None and start > 0.5  # still in the room at the start
