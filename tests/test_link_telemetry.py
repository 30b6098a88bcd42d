"""Telemetry: configured topics at their rates, datagrams ≤ 1472 B, decodable with plain msgpack
by the example script of docs/telemetry.md, never blocking on a vanished peer."""

from __future__ import annotations

import asyncio
import json
import re
import sys

import pytest

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.component import Context
from quadd.config.link import LinkConfig
from quadd.daemon import Daemon
from quadd.link import subscribe
from quadd.link.telemetry import QUEUE_MAX, RateLimiter, Telemetry, parse_peer
from quadd.logsetup import get_logger
from quadd.msg.state import Height
from quadd.topics import TOPICS
from tests.conftest import REPO
from tests.test_link_helpers import BEAMS, FakeVehicle, free_udp_port

RATES = {"state.height": 50.0, "imu.sample": 20.0, "laser.scan": 10.0, "health": 1.0}


def example_script() -> str:
    """The example script of docs/telemetry.md, as a user would copy it."""
    text = (REPO / "docs" / "telemetry.md").read_text()
    part = text.split("## Example: decode the telemetry with msgpack only", 1)[1]
    return re.search(r"```python\n(.*?)```", part, re.S).group(1)


async def test_docs_script_decodes_topics_at_their_rates():
    port = free_udp_port()
    # The user's script, with quadd made unimportable: it must need msgpack only.
    code = "import sys; sys.modules['quadd'] = None\n" + example_script()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", code, "--port", str(port), "--seconds", "3.0",
        stdout=asyncio.subprocess.PIPE)
    clock = SimClock(speed=2.0)
    tele = Telemetry(LinkConfig(rates_hz=RATES), extra_peers=[f"127.0.0.1:{port}"])
    d = Daemon([FakeVehicle(), tele], Bus(TOPICS), clock, handle_signals=False)
    async with asyncio.timeout(30):
        run = asyncio.create_task(d.run())
        out, _ = await proc.communicate()
        d.request_stop()
        assert await run == 0
    assert proc.returncode == 0
    summary = json.loads(out)
    assert 0 < summary["max_datagram"] <= 1472
    topics = summary["topics"]
    assert set(topics) <= set(RATES) | {"_config"}
    for topic in ("state.height", "imu.sample", "laser.scan"):
        # never above the configured rate; below it by up to half: on a loaded 2-core host
        # the fake vehicle itself falls behind its schedule (34 of 50 Hz with both cores busy)
        assert 0.5 * RATES[topic] <= topics[topic]["rate_hz"] <= 1.1 * RATES[topic], topic
    assert topics["laser.scan"]["beams"] == BEAMS
    assert topics["health"]["n"] >= 2
    counters = d.contexts["telemetry"].counters
    assert counters.get("queue_drops", 0) == 0


async def test_subscribe_yields_messages_and_counts_garbage():
    import socket
    clock = SimClock(speed=2.0)
    async with asyncio.timeout(20), subscribe("127.0.0.1", 0) as sub:
        tele = Telemetry(LinkConfig(rates_hz=RATES), extra_peers=[f"127.0.0.1:{sub.port}"])
        d = Daemon([FakeVehicle(), tele], Bus(TOPICS), clock, handle_signals=False)
        run = asyncio.create_task(d.run())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for junk in (b"\xc1", b"\x94\x01", b"\x85garbage", b""):
                s.sendto(junk, ("127.0.0.1", sub.port))
        seen: dict[str, int] = {}
        async for topic, msg in sub:
            assert type(msg) is TOPICS[topic]
            seen[topic] = seen.get(topic, 0) + 1
            if seen.get("laser.scan", 0) >= 5 and "health" in seen:
                break
        d.request_stop()
        assert await run == 0
    assert msg.seq >= 0
    assert sub.stats.bad_records + sub.stats.bad_chunks >= 3
    assert seen["state.height"] > seen["laser.scan"]


async def test_vanished_peer_never_stalls():
    """Peers that refuse (closed port) or are unroutable: the loop keeps ticking."""
    closed = free_udp_port()
    tele = Telemetry(LinkConfig(rates_hz=RATES),
                     extra_peers=[f"127.0.0.1:{closed}", "192.0.2.1:9", "[::1]:9"])
    veh = FakeVehicle()
    d = Daemon([veh, tele], Bus(TOPICS), SimClock(speed=4.0), handle_signals=False)
    async with asyncio.timeout(20):
        run = asyncio.create_task(d.run())
        while veh.ticks < 400:  # 4 s of simulated flight
            await veh.ticked.wait()
        d.request_stop()
        assert await run == 0
    c = d.contexts["telemetry"].counters
    assert c["messages"] > 100
    assert c.get("datagrams", 0) + c.get("send_errors", 0) + c.get("send_drops", 0) > 0


