"""The authenticated inbound channel: poses and setpoints from the ground peer.

:class:`Inbound` (component ``inbound``) binds a UDP port, checks every datagram with
:class:`~quadd.link.auth.Verifier` and publishes only ``state.pose`` (with
``source="ground"``) and ``control.setpoint``. Everything else is dropped and counted by
reason (``rejected_<reason>`` counters in ``health``), with at most one log line per reason
per :data:`LOG_EVERY_S`. Work per datagram is a size check and one HMAC before anything is
parsed, so a flood costs the loop microseconds per datagram.

:class:`InboundSender` is what the ground peer uses to make datagrams.
"""

from __future__ import annotations

import asyncio
import socket
from typing import Any

from quadd.clock import TimeSource
from quadd.component import Context
from quadd.config.link import LinkConfig
from quadd.link.auth import MIN_KEY_BYTES, Reject, Verifier, seal
from quadd.link.codec import CodecError, decode_unpacked, encode, unpack
from quadd.link.udp import LogLimiter, bind_udp, kernel_drops
from quadd.msg.base import Message

#: The only topics the ground may publish on the vehicle's bus.
ACCEPTED_TOPICS = ("state.pose", "control.setpoint")
#: At most one log line per reject reason per this many seconds of clock time.
LOG_EVERY_S = 5.0
#: Period of reading the kernel's drop count of the socket [s]: one getsockopt, so a flood
#: the kernel cut short is visible in ``health`` within about a second.
DROPS_POLL_S = 0.5


class InboundSender:
    """Makes authenticated datagrams for the vehicle's inbound port (the ground peer's side).

    Args:
        key: the shared key (:func:`quadd.link.auth.load_key`).
        sender_id: this peer's name (≤ 64 characters), e.g. ``"ground"``.
        clock: a clock on the vehicle's time base (``sent_at`` is checked against it).

    ``seq`` starts at the clock's time in microseconds, so a restarted sender continues above
    the sequence the vehicle last accepted from it.
    """

    def __init__(self, key: bytes, sender_id: str, clock: TimeSource,
                 max_datagram: int = 1472) -> None:
        if len(key) < MIN_KEY_BYTES:
            raise ValueError("key too short")
        if not 0 < len(sender_id) <= 64:
            raise ValueError("sender_id must have 1–64 characters")
        self._key, self.sender_id, self.clock = key, sender_id, clock
        self.max_datagram = max_datagram
        self._seq = -1

    def datagram(self, topic: str, msg: Message) -> bytes:
        """The datagram carrying ``msg`` on ``topic``.

        Raises:
            ValueError: ``topic`` is not accepted inbound, or the datagram would be too big.
        """
        if topic not in ACCEPTED_TOPICS:
            raise ValueError(f"topic {topic!r} is not accepted inbound")
        now = self.clock.now()
        self._seq = max(self._seq + 1, int(now * 1e6))
        d = seal(self._key, self.sender_id, self._seq, now, encode(topic, msg))
        if len(d) > self.max_datagram:
            raise ValueError(f"datagram of {len(d)} B exceeds {self.max_datagram}")
        return d


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: Inbound, ctx: Context) -> None:
        self.owner, self.ctx = owner, ctx

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner.handle(self.ctx, data, addr)

    def error_received(self, exc: Exception) -> None:
        self.ctx.count("socket_errors")


