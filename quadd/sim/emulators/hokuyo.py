"""A Hokuyo laser that speaks SCIP 2.0 behind a pseudo-terminal or on TCP (docs/design.md, rule 5).

The emulator answers the commands the driver and third-party clients use (``SCIP2.0``, VV,
PP, II, BM, QT, RS, TM0/1/2, GD/GS, MD/MS, ME on the UTM-30LX) exactly as the spec
(``shared/protocols/scip2.md``) describes, and streams MD/MS frames one per motor revolution
on the injected clock. Its millisecond counter starts at a non-zero offset from host time, so
a client has to synchronise with TM. Faults (:class:`quadd.sim.faults.FaultSchedule`) spoil
scan frames by index and silence or unplug the device in time windows.

Ranges come from a :class:`quadd.sim.sources.LaserSource` at the host time of the scan's
first requested beam, sampled at that instant (the whole scan at once: no scan skew), and the
frame is sent when the revolution has measured the last requested beam.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import math

import numpy as np

from quadd.clock import Clock, MonotonicClock
from quadd.drivers import scip2
from quadd.drivers.scip2 import ScanRequest
from quadd.sim.emulators.hokuyo_scip import MODELS, Device
from quadd.sim.emulators.standalone import first, say, serve_pty_until_signal, stop_on_signals
from quadd.sim.faults import FaultSchedule, garbage, truncate
from quadd.sim.pty import PtyPort
from quadd.sim.sources import LaserSource, RectangularRoom

#: Device clock at power-up [ms]: far from host time, so that a client must use TM.
DEFAULT_TIME_OFFSET_MS = 5_000_000


class HokuyoEmulator:
    """A SCIP 2.0 laser on the injected clock.

    Args:
        source: ranges at a time for given beam angles.
        clock: the injected clock; scans come once per ``60/SCAN`` s of it.
        model: ``URG-04LX`` (10 Hz, 240°, 682 steps) or ``UTM-30LX`` (40 Hz, 270°, 1081 steps).
        faults: what goes wrong and when (default: nothing).
        time_offset_ms: the device's ms counter at the emulator's creation (power-up).

    ``counters``: ``commands``, ``frames`` (scan frames made), ``bad_checksum``, ``truncated``,
    ``garbage`` (frames spoiled so), ``silenced_frames`` (not sent: stall/unplug),
    ``unplugs``, ``connections`` (TCP).
    """

    def __init__(self, source: LaserSource, clock: Clock, model: str = "URG-04LX",
                 faults: FaultSchedule | None = None,
                 time_offset_ms: int = DEFAULT_TIME_OFFSET_MS) -> None:
        if model not in MODELS:
            raise ValueError(f"unknown Hokuyo model {model!r}; choose from {sorted(MODELS)}")
        self.source = source
        self.clock = clock
        self.model = MODELS[model]
        self.faults = faults or FaultSchedule()
        self._rng = self.faults.rng()
        self.time_offset_ms = time_offset_ms
        self.boot_t = clock.now()
        self.counters: dict[str, int] = dict.fromkeys(
            ("commands", "frames", "bad_checksum", "truncated", "garbage", "silenced_frames",
             "unplugs", "connections"), 0)
        #: the last command lines received (capped: a test or a log wants the recent ones)
        self.recent_commands: collections.deque[bytes] = collections.deque(maxlen=64)
        self.tcp_address: tuple[str, int] | None = None
        self.listening = asyncio.Event()
        self.plugged = asyncio.Event()
        self.plugged.set()

    # -- device time and data ----------------------------------------------------------------
    def device_ms(self, t: float) -> int:
        """The device's 24-bit millisecond counter at host time ``t`` [s]."""
        # the epsilon keeps boot + k·period (float) on its millisecond, not 1 ms before it
        return (math.floor((t - self.boot_t) * 1000.0 + 1e-6) + self.time_offset_ms) \
            % scip2.DEVICE_TIME_WRAP_MS

    def reset_timer(self) -> None:
        """RS / power-up: the counter restarts from the offset now."""
        self.boot_t = self.clock.now()

    def values(self, req: ScanRequest, t_scan: float) -> np.ndarray:
        """The data values of one scan whose step 0 is at host time ``t_scan`` [s]."""
        m, g = self.model, self.model.geometry
        steps = np.arange(req.start, req.end + 1)
        t_first = t_scan + req.start * g.step_time_s
        r_m = np.asarray(self.source.ranges(t_first, g.step_angle_rad(steps)), dtype=np.float64)
        with np.errstate(invalid="ignore"):
            mm = np.where(np.isfinite(r_m), np.round(r_m * 1000.0), np.inf)
        valid = (mm >= g.dmin_mm) & (mm <= g.dmax_mm)
        code = np.where(mm < g.dmin_mm, m.too_near_code, m.no_echo_code)
        c = max(1, req.cluster)
        groups = np.arange(0, len(steps), c)
        # a cluster reports its smallest valid range, or an error code if it has none (§5)
        best = np.minimum.reduceat(np.where(valid, mm, np.inf), groups)
        out = np.where(np.isfinite(best), best, code[groups]).astype(np.int64)
        out = np.minimum(out, (1 << (6 * req.nchars)) - 1)
        if req.per_step == 2:
            # synthetic intensity (the source has none): falls with range, 0 without an echo
            inten = np.where(np.isfinite(best), 1e7 / np.maximum(best, 100.0), 0.0)
            out = np.stack([out, np.minimum(inten, 0x3FFFF).astype(np.int64)], 1).ravel()
        return out

    def scan_frame(self, req: ScanRequest, t_scan: float, remaining: int,
                   echo: bytes | None = None, values: np.ndarray | None = None) -> bytes:
        """The bytes of one scan frame (for GD, ``echo`` is the command line as received).

        ``values``: the scan's data values if already sampled (see :meth:`values`), else they
        are sampled now.
        """
        self.counters["frames"] += 1
        if values is None:
            values = self.values(req, t_scan)
        frame = scip2.encode_scan(req, self.device_ms(t_scan), values, remaining)
        if echo is not None and echo != req.echo():
            frame = echo + frame[frame.index(b"\n"):]
        return frame

    def spoil(self, frame: bytes) -> bytes:
        """``frame`` after the fault schedule's per-frame fault (by frame index)."""
        fault = self.faults.frame_fault(self.counters["frames"])
        if fault == "bad_checksum":
            self.counters["bad_checksum"] += 1
            # the sum char of the first data line (4th line) is moved to another valid char
            at = _nth(frame, b"\n", 4) - 1
            c = frame[at]
            frame = frame[:at] + bytes((((c - 0x30 + 1) & 0x3F) + 0x30,)) + frame[at + 1:]
        elif fault == "truncate":
            self.counters["truncated"] += 1
            frame = truncate(frame, self._rng)
        elif fault == "garbage":
            self.counters["garbage"] += 1
            frame = garbage(self._rng) + frame
        return frame

    def _silent(self, t: float) -> bool:
        return self.faults.stalled(t) or self.faults.unplugged(t)

    # -- pty -------------------------------------------------------------------------------------
    async def serve_pty(self, port: PtyPort) -> None:
        """Serve on ``port`` (opened here if needed) until cancelled; unplugs per schedule."""
        if not port.plugged:
            port.open()
        dev = Device(self, port.write)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(dev.stream_loop(self._silent))
            tg.create_task(self._unplug_loop(port, dev))
            while True:
                if not port.plugged:
                    await self.plugged.wait()
                    continue
                data = await port.read()
                if data:
                    if self.faults.stalled(self.clock.now()):
                        continue  # a stalled device ignores what it is sent
                    dev.feed(data)

    async def _unplug_loop(self, port: PtyPort, dev: Device) -> None:
        for start, duration in sorted(self.faults.unplugs):
            await self.clock.sleep_until(start)
            self.plugged.clear()
            port.unplug()
            self.counters["unplugs"] += 1
            dev.laser_on, dev.tm_mode = False, False
            dev._stop()
            dev.cmd_buf.clear()
            await self.clock.sleep_until(start + duration)
            self.reset_timer()  # power-up: the device counter starts over
            port.open()
            self.plugged.set()
        await asyncio.Event().wait()  # nothing more scheduled: idle until cancelled

    # -- tcp -------------------------------------------------------------------------------------
    async def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> None:
        """Listen on ``host:port`` (0 = any free port) until cancelled; one device state per
        connection. Sets ``tcp_address`` and ``listening`` once bound."""
        clients: set[asyncio.Task[None]] = set()

        def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            task = asyncio.create_task(self._tcp_client(reader, writer))
            clients.add(task)
            task.add_done_callback(clients.discard)

        server = await asyncio.start_server(on_client, host, port)
        sock = server.sockets[0].getsockname()
        self.tcp_address = (sock[0], sock[1])
        self.listening.set()
        try:
            async with server:
                await server.serve_forever()
        finally:
            self.listening.clear()
            # a stopped device drops its connections (Python 3.11's server leaves them open)
            for task in list(clients):
                task.cancel()
            await asyncio.gather(*clients, return_exceptions=True)

    async def _tcp_client(self, reader: asyncio.StreamReader,
                          writer: asyncio.StreamWriter) -> None:
        self.counters["connections"] += 1
        dev = Device(self, writer.write)
        streamer = asyncio.create_task(dev.stream_loop(self._silent))
        try:
            while True:
                data = await reader.read(4096)
                if not data or self.faults.unplugged(self.clock.now()):
                    break
                if not self.faults.stalled(self.clock.now()):
                    dev.feed(data)
        except ConnectionError:
            pass
        finally:
            streamer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await streamer
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()


