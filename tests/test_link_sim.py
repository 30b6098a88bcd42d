"""End to end with `quadd sim`: the docs' msgpack-only script decodes the live telemetry at the
configured rates with no datagram over 1472 B, and a SIGKILL mid-flight leaves a flight log
that reads back with at most 0.5 s of records missing."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys

import pytest

from quadd.config.link import LinkConfig
from quadd.link import subscribe
from quadd.link.flightlog import ReadStats, read_config, read_messages
from tests.test_link_helpers import free_udp_port, reaped
from tests.test_link_telemetry import example_script

SCRIPT_S = 4.0  # real seconds the user's script listens
MAX_LOST_S = 0.5  # issue 4: "at most 0.5 s of records missing"


@pytest.mark.slow
async def test_sim_telemetry_decoded_by_docs_script_and_sigkill_keeps_the_log(tmp_path):
    port = free_udp_port()
    out_dir = tmp_path / "run"
    latest = 0.0
    flying = asyncio.Event()
    async with asyncio.timeout(60), subscribe("127.0.0.1", 0) as sub:
        sim = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadd", "--log-level", "warning", "sim", "--duration", "120",
            "--speed", "1", "--out", str(out_dir), "--no-status",
            "--telemetry", f"127.0.0.1:{port}", "--telemetry", f"127.0.0.1:{sub.port}",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL)

        async def follow() -> None:
            nonlocal latest
            async for _, msg in sub:
                latest = max(latest, msg.stamp)
                if latest > 1.0:
                    flying.set()

        follower = asyncio.create_task(follow())
        async with reaped(sim, follower):
            await flying.wait()  # the simulated flight is under way: start the user's script
            script = await asyncio.create_subprocess_exec(
                sys.executable, "-c", "import sys; sys.modules['quadd'] = None\n"
                + example_script(), "--port", str(port), "--seconds", str(SCRIPT_S),
                stdout=asyncio.subprocess.PIPE)
            out, _ = await script.communicate()
            assert sim.returncode is None, "quadd sim ended before the kill"
            os.kill(sim.pid, signal.SIGKILL)
            await sim.wait()
            await asyncio.sleep(0.05)  # datagrams already in our socket buffer
    assert sim.returncode == -signal.SIGKILL
    summary = json.loads(out)

    # -- the flight log after SIGKILL
    log = out_dir / "flight.qlog"
    stats = ReadStats()
    msgs = list(read_messages(log, stats))
    assert read_config(log)["link"]["max_datagram"] == 1472
    last = max(m.stamp for _, m in msgs)
    print(f"SIGKILL at ≈{latest:.3f} s (latest telemetry stamp), log ends at {last:.3f} s, "
          f"unreadable tail {stats.unreadable_bytes} B")
    # the flight was under way (> 1 s: `flying`) when the script ran; the log keeps all but
    # the last MAX_LOST_S of it
    assert latest > 1.0 and last >= latest - MAX_LOST_S, (latest, last)
    assert stats.bad_records == 0 and stats.unreadable_bytes < 64 * 1024

    # -- the telemetry as the user's script saw it
    assert 0 < summary["max_datagram"] <= 1472
    topics = summary["topics"]
    rates = dict(LinkConfig().rates_hz)
    span = max(m.stamp for _, m in msgs) - min(m.stamp for _, m in msgs)
    logged: dict[str, int] = {}
    for t, _ in msgs:
        logged[t] = logged.get(t, 0) + 1
    assert {"state.height", "imu.sample", "laser.scan", "health", "sim.truth"} <= set(topics)
    assert set(topics) <= set(rates)
    for topic, t in topics.items():
        if topic == "health" or t["n"] < 10:
            continue
        source_hz = logged[topic] / span  # what the vehicle published, from its own log
        want = min(rates[topic], source_hz)
        # 30 %: the sim shares 2 cores with its world process, and this VM stalls processes
        assert t["rate_hz"] == pytest.approx(want, rel=0.3), (topic, t, source_hz)
