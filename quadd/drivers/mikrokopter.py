"""The MikroKopter FlightCtrl driver: ExternControl out, the pilot's sticks and FC status in.

Protocol: ``shared/protocols/mikrokopter.md`` (codec in :mod:`quadd.drivers.mkproto`).

At connect (each session): version query ``v`` (0.6x refused with
:class:`UnsupportedFirmware`; the ExternControl layout comes from ``fc.extern_layout`` and a
warning is logged when the version suggests the other one), the 32 debug labels ``a`` (kept
across reconnects to the same firmware), the debug subscription ``d``. Then, until the link is
lost: ``d`` renewed every :data:`DEBUG_RENEW_S`, RC channels ``p`` every ``fc.rc_interval_s``,
and one ExternControl ``b`` frame for every new ``fc.command`` message, each with an
incrementing non-zero Frame byte whose ``B`` confirm gives the round-trip latency. When
commands stop (the newest is older than :data:`COMMAND_MAX_AGE_S`) the neutral command
(Config = 0) is sent every :data:`NEUTRAL_PERIOD_S` instead of repeating a stale one. On stop
(cancellation) the neutral command is written and drained first (best effort, bounded).

Stick conventions (quadd normalised units ↔ FC stick units, same sign on every axis):

* Nick/Roll/Gier: ``fc = round(normalised × fc.stick_full_scale)``; FcCommand nick/roll/yaw are
  *offsets* the FC adds to the pilot's sticks (ExternControl Nick/Roll/Gier, clipped to s8).
* ``fc.rc``: nick/roll/yaw = PPM value / ``stick_full_scale`` clipped to [-1, 1];
  gas = (PPM + 120) / 240 clipped to [0, 1] (StickGas = PPM + 120 in the firmware);
  autonomy = the autonomy channel's value > 0.
* Gas, 0.7x layout: ExternControl Gas = round(gas × 240) clipped to 0…255 (StickGas units).
  Stock firmware uses it as a limit, ``min(pilot, gas)`` (``fc.gas_mode = "limit"``); a fork
  that sets it directly is ``"direct"`` — the bytes are the same, only the FC differs.
* Gas, 2.10a layout (§9, s8 in channel units): ``"limit"`` sends Gas = round(gas × 240) − 120
  as a maximum (Config = 0x01); ``"direct"`` uses the gas-add flag (Config = 0x03) with the
  difference to the pilot's last reported throttle, so that the FC's sum is the program's gas.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

from quadd.component import Context
from quadd.config.devices import FcConfig
from quadd.drivers import mkproto as mk
from quadd.drivers.transport import Backoff, Link, LinkLost, run_reconnecting
from quadd.msg.fc import FcCommand, FcRc, FcStatus

#: A request (``v``, ``a``, first ``D``) unanswered this long is sent again [s]; an answer
#: takes ≈ 5 ms at 57600 bit/s plus one FC main-loop pass.
REQUEST_TIMEOUT_S = 0.1
#: Tries per handshake request before the session counts as lost.
REQUEST_TRIES = 5
#: Renewal period of the debug subscription [s]; the FC drops it 4 s after the last ``d``.
DEBUG_RENEW_S = 1.5
#: A command older than this is stale [s]: the control loop publishes at 50 Hz (20 ms), so
#: this is ten missed cycles.
COMMAND_MAX_AGE_S = 0.2
#: While commands are stale, the neutral command is repeated this often [s] (keeps the link's
#: confirms flowing at 220 B/s, ≈ 4 % of the host→FC direction).
NEUTRAL_PERIOD_S = 0.1
#: An ExternControl frame without its ``B`` confirm after this long is a confirm timeout [s].
CONFIRM_TIMEOUT_S = 0.5
#: Bounded time to drain the neutral command on stop [s].
NEUTRAL_DRAIN_S = 0.2
#: SenderOkay below this is bad reception (fc.c "Empfang schlecht").
SIGNAL_OK_LEVEL = 100
#: StickGas = PPM throttle + 120 (fc.c); full throttle range is 240 StickGas units.
GAS_OFFSET = 120
GAS_RANGE = 240
#: Largest ExternControl s8 value (2.10a Gas: no limit in stock limit mode).
S8_MAX = 127
#: Firmware from this version on uses the 7-byte ExternControl (§9).
NEW_LAYOUT_VERSION = (2, 10)
#: Oldest supported firmware: 0.6x sends raw confirms and unsubscribed debug data (§9).
OLDEST_VERSION = (0, 70)


class UnsupportedFirmware(RuntimeError):
    """The FlightCtrl runs firmware this driver cannot fly with (0.6x)."""


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _s8(x: float) -> int:
    return int(_clip(round(x), -128, 127))


def extern_payload(cmd: FcCommand | None, layout: str, gas_mode: str, stick_full_scale: int,
                   frame: int, pilot_gas_ppm: int | None = None) -> bytes:
    """The ExternControl payload for ``cmd`` (None = neutral) — see the module docstring.

    Args:
        layout: ``"0.7x"`` (11 bytes) or ``"2.10a"`` (7 bytes).
        frame: Frame byte 0–255 (≠ 0 asks for a confirm).
        pilot_gas_ppm: the pilot's throttle channel [PPM units], for 2.10a ``"direct"``;
            None falls back to the limit rule.
    """
    if cmd is None or not cmd.active:
        neutral = mk.ExternControl210 if layout == "2.10a" else mk.ExternControl
        return neutral(frame=frame).pack()
    fs = stick_full_scale
    nick, roll, gier = _s8(cmd.nick * fs), _s8(cmd.roll * fs), _s8(cmd.yaw * fs)
    gas_stick = round(_clip(cmd.gas, 0.0, 1.0) * GAS_RANGE)
    if layout == "0.7x":
        # limit mode: gas 1.0 is "no limit" — 255, above any StickGas, not the nominal 240,
        # which would cut a stick held past full scale
        no_limit = gas_mode == "limit" and cmd.gas >= 1.0
        gas_byte = 255 if no_limit else int(_clip(gas_stick, 0, 255))
        return mk.ExternControl(nick=nick, roll=roll, gier=gier, gas=gas_byte, frame=frame,
                                config=mk.CONFIG_VALID).pack()
    if gas_mode == "direct" and (math.isfinite(cmd.pilot_gas) or pilot_gas_ppm is not None):
        # gas-add is an offset to the pilot's stick: take it against the stick the mixer
        # bounded the command with, not a newer reading, or a moving stick adds to the ±20 %
        pilot_stick = (round(_clip(cmd.pilot_gas, 0.0, 1.0) * GAS_RANGE)
                       if math.isfinite(cmd.pilot_gas) else pilot_gas_ppm + GAS_OFFSET)
        gas = _s8(gas_stick - pilot_stick)
        config = mk.CONFIG_VALID | mk.CONFIG_GAS_ADD
    elif gas_mode == "limit" and cmd.gas >= 1.0:
        gas, config = S8_MAX, mk.CONFIG_VALID  # no limit, as 255 in the 0.7x layout
    else:
        gas, config = _s8(gas_stick - GAS_OFFSET), mk.CONFIG_VALID
    return mk.ExternControl210(nick=nick, roll=roll, gier=gier, gas=gas, frame=frame,
                               config=config).pack()


def rc_from_channels(channels: tuple[int, ...], cfg: FcConfig, stamp: float, seq: int,
                     signal_ok: bool) -> FcRc:
    """The pilot's sticks (``fc.rc``) from PPM_in values (index 0 unused)."""
    def ch(k: int) -> int:
        return channels[k] if k < len(channels) else 0

    fs = cfg.stick_full_scale
    return FcRc(
        stamp=stamp, seq=seq,
        nick=_clip(ch(cfg.channel_nick) / fs, -1.0, 1.0),
        roll=_clip(ch(cfg.channel_roll) / fs, -1.0, 1.0),
        yaw=_clip(ch(cfg.channel_yaw) / fs, -1.0, 1.0),
        gas=_clip((ch(cfg.channel_gas) + GAS_OFFSET) / GAS_RANGE, 0.0, 1.0),
        autonomy=ch(cfg.channel_autonomy) > 0,
        channels=tuple(channels), signal_ok=signal_ok,
    )


