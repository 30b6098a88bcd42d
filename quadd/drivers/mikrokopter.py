"""The MikroKopter FlightCtrl driver: ExternControl out, the pilot's sticks and FC status in.

Protocol: ``shared/protocols/mikrokopter.md`` (codec in :mod:`quadd.drivers.mkproto`).

At connect (each session): version query ``v`` (0.6x refused with
:class:`UnsupportedFirmware`; the ExternControl layout comes from ``fc.extern_layout`` and a
warning is logged when the version suggests the other one), the 32 debug labels ``a`` (kept
across reconnects to the same firmware), the debug subscription ``d``. Then, until the link is
lost: ``d`` renewed every :data:`DEBUG_RENEW_S`, RC channels ``p`` every ``fc.rc_interval_s``,
and one ExternControl ``b`` frame for every new ``fc.command`` message, each with an
incrementing non-zero Frame byte whose ``B`` confirm gives the round-trip latency. The
commands are sent from a bus tap, inside the control loop's publish (no task wake-up per
command); a clock timer sends the requests at their times. When commands stop (the newest
is older than :data:`COMMAND_MAX_AGE_S`) the timer sends the neutral command (Config = 0) every
:data:`NEUTRAL_PERIOD_S` instead of repeating a stale one. On stop (cancellation) the neutral
command is written and drained first (best effort, bounded).

Reading: the port is read at every control tick (what arrived before a tick is consumed
before it) and wakes the loop by itself only once :data:`~quadd.drivers.fdport.MAX_WAKE_BYTES`
wait — more than a control period's traffic at 57600 bit/s (``Link.stream``). A frame's
arrival time is the time of the read that found it, so the confirm round trip is measured to
the read: at most one control period above the line's while the ticks run.

The stick and gas conventions of the payloads are :mod:`quadd.drivers.mkcommand`'s.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

from quadd.clock import run_timed
from quadd.component import Context
from quadd.config.devices import FcConfig
from quadd.drivers import mkproto as mk
from quadd.drivers.fdport import MAX_WAKE_BYTES
from quadd.drivers.mkcommand import extern_payload, rc_from_channels
from quadd.drivers.transport import Backoff, Link, LinkLost, ParserCounts, run_reconnecting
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
#: Firmware from this version on uses the 7-byte ExternControl (§9).
NEW_LAYOUT_VERSION = (2, 10)
#: Oldest supported firmware: 0.6x sends raw confirms and unsubscribed debug data (§9).
OLDEST_VERSION = (0, 70)


_PARSER_ERRORS = ("checksum_errors", "resyncs", "malformed")
#: The RC channel request (no payload): the same frame every time.
_RC_REQUEST = mk.build_frame(mk.ADDR_FC, "p")
#: The ExternControl frames (``b``), one a control tick: address and command checked once.
_EXTERN_FRAME = mk.FrameEncoder(mk.ADDR_FC, "b")


class UnsupportedFirmware(RuntimeError):
    """The FlightCtrl runs firmware this driver cannot fly with (0.6x)."""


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
        self.counts = ParserCounts(ctx, _PARSER_ERRORS)
        self._waiting: tuple[str, int | None, asyncio.Future[object]] | None = None
        # Frame byte → send time, in the order sent; ≤ 255 keys by construction
        self.pending: dict[int, float] = {}
        self.version: mk.Version | None = None
        self.labels: tuple[str, ...] = tuple(f"Analog{i}" for i in range(mk.DEBUG_CHANNELS))
        self.last_frame_t = self.clock.now()
        self.last_confirm_t = -math.inf
        self.latency_s = float("nan")
        self.receiver_level: int | None = None
        self.pilot_gas_ppm: int | None = None
        # streaming: the next request and neutral times [clock s], the newest command's stamp
        self.next_rc = self.next_debug = self.next_neutral = 0.0
        self.last_cmd_stamp = -math.inf
        self.debug_request = b""  # the debug renewal's frame (built when streaming starts)
        # the FC's topics, their types checked once (an RC and a status frame every few ticks)
        self.publish_rc = ctx.bus.publisher("fc.rc", FcRc)
        self.publish_status = ctx.bus.publisher("fc.status", FcStatus)

    # -- the whole session ---------------------------------------------------------------------
    async def run(self) -> None:
        reader = asyncio.create_task(self._reader(), name="fc.reader")
        main = asyncio.create_task(self._main(), name="fc.main")
        try:
            done, _ = await asyncio.wait({reader, main}, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            # the command tap goes with the streaming task: nothing may follow the neutral
            main.cancel()
            await asyncio.gather(main, return_exceptions=True)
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
        # the link is lost or the handshake failed: the pilot gets full authority back all the
        # same (only the FC→host direction may have died, and the FC keeps the last offsets)
        await self._neutral_on_stop()
        for t in done:
            exc = t.exception()
            if exc is not None:
                raise exc
        raise LinkLost("session ended")

    async def _neutral_on_stop(self) -> None:
        # the pilot gets full authority back before the port closes (docs/design.md, rule 1)
        with contextlib.suppress(Exception):
            self.link.write(_EXTERN_FRAME(extern_payload(
                None, self.cfg.extern_layout, self.cfg.gas_mode, self.cfg.stick_full_scale, 0)))
            async with asyncio.timeout(NEUTRAL_DRAIN_S):
                await self.link.drain()
        self.ctx.log.info("fc.neutral_sent")

    async def _main(self) -> None:
        await self._handshake()
        self.ctx.alarm("link_lost", False)
        self.link.healthy()
        self.ctx.ready()
        self.ctx.log.info("fc.streaming", firmware=self.version.text,  # type: ignore[union-attr]
                          layout=self.cfg.extern_layout)
        await self._stream()

    # -- receiving -------------------------------------------------------------------------------
    async def _reader(self) -> None:
        await self.link.stream(self._consume, self.cfg.timeout_s, lambda: self.last_frame_t,
                               "valid frame", at_ticks=True, wake_bytes=MAX_WAKE_BYTES)

    def _consume(self, data: bytes) -> bool:
        """Parse ``data`` and act on every frame in it (never stops the stream: False)."""
        now = self.clock.now()
        frames = self.parser.feed(data)
        self.counts.update(self.parser)
        if frames:
            self.last_frame_t = now
        for f in frames:
            try:
                self._decode(f, now)
            except mk.ProtocolError as exc:  # a frame of the right CRC but the wrong size
                self.ctx.count("malformed")
                self.ctx.log.debug("fc.bad_payload", cmd=f.cmd, error=str(exc))
        return False

    def _decode(self, f: mk.Frame, now: float) -> None:
        w = self._waiting
        if f.cmd == "B":
            self._confirm(mk.decode_confirm(f.data), now)
        elif f.cmd == "P":
            ch = mk.decode_rc_channels(f.data)
            if self.cfg.channel_gas < len(ch):
                self.pilot_gas_ppm = ch[self.cfg.channel_gas]
            ok = self.receiver_level is None or self.receiver_level >= SIGNAL_OK_LEVEL
            self.publish_rc(rc_from_channels(ch, self.cfg, now, self.drv._rc_seq, ok))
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
        volt, nick, roll = (analog.get(k) for k in ("Voltage", "AngleNick", "AngleRoll"))
        msg = FcStatus(
            stamp=now, seq=self.drv._status_seq,
            firmware=self.version.text if self.version else "",
            link_ok=link_ok and now - self.last_confirm_t < CONFIRM_TIMEOUT_S,
            confirm_latency_s=self.latency_s,
            battery_v=volt * 0.1 if volt is not None else math.nan,
            angle_nick_deg=nick * 0.1 if nick is not None else math.nan,
            angle_roll_deg=roll * 0.1 if roll is not None else math.nan,
            receiver_level=int(analog.get("Receiver Level", 0)), analog=analog,
        )
        self.drv._status_seq += 1
        self.publish_status(msg)

    # -- handshake -------------------------------------------------------------------------------
    async def _request(self, cmd: str, payload: bytes, answer: str, index: int | None = None,
                       tries: int = REQUEST_TRIES) -> object:
        frame = mk.build_frame(mk.ADDR_FC, cmd, payload)
        for _ in range(tries):
            fut: asyncio.Future[object] = asyncio.get_running_loop().create_future()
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
            log.error("fc.unsupported_firmware", firmware=v.text)
            raise UnsupportedFirmware(f"FlightCtrl firmware {v.text} is older than 0.70")
        new_fw = v.number >= NEW_LAYOUT_VERSION
        if new_fw != (self.cfg.extern_layout == "2.10a"):
            log.warning("fc.layout_mismatch", firmware=v.text,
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
        """Send every fresh command from a bus tap on ``fc.command`` (inside the control loop's
        publish, so a command costs no wake-up of this task; the tap's time is the ``fc``'s);
        a clock timer sends the requests (``p``, ``d``) at their times and, while commands are
        stale, the neutral command every :data:`NEUTRAL_PERIOD_S` (:meth:`_keep_alive`: one
        loop callback each time, no task to wake, :func:`~quadd.clock.run_timed`)."""
        now = self.clock.now()
        self.next_rc, self.next_debug, self.next_neutral = now, now + DEBUG_RENEW_S, now
        self.last_cmd_stamp = -math.inf
        self.debug_request = mk.build_frame(mk.ADDR_FC, "d", bytes((self._debug_byte(),)))
        current = self.ctx.bus.latest("fc.command", FcCommand).value
        if current is not None:
            self._on_command("fc.command", current)
        untap = self.ctx.bus.tap(self._on_command, ("fc.command",))
        try:
            await run_timed(self.clock, self._keep_alive(), self._keep_alive)
        finally:
            untap()

    def _on_command(self, topic: str, msg: object) -> None:
        """The ``fc.command`` tap: send ``msg`` unless it is stale."""
        assert isinstance(msg, FcCommand)
        now = self.clock.now()
        if now - msg.stamp <= COMMAND_MAX_AGE_S:
            self._send_extern(msg)
            self.last_cmd_stamp = msg.stamp
        self._expire_confirms(now)

    def _keep_alive(self) -> float:
        """The RC request and the debug renewal when due; while commands are stale, the
        neutral command. Returns when to run again: the next of these (or when the newest
        command would be stale)."""
        cfg = self.cfg
        now = self.clock.now()
        if now >= self.next_rc:
            self.link.write(_RC_REQUEST)
            self.next_rc += cfg.rc_interval_s
            if self.next_rc < now:
                self.next_rc = now + cfg.rc_interval_s
        if now >= self.next_debug:
            self.link.write(self.debug_request)
            self.next_debug = now + DEBUG_RENEW_S
        # (the same sum as the wake-up below, so a step at that instant sees it stale)
        stale = now >= self.last_cmd_stamp + COMMAND_MAX_AGE_S
        if stale and now >= self.next_neutral:
            self._send_extern(None)
            self.next_neutral = now + NEUTRAL_PERIOD_S
        self._expire_confirms(now)
        return min(self.next_rc, self.next_debug,
                   self.next_neutral if stale else self.last_cmd_stamp + COMMAND_MAX_AGE_S)

    def _send_extern(self, cmd: FcCommand | None) -> None:
        frame = self.drv.next_frame_byte()
        now = self.clock.now()
        if frame in self.pending:  # 255 frames unconfirmed: that one is long overdue
            del self.pending[frame]
            self.ctx.count("confirm_timeouts")
        self.pending[frame] = now
        payload = extern_payload(cmd, self.cfg.extern_layout, self.cfg.gas_mode,
                                 self.cfg.stick_full_scale, frame, self.pilot_gas_ppm)
        self.link.write(_EXTERN_FRAME(payload))
        self.ctx.count("extern_sent")

    def _expire_confirms(self, now: float) -> None:
        pending = self.pending
        # in the order sent, so none is expired unless the oldest is (the common case: one
        # frame in flight, or none)
        if not pending or now - next(iter(pending.values())) <= CONFIRM_TIMEOUT_S:
            return
        old = [f for f, t in pending.items() if now - t > CONFIRM_TIMEOUT_S]
        for f in old:
            del self.pending[f]
        if old:
            self.ctx.count("confirm_timeouts", len(old))
