"""CPU of one control tick and the FC driver's work in it, over a flight log's recorded inputs.

    .venv/bin/python bench/control_tick.py LOG [--cold] [--repeat N]

LOG is a lock-step flight's log (``quadd sim --seed 0 --speed 0 --out DIR``: DIR/flight.qlog).
Before each recorded ``control.status`` stamp, the ``state.*``, ``imu.sample``,
``laser.planar``, ``nav.setpoint`` and ``control.setpoint`` messages published since the
previous one go onto a real bus (not timed); then the control loop's real tick runs, timed:
its tick hook is the FC driver's real ``_consume``, fed the frames the FC sends in one period
(the ``B`` confirm of the previous command, and the ``P`` and ``D`` answers rebuilt from the
log's ``fc.rc`` channels and ``fc.status`` debug values), and the driver's real ``fc.command``
tap encodes and writes each ExternControl frame (to memory). A keeping tap on every topic
stands for the flight log. With ``--cold`` a 32 MB array is rewritten between ticks (what
20 ms of the other processes and the daemon's other work do to the caches in flight).

Printed: the median per tick [µs] of the whole tick, of its FC read, of ``ControlCore.tick``,
and of the rest (the shell: the inputs, the timing, the publishing with the FC's command
tap), and a sha256 of every message the tick and the FC publish and every byte written to
the port: two trees that print the same hash behave the same on these inputs. Run it with
``PYTHONPATH`` set to a tree's archive to time that tree (alternate the runs).
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import structlog

from quadd import config as qconfig
from quadd.bus import Bus
from quadd.clock import ManualClock
from quadd.component import Context
from quadd.control.core import ControlCore
from quadd.control.loop import _Inputs, _Ticker
from quadd.control.mixer import Mixer
from quadd.drivers import mkproto as mk
from quadd.drivers.mikrokopter import MikroKopterDriver, _Session
from quadd.link.flightlog import read_config, read_messages
from quadd.msg.base import Message
from quadd.topics import TOPICS

#: The recorded topics put on the bus before each tick (the FC's own are rebuilt as frames).
FED = {"state.height", "state.odometry", "state.pose", "state.velocity", "imu.sample",
       "laser.planar", "nav.setpoint", "control.setpoint"}
COLD_BYTES = 32 * 1024 * 1024


class _MemoryLink:
    """The driver's port: what it writes, kept."""

    def __init__(self) -> None:
        self.out = bytearray()

    def write(self, data: bytes) -> None:
        self.out += data


def _by_tick(msgs: list[tuple[str, Message]], ticks: list[float]
             ) -> tuple[list[list[tuple[str, Message]]], list[bytes]]:
    """The fed messages before each tick, and the FC's frames of each period (``P``, ``D``)."""
    feed: list[list[tuple[str, Message]]] = [[] for _ in ticks]
    frames: list[list[bytes]] = [[] for _ in ticks]
    m: Any
    k = 0
    for topic, m in msgs:
        while k < len(ticks) and m.stamp > ticks[k]:
            k += 1
        if k == len(ticks):
            break
        if topic in FED:
            feed[k].append((topic, m))
        elif topic == "fc.rc":
            frames[k].append(mk.build_frame(mk.ADDR_FC, "P", mk.encode_rc_channels(
                m.channels)))
        elif topic == "fc.status" and len(m.analog) == mk.DEBUG_CHANNELS:
            frames[k].append(mk.build_frame(mk.ADDR_FC, "D", mk.DebugData(
                (0, 0), tuple(m.analog.values())).pack()))
    return feed, [b"".join(f) for f in frames]


def _labels(msgs: list[tuple[str, Message]]) -> tuple[str, ...] | None:
    m: Any
    for topic, m in msgs:
        if topic == "fc.status" and len(m.analog) == mk.DEBUG_CHANNELS:
            return tuple(m.analog)
    return None