class MikroKopterDriver:
    """The ``fc`` component (flight-critical, required). See the module docstring.

    Counters: ``frames``, ``checksum_errors``, ``resyncs``, ``malformed``, ``extern_sent``,
    ``confirms``, ``confirm_timeouts``, ``confirms_late``, plus the transport's
    (``reconnects``, ``link_errors``, ``connect_failures``). Alarm ``link_lost`` while
    disconnected.
    """

    name = "fc"
    critical = True
    required = True
    stage = "main"

    def __init__(self, cfg: FcConfig) -> None:
        self.cfg = cfg
        self._rc_seq = 0
        self._status_seq = 0
        self._frame_byte = 0
        self._labels: dict[str, tuple[str, ...]] = {}  # firmware version → its 32 labels

    async def run(self, ctx: Context) -> None:
        for key in ("frames", "checksum_errors", "resyncs", "malformed", "extern_sent",
                    "confirms", "confirm_timeouts", "confirms_late"):
            ctx.counters.setdefault(key, 0)
        ctx.alarm("link_lost")
        backoff = Backoff(self.cfg.reconnect_min_s, self.cfg.reconnect_max_s)
        await run_reconnecting(ctx, self.cfg.url, self.cfg.baudrate,
                               lambda link: _Session(self, ctx, link).run(), backoff)

    def next_frame_byte(self) -> int:
        """1, 2, … 255, 1, …: never 0 (0 asks the FC for no confirm)."""
        self._frame_byte = self._frame_byte % 255 + 1
        return self._frame_byte


