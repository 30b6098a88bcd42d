"""Telemetry peers given by hostname are re-resolved in the background: a peer whose address
changes (DHCP on the WiFi) is followed, a failed or hung resolution keeps the last good
address and is counted, and "localhost" goes through the real resolver."""

from __future__ import annotations

import asyncio
import socket

import pytest

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.config import ConfigError, from_table
from quadd.config.link import LinkConfig
from quadd.daemon import Daemon
from quadd.link import Subscription, subscribe
from quadd.link import telemetry as tm
from quadd.link.telemetry import Telemetry, getaddrinfo_resolver
from quadd.topics import TOPICS
from tests.test_link_helpers import FakeVehicle, free_udp_port

RATES = {"state.height": 50.0}
RESOLVE_S = 0.2  # re-resolution period of the test [s]: a few per second of flight
#: The laptop's name in the test; only the fake resolver knows it.
LAPTOP = "laptop.lan"


class FakeDns:
    """Answers for ``LAPTOP`` as told (an address, a failure, or a hang); anything else goes to
    the system resolver."""

    def __init__(self, addr: str) -> None:
        self.addr: str | None = addr
        self.hang = False
        self.calls = 0

    async def __call__(self, host: str, port: int) -> list[tuple[int, tuple]]:
        if host != LAPTOP:
            return await getaddrinfo_resolver(host, port)
        self.calls += 1
        if self.hang:
            await asyncio.Event().wait()  # a DNS server that never answers
        if self.addr is None:
            raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
        return [(socket.AF_INET, (self.addr, port))]


async def until(cond, poll_s: float = 0.01) -> None:
    while not cond():
        await asyncio.sleep(poll_s)


async def grows(sub: Subscription) -> None:
    """Until ``sub`` receives more datagrams than it has now."""
    n = sub.stats.datagrams
    await until(lambda: sub.stats.datagrams > n + 3)


async def test_peer_follows_a_new_address_and_keeps_the_last_good_one(monkeypatch):
    monkeypatch.setattr(tm, "RESOLVE_TIMEOUT_S", 0.3)  # the hung resolver gives up sooner
    _, (lh_host, _) = (await getaddrinfo_resolver("localhost", 1))[0]
    port = free_udp_port()
    dns = FakeDns("127.0.0.1")
    async with asyncio.timeout(30), subscribe("127.0.0.1", port) as first, \
            subscribe("127.0.0.2", port) as moved, subscribe(lh_host, 0) as local:
        tele = Telemetry(LinkConfig(rates_hz=RATES, peer_resolve_s=RESOLVE_S),
                         extra_peers=[f"{LAPTOP}:{port}", f"localhost:{local.port}"],
                         resolver=dns)
        veh = FakeVehicle()
        d = Daemon([veh, tele], Bus(TOPICS), SimClock(speed=1.0), handle_signals=False)
        run = asyncio.create_task(d.run())
        try:
            await d.ready.wait()
            c = d.contexts["telemetry"].counters
            await grows(first)
            await grows(local)  # the real resolver's answer for localhost
            assert c["peers"] == 2

            dns.addr = "127.0.0.2"  # DHCP gave the laptop a new address
            await until(lambda: c.get("peer_changes", 0) == 1)
            await grows(moved)
            n_first = first.stats.datagrams
            await grows(moved)
            assert first.stats.datagrams - n_first <= 1  # (one may have been in flight)

            dns.addr = None  # the name no longer resolves: keep sending to the last address
            calls = dns.calls
            await until(lambda: dns.calls >= calls + 2)
            await grows(moved)
            assert c["resolve_failures"] >= 1 and c["peers"] == 2

            dns.hang = True  # a hung resolution: the loop keeps ticking, the address is kept
            fails = c["resolve_failures"]
            ticks = veh.ticks
            await until(lambda: c["resolve_failures"] >= fails + 2)
            await grows(moved)
            assert veh.ticks - ticks > 50  # ≥ 0.6 s of 100 Hz ticks went by meanwhile
            assert c.get("peer_changes", 0) == 1
        finally:
            d.request_stop()
            assert await run == 0
    assert first.stats.bad_records == moved.stats.bad_records == 0


async def test_numeric_peers_are_resolved_once():
    dns = FakeDns("127.0.0.1")
    port = free_udp_port()
    async with asyncio.timeout(20), subscribe("127.0.0.1", port) as sub:
        calls = []

        async def counting(host: str, p: int):
            calls.append(host)
            return await dns(host, p)

        tele = Telemetry(LinkConfig(rates_hz=RATES, peer_resolve_s=0.05),
                         extra_peers=[f"127.0.0.1:{port}"], resolver=counting)
        d = Daemon([FakeVehicle(), tele], Bus(TOPICS), SimClock(speed=1.0),
                   handle_signals=False)
        run = asyncio.create_task(d.run())
        try:
            await grows(sub)
            await asyncio.sleep(0.3)  # six periods of the re-resolver (it must not ask)
        finally:
            d.request_stop()
            assert await run == 0
    assert calls == ["127.0.0.1"]


async def test_unresolved_at_start_is_counted_and_found_later():
    port = free_udp_port()
    dns = FakeDns("127.0.0.1")
    dns.addr = None  # the WiFi is not up yet when the daemon starts
    async with asyncio.timeout(20), subscribe("127.0.0.1", port) as sub:
        tele = Telemetry(LinkConfig(rates_hz=RATES, peer_resolve_s=RESOLVE_S),
                         extra_peers=[f"{LAPTOP}:{port}"], resolver=dns)
        d = Daemon([FakeVehicle(), tele], Bus(TOPICS), SimClock(speed=1.0),
                   handle_signals=False)
        run = asyncio.create_task(d.run())
        try:
            await d.ready.wait()
            await d.contexts["telemetry"].ready_event.wait()  # (not required: later than d)
            c = d.contexts["telemetry"].counters
            assert c["peers"] == 0 and c["resolve_failures"] == 1
            dns.addr = "127.0.0.1"
            await grows(sub)
            assert c["peers"] == 1 and c.get("peer_changes", 0) == 0
        finally:
            d.request_stop()
            assert await run == 0


def test_peer_resolve_s_is_validated():
    assert from_table({"link": {"peer_resolve_s": 0}}).link.peer_resolve_s == 0
    with pytest.raises(ConfigError, match=r"link\.peer_resolve_s"):
        from_table({"link": {"peer_resolve_s": -1.0}})
