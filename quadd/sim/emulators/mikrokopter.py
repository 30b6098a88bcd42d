"""A MikroKopter FlightCtrl behind a pseudo-terminal, speaking the real serial protocol.

Spec: ``shared/protocols/mikrokopter.md``. What it does, on the injected clock:

* the receiver of §5: frames cut at ``\\r`` and CRC-checked (bad ones are dropped and counted);
  the FC-address command ``p`` only for address ``b``, the common group for any address;
* the replies: ``V`` version, ``B`` confirm (Frame ≠ 0), ``D`` debug data (once at once, then
  every subscribed interval; the subscription lapses 4 s after the last ``d``), ``A`` labels,
  ``G`` the stored ExternControl, ``P`` the RC channels from ``vehicle.rc(t)``. As in the
  firmware (V2.00a ``DatenUebertragung``) a request only sets a flag (a second request before
  the answer went out is merged into it; a new ``b`` replaces a pending confirm), and an idle
  transmitter sends one answer at a time in the fixed order V, G, D, A, B, P, each taking its
  bytes' time at ``baudrate`` (10 bits a byte, 8N1) of clock time;
* the FC cycle (every :data:`FC_CYCLE_S` of clock time, and on every ExternControl frame): the
  documented mixing of external control into the pilot's sticks (§6.1 for ``0.7x``; §9 for
  ``2.10a``) → ``vehicle.command(t, MixedControl(...))``;
* the external-control timeout: Config is cleared when the host has been silent for
  PcZugriff ≈ 5.1 s (``0.7x``, any of ``b a d h p t`` renews it) or 2 s after the last
  ExternControl frame (``2.10a``);
* faults from a :class:`~quadd.sim.faults.FaultSchedule`: per transmitted frame (bad checksum,
  truncation, garbage burst before it) and time windows (stall: nothing sent; unplug: the pty
  vanishes and comes back under the same path; the FC itself keeps flying meanwhile).

Not modelled: the host→FC direction's byte time (the host's own serial port paces it) and
the one-frame receive buffer (frames are processed as they arrive, so none is lost to it).
"""

from __future__ import annotations

import argparse
import asyncio
import math

from quadd.clock import Clock, MonotonicClock
from quadd.drivers import mkproto as mk
from quadd.sim.emulators.standalone import serve_pty_until_signal
from quadd.sim.faults import FaultSchedule, garbage, truncate
from quadd.sim.pty import PtyPort
from quadd.sim.sources import MixedControl, StaticPilot, VehicleSource

#: Period of the emulated FC control cycle [s]; the firmware runs every 2 ms, 10 ms is the
#: coarsest step the brief allows and keeps the emulator light on a shared 2-core machine.
FC_CYCLE_S = 0.01
#: PcZugriff: 255 main-loop ticks of 20 ms before external control drops out (V2.00a main.c).
PC_ACCESS_TIMEOUT_S = 255 * 0.020
#: ExternalControlTimeout of 2.10a+ firmware: 100 ticks of 20 ms (§9).
EXTERN_TIMEOUT_210_S = 100 * 0.020
#: ABO_TIMEOUT: a debug subscription not renewed for 4 s stops (§6.2).
DEBUG_SUBSCRIPTION_TIMEOUT_S = 4.0
#: Offset from an RC throttle channel value to StickGas (fc.c: StickGas = PPM + 120).
STICK_GAS_OFFSET = 120
#: PPM_in[] entries sent in a ``P`` answer (V2.00a: 35; index 0 unused).
PPM_ENTRIES = 35
#: 2.10a+ ignores ``b`` frames this long or longer (the old 22-byte layout, §9).
FRAME_LEN_IGNORED_210 = 20
#: The emulated battery [0.1 V] and receiver level (SenderOkay, 0–200) in the debug data:
#: constants of the static scene (the vehicle source has no battery model).
BATTERY_DV = 115
RECEIVER_LEVEL = 190

