"""One host connection of the emulated Hokuyo: the SCIP 2.0 command state and the scan stream.

:class:`Device` answers each command line (``shared/protocols/scip2.md``) and, while an MD/MS
request runs, sends one frame per motor revolution on its emulator's clock;
:class:`quadd.sim.emulators.hokuyo.HokuyoEmulator` owns the ranges, the faults and the ports.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from quadd.drivers import scip2
from quadd.drivers.scip2 import Geometry, ScanRequest, ScipError

if TYPE_CHECKING:  # the emulator owns its devices: a type only, not an import cycle
    from quadd.sim.emulators.hokuyo import HokuyoEmulator

#: A host that never ends its command line gets this many bytes before we drop them: the
#: longest SCIP command (MD + 13 digits + ;16-char string) is 32 bytes.
COMMAND_BUFFER_CAP = 256

@dataclass(frozen=True)
class Model:
    """What one Hokuyo model reports and how it codes errors."""

    geometry: Geometry
    product: str
    no_echo_code: int  # value sent when a beam gets no echo (or is beyond DMAX)
    too_near_code: int  # value sent when the echo is closer than DMIN
    intensity: bool  # supports ME


MODELS: dict[str, Model] = {
    # values from scip2.md §4 (PP table) and §5 (error codes)
    "URG-04LX": Model(Geometry("URG-04LX", 20, 5600, 1024, 44, 725, 384, 600),
                      "SOKUIKI Sensor URG-04LX", no_echo_code=0, too_near_code=19,
                      intensity=False),
    "UTM-30LX": Model(Geometry("UTM-30LX", 23, 60000, 1440, 0, 1080, 540, 2400),
                      "SOKUIKI Sensor TOP-URG UTM-30LX", no_echo_code=1, too_near_code=2,
                      intensity=True),
}


class Device:
    """The sensor's state for one host connection; ``write`` sends bytes to the host."""

    def __init__(self, emu: HokuyoEmulator, write: Callable[[bytes], None]) -> None:
        self.emu = emu
        self.write = write
        self.cmd_buf = bytearray()
        self.laser_on = False
        self.tm_mode = False
        self.stream: ScanRequest | None = None
        self.remaining = 0
        self.generation = 0  # bumped whenever the stream changes, so a pending frame is void
        self.changed = asyncio.Event()

    # -- commands ------------------------------------------------------------------------------
    def feed(self, data: bytes) -> None:
        self.cmd_buf += data
        for line in scip2.split_commands(self.cmd_buf):
            self.emu.counters["commands"] += 1
            self.emu.recent_commands.append(line)
            self.write(self.handle(line))
        if len(self.cmd_buf) > COMMAND_BUFFER_CAP:
            self.cmd_buf.clear()

    def _stop(self) -> None:
        self.stream = None
        self.generation += 1
        self.changed.set()

    def handle(self, line: bytes) -> bytes:
        """The reply bytes to one command line (the echo is the line itself)."""
        emu = self.emu
        g = emu.model.geometry
        try:
            cmd = scip2.parse_command(line)
        except ScipError:
            return scip2.encode_reply(line if scip2.ECHO_RE.fullmatch(line) else b"", b"0E")
        sym = cmd.symbol
        if sym == "SCIP2.0":
            return scip2.encode_reply(line, b"0")
        if sym == "VV":
            lines = [b"VEND:Hokuyo Automatic Co.,Ltd.", b"PROD:" + emu.model.product.encode(),
                     b"FIRM:quadd emulator", b"PROT:SCIP 2.0", b"SERI:H0000000"]
            return scip2.encode_reply(line, b"00", lines, info=True)
        if sym == "II":
            on = self.laser_on
            status = [f"MODL:{g.model}", f"LASR:{'ON' if on else 'OFF'}",
                      f"SCSP:Initial({g.scan_rpm}[rpm])", f"MESM:{'MEAS' if on else 'IDLE'}",
                      "SBPS:USB only", f"TIME:{emu.device_ms(emu.clock.now()):06X}",
                      "STAT:Sensor works well."]
            return scip2.encode_reply(line, b"00", [x.encode() for x in status], info=True)
        if sym == "TM":
            return self._tm(line, cmd.params)
        if self.tm_mode:
            return scip2.encode_reply(line, b"0E")  # only TM (and VV/II) in adjust mode
        if sym == "PP":
            return scip2.encode_reply(line, b"00", g.info_lines(), info=True)
        if sym == "BM":
            was_on, self.laser_on = self.laser_on, True
            return scip2.encode_reply(line, b"02" if was_on else b"00")
        if sym in ("QT", "RS"):
            self.laser_on = False
            self._stop()
            if sym == "RS":
                emu.reset_timer()
            return scip2.encode_reply(line, b"00")
        if sym in ("GD", "GS", "MD", "MS", "ME"):
            return self._scan_command(line, cmd)
        return scip2.encode_reply(line, b"0E")

    def _tm(self, line: bytes, params: str) -> bytes:
        if params == "0":
            if self.tm_mode:
                return scip2.encode_reply(line, b"02")
            self.tm_mode, self.laser_on = True, False
            self._stop()
            return scip2.encode_reply(line, b"00")
        if params == "1":
            if not self.tm_mode:
                return scip2.encode_reply(line, b"04")
            now_ms = self.emu.device_ms(self.emu.clock.now())
            return scip2.encode_reply(line, b"00", [scip2.encode_int(now_ms, 4)])
        if params == "2":
            if not self.tm_mode:
                return scip2.encode_reply(line, b"03")
            self.tm_mode = False
            return scip2.encode_reply(line, b"00")
        return scip2.encode_reply(line, b"01")

    def _scan_command(self, line: bytes, cmd: scip2.Command) -> bytes:
        sym, p = cmd.symbol, cmd.params
        g = self.emu.model.geometry
        cont = sym[0] == "M"
        if sym == "ME" and not self.emu.model.intensity:
            return scip2.encode_reply(line, b"0E")
        fields = [(p[0:4], b"01"), (p[4:8], b"02"), (p[8:10], b"03")]
        if cont:
            fields += [(p[10:11], b"06"), (p[11:13], b"07")]
        want_len = 13 if cont else 10
        for text, err in fields:
            if len(text) == 0 or not text.isdigit():
                return scip2.encode_reply(line, err)
        if len(p) != want_len:
            return scip2.encode_reply(line, b"0C")
        start, end, cluster = int(p[0:4]), int(p[4:8]), int(p[8:10])
        if end > g.amax:
            return scip2.encode_reply(line, b"04")
        if end < start:
            return scip2.encode_reply(line, b"05")
        req = ScanRequest(sym, start, end, cluster, int(p[10:11]) if cont else 0,
                          int(p[11:13]) if cont else 0, cmd.tag)
        if not cont:
            if not self.laser_on:
                return scip2.encode_reply(line, b"10")
            return self.emu.scan_frame(req, self.emu.clock.now(), 0, echo=line)
        self.laser_on = True
        self.stream, self.remaining = req, req.count
        self.generation += 1
        self.changed.set()
        return scip2.encode_reply(line, b"00")

    # -- streaming -----------------------------------------------------------------------------
    async def stream_loop(self, silent: Callable[[float], bool]) -> None:
        """Send one frame per revolution (skipping ``interval`` scans) while a stream is on."""
        emu = self.emu
        g = emu.model.geometry
        skipped = 0
        while True:
            if self.stream is None:
                self.changed.clear()
                await self.changed.wait()
                skipped = 0
                continue
            req, gen = self.stream, self.generation
            now = emu.clock.now()
            # next revolution whose requested steps are not yet measured
            # (the epsilon: a clock standing exactly at a revolution's end — a lock-step clock
            # does — counts it as measured; else the float quotient k−ε resends revolution k)
            k = math.floor((now - emu.boot_t - req.end * g.step_time_s) / g.scan_period_s
                           + 1e-9) + 1
            t_scan = emu.boot_t + k * g.scan_period_s  # step 0 of this revolution
            t_end = t_scan + req.end * g.step_time_s
            # The world is sampled when the first requested beam is measured — the instant the
            # frame's timestamp (and so the driver's stamp) names. The source cannot go back in
            # time, so sampling after the revolution (when the frame is sent) would give the
            # ranges of ≈ 70 ms later than their stamp (URG-04LX, steps 44…725).
            await emu.clock.sleep_until(t_scan + req.start * g.step_time_s)
            if gen != self.generation:
                continue
            if skipped < req.interval:
                skipped += 1
                await emu.clock.sleep_until(t_end)
                continue
            skipped = 0
            values = emu.values(req, t_scan)
            await emu.clock.sleep_until(t_end)
            if gen != self.generation:
                continue
            if req.count:
                self.remaining -= 1
            rem = self.remaining if req.count else 0
            frame = emu.scan_frame(req, t_scan, rem, values=values)
            if req.count and self.remaining <= 0:
                self.stream, self.laser_on = None, False
            if silent(emu.clock.now()):
                emu.counters["silenced_frames"] += 1
                continue
            self.write(emu.spoil(frame))