class Inbound:
    """Component ``inbound``: verifies and publishes the ground peer's poses and setpoints.

    Args:
        cfg: the ``[link]`` section (``inbound_host``, ``inbound_port``, ``max_datagram``,
            ``replay_window_s``).
        key: the shared key (load it with :func:`quadd.link.auth.load_key` before building
            the component, so a bad key file stops the start).

    Counters: ``received``, ``accepted``, ``rejected`` (total) and ``rejected_<reason>`` for
    ``oversize``, ``short``, ``bad_mac``, ``malformed``, ``stale``, ``replay``,
    ``too_many_senders``, ``bad_record`` (not a valid codec record, or a message that fails
    its type's checks: shapes, finite numbers, ranges), ``topic`` (not accepted inbound),
    ``error`` (anything else); ``kernel_drops``: datagrams the kernel dropped before we could
    read them (the receive buffer was full: a flood faster than we check), so that ``received +
    kernel_drops`` is everything that arrived (Linux; refreshed every :data:`DROPS_POLL_S`);
    ``rcvbuf_bytes``: the receive buffer the kernel granted.
    """

    name = "inbound"
    critical = False
    required = False
    stage = "main"

    def __init__(self, cfg: LinkConfig, key: bytes, port: int | None = None) -> None:
        self.host = cfg.inbound_host
        self.port = cfg.inbound_port if port is None else port
        self._verifier = Verifier(key, cfg.max_datagram, cfg.replay_window_s)
        self._log_limit = LogLimiter(LOG_EVERY_S)  # per reject reason
        self.bound_port: int | None = None

    def handle(self, ctx: Context, data: bytes, addr: Any) -> None:
        """Check one datagram; publish it or count why not. Never raises.

        A record is decoded and validated against its message type (:mod:`quadd.link.codec`)
        before it is published, so a NaN setpoint or a malformed covariance never reaches the
        bus. An exception no check foresaw is counted as ``rejected_error`` and logged, never
        passed on to the event loop.
        """
        ctx.count("received")
        now = ctx.clock.now()
        try:
            topic, msg = self._check(data, now)
            ctx.bus.publish(topic, msg)
        except Reject as r:
            self._reject(ctx, r, addr, now)
            return
        except Exception as exc:  # the contract: a datagram never crashes the component
            self._reject(ctx, Reject("error", f"{type(exc).__name__}: {exc}"), addr, now)
            return
        ctx.count("accepted")

    def _check(self, data: bytes, now: float) -> tuple[str, Message]:
        """(topic, message) of an authentic, valid datagram; raises :class:`Reject`."""
        _, record = self._verifier.open(data, now)
        try:
            obj = unpack(record)
            fields = obj["fields"]
            if obj["topic"] == "state.pose" and type(fields.get("source", "")) is str:
                # a ground pose whatever the sender says (set before the message is built:
                # no second message just to change one field)
                fields["source"] = "ground"
            topic, msg = decode_unpacked(obj)
        except CodecError as exc:
            raise Reject("bad_record", str(exc)) from None
        if topic not in ACCEPTED_TOPICS:
            raise Reject("topic", topic)
        return topic, msg

    def _reject(self, ctx: Context, r: Reject, addr: Any, now: float) -> None:
        ctx.count("rejected")
        ctx.count(f"rejected_{r.reason}")
        self._log_reject(ctx, r, addr, now)

    def _log_reject(self, ctx: Context, r: Reject, addr: Any, now: float) -> None:
        suppressed = self._log_limit.due(r.reason, now)
        if suppressed is None:
            return
        ctx.log.warning("inbound.rejected", reason=r.reason,
                        detail=str(r), peer=str(addr), suppressed=suppressed)

    async def run(self, ctx: Context) -> None:
        loop = asyncio.get_running_loop()
        sock = bind_udp(self.host, self.port)
        transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self, ctx),
                                                           sock=sock)
        self.bound_port = transport.get_extra_info("sockname")[1]
        ctx.log.info("inbound.listening", host=self.host,
                     port=self.bound_port)
        ctx.counters["rcvbuf_bytes"] = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        drops0 = kernel_drops(sock)
        ctx.ready()
        try:
            while True:
                await ctx.clock.sleep(DROPS_POLL_S * ctx.clock.speed)  # real seconds
                if drops0 is not None and (n := kernel_drops(sock)) is not None:
                    ctx.counters["kernel_drops"] = n - drops0
        finally:
            transport.close()