def run(cfg: Any, msgs: list[tuple[str, Message]], cold: bool
        ) -> tuple[str, dict[str, list[float]]]:
    """One replay of the log; returns the hash and the per-tick times [µs] by part."""
    ticks = [m.stamp for t, m in msgs if t == "control.status"]
    feed, rx = _by_tick(msgs, ticks)
    bus = Bus(TOPICS)
    clock = ManualClock(ticks[0] - 1.0)
    log = structlog.get_logger()
    kept: list[tuple[str, Message]] = []
    bus.tap(lambda t, m: kept.append((t, m)), keep=True)
    ctx = Context(name="control", bus=bus, clock=clock, log=log)
    fc_ctx = Context(name="fc", bus=bus, clock=clock, log=log, host=ctx.host)
    mixer = Mixer.from_config(cfg.control.mixer, cfg.fc.gas_mode, cfg.fc.stick_full_scale)
    core = ControlCore(cfg.control, mixer)
    drv = MikroKopterDriver(cfg.fc)
    link = _MemoryLink()
    session = _Session(drv, fc_ctx, link)  # type: ignore[arg-type]  # (only write is used)
    session.version = mk.Version(0, 74, 0, 0, 3)
    session.labels = _labels(msgs) or session.labels
    session.next_rc = session.next_debug = session.next_neutral = float("inf")
    bus.tap(session._on_command, ("fc.command",))
    times: dict[str, list[float]] = {"tick": [], "fc_read": [], "core": []}
    now_rx = [b""]

    def fc_read() -> None:
        t0 = time.perf_counter_ns()
        session._consume(now_rx[0])
        times["fc_read"].append((time.perf_counter_ns() - t0) / 1e3)
    ctx.host.ticks.add(fc_read)
    core_tick: Callable[..., Any] = core.tick

    def timed_core(*args: Any) -> Any:
        t0 = time.perf_counter_ns()
        res = core_tick(*args)
        times["core"].append((time.perf_counter_ns() - t0) / 1e3)
        return res
    core.tick = timed_core  # type: ignore[method-assign,assignment]  # (timed, same call)
    ticker = _Ticker(ctx, cfg.control, core, _Inputs(bus))
    big = np.zeros(COLD_BYTES // 8) if cold else None
    h = hashlib.sha256()
    last_frame = 0
    for i, stamp in enumerate(ticks):
        for topic, m in feed[i]:
            bus.publish(topic, m)
        confirm = mk.build_frame(mk.ADDR_FC, "B", bytes((last_frame,))) if last_frame else b""
        now_rx[0] = confirm + rx[i]
        clock._now = stamp
        ticker.start = stamp - ticker.k * ticker.period  # this tick's deadline: the recorded one
        if big is not None:
            big[:] = i
        t0 = time.perf_counter_ns()
        ticker.tick()
        times["tick"].append((time.perf_counter_ns() - t0) / 1e3)
        last_frame = drv._frame_byte
    for topic, m in kept:  # (after the replay: nothing but the ticks between the ticks)
        if topic not in FED:
            h.update(topic.encode())
            h.update(repr(m).encode())
    h.update(bytes(link.out))
    return h.hexdigest(), times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log")
    ap.add_argument("--cold", action="store_true", help="rewrite 32 MB between ticks")
    ap.add_argument("--repeat", type=int, default=1, help="replays of the log")
    args = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    cfg = qconfig.from_table(read_config(args.log))
    msgs = list(read_messages(args.log))
    allt: dict[str, list[float]] = {"tick": [], "fc_read": [], "core": []}
    digest = ""
    for _ in range(args.repeat):
        digest, times = run(cfg, msgs, args.cold)
        for k, v in times.items():
            allt[k] += v
    shell = [t - f - c for t, f, c in zip(allt["tick"], allt["fc_read"], allt["core"],
                                          strict=True)]
    med = {k: statistics.median(v) for k, v in allt.items()}
    print(f"{'cold' if args.cold else 'warm'} ticks={len(allt['tick'])} "
          f"tick_us={med['tick']:.1f} fc_read_us={med['fc_read']:.1f} core_us={med['core']:.1f} "
          f"shell_us={statistics.median(shell):.1f} sha256={digest[:16]}")


if __name__ == "__main__":
    main()
