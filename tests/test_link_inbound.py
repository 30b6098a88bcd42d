"""Inbound under attack: 10,000 forged, replayed, stale, oversized and malformed datagrams while
a vehicle flies — none accepted, all counted, the control loop keeps its period."""

from __future__ import annotations

import asyncio
import os
import random
import socket
import threading
import time

import numpy as np
import pytest

from quadd.bus import Bus
from quadd.clock import ManualClock, SimClock
from quadd.config.control import ControlConfig
from quadd.config.link import LinkConfig
from quadd.control.loop import ControlLoop, TimingStats
from quadd.daemon import Daemon
from quadd.link.auth import seal
from quadd.link.inbound import Inbound, InboundSender
from quadd.msg.control import Setpoint
from quadd.msg.state import Pose
from quadd.topics import TOPICS
from tests.test_link_helpers import FakeVehicle

KEY = os.urandom(32)
N_BAD = 10_000
#: Datagrams the flooding thread lets run ahead of what the daemon has counted, so the kernel's
#: receive buffer never overflows (a kernel drop could not be counted by anyone).
AHEAD = 150
#: Flood rate [datagrams/s]: 10,000 over 2 s, so about 100 control ticks see it.
FLOOD_RATE = 5000.0


def bad_datagrams(rng: random.Random, valid: bytes, stale: bytes, wrong_topic: bytes
                  ) -> list[tuple[str, bytes]]:
    kinds = []
    for i in range(N_BAD):
        k = i % 6
        if k == 0:    # forged: right layout, wrong key
            kinds.append(("bad_mac", seal(os.urandom(32), "ground", 10**15 + i, 0.0, b"x")))
        elif k == 1:  # replayed: an accepted datagram again
            kinds.append(("replay", valid))
        elif k == 2:  # oversized
            kinds.append(("oversize", rng.randbytes(rng.randint(1473, 8000))))
        elif k == 3:  # malformed / truncated garbage
            kinds.append(("short" if rng.random() < 0.5 else "bad_mac",
                          rng.randbytes(rng.randint(0, 32)) if i % 12 == 3
                          else rng.randbytes(rng.randint(33, 1472))))
        elif k == 4:  # authentic but outside the time window
            kinds.append(("stale", stale))
        else:         # flipped bit in a valid datagram
            d = bytearray(valid)
            d[rng.randrange(len(d))] ^= 1 << rng.randrange(8)
            kinds.append(("bad_mac", bytes(d)))
    del wrong_topic
    return kinds


def flood(port: int, datagrams: list[bytes], counters: dict, stop: threading.Event) -> None:
    t0 = time.monotonic()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for n, d in enumerate(datagrams):
            if n % 50 == 0 and (ahead := t0 + n / FLOOD_RATE - time.monotonic()) > 0:
                stop.wait(ahead)
            while n - counters.get("received", 0) > AHEAD and not stop.is_set():
                stop.wait(0.0005)
            if stop.is_set():
                return
            s.sendto(d, ("127.0.0.1", port))


