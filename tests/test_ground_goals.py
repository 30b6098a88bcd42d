"""Goals from the ground: validation, the POST /goal handler over real HTTP, and
`quadd goto --vehicle` against a real inbound port with a telemetry stream."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import urllib.request

import pytest

from quadd.ground.goals import GoalError, GoalSender, goal_setpoint
from quadd.msg.control import Setpoint


def test_goal_requests_become_setpoints_or_are_refused():
    sp = goal_setpoint({"x_m": 3, "y_m": -1.5, "yaw_deg": 90}, 12.0, 4)
    assert (sp.mode, sp.goal_x_m, sp.goal_y_m, sp.stamp, sp.seq) == ("goto", 3.0, -1.5, 12.0, 4)
    assert sp.goal_yaw_rad == pytest.approx(math.pi / 2)
    assert goal_setpoint({"mode": "off"}, 0.0, 0).mode == "off"
    for bad in ({"x_m": 1.0}, {"x_m": "1", "y_m": 0}, {"x_m": math.nan, "y_m": 0},
                {"x_m": 1, "y_m": 2, "mode": "fly"}, {"x_m": 1, "y_m": 2, "z": 1},
                {"x_m": True, "y_m": 0}, {"x_m": 1e9, "y_m": 0}):
        with pytest.raises(GoalError):
            goal_setpoint(bad, 0.0, 0)


def test_the_sender_needs_a_link_and_the_vehicle_clock():
    sent: list[Setpoint] = []
    assert GoalSender(None, lambda: True, lambda: 0.0).handle({"x_m": 1, "y_m": 1})[0] == 503
    unsynced = GoalSender(sent.append, lambda: False, lambda: 0.0)
    assert unsynced.handle({"x_m": 1, "y_m": 1})[0] == 503
    ok = GoalSender(sent.append, lambda: True, lambda: 7.5)
    assert ok.handle({"x_m": 1, "y_m": "x"})[0] == 400
    status, answer = ok.handle({"x_m": 1, "y_m": 2})
    assert status == 202 and answer["sent"] and len(sent) == 1 and sent[0].stamp == 7.5


async def test_post_goal_over_http():
    pytest.importorskip("aiohttp")
    from quadd.ground.web import WebView

    sent: list[Setpoint] = []
    view = WebView(lambda: {}, {"width": 1}, port=0,
                   on_goal=GoalSender(sent.append, lambda: True, lambda: 1.0).handle)
    url = await view.start()
    task = asyncio.create_task(view.run())
    try:
        def post(body: bytes) -> tuple[int, dict]:
            req = urllib.request.Request(url + "goal", data=body,
                                         headers={"Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(req, timeout=5) as r:
                    return r.status, json.loads(r.read())
            except urllib.error.HTTPError as exc:
                return exc.code, json.loads(exc.read())

        async with asyncio.timeout(20):
            good = await asyncio.to_thread(post, json.dumps({"x_m": 2.5, "y_m": 1.0}).encode())
            bad = await asyncio.to_thread(post, b"not json")
            worse = await asyncio.to_thread(post, b"[1, 2]")
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    assert good == (202, {"sent": True, "mode": "goto", "x_m": 2.5, "y_m": 1.0,
                          "yaw_rad": None})
    assert bad[0] == 400 and worse[0] == 400
    assert [(s.goal_x_m, s.goal_y_m) for s in sent] == [(2.5, 1.0)]


async def test_quadd_goto_straight_to_the_vehicle(tmp_path):
    """The CLI syncs to the vehicle's clock from its telemetry, sends an authenticated goal the
    real inbound component accepts, and exits 0 when nav.setpoint says reached."""
    import argparse

    from quadd.bus import Bus
    from quadd.cli.goto import _via_vehicle
    from quadd.clock import MonotonicClock
    from quadd.component import Context
    from quadd.config.link import LinkConfig
    from quadd.link.auth import load_key, write_key
    from quadd.link.codec import encode
    from quadd.link.inbound import Inbound
    from quadd.logsetup import get_logger
    from quadd.msg.control import NavSetpoint
    from quadd.topics import TOPICS

    key_file = tmp_path / "key"
    write_key(key_file)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    inbound_port = probe.getsockname()[1]
    probe.close()
    bus = Bus(TOPICS)
    clock = MonotonicClock()
    ctx = Context(name="inbound", bus=bus, clock=clock, log=get_logger("test"))
    inbound = Inbound(LinkConfig(inbound_host="127.0.0.1", inbound_port=inbound_port,
                                 key_file=str(key_file)), load_key(str(key_file)))
    bus.bind_loop()
    setpoints = bus.queue("control.setpoint", 8, Setpoint)
    listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listen.bind(("127.0.0.1", 0))
    listen_port = listen.getsockname()[1]
    listen.close()
    args = argparse.Namespace(x=2.0, y=3.0, yaw=None, hold=False, key=str(key_file),
                              vehicle=("127.0.0.1", inbound_port),
                              listen=("127.0.0.1", listen_port), timeout=20.0, no_wait=False)
    tele = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    async def vehicle() -> None:
        state, seq = "following", 0
        while True:
            if len(setpoints):
                sp = setpoints.get_nowait()
                assert sp is not None and (sp.goal_x_m, sp.goal_y_m) == (2.0, 3.0)
                state = "reached"
            msg = NavSetpoint(stamp=clock.now(), seq=seq, goal_x_m=2.0, goal_y_m=3.0,
                              state=state, remaining_m=1.0)
            tele.sendto(encode("nav.setpoint", msg), ("127.0.0.1", listen_port))
            seq += 1
            await asyncio.sleep(0.05)

    tasks = [asyncio.create_task(inbound.run(ctx)), asyncio.create_task(vehicle())]
    try:
        async with asyncio.timeout(30):
            code = await _via_vehicle(args)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        tele.close()
    assert code == 0
    assert ctx.counters.get("accepted", 0) >= 1


def test_the_view_state_carries_the_path_the_progress_and_the_mode():
    import numpy as np

    from quadd.ground.view import ViewState
    from quadd.msg.control import ControlStatus, NavPath, NavSetpoint
    from quadd.msg.state import Pose

    v = ViewState()
    v.on_message("nav.path", NavPath(stamp=1.0, seq=0, goal_x_m=5.0, goal_y_m=1.0,
                                     points_m=np.array([[1, 1], [3, 2], [5, 1]], np.float32),
                                     length_m=4.5))
    v.on_message("state.pose", Pose(stamp=1.1, seq=0, x_m=1.2, y_m=1.1, yaw_rad=0.0,
                                    covariance=np.eye(3) * 1e-4, converged=True,
                                    n_particles=500))
    v.on_message("nav.setpoint", NavSetpoint(stamp=1.2, seq=0, goal_x_m=5.0, goal_y_m=1.0,
                                             state="following", remaining_m=4.2,
                                             speed_limit_mps=0.4))
    v.on_message("control.status", ControlStatus(stamp=1.2, seq=0, period_s=0.02,
                                                 lateness_s=0.0, overruns=0, engaged=True,
                                                 position_mode="goto", position_engaged=True,
                                                 position_error_m=4.0))
    snap = json.loads(json.dumps(v.snapshot()))  # JSON-able
    assert snap["path"] == [[1.0, 1.0], [3.0, 2.0], [5.0, 1.0]] and snap["goal"] == [5.0, 1.0]
    assert snap["flown"] == [[1.2, 1.1]]
    assert snap["nav"]["state"] == "following" and snap["nav"]["remaining_m"] == 4.2
    assert snap["position"] == {"mode": "goto", "engaged": True, "error_m": 4.0}