#: Debug labels (§6.2, stock 0.7x–2.0x ANALOG_TEXT); unnamed slots get their index.
LABELS = tuple({
    0: "AngleNick", 1: "AngleRoll", 2: "AccNick", 3: "AccRoll", 4: "YawGyro",
    5: "Height Value", 6: "AccZ", 7: "Gas", 8: "Compass Value", 9: "Voltage",
    10: "Receiver Level", 11: "Gyro Compass", 12: "Motor 1", 13: "Motor 2", 14: "Motor 3",
    15: "Motor 4", 20: "Servo", 21: "Hovergas", 22: "Current", 23: "Capacity",
    28: "I2C-Error", 30: "GPS_Nick", 31: "GPS_Roll",
}.get(i, f"Analog{i}") for i in range(mk.DEBUG_CHANNELS))

#: Firmware each layout reports by default: 0.70d with serial protocol 10.0 (§7's example
#: answer), and 2.10a (its protocol number is not in the spec; 11.0 is V2.00a's).
DEFAULT_VERSIONS = {"0.7x": (0, 70, 10, 0, 3), "2.10a": (2, 10, 11, 0, 0)}
#: Bits on the wire per byte at 8N1 (start + 8 data + stop).
BITS_PER_BYTE = 10
#: Reply order of an idle transmitter (V2.00a uart.c DatenUebertragung).
REPLY_ORDER = ("V", "G", "D", "A", "B", "P")

#: Host commands that renew PcZugriff (§5).
_PC_ACCESS_CMDS = frozenset("badhpt")


