"""A goal clicked in `quadd ground`'s view in a real headless Chromium reaches a simulated
vehicle over the authenticated inbound link, and the page shows the vehicle get there.

The vehicle is the daemon's navigation and control cores (planner, path follower, position
control, mixer) flying the vehicle model of the control tests on the bundled office map in
real time; its telemetry (pose, truth, nav.path, nav.setpoint, control.status) goes to the
ground peer over UDP like the daemon's, and the goal comes back as a verified datagram.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest

from quadd.clock import MonotonicClock
from quadd.config.control import ControlConfig, PositionControlConfig
from quadd.config.estimation import MclConfig
from quadd.config.navigation import NavigationConfig
from quadd.control.core import ControlCore, TickTiming
from quadd.control.mixer import Mixer
from quadd.gridmap import load_map
from quadd.ground.runner import Ground, GroundOptions
from quadd.link.auth import Verifier
from quadd.link.chunks import split
from quadd.link.codec import decode, encode
from quadd.msg.control import Setpoint
from quadd.msg.sim import SimTruth
from quadd.msg.state import Pose
from quadd.navigation.component import make_planner
from quadd.navigation.core import NavigationCore
from tests.test_control_position import _Plant
from tests.test_ground_browser import CHROMIUM, launch
from tests.test_navigation_core import _inputs, _vel

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium not installed")
playwright = pytest.importorskip("playwright.async_api")
pytest.importorskip("aiohttp")

KEY = bytes(range(32))
SHOTS = Path(os.environ["QUADD_SCREENSHOTS"]) if os.environ.get("QUADD_SCREENSHOTS") else None
START, GOAL = (3.0, 2.0), (7.5, 3.85)  # from the office room into the corridor


class _Vehicle:
    """The simulated vehicle: receives goals on its inbound socket, flies, sends telemetry."""

    def __init__(self, clock: MonotonicClock) -> None:
        self.clock = clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.ground = ("127.0.0.1", 0)  # the ground peer's telemetry port, once it listens
        self.verifier = Verifier(KEY, 1472, window_s=5.0)
        self.nav = NavigationCore(NavigationConfig(), make_planner(NavigationConfig(), ""))
        self.ctl = ControlCore(ControlConfig(position=PositionControlConfig(mode="hold")),
                               Mixer(engage_ramp_s=0.0))
        self.plant = _Plant()
        self.plant.x, self.plant.y = START
        self.goals: list[Setpoint] = []
        self._msg_id = 0

    def _send(self, topic: str, msg) -> None:
        for d in split(encode(topic, msg), self._msg_id):
            self.sock.sendto(d, self.ground)
        self._msg_id += 1

    def _receive(self) -> tuple[Setpoint | None, int]:
        while True:
            try:
                data = self.sock.recv(2048)
            except BlockingIOError:
                return None, 0
            sender, record = self.verifier.open(data, self.clock.now())
            topic, msg = decode(record)
            assert sender == "ground" and topic == "control.setpoint"
            self.goals.append(msg)  # type: ignore[arg-type]
            self.nav.on_setpoint(msg)  # type: ignore[arg-type]
            return msg, len(self.goals)  # type: ignore[return-value]

    async def fly(self) -> None:
        dt, k, ref, sp, gen = 0.02, 0, None, None, 0
        timing = TickTiming(period_s=dt, lateness_s=0.0, dt_s=dt)
        t0 = self.clock.now()
        while True:
            t = self.clock.now()
            got, n = self._receive()
            if got is not None:
                sp, gen = got, n
            p = self.plant
            vel = _vel(t, p.x, p.y, p.vx, p.vy)
            if k % 2 == 0:
                job = self.nav.plan_job(vel)
                if job is not None:
                    for topic, msg in self.nav.plan(job, t):
                        self._send(topic, msg)
                ref = self.nav.step(t, vel) or ref
                if ref is not None:
                    self._send("nav.setpoint", ref)
            r = self.ctl.tick(t, _inputs(t, p, vel, sp, gen, ref), timing)
            p.step(r.command.nick, r.command.roll)
            if k % 5 == 0:  # 10 Hz telemetry, like the daemon's defaults
                self._send("control.status", r.status)
                self._send("state.pose", Pose(stamp=t, seq=k, x_m=p.x, y_m=p.y, yaw_rad=0.0,
                                              covariance=np.eye(3) * 1e-4, converged=True,
                                              n_particles=500))
                self._send("sim.truth", SimTruth(stamp=t, seq=k, x_m=p.x, y_m=p.y, z_m=0.6,
                                                 roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
            k += 1
            await self.clock.sleep_until(t0 + k * dt)


async def test_a_goal_clicked_in_the_view_is_flown_to(tmp_path):
    clock = MonotonicClock()
    vehicle = _Vehicle(clock)
    ground = Ground(GroundOptions(listen_host="127.0.0.1", listen_port=0, http_port=0,
                                  vehicle=vehicle.sock.getsockname(), key=KEY),
                    load_map(), MclConfig(seed=1, max_particles=500, min_particles=100))
    run = asyncio.create_task(ground.run())
    shots = SHOTS or tmp_path
    fly = None
    try:
        async with asyncio.timeout(20):
            await ground.started.wait()
        vehicle.ground = ("127.0.0.1", ground.listen_port)
        fly = asyncio.create_task(vehicle.fly())
        async with playwright.async_playwright() as pw:
            browser = await launch(pw)
            try:
                page = await browser.new_page(viewport={"width": 1600, "height": 760})
                await page.goto(ground.url)
                await page.wait_for_function("window.quaddView.mapLoaded && "
                                             "window.quaddView.positionMode", timeout=30_000)
                # the pixel of GOAL, by the page's own transform, then a real mouse click
                px = await page.evaluate(
                    """([x, y]) => { const c = document.getElementById('map');
                       const [u, v] = toPixel(c, x, y); const r = c.getBoundingClientRect();
                       return [r.left + u * r.width / c.width, r.top + v * r.height / c.height];
                    }""", list(GOAL))
                await page.mouse.click(px[0], px[1])
                await page.wait_for_function("window.quaddView.goalsSent === 1", timeout=10_000)
                await page.wait_for_function("window.quaddView.nav === 'following'",
                                             timeout=20_000)
                await asyncio.sleep(2.0)
                await page.screenshot(path=str(shots / "ground-goto.png"))
                await page.wait_for_function("window.quaddView.nav === 'reached'",
                                             timeout=60_000, polling=200)
                await asyncio.sleep(1.0)
                await page.screenshot(path=str(shots / "ground-goto-reached.png"))
            finally:
                await browser.close()
    finally:
        for t in (fly, run):
            if t is not None:
                t.cancel()
        await asyncio.gather(*(t for t in (fly, run) if t is not None), return_exceptions=True)
    assert len(vehicle.goals) == 1
    g = vehicle.goals[0]
    assert g.mode == "goto" and math.dist((g.goal_x_m, g.goal_y_m), GOAL) < 0.05  # a pixel
    assert math.dist((vehicle.plant.x, vehicle.plant.y), (g.goal_x_m, g.goal_y_m)) < 0.15
    assert (shots / "ground-goto-reached.png").stat().st_size > 20_000
    vehicle.sock.close()