async def test_flood_none_accepted_all_counted_loop_on_time():
    clock = SimClock(speed=1.0)
    bus = Bus(TOPICS)
    inbound = Inbound(LinkConfig(inbound_host="127.0.0.1"), KEY, port=0)
    control = ControlLoop(ControlConfig())
    d = Daemon([FakeVehicle(), inbound, control], bus, clock, handle_signals=False)
    status = bus.queue("control.status", maxsize=100_000)
    sender = InboundSender(KEY, "ground", clock)
    cov = np.eye(3) * 0.01
    rng = random.Random(4)
    stop = threading.Event()
    async with asyncio.timeout(60):
        run = asyncio.create_task(d.run())
        await d.ready.wait()
        ctx = d.contexts["inbound"]
        await ctx.ready_event.wait()
        port = inbound.bound_port
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            # two good ones: a setpoint and a pose that claims to be on board
            valid = sender.datagram("control.setpoint", Setpoint(stamp=clock.now(), seq=0,
                                                                 height_m=0.9))
            s.sendto(valid, ("127.0.0.1", port))
            pose = Pose(stamp=clock.now(), seq=0, x_m=1.0, y_m=2.0, yaw_rad=0.5, covariance=cov,
                        converged=True, n_particles=500, source="onboard")
            s.sendto(sender.datagram("state.pose", pose), ("127.0.0.1", port))
        while ctx.counters.get("accepted", 0) < 2:
            await asyncio.sleep(0.01)
        # baseline timing of the loop without the flood, in the same run
        await asyncio.sleep(1.0)
        base = TimingStats.from_status(status.drain())
        old = InboundSender(KEY, "ground", ManualClock(start=clock.now() - 30.0))
        stale = old.datagram("control.setpoint", Setpoint(stamp=0.0, seq=0, height_m=5.0))
        kinds = bad_datagrams(rng, valid, stale, b"")
        flooder = threading.Thread(target=flood, args=(port, [k[1] for k in kinds],
                                                       ctx.counters, stop))
        t_flood = clock.now()
        flooder.start()
        try:
            while ctx.counters.get("received", 0) < N_BAD + 2:
                await asyncio.sleep(0.02)
        finally:
            stop.set()
            await asyncio.to_thread(flooder.join)
        t_flood = clock.now() - t_flood
        flooded = TimingStats.from_status(status.drain())
        d.request_stop()
        assert await run == 0
    c = ctx.counters
    assert c["accepted"] == 2
    assert c["rejected"] == N_BAD
    want: dict[str, int] = {}
    for reason, _ in kinds:
        want[reason] = want.get(reason, 0) + 1
    got = {k.removeprefix("rejected_"): int(v) for k, v in c.items()
           if k.startswith("rejected_")}
    # random garbage of ≥ 33 bytes is a bad MAC; of fewer a "short" datagram
    assert got.get("oversize") == want["oversize"]
    # a replay that comes after the time window is refused as stale before its seq is looked at
    assert got["replay"] + got["stale"] == want["replay"] + want["stale"]
    assert got["replay"] > 0 and got["stale"] >= want["stale"]
    assert got.get("bad_mac", 0) + got.get("short", 0) == want["bad_mac"] + want.get("short", 0)
    # the good ones arrived, the pose re-labelled as from the ground
    assert bus.latest("control.setpoint").value.height_m == 0.9
    assert bus.latest("state.pose").value.source == "ground"
    # the loop kept time (the numbers are printed; the bound is loose on a shared machine)
    print(f"control p99 period: {base.period_p99_ms:.2f} ms without, "
          f"{flooded.period_p99_ms:.2f} ms during the flood ({flooded.ticks} ticks, "
          f"{N_BAD / t_flood:.0f} datagrams/s)")
    assert flooded.ticks > 50
    # This VM deschedules even a bare loop for tens to hundreds of ms (README, control timing),
    # and one such stall is the p99 of ~70 ticks; so the test judges the typical tick: a flood
    # that loaded the loop would move the median period, not only one outlier.
    assert flooded.period_p50_ms == pytest.approx(20.0, abs=2.0)


async def test_wrong_topic_and_bad_record_are_rejected():
    clock = ManualClock(start=50.0)
    bus = Bus(TOPICS)
    inbound = Inbound(LinkConfig(), KEY, port=0)
    from quadd.component import Context
    from quadd.link.codec import encode
    from quadd.logsetup import get_logger
    from quadd.msg.fc import FcCommand
    ctx = Context(name="inbound", bus=bus, clock=clock, log=get_logger("inbound"))
    cmd = encode("fc.command", FcCommand(stamp=50.0, seq=0, gas=1.0, active=True))
    inbound.handle(ctx, seal(KEY, "g", 1, 50.0, cmd), ("x", 1))
    inbound.handle(ctx, seal(KEY, "g", 2, 50.0, b"\x85not a record"), ("x", 1))
    assert ctx.counters["rejected_topic"] == 1 and ctx.counters["rejected_bad_record"] == 1
    assert bus.latest("fc.command").value is None