class MikroKopterEmulator:
    """The FlightCtrl: receiver, replies, mixing, external-control timeout, faults.

    Args:
        vehicle: the pilot's sticks in (``rc``), the mixed control out (``command``).
        clock: the injected clock; all device timing is made on it.
        layout: ``"0.7x"`` (11-byte ExternControl, V0.7x–V2.08) or ``"2.10a"`` (7 bytes).
        gas_mode: external gas as the stock ``"limit"`` (min of pilot and program) or a
            fork's ``"direct"`` (program gas replaces the pilot's); 0.7x layout only — 2.10a
            follows its Config flags.
        faults: what goes wrong and when (default: nothing).
        version: the ``V`` answer's first five bytes (SWMajor, SWMinor, ProtoMajor,
            ProtoMinor, SWPatch); default :data:`DEFAULT_VERSIONS` of the layout.
        channel_map: 1-based PPM channels of nick, roll, gas, yaw (EEPROM Kanalbelegung).
        baudrate: FC→host line rate [bit/s] that paces the replies; None = no byte time.

    Raises:
        ValueError: an unknown layout or gas mode, or a bad version tuple.
    """

    def __init__(self, vehicle: VehicleSource, clock: Clock, layout: str = "0.7x",
                 gas_mode: str = "limit", faults: FaultSchedule | None = None,
                 version: tuple[int, int, int, int, int] | None = None,
                 channel_map: tuple[int, int, int, int] = (1, 2, 3, 4),
                 baudrate: float | None = 57600) -> None:
        if layout not in ("0.7x", "2.10a"):
            raise ValueError(f"layout must be '0.7x' or '2.10a', got {layout!r}")
        if gas_mode not in ("limit", "direct"):
            raise ValueError(f"gas_mode must be 'limit' or 'direct', got {gas_mode!r}")
        if baudrate is not None and not baudrate > 0:
            raise ValueError(f"baudrate must be > 0 or None, got {baudrate!r}")
        if version is None:
            version = DEFAULT_VERSIONS[layout]
        if len(version) != 5 or not all(isinstance(v, int) and 0 <= v <= 255 for v in version):
            raise ValueError(f"version must be 5 bytes, got {version!r}")
        self.vehicle, self.clock = vehicle, clock
        self.layout, self.gas_mode = layout, gas_mode
        self.faults = faults or FaultSchedule()
        self.version = mk.Version(*version)
        self.channel_map = channel_map
        self.baudrate = baudrate
        self._rng = self.faults.rng()
        self._parser = mk.FrameParser()
        self._extern: mk.ExternControl | mk.ExternControl210 = self._neutral()
        self._extern_deadline = -math.inf
        self._debug_interval_s = 0.0
        self._next_debug = math.inf
        self._debug_expires = -math.inf
        self._tx_index = 0
        # the firmware's request flags (uart.c): what the transmitter owes the host
        self._want: set[str] = set()
        self._want_label = 0
        self._confirm = 0  # ConfirmFrame: 0 = none pending
        self._tx_wake = asyncio.Event()
        self._tx_idle_at = -math.inf
        self.last_fault: str | None = None  # fault of the last frame sent (None = intact)
        self._plugged = asyncio.Event()
        self.replugged_at: float | None = None
        self.counters: dict[str, int] = dict.fromkeys((
            "frames", "bad_checksum", "truncated", "garbage", "stalled_frames",
            "unplugged_frames", "rx_frames", "rx_checksum_errors", "rx_ignored",
            "extern_frames", "confirms", "extern_timeouts", "debug_frames", "unplugs",
            "merged_requests",
        ), 0)

    # -- life cycle ----------------------------------------------------------------------------
    async def serve_pty(self, port: PtyPort) -> None:
        """Serve the host on ``port`` until cancelled (opens it if needed; honours unplugs)."""
        if not port.plugged:
            port.open()
        self._plugged.set()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._receive(port))
            tg.create_task(self._transmit(port))
            await self._cycle(port)

    async def _receive(self, port: PtyPort) -> None:
        while True:
            await self._plugged.wait()
            data = await port.read()
            if not data:
                continue  # unplugged: wait for the replug
            before = self._parser.checksum_errors
            frames = self._parser.feed(data)
            self.counters["rx_checksum_errors"] += self._parser.checksum_errors - before
            t = self.clock.now()
            for f in frames:
                self.counters["rx_frames"] += 1
                self._handle(f, t)

    async def _cycle(self, port: PtyPort) -> None:
        next_t = self.clock.now()
        while True:
            t = self.clock.now()
            self._plug_state(port, t)
            self._expire(t)
            self.vehicle.command(t, self.mix(t))
            if t >= self._next_debug and "D" not in self._want:
                self._request("D")  # the debug timer ran out (re-armed when D goes out)
            next_t += FC_CYCLE_S
            if next_t < t:  # starved: do not burst to catch up
                next_t = t + FC_CYCLE_S
            await self.clock.sleep_until(next_t)

    def _plug_state(self, port: PtyPort, t: float) -> None:
        unplugged = self.faults.unplugged(t)
        if unplugged and port.plugged:
            port.unplug()
            self._plugged.clear()
            self.counters["unplugs"] += 1
        elif not unplugged and not port.plugged:
            port.open()
            self._parser.reset()
            self.replugged_at = t
            self._plugged.set()

    def _expire(self, t: float) -> None:
        if self._extern.config & mk.CONFIG_VALID and t >= self._extern_deadline:
            self._extern = self._with_config(self._extern, 0)
            self.counters["extern_timeouts"] += 1
        if self._debug_interval_s and t >= self._debug_expires:
            self._debug_interval_s, self._next_debug = 0.0, math.inf

    # -- the FC's mixing (§6.1, §9) ------------------------------------------------------------
    def mix(self, t: float) -> MixedControl:
        """The FC's sticks after external control at time ``t`` [s] (FC stick units)."""
        ch = self.vehicle.rc(t).channels
        n_ch, r_ch, g_ch, y_ch = (ch[k] if k < len(ch) else 0 for k in self.channel_map)
        e = self._extern
        active = bool(e.config & mk.CONFIG_VALID)
        if not active:
            return MixedControl(nick=float(n_ch), roll=float(r_ch), yaw=float(y_ch),
                                gas=float(max(0, g_ch + STICK_GAS_OFFSET)),
                                external_active=False)
        stick_p = 1  # the FC's stick gain Stick_P, 1 in this emulator
        if isinstance(e, mk.ExternControl):  # 0.7x–2.08: fc.c after the stick processing
            gas = max(0, g_ch + STICK_GAS_OFFSET)
            if self.gas_mode == "direct" or e.gas < gas:
                gas = e.gas
        else:  # 2.10a: offsets added to the channel values before stick processing
            g = g_ch + e.gas if e.config & mk.CONFIG_GAS_ADD else min(g_ch, e.gas)
            gas = max(0, g + STICK_GAS_OFFSET)
        return MixedControl(nick=float(n_ch + e.nick * stick_p),
                            roll=float(r_ch + e.roll * stick_p),
                            yaw=float(y_ch + e.gier), gas=float(gas), external_active=True)

    # -- the receiver's command handling (§5, §6) ------------------------------------------------
    def _handle(self, f: mk.Frame, t: float) -> None:
        cmd = f.cmd
        if cmd in _PC_ACCESS_CMDS and self.layout == "0.7x":
            self._extern_deadline = t + PC_ACCESS_TIMEOUT_S
        if cmd == "v":
            self._request("V")
        elif cmd == "b":
            self._extern_control(f, t)
        elif cmd == "d":
            self._debug_interval_s = (f.data[0] if f.data else 0) * 0.010
            self._debug_expires = t + DEBUG_SUBSCRIPTION_TIMEOUT_S
            if self._debug_interval_s:
                self._request("D")
            else:
                self._want.discard("D")
                self._next_debug = math.inf
        elif cmd == "a":
            if "A" in self._want:
                self.counters["merged_requests"] += 1
            self._want_label = min(f.data[0] if f.data else 0, mk.DEBUG_CHANNELS - 1)
            self._request("A", count=False)
        elif cmd == "g":
            self._request("G")
        elif cmd == "p" and f.addr == mk.ADDR_FC:
            self._request("P")
        else:
            self.counters["rx_ignored"] += 1

    def _request(self, reply: str, count: bool = True) -> None:
        if count and reply in self._want:
            self.counters["merged_requests"] += 1
        self._want.add(reply)
        self._tx_wake.set()

    def _extern_control(self, f: mk.Frame, t: float) -> None:
        if self.layout == "2.10a":
            if 6 + len(f.data) // 3 * 4 >= FRAME_LEN_IGNORED_210:
                self.counters["rx_ignored"] += 1
                return
            e: mk.ExternControl | mk.ExternControl210 = mk.ExternControl210.unpack(
                f.data.ljust(mk.ExternControl210.SIZE, b"\0"))
            self._extern_deadline = t + EXTERN_TIMEOUT_210_S
        else:
            # the FC copies sizeof(struct) bytes from its buffer; a short frame's tail is stale
            # there, zero here
            e = mk.ExternControl.unpack(f.data.ljust(mk.ExternControl.SIZE, b"\0"))
        self._extern = e
        self.counters["extern_frames"] += 1
        if self._confirm:
            self.counters["merged_requests"] += 1  # that confirm will never be sent
        self._confirm = e.frame  # uart.c: ConfirmFrame = ExternControl.Frame (0 cancels)
        if e.frame:
            self._request("B", count=False)
        else:
            self._want.discard("B")
        self.vehicle.command(t, self.mix(t))

    # -- the transmitter ---------------------------------------------------------------------------
    async def _transmit(self, port: PtyPort) -> None:
        while True:
            if not self._want:
                self._tx_wake.clear()
                await self._tx_wake.wait()
                continue
            if self.clock.now() < self._tx_idle_at:
                await self.clock.sleep_until(self._tx_idle_at)
                continue  # flags may have changed while the last frame went out
            t = self.clock.now()
            reply = next(r for r in REPLY_ORDER if r in self._want)
            self._want.discard(reply)
            n = self._send(port, reply, self._reply_payload(reply, t), t)
            if self.baudrate is not None:
                self._tx_idle_at = t + n * BITS_PER_BYTE / self.baudrate

    def _reply_payload(self, reply: str, t: float) -> bytes:
        if reply == "V":
            return self.version.pack()
        if reply == "G":
            return self._extern.pack()
        if reply == "D":
            self.counters["debug_frames"] += 1
            self._next_debug = (t + self._debug_interval_s if self._debug_interval_s
                                else math.inf)
            return self._debug_payload(t)
        if reply == "A":
            return mk.DebugLabel(self._want_label, LABELS[self._want_label]).pack()
        if reply == "B":
            frame, self._confirm = self._confirm, 0
            self.counters["confirms"] += 1
            return bytes((frame,))
        ch = tuple(int(c) for c in self.vehicle.rc(t).channels[:PPM_ENTRIES])
        return mk.encode_rc_channels(ch + (0,) * (PPM_ENTRIES - len(ch)))

    def _debug_payload(self, t: float) -> bytes:
        m = self.mix(t)
        analog = [0] * mk.DEBUG_CHANNELS
        analog[7] = int(m.gas)
        analog[9] = BATTERY_DV
        analog[10] = RECEIVER_LEVEL
        analog[12:16] = [int(m.gas)] * 4
        return mk.DebugData(analog=tuple(analog)).pack()

    def _send(self, port: PtyPort, cmd: str, payload: bytes, t: float) -> int:
        """Write one reply frame with its scheduled fault; returns the bytes it takes."""
        if self.faults.stalled(t):
            self.counters["stalled_frames"] += 1
            return 0
        if not port.plugged:
            self.counters["unplugged_frames"] += 1
            return 0
        frame = mk.build_frame(mk.ADDR_FC, cmd, payload)
        self._tx_index += 1
        fault = self.last_fault = self.faults.frame_fault(self._tx_index)
        if fault == "bad_checksum":
            c = frame[-2] - mk.CHAR_MIN
            frame = frame[:-2] + bytes((mk.CHAR_MIN + (c + 1) % 64,)) + b"\r"
            self.counters["bad_checksum"] += 1
        elif fault == "truncate":
            frame = truncate(frame, self._rng)
            self.counters["truncated"] += 1
        elif fault == "garbage":
            frame = garbage(self._rng) + frame
            self.counters["garbage"] += 1
            self.counters["frames"] += 1
        else:
            self.counters["frames"] += 1
        port.write(frame)
        return len(frame)

    # -- helpers ---------------------------------------------------------------------------------
    def _neutral(self) -> mk.ExternControl | mk.ExternControl210:
        return mk.ExternControl210() if self.layout == "2.10a" else mk.ExternControl()

    @staticmethod
    def _with_config(e: mk.ExternControl | mk.ExternControl210, config: int
                     ) -> mk.ExternControl | mk.ExternControl210:
        if isinstance(e, mk.ExternControl):
            return mk.ExternControl(nick=e.nick, roll=e.roll, gier=e.gier, gas=e.gas,
                                    hight=e.hight, frame=e.frame, config=config)
        return mk.ExternControl210(nick=e.nick, roll=e.roll, gier=e.gier, gas=e.gas,
                                   frame=e.frame, config=config)


