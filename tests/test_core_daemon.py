"""The daemon: supervision, restart storms, ordered shutdown, readiness, health, sd_notify."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.component import Context
from quadd.config.daemon import DaemonConfig
from quadd.daemon import Daemon
from quadd.msg.control import Setpoint
from quadd.sdnotify import Notifier
from quadd.supervisor import EXIT_RESTART_STORM
from quadd.topics import TOPICS

FAST = DaemonConfig(ready_timeout_s=2.0, backoff_min_s=0.05, backoff_max_s=0.4,
                    storm_restarts=4, storm_window_s=30.0, health_rate_hz=10.0,
                    stop_timeout_s=0.5)


class Ticker:
    """A healthy component: publishes a setpoint every 10 ms of clock time."""

    def __init__(self, name="ticker", stage="main", required=True, log=None):
        self.name, self.stage, self.required, self.critical = name, stage, required, False
        self.ticks = 0
        self.log = log if log is not None else []

    async def run(self, ctx: Context) -> None:
        ctx.ready()
        self.log.append(("start", self.name))
        try:
            while True:
                ctx.bus.publish("control.setpoint", Setpoint(stamp=ctx.clock.now(),
                                                              seq=self.ticks))
                self.ticks += 1
                ctx.count("ticks")
                await ctx.clock.sleep(0.01)
        finally:
            self.log.append(("stop", self.name))


class Crasher:
    """Fails ``fail_times`` times, then runs forever."""

    def __init__(self, critical: bool, fail_times: int = 3):
        self.name, self.stage, self.required, self.critical = "crasher", "main", False, critical
        self.fail_times = fail_times
        self.starts: list[float] = []

    async def run(self, ctx: Context) -> None:
        self.starts.append(time.monotonic())
        if len(self.starts) <= self.fail_times:
            raise RuntimeError(f"boom {len(self.starts)}")
        await asyncio.Event().wait()


def make(components, speed=1.0, config=FAST, notifier=None):
    clock = SimClock(speed=speed)
    return Daemon(components, Bus(TOPICS), clock, config, notifier=notifier,
                  handle_signals=False)


async def test_failing_component_restarts_with_backoff_while_others_run():
    ticker, crasher = Ticker(), Crasher(critical=False, fail_times=3)
    d = make([ticker, crasher])
    task = asyncio.create_task(d.run())
    async with asyncio.timeout(10):
        while len(crasher.starts) < 4:
            await asyncio.sleep(0.01)
    ticks_at_recovery = ticker.ticks
    d.request_stop()
    async with asyncio.timeout(5):
        assert await task == 0
    gaps = [b - a for a, b in zip(crasher.starts, crasher.starts[1:], strict=False)]
    # 0.05, 0.1, 0.2 s: each delay at least the configured one, and growing
    assert gaps[0] >= 0.05 * 0.9 and gaps[1] >= 0.1 * 0.9 and gaps[2] >= 0.2 * 0.9
    assert gaps[0] < gaps[1] < gaps[2]
    assert d.contexts["crasher"].counters["restarts"] == 3
    assert ticks_at_recovery > 20  # the healthy one kept running throughout


async def test_critical_restart_storm_stops_nonzero_in_reverse_order():
    log: list = []
    first, crasher = Ticker("first", log=log), Crasher(critical=True, fail_times=100)
    d = make([first, crasher])
    async with asyncio.timeout(10):
        code = await d.run()
    assert code == EXIT_RESTART_STORM
    assert len(crasher.starts) == FAST.storm_restarts
    assert log[-1] == ("stop", "first")


async def test_stop_is_reverse_start_order_and_control_waits_for_ready():
    log: list = []
    comps = [Ticker("a", log=log), Ticker("b", log=log), Ticker("c", stage="control", log=log)]
    d = make(comps)
    task = asyncio.create_task(d.run())
    async with asyncio.timeout(5):
        await d.ready.wait()
        while ("start", "c") not in log:
            await asyncio.sleep(0.005)
    d.request_stop()
    async with asyncio.timeout(5):
        assert await task == 0
    starts = [n for e, n in log if e == "start"]
    stops = [n for e, n in log if e == "stop"]
    assert starts == ["a", "b", "c"]
    assert stops == ["c", "b", "a"]


class NeverReady:
    name, stage, required, critical = "sleepy", "main", True, False

    async def run(self, ctx: Context) -> None:
        await asyncio.Event().wait()


async def test_ready_timeout_starts_control_stage_anyway():
    log: list = []
    d = make([NeverReady(), Ticker("ctl", stage="control", log=log)],
             config=DaemonConfig(ready_timeout_s=0.2, stop_timeout_s=0.5))
    task = asyncio.create_task(d.run())
    async with asyncio.timeout(5):
        await d.ready.wait()
    assert ("start", "ctl") in log
    d.request_stop()
    async with asyncio.timeout(5):
        assert await task == 0


async def test_health_carries_counters_and_drops():
    d = make([Ticker()])
    health = d.bus.latest("health")
    q = d.bus.queue("control.setpoint", 1)  # a subscriber that never reads: drops
    task = asyncio.create_task(d.run())
    async with asyncio.timeout(5):
        await health.wait_newer(1)
    d.request_stop()
    async with asyncio.timeout(5):
        await task
    h = health.value
    assert h.components["ticker"]["ticks"] > 0
    assert h.components["ticker"]["restarts"] == 0
    # the health message counted the drops up to its publication; the queue went on dropping
    assert 0 < h.bus_drops["control.setpoint"] <= q.dropped == d.bus.drops()["control.setpoint"]


def _notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(30)  # a loaded host takes seconds to start a Python process
    return sock, path


async def test_ready_and_watchdog_on_a_real_notify_socket(tmp_path):
    sock, path = _notify_socket(tmp_path)
    clock = SimClock()
    notifier = Notifier(clock, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    d = Daemon([Ticker()], Bus(TOPICS), clock, FAST, notifier=notifier, handle_signals=False)
    task = asyncio.create_task(d.run())
    got: list[str] = []
    loop = asyncio.get_running_loop()
    async with asyncio.timeout(10):
        while sum(m == "WATCHDOG=1" for m in got) < 2:
            got.append((await loop.run_in_executor(None, sock.recv, 4096)).decode())
    d.request_stop()
    async with asyncio.timeout(5):
        await task
    sock.close()
    assert got[0].startswith("READY=1")
    assert "STATUS=flying" in got[0]


async def test_notifier_without_systemd_is_a_noop():
    n = Notifier(SimClock(), env={})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False


def test_quadd_run_stops_on_sigterm_within_2s_exit_0(tmp_path):
    cfg = tmp_path / "q.toml"
    cfg.write_text(
        f'[laser]\nurl = "{tmp_path}/no-laser"\n[imu]\nurl = "{tmp_path}/no-imu"\n'
        f'[fc]\nurl = "{tmp_path}/no-fc"\n[daemon]\nready_timeout_s = 1.0\n'
    )
    sock, path = _notify_socket(tmp_path)
    env = dict(os.environ, NOTIFY_SOCKET=path)
    p = subprocess.Popen([sys.executable, "-m", "quadd", "--log-format", "json", "run",
                          "--config", str(cfg)], stderr=subprocess.PIPE, text=True, env=env)
    try:
        # the daemon keeps running: it reports READY (degraded) after the ready timeout
        msg = sock.recv(4096).decode()
        assert msg.startswith("READY=1")
        time.sleep(1.0)
        assert p.poll() is None
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        code = p.wait(timeout=5)
        elapsed = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
        sock.close()
    err = p.stderr.read()
    assert code == 0, err
    assert elapsed < 2.0
    assert '"daemon.stopped"' in err
    # every device driver kept trying to connect, with a growing delay
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    for device in ("laser", "imu", "fc"):
        delays = [e["retry_in_s"] for e in events
                  if e.get("event") == "link.connect_failed" and e.get("component") == device]
        assert len(delays) >= 3, (device, delays)
        assert delays[:3] == sorted(delays[:3]) and delays[2] > delays[0], (device, delays)