class _Session:
    """One connection: handshake, then streaming until the link is lost or we are cancelled."""

    def __init__(self, drv: MikroKopterDriver, ctx: Context, link: Link) -> None:
        self.drv, self.ctx, self.link, self.cfg = drv, ctx, link, drv.cfg
        self.clock = ctx.clock
        self.parser = mk.FrameParser()
        self._waiting: tuple[str, int | None, asyncio.Future] | None = None
        self.pending: dict[int, float] = {}  # Frame byte → send time; ≤ 255 keys by construction
        self.version: mk.Version | None = None
        self.labels: tuple[str, ...] = tuple(f"Analog{i}" for i in range(mk.DEBUG_CHANNELS))
        self.last_frame_t = self.clock.now()
        self.last_confirm_t = -math.inf
        self.latency_s = float("nan")
        self.receiver_level: int | None = None
        self.pilot_gas_ppm: int | None = None

    # -- the whole session ---------------------------------------------------------------------
    async def run(self) -> None:
        reader = asyncio.create_task(self._reader(), name="fc.reader")
        main = asyncio.create_task(self._main(), name="fc.main")
        try:
            done, _ = await asyncio.wait({reader, main}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            await self._neutral_on_stop()
            raise
        finally:
            for t in (reader, main):
                t.cancel()
            await asyncio.gather(reader, main, return_exceptions=True)
            if self.pending:  # their confirms can no longer arrive
                self.ctx.count("confirm_timeouts", len(self.pending))
                self.pending.clear()
            self._publish_status(link_ok=False)
        for t in done:
            exc = t.exception()
            if exc is not None:
                raise exc
        raise LinkLost("session ended")

    async def _neutral_on_stop(self) -> None:
        # the pilot gets full authority back before the port closes (DESIGN rule 1)
        with contextlib.suppress(Exception):
            self.link.write(mk.build_frame(mk.ADDR_FC, "b", extern_payload(
                None, self.cfg.extern_layout, self.cfg.gas_mode, self.cfg.stick_full_scale, 0)))
            async with asyncio.timeout(NEUTRAL_DRAIN_S):
                await self.link.drain()
        self.ctx.log.info("fc.neutral_sent")  # type: ignore[attr-defined]

    async def _main(self) -> None:
        await self._handshake()
        self.ctx.alarm("link_lost", False)
        self.link.healthy()
        self.ctx.ready()
        self.ctx.log.info("fc.streaming", firmware=self.version.text,  # type: ignore[union-attr,attr-defined]
                          layout=self.cfg.extern_layout)
        await self._stream()

    # -- receiving -------------------------------------------------------------------------------
    async def _reader(self) -> None:
        p, ctx = self.parser, self.ctx
        while True:
            data = await self._read()
            now = self.clock.now()
            before = (p.frames, p.checksum_errors, p.resyncs, p.malformed)
            frames = p.feed(data)
            for key, old, new in zip(("frames", "checksum_errors", "resyncs", "malformed"),
                                     before, (p.frames, p.checksum_errors, p.resyncs,
                                              p.malformed), strict=True):
                if new != old:
                    ctx.count(key, new - old)
            for f in frames:
                self.last_frame_t = now
                self._dispatch(f, now)
            if now - self.last_frame_t > self.cfg.timeout_s:
                raise LinkLost(f"no valid frame for {self.cfg.timeout_s:.3g} s")

    async def _read(self) -> bytes:
        # the link's read: a timeout on the clock, byte counting
        return await self.link.read(self.cfg.timeout_s)

    def _dispatch(self, f: mk.Frame, now: float) -> None:
        try:
            self._decode(f, now)
        except mk.ProtocolError as exc:  # a frame of the right CRC but the wrong size
            self.ctx.count("malformed")
            self.ctx.log.debug("fc.bad_payload", cmd=f.cmd, error=str(exc))  # type: ignore[attr-defined]

    def _decode(self, f: mk.Frame, now: float) -> None:
        w = self._waiting
        if f.cmd == "B":
            self._confirm(mk.decode_confirm(f.data), now)
        elif f.cmd == "P":
            ch = mk.decode_rc_channels(f.data)
            if self.cfg.channel_gas < len(ch):
                self.pilot_gas_ppm = ch[self.cfg.channel_gas]
            ok = self.receiver_level is None or self.receiver_level >= SIGNAL_OK_LEVEL
            self.ctx.bus.publish("fc.rc", rc_from_channels(ch, self.cfg, now, self.drv._rc_seq,
                                                           ok))
            self.drv._rc_seq += 1
        elif f.cmd == "D":
            self._debug(mk.DebugData.unpack(f.data), now)
            if w and w[0] == "D" and not w[2].done():
                w[2].set_result(None)
        elif f.cmd == "V":
            v = mk.Version.unpack(f.data)
            if w and w[0] == "V" and not w[2].done():
                w[2].set_result(v)
        elif f.cmd == "A":
            lab = mk.DebugLabel.unpack(f.data)
            if w and w[0] == "A" and w[1] == lab.index and not w[2].done():
                w[2].set_result(lab.text)
        else:
            self.ctx.count("frames_ignored")

    def _confirm(self, frame: int, now: float) -> None:
        sent = self.pending.pop(frame, None)
        if sent is None:
            self.ctx.count("confirms_late")  # already counted as a timeout, or not ours
            return
        self.ctx.count("confirms")
        self.latency_s = now - sent
        self.last_confirm_t = now

    def _debug(self, d: mk.DebugData, now: float) -> None:
        analog = dict(zip(self.labels, d.analog, strict=True))
        self.receiver_level = analog.get("Receiver Level")
        self._publish_status(link_ok=True, analog=analog, now=now)

    def _publish_status(self, link_ok: bool, analog: dict[str, int] | None = None,
                        now: float | None = None) -> None:
        now = self.clock.now() if now is None else now
        analog = analog or {}

        def scaled(label: str, factor: float) -> float:
            return analog[label] * factor if label in analog else float("nan")

        msg = FcStatus(
            stamp=now, seq=self.drv._status_seq,
            firmware=self.version.text if self.version else "",
            link_ok=link_ok and now - self.last_confirm_t < CONFIRM_TIMEOUT_S,
            confirm_latency_s=self.latency_s,
            battery_v=scaled("Voltage", 0.1),
            angle_nick_deg=scaled("AngleNick", 0.1), angle_roll_deg=scaled("AngleRoll", 0.1),
            receiver_level=int(analog.get("Receiver Level", 0)), analog=analog,
        )
        self.drv._status_seq += 1
        self.ctx.bus.publish("fc.status", msg)

    # -- handshake -------------------------------------------------------------------------------
    async def _request(self, cmd: str, payload: bytes, answer: str, index: int | None = None,
                       tries: int = REQUEST_TRIES) -> object:
        frame = mk.build_frame(mk.ADDR_FC, cmd, payload)
        for _ in range(tries):
            fut: asyncio.Future = asyncio.get_running_loop().create_future()
            self._waiting = (answer, index, fut)
            self.link.write(frame)
            try:
                async with self.clock.timeout(REQUEST_TIMEOUT_S):
                    return await fut
            except TimeoutError:
                continue
            finally:
                self._waiting = None
        raise LinkLost(f"no {answer!r} answer to {cmd!r} after {tries} tries")

    async def _handshake(self) -> None:
        v = await self._request("v", b"", "V")
        assert isinstance(v, mk.Version)
        self.version = v
        log = self.ctx.log
        if v.number < OLDEST_VERSION:
            log.error("fc.unsupported_firmware", firmware=v.text)  # type: ignore[attr-defined]
            raise UnsupportedFirmware(f"FlightCtrl firmware {v.text} is older than 0.70")
        new_fw = v.number >= NEW_LAYOUT_VERSION
        if new_fw != (self.cfg.extern_layout == "2.10a"):
            log.warning("fc.layout_mismatch", firmware=v.text,  # type: ignore[attr-defined]
                        layout=self.cfg.extern_layout,
                        hint="2.10a" if new_fw else "0.7x")
        cached = self.drv._labels.get(v.text)
        if cached is None:
            labels = []
            for i in range(mk.DEBUG_CHANNELS):
                text = await self._request("a", bytes((i,)), "A", index=i)
                labels.append(str(text) or f"Analog{i}")
            cached = self.drv._labels[v.text] = tuple(labels)
        self.labels = cached
        await self._request("d", bytes((self._debug_byte(),)), "D")

    def _debug_byte(self) -> int:
        return max(1, min(255, round(self.cfg.debug_interval_ms / 10)))

    # -- streaming -------------------------------------------------------------------------------
    async def _stream(self) -> None:
        cfg, clock = self.cfg, self.clock
        commands = self.ctx.bus.latest("fc.command", FcCommand)
        seen = commands.generation
        now = clock.now()
        next_rc, next_debug, next_neutral = now, now + DEBUG_RENEW_S, now
        last_cmd_stamp = -math.inf
        current = commands.value
        if current is not None and now - current.stamp <= COMMAND_MAX_AGE_S:
            self._send_extern(current)
            last_cmd_stamp = current.stamp
        while True:
            now = clock.now()
            if now >= next_rc:
                self.link.write(mk.build_frame(mk.ADDR_FC, "p"))
                next_rc += cfg.rc_interval_s
                if next_rc < now:
                    next_rc = now + cfg.rc_interval_s
            if now >= next_debug:
                self.link.write(mk.build_frame(mk.ADDR_FC, "d", bytes((self._debug_byte(),))))
                next_debug = now + DEBUG_RENEW_S
            if now - last_cmd_stamp > COMMAND_MAX_AGE_S and now >= next_neutral:
                self._send_extern(None)
                next_neutral = now + NEUTRAL_PERIOD_S
            self._expire_confirms(now)
            deadline = min(next_rc, next_debug,
                           next_neutral if now - last_cmd_stamp > COMMAND_MAX_AGE_S
                           else last_cmd_stamp + COMMAND_MAX_AGE_S)
            delay = max(0.0, deadline - clock.now())
            try:
                async with clock.timeout(delay):
                    msg = await commands.wait_newer(seen)
            except TimeoutError:
                continue
            seen = commands.generation
            if clock.now() - msg.stamp <= COMMAND_MAX_AGE_S:
                self._send_extern(msg)
                last_cmd_stamp = msg.stamp

    def _send_extern(self, cmd: FcCommand | None) -> None:
        frame = self.drv.next_frame_byte()
        now = self.clock.now()
        if frame in self.pending:  # 255 frames unconfirmed: that one is long overdue
            del self.pending[frame]
            self.ctx.count("confirm_timeouts")
        self.pending[frame] = now
        payload = extern_payload(cmd, self.cfg.extern_layout, self.cfg.gas_mode,
                                 self.cfg.stick_full_scale, frame, self.pilot_gas_ppm)
        self.link.write(mk.build_frame(mk.ADDR_FC, "b", payload))
        self.ctx.count("extern_sent")

    def _expire_confirms(self, now: float) -> None:
        old = [f for f, t in self.pending.items() if now - t > CONFIRM_TIMEOUT_S]
        for f in old:
            del self.pending[f]
        if old:
            self.ctx.count("confirm_timeouts", len(old))