# -- `quadd emulate mikrokopter` ----------------------------------------------------------------
def register_cli(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``mikrokopter`` parser to ``quadd emulate``."""
    p = sub.add_parser("mikrokopter", help="a MikroKopter FlightCtrl with a pilot at rest")
    p.add_argument("--pty", action="store_true", required=True,
                   help="serve on a pty; print its path (one line) first")
    p.add_argument("--model", choices=("0.7x", "2.10a"), default="0.7x",
                   help="ExternControl layout and firmware generation (default 0.7x)")
    p.add_argument("--gas-mode", choices=("limit", "direct"), default="limit",
                   help="how external gas is applied (0.7x layout; default stock limit)")
    p.add_argument("--link", default=None, help="path of the pty symlink (default: a temp dir)")
    p.set_defaults(func=run_cli)


def run_cli(args: argparse.Namespace) -> int:
    """Run the emulator until SIGINT/SIGTERM; returns the exit status."""
    return asyncio.run(_run_standalone(args))


async def _run_standalone(args: argparse.Namespace) -> int:
    emu = MikroKopterEmulator(StaticPilot(), MonotonicClock(), layout=args.model,
                              gas_mode=args.gas_mode)
    return await serve_pty_until_signal(emu.serve_pty, PtyPort(args.link, name="flightctrl"))