def _nth(data: bytes, sep: bytes, n: int) -> int:
    """Index of the ``n``-th (1-based) ``sep`` in ``data``."""
    i = -1
    for _ in range(n):
        i = data.index(sep, i + 1)
    return i


# -- `quadd emulate hokuyo` ------------------------------------------------------------------------
def register_cli(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``hokuyo`` parser to ``quadd emulate``."""
    p = sub.add_parser("hokuyo", help="a Hokuyo SCIP 2.0 laser in a static rectangular room")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a pty; print its path")
    where.add_argument("--tcp", metavar="[HOST:]PORT", type=_tcp_address,
                       help="serve on TCP (the Ethernet models; HOST defaults to 127.0.0.1)")
    p.add_argument("--model", choices=sorted(MODELS), default="URG-04LX")
    p.add_argument("--link", default=None, help="path of the pty symlink (default: a temp dir)")
    p.set_defaults(func=run_cli)


def _tcp_address(text: str) -> tuple[str, int]:
    """``--tcp [HOST:]PORT`` → (host, port), the host 127.0.0.1 unless given."""
    host, _, port = text.rpartition(":")
    if not (port.isdigit() and int(port) <= 65535):
        raise argparse.ArgumentTypeError(f"expected [HOST:]PORT, a port 0 … 65535; got {text!r}")
    return host or "127.0.0.1", int(port)


def run_cli(args: argparse.Namespace) -> int:
    """Run one emulator until SIGINT/SIGTERM; returns the exit status."""
    return asyncio.run(_run_standalone(args))


async def _run_standalone(args: argparse.Namespace) -> int:
    emu = HokuyoEmulator(RectangularRoom(), MonotonicClock(), model=args.model)
    if not args.tcp:
        return await serve_pty_until_signal(emu.serve_pty, PtyPort(args.link, name="hokuyo"))
    host, port = args.tcp
    stop = stop_on_signals()
    async with asyncio.TaskGroup() as tg:
        task = tg.create_task(emu.serve_tcp(host, port))
        await first(emu.listening.wait(), task)
        assert emu.tcp_address is not None  # set before listening is
        say(f"{emu.tcp_address[0]}:{emu.tcp_address[1]}")
        await first(stop.wait(), task)
        task.cancel()
    return 0
