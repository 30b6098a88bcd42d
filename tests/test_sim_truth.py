"""The simulator's truth receiver: datagrams from a UDP socket onto the bus, bad ones counted."""

from __future__ import annotations

import asyncio
import socket

import msgpack

from quadd.bus import Bus
from quadd.clock import MonotonicClock
from quadd.component import Context
from quadd.logsetup import get_logger
from quadd.sim.truth import TruthReceiver
from quadd.topics import TOPICS

FIELDS = {"stamp": 1.0, "x_m": 1.0, "y_m": 2.0, "z_m": 0.5, "roll_rad": 0.0, "pitch_rad": 0.0,
          "yaw_rad": 0.1, "vx_mps": 0.0, "vy_mps": 0.0, "vz_mps": 0.0, "surface_z_m": 0.0}


async def test_truth_datagrams_are_published_and_bad_ones_counted():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bus = Bus(TOPICS)
    ctx = Context(name="sim.truth", bus=bus, clock=MonotonicClock(), log=get_logger("test"))
    latest = bus.latest("sim.truth")
    task = asyncio.create_task(TruthReceiver(rx).run(ctx))
    try:
        async with asyncio.timeout(5):
            await ctx.ready_event.wait()
            tx.sendto(b"\xc1 not msgpack", rx.getsockname())
            tx.sendto(msgpack.packb({**FIELDS, "stamp": 0.0}), rx.getsockname())  # one record
            tx.sendto(msgpack.packb([{**FIELDS, "stamp": 1.0}, {**FIELDS, "x_m": None}]),
                      rx.getsockname())  # a burst with a bad record: refused whole
            tx.sendto(msgpack.packb([{**FIELDS, "stamp": float(i)} for i in (1, 2)]),
                      rx.getsockname())  # a burst: each record published
            while latest.generation < 3:
                await latest.wait_newer(latest.generation)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        rx.close()
        tx.close()
    assert latest.value.stamp == 2.0 and latest.value.seq == 2 and latest.value.y_m == 2.0
    assert ctx.counters["messages"] == 3 and ctx.counters["bad_datagrams"] == 2
