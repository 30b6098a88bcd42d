"""`quadd ground` end to end: telemetry in over UDP, MCL, authenticated poses out, and the web
view in a real headless Chromium showing the particles converge (screenshots kept)."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from quadd.clock import MonotonicClock
from quadd.config.estimation import MclConfig
from quadd.gridmap import load_map
from quadd.ground.runner import Ground, GroundOptions
from quadd.link.auth import Verifier
from quadd.link.chunks import split
from quadd.link.codec import decode, encode
from quadd.msg.sim import SimTruth
from quadd.msg.state import Height
from tests.test_mcl_synthetic import LAB_FLIGHT, Flight, path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian chromium not installed")
playwright = pytest.importorskip("playwright.async_api")
pytest.importorskip("aiohttp")

KEY = bytes(range(32))


def launch(pw):
    """Debian's Chromium, headless, without the background services a test does not need."""
    return pw.chromium.launch(
        executable_path=CHROMIUM,
        args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run"])
SHOTS = Path(os.environ.get("QUADD_SCREENSHOTS", "")) if os.environ.get("QUADD_SCREENSHOTS") \
    else None


async def _fly(port: int, flight: Flight, n: int, clock: MonotonicClock, period_s: float):
    """Send scans and odometry of the synthetic flight as telemetry (chunked datagrams)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    t0 = clock.now()
    msg_id = 0
    try:
        for k in range(n):
            odom, planar = flight.messages(k)
            # the vehicle's stamps: its own clock, so the ground learns the time base
            now = t0 + k * period_s
            odom, planar = replace(odom, stamp=now), replace(planar, stamp=now)
            x, y, yaw = flight.truth[k]
            truth = SimTruth(stamp=now, seq=k, x_m=x, y_m=y, z_m=0.6, roll_rad=0.0,
                             pitch_rad=0.0, yaw_rad=yaw)
            height = Height(stamp=now, seq=k, z_m=0.6 + 0.02 * np.sin(k / 5), vz_mps=0.0,
                            variance_m2=1e-4)
            for topic, msg in (("laser.planar", planar), ("state.odometry", odom),
                               ("sim.truth", truth), ("state.height", height)):
                for d in split(encode(topic, msg), msg_id):
                    sock.sendto(d, ("127.0.0.1", port))
                msg_id += 1
            await clock.sleep_until(t0 + (k + 1) * period_s)
    finally:
        sock.close()


async def test_ground_view_shows_particles_converging(tmp_path):
    grid = load_map()
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.setblocking(False)
    ground = Ground(GroundOptions(listen_host="127.0.0.1", listen_port=0,
                                  vehicle=vehicle.getsockname(), key=KEY, http_port=0),
                    grid, MclConfig(seed=3))
    run = asyncio.create_task(ground.run())
    shots = SHOTS or tmp_path
    try:
        async with asyncio.timeout(60):
            await ground.started.wait()
        poses = path(LAB_FLIGHT)
        flight = Flight(grid, poses, seed=5)
        async with playwright.async_playwright() as pw:
            browser = await launch(pw)
            try:
                page = await browser.new_page(viewport={"width": 1600, "height": 760})
                await page.goto(ground.url)
                # generous waits: a loaded 2-core host renders slowly (60 s, not 20)
                await page.wait_for_function("window.quaddView && window.quaddView.mapLoaded",
                                             timeout=60_000)
                fly = asyncio.create_task(_fly(ground.listen_port, flight, len(poses),
                                               MonotonicClock(), 0.05))
                await page.wait_for_function("window.quaddView.spread !== null", timeout=60_000)
                early = await page.evaluate("window.quaddView.spread")
                await page.screenshot(path=str(shots / "ground-start.png"))
                await page.wait_for_function("window.quaddView.converged", timeout=60_000,
                                             polling=200)
                await asyncio.sleep(1.0)  # let a few more frames arrive after convergence
                late = await page.evaluate("window.quaddView.spread")
                await page.screenshot(path=str(shots / "ground-converged.png"))
                fly.cancel()
                await asyncio.gather(fly, return_exceptions=True)
            finally:
                await browser.close()
    finally:
        run.cancel()
        await asyncio.gather(run, return_exceptions=True)
    assert early > 3.0, early  # uniform over the free space of a 36 m × 19 m office
    assert late < 0.5, late
    assert late < early / 10
    for name in ("ground-start.png", "ground-converged.png"):
        assert (shots / name).stat().st_size > 20_000  # a drawn map, not a blank page
    # the vehicle received authenticated poses, and they decode
    verifier = Verifier(KEY, 1472, window_s=5.0)
    got = 0
    while True:
        try:
            data = vehicle.recv(2048)
        except BlockingIOError:
            break
        sender, record = verifier.open(data, ground.vclock.now())
        topic, msg = decode(record)
        assert sender == "ground" and topic == "state.pose" and msg.source == "ground"
        got += 1
    vehicle.close()
    assert got > 5
    assert ground.peer.counters["poses_sent"] >= got
    assert np.isfinite(late)
