"""UDP telemetry: selected topics at configured rates to one or more peers.

A keeping bus tap (:meth:`quadd.bus.Bus.tap` with ``keep``: in the publisher's account, with
no accounting switch) picks each topic's messages at ``link.rates_hz`` (by message stamp, so
the rate is in the clock's time) and queues the due ones in a bounded queue: most messages on
a sent topic are not due (``state.height`` is published at 100 Hz and sent at 5 Hz), and the
rate check is a few dictionary lookups, less than the switch a plain tap costs per message. A
callback scheduled on the loop when the queue stops being empty (in the telemetry's account;
one per burst: everything published by the same callback goes out together, with no task to
wake) encodes each message (:mod:`quadd.link.codec`), splits the record into datagrams of at
most ``link.max_datagram`` bytes (:mod:`quadd.link.chunks`) and sends them with a
non-blocking socket. Nothing here ever waits for the network: a full queue drops the oldest
message, a full socket buffer or an unreachable peer drops the datagram, and each is counted in
``health`` (``telemetry`` counters).

Peers given by hostname are resolved again every ``link.peer_resolve_s`` in a background task
(a laptop on the WiFi gets a new address from DHCP): resolution runs in the loop's executor
(``loop.getaddrinfo``), the send loop keeps the last good address meanwhile, and failures are
counted. A peer that did not resolve at start is retried on the same period.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import contextvars
import ipaddress
import math
import socket
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from quadd.component import Context
from quadd.config.link import LinkConfig
from quadd.config.schema import ConfigError
from quadd.link.chunks import split
from quadd.link.codec import encode
from quadd.link.udp import LogLimiter
from quadd.msg.base import Message

#: Messages waiting to be sent: ~1 s of every default topic at its rate; past it the oldest is
#: dropped (a stalled sender must not grow memory, and stale telemetry is worthless).
QUEUE_MAX = 256
#: A message up to this fraction of a period early still counts as due, so a 50 Hz topic sent
#: at 50 Hz is not halved by stamp jitter.
RATE_SLACK = 0.1
#: Stamps this far behind the last sent one mean a restarted source: start its limiter over.
RESTART_S = 1.0
#: Messages sent per loop callback (the rest in the next one), so a burst of chunked scans
#: cannot hold the loop for more than a fraction of a millisecond.
YIELD_EVERY = 8
#: At most one send-error (or resolve-failure) log line per peer per this many seconds.
LOG_EVERY_S = 5.0
#: Longest wait for one name resolution [real s]: a dead DNS server makes getaddrinfo hang for
#: its own timeouts (5 s × attempts); the peer keeps its last address and is retried later.
RESOLVE_TIMEOUT_S = 5.0

#: ``(host, port) → [(family, sockaddr), …]``: how peers are resolved (injectable for tests).
Resolver = Callable[[str, int], Awaitable[list[tuple[int, Any]]]]


async def getaddrinfo_resolver(host: str, port: int) -> list[tuple[int, Any]]:
    """The system resolver in the loop's executor (never blocks the loop).

    Raises:
        OSError: (``socket.gaierror``) the name does not resolve.
    """
    infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    return [(family, addr) for family, _, _, _, addr in infos]


def _is_ip(host: str) -> bool:
    """A numeric address (never re-resolved: it cannot move)."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def parse_peer(peer: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``[V6ADDR]:PORT``) → (host, port).

    Raises:
        ValueError: not of that form, or the port is not 1–65535.
    """
    host, sep, port_s = peer.rpartition(":")
    if not sep or not host or not port_s.isdigit():
        raise ValueError(f"peer {peer!r} is not HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    port = int(port_s)
    if not 1 <= port <= 65535:
        raise ValueError(f"peer {peer!r}: port out of range")
    return host, port


class RateLimiter:
    """Per-topic rate limit by message stamp (pure: time is the stamp).

    Args:
        rates_hz: topic → rate [Hz]; other topics never pass.
    """

    def __init__(self, rates_hz: dict[str, float]) -> None:
        self._period = {t: 1.0 / r for t, r in rates_hz.items() if r > 0}
        self._due: dict[str, float] = {}
        self._last: dict[str, float] = {}

    @property
    def topics(self) -> tuple[str, ...]:
        """The topics that may pass (a rate > 0)."""
        return tuple(self._period)

    def __call__(self, topic: str, stamp: float) -> bool:
        """True if the message of ``topic`` stamped ``stamp`` [s] should be sent."""
        period = self._period.get(topic)
        if period is None or not math.isfinite(stamp):
            return False
        due = self._due.get(topic)
        if due is not None and stamp >= self._last[topic] - RESTART_S:
            # (a message a little older than the last sent one, out of order, is just early)
            if stamp < due - RATE_SLACK * period:
                return False
            # keep the phase unless we fell more than a period behind (no bursts to catch up)
            self._due[topic] = due + period if stamp < due + period else stamp + period
        else:  # first message, or the stamps jumped back (a restarted source or clock)
            self._due[topic] = stamp + period
        self._last[topic] = stamp
        return True


class Telemetry:
    """Component ``telemetry``: sends the configured topics to every peer.

    Args:
        cfg: the ``[link]`` section (peers, rates, datagram size).
        extra_peers: more ``HOST:PORT`` peers (``--telemetry``).
        resolver: how peers are resolved (default :func:`getaddrinfo_resolver`).

    Counters: ``messages`` (queued and sent), ``datagrams``, ``queue_drops``,
    ``send_drops`` (socket buffer full), ``send_errors`` (unreachable network, refused …),
    ``encode_errors``, ``peers`` (resolved now), ``resolve_failures`` (each failed or timed
    out resolution, at start or later), ``peer_changes`` (a re-resolution gave a new address).

    Raises:
        ConfigError: a malformed peer (at construction: a bad ``--telemetry`` stops the start).
    """

    name = "telemetry"
    critical = False
    required = False
    stage = "main"

    def __init__(self, cfg: LinkConfig, extra_peers: Sequence[str] = (),
                 resolver: Resolver | None = None) -> None:
        self.peers = tuple(dict.fromkeys((*cfg.peers, *extra_peers)))
        try:
            self._targets = [parse_peer(p) for p in self.peers]
        except ValueError as exc:
            raise ConfigError("link.peers", str(exc)) from None
        self.max_datagram = cfg.max_datagram
        self._limiter = RateLimiter(dict(cfg.rates_hz))
        self._queue: collections.deque[tuple[str, Message]] = collections.deque()  # due
        self._msg_id = 0
        self._ctx: Context | None = None
        self._sender: _Sender | None = None
        self.resolve_s = cfg.peer_resolve_s
        self._resolver: Resolver = resolver or getaddrinfo_resolver
        #: per peer, the address sent to (the last good resolution), None until one
        self._addrs: list[tuple[int, Any] | None] = [None] * len(self._targets)
        self._socks: dict[int, socket.socket] = {}
        self._resolve_log = LogLimiter(LOG_EVERY_S)  # per peer
        self._send_log = LogLimiter(LOG_EVERY_S)  # per peer address

    def _tap(self, topic: str, msg: Message) -> None:
        """The keeping tap: the rate check, and a due message queued for the sender."""
        if not self._limiter(topic, msg.stamp):
            return
        if len(self._queue) >= QUEUE_MAX:
            self._queue.popleft()
            self._ctx.count("queue_drops")  # type: ignore[union-attr]
        self._queue.append((topic, msg))
        sender = self._sender
        if sender is not None:
            sender.schedule()

    async def _resolve_one(self, ctx: Context, i: int) -> bool:
        """Resolve peer ``i`` once; on success it sends to the new address, on failure it keeps
        its last good one. Returns whether it resolved."""
        host, port = self._targets[i]
        try:
            async with asyncio.timeout(RESOLVE_TIMEOUT_S):
                infos = await self._resolver(host, port)
            if not infos:
                raise OSError("no address")
            family, addr = infos[0]
        except (OSError, TimeoutError) as exc:
            ctx.count("resolve_failures")
            if self._resolve_log.due(i, ctx.clock.now()) is not None:
                kept = self._addrs[i]
                ctx.log.warning("telemetry.peer_unresolved",
                                peer=self.peers[i], error=str(exc) or type(exc).__name__,
                                keeping=str(kept[1]) if kept else None,
                                resolve_failures=int(ctx.counters["resolve_failures"]))
            return False
        old = self._addrs[i]
        if old is not None and old[1] != addr:
            ctx.count("peer_changes")
            ctx.log.info("telemetry.peer_moved", peer=self.peers[i],
                         old=str(old[1]), new=str(addr))
        if family not in self._socks:
            sock = socket.socket(family, socket.SOCK_DGRAM)
            sock.setblocking(False)  # sendto raises BlockingIOError instead of waiting
            self._socks[family] = sock
        self._addrs[i] = (family, addr)
        return True

    def _count_resolved(self, ctx: Context) -> None:
        ctx.counters["peers"] = sum(a is not None for a in self._addrs)

    async def _re_resolve(self, ctx: Context) -> None:
        """Every ``peer_resolve_s``, resolve again each peer named by hostname (or never
        resolved); the send loop meanwhile keeps the last good address."""
        todo = [i for i, (host, _) in enumerate(self._targets) if not _is_ip(host)]
        while True:
            await ctx.clock.sleep(self.resolve_s)
            for i in range(len(self._targets)):
                if i in todo or self._addrs[i] is None:
                    await self._resolve_one(ctx, i)
            self._count_resolved(ctx)

    async def run(self, ctx: Context) -> None:
        self._ctx = ctx
        self._addrs = [None] * len(self._targets)
        self._resolve_log = LogLimiter(LOG_EVERY_S)
        self._send_log = LogLimiter(LOG_EVERY_S)
        try:
            # (all at once: a hung name costs RESOLVE_TIMEOUT_S once, not once per peer)
            await asyncio.gather(*(self._resolve_one(ctx, i) for i in range(len(self._targets))))
            self._count_resolved(ctx)
            ctx.log.info("telemetry.start", peers=list(self.peers),
                         resolved=[str(a[1]) if a else None for a in self._addrs])
            # only the topics with a rate: the others would cost every message a limiter
            # call for nothing
            untap = ctx.bus.tap(self._tap, [t for t in self._limiter.topics
                                            if t in ctx.bus.topics], keep=True)
            ctx.ready()
            try:
                async with asyncio.TaskGroup() as tg:
                    if self.resolve_s > 0:
                        tg.create_task(self._re_resolve(ctx), name="telemetry.resolve")
                    self._sender = _Sender(self._send_some)
                    await self._sender.failed
            finally:
                if self._sender is not None:
                    self._sender.close()
                    self._sender = None
                untap()
                self._queue.clear()
        finally:
            for s in self._socks.values():
                with contextlib.suppress(OSError):
                    s.close()
            self._socks = {}

    def _send_some(self) -> bool:
        """Send up to :data:`YIELD_EVERY` queued messages; True if more are waiting."""
        ctx = self._ctx
        assert ctx is not None
        for _ in range(YIELD_EVERY):
            if not self._queue:
                return False
            topic, msg = self._queue.popleft()
            try:  # kept for the flight log, which encodes the same message in its next batch
                dgrams = split(encode(topic, msg, keep=True), self._msg_id, self.max_datagram)
            except Exception:  # CodecError, ValueError (more than MAX_CHUNKS datagrams), and
                # msgpack's own (OverflowError for an int beyond 64 bits): one message lost
                ctx.count("encode_errors")
                continue
            self._msg_id += 1
            ctx.count("messages")
            for d in dgrams:
                for target in self._addrs:
                    if target is not None:
                        self._send(ctx, d, target)
        return bool(self._queue)

    def _send(self, ctx: Context, datagram: bytes, target: tuple[int, Any]) -> None:
        family, addr = target
        try:
            self._socks[family].sendto(datagram, addr)
            ctx.count("datagrams")
        except BlockingIOError:
            ctx.count("send_drops")
        except OSError as exc:
            ctx.count("send_errors")
            if self._send_log.due(addr, ctx.clock.now()) is not None:
                ctx.log.warning("telemetry.send_error", peer=str(addr), error=str(exc),
                                send_errors=int(ctx.counters["send_errors"]))


class _Sender:
    """Runs ``send_some`` from the loop, in the context (the component) that created it, once
    per :meth:`schedule` until it reports nothing left. A bug in it ends :attr:`failed` with its
    exception, so the component's task fails as if the code had run in it."""

    def __init__(self, send_some: Callable[[], bool]) -> None:
        self._send_some = send_some
        self._loop = asyncio.get_running_loop()
        self._context = contextvars.copy_context()  # the component's: the time is charged there
        self._handle: asyncio.Handle | None = None
        self.failed: asyncio.Future[None] = self._loop.create_future()

    def schedule(self) -> None:
        if self._handle is None and not self.failed.done():
            self._handle = self._loop.call_soon(self._run, context=self._context)

    def _run(self) -> None:
        self._handle = None
        try:
            more = self._send_some()
        except Exception as exc:  # a bug: the component's supervisor restarts it
            if not self.failed.done():
                self.failed.set_exception(exc)
            return
        if more:
            self.schedule()

    def close(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