async def test_full_queue_drops_oldest_and_counts():
    bus = Bus(TOPICS)
    ctx = Context(name="telemetry", bus=bus, clock=SimClock(), log=get_logger("t"))
    tele = Telemetry(LinkConfig(rates_hz={"state.height": 1000.0}))
    tele._ctx = ctx
    for i in range(QUEUE_MAX + 50):
        tele._tap("state.height", Height(stamp=i * 0.01, seq=i, z_m=0.0, vz_mps=0.0,
                                         variance_m2=0.0))
    assert ctx.counters["queue_drops"] == 50
    assert tele._queue[0][1].seq == 50  # the queue holds the due messages, oldest first


def test_rate_limiter_keeps_the_rate_despite_jitter():
    limiter = RateLimiter({"a": 50.0, "b": 20.0})
    jitter = [0.0, 0.0003, -0.0004, 0.0002]
    passed_a = sum(limiter("a", k * 0.02 + jitter[k % 4]) for k in range(500))
    passed_b = sum(limiter("b", k * 0.01) for k in range(1000))
    assert passed_a == 500 and passed_b == 200
    assert not limiter("c", 1.0)
    assert not limiter("a", 9.975)  # out of order, a little older: not a second message
    assert limiter("a", 0.0)  # stamps jumped back by > 1 s: a restarted source is sent again


@pytest.mark.parametrize("peer, want", [("127.0.0.1:9870", ("127.0.0.1", 9870)),
                                        ("[::1]:5", ("::1", 5)), ("ground:1", ("ground", 1))])
def test_parse_peer(peer, want):
    assert parse_peer(peer) == want


@pytest.mark.parametrize("peer", ["nohost", ":9", "h:0", "h:99999", "h:x"])
def test_parse_peer_rejects(peer):
    with pytest.raises(ValueError):
        parse_peer(peer)


async def test_a_message_that_cannot_be_encoded_is_counted_and_the_next_one_sent():
    bus = Bus(TOPICS)
    ctx = Context(name="telemetry", bus=bus, clock=SimClock(), log=get_logger("t"))
    tele = Telemetry(LinkConfig(rates_hz={"state.height": 1000.0}))
    tele._ctx = ctx
    good = Height(stamp=0.0, seq=0, z_m=0.5, vz_mps=0.0, variance_m2=0.0)
    tele._tap("state.height", Height(stamp=-1.0, seq=0, z_m=0.5, vz_mps=0.0, variance_m2=0.0,
                                     level_change={"no"}))  # type: ignore[arg-type]  # a set
    tele._tap("state.height", Height(stamp=-0.5, seq=0, z_m=0.5, vz_mps=0.0, variance_m2=0.0,
                                     level_change=10**30))  # type: ignore[arg-type]  # > 64 bits
    tele._tap("state.height", good)
    assert len(tele._queue) == 3  # the tap only checks the rate
    assert tele._send_some() is False
    assert ctx.counters["encode_errors"] == 2 and ctx.counters["messages"] == 1


async def test_subscription_reads_a_burst_larger_than_one_read_callback():
    """Datagrams are read READ_BURST per readiness callback: a longer burst of chunked records
    still arrives whole and in order."""
    import socket

    from quadd.link import READ_BURST
    from quadd.link.chunks import split
    from quadd.link.codec import encode

    n = 50
    dgrams = [d for i in range(n) for d in split(encode("state.height", Height(
        stamp=float(i), seq=i, z_m=0.5, vz_mps=0.0, variance_m2=0.0,
        surface_offset_m=0.0)), i, max_datagram=100)]
    assert len(dgrams) > 2 * READ_BURST
    async with asyncio.timeout(20), subscribe("127.0.0.1", 0) as sub:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for d in dgrams:
                s.sendto(d, ("127.0.0.1", sub.port))
        got = [msg.seq async for _, msg in _take(sub, n)]
    assert got == list(range(n)) and sub.stats.datagrams == len(dgrams)


async def _take(sub, n):  # the first n messages of a subscription
    async for item in sub:
        yield item
        n -= 1
        if n == 0:
            return
