"""The off-board localization peer: telemetry in, MCL, authenticated pose out, view state.

Runs on the user's laptop (the paper's setup). It pairs each ``laser.planar`` with the
``state.odometry`` of the same scan (``scan_seq``), runs the localizer on a worker thread
(newest pair wins while it is busy — the localizer integrates odometry from absolute odometry
poses, so a skipped pair loses no motion), and sends every ``state.pose`` back to the vehicle's
inbound port, HMAC-authenticated. All messages also feed the :class:`ViewState`.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import socket
from collections.abc import AsyncIterator, Callable
from typing import Any, Protocol

import structlog

from quadd.ground.view import ViewState
from quadd.msg.base import Message
from quadd.msg.state import Odometry, PlanarScan

log = structlog.get_logger().bind(component="ground")

#: Unpaired planar scans / odometry kept while waiting for their partner (a few scans of slack).
PAIRING_WINDOW = 8


class Localizer(Protocol):
    def update(self, odom: Odometry, planar: PlanarScan) -> list[tuple[str, Message]]: ...


class GroundPeer:
    """Telemetry consumer, localizer driver and pose sender.

    Args:
        localizer: e.g. :class:`quadd.estimation.mcl.onboard.OnboardLocalizer` (source "ground").
        send: called with each outbound datagram (``state.pose`` for the vehicle), or None.
        encode_pose: turns (topic, msg) into an authenticated datagram.
    """

    def __init__(self, localizer: Localizer,
                 send: Callable[[bytes], None] | None = None,
                 encode_pose: Callable[[str, Message], bytes] | None = None) -> None:
        self.localizer = localizer
        self.view = ViewState()
        self._send = send
        self._encode = encode_pose
        self._planar: collections.OrderedDict[int, PlanarScan] = collections.OrderedDict()
        self._odom: collections.OrderedDict[int, Odometry] = collections.OrderedDict()
        self._pending: tuple[Odometry, PlanarScan] | None = None
        self._busy = False
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="ground-mcl")
        self.counters = {"pairs": 0, "updates": 0, "skipped": 0, "poses_sent": 0,
                         "send_errors": 0}

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)

    async def consume(self, stream: AsyncIterator[tuple[str, Message]]) -> None:
        """Take telemetry until the stream ends or the task is cancelled."""
        async for topic, msg in stream:
            self.on_message(topic, msg)

    def on_message(self, topic: str, msg: Message) -> None:
        self.view.on_message(topic, msg)
        if topic == "laser.planar" and isinstance(msg, PlanarScan):
            self._planar[msg.scan_seq] = msg
            self._trim(self._planar)
            self._try_pair(msg.scan_seq)
        elif topic == "state.odometry" and isinstance(msg, Odometry):
            self._odom[msg.scan_seq] = msg
            self._trim(self._odom)
            self._try_pair(msg.scan_seq)

    @staticmethod
    def _trim(d: collections.OrderedDict[int, Any]) -> None:
        while len(d) > PAIRING_WINDOW:
            d.popitem(last=False)

    def _try_pair(self, seq: int) -> None:
        if seq not in self._planar or seq not in self._odom:
            return
        pair = (self._odom.pop(seq), self._planar.pop(seq))
        self.counters["pairs"] += 1
        if self._busy:
            if self._pending is not None:
                self.counters["skipped"] += 1
            self._pending = pair  # newest wins
            return
        self._start(pair)

    def _start(self, pair: tuple[Odometry, PlanarScan]) -> None:
        self._busy = True
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._executor, self.localizer.update, *pair)
        fut.add_done_callback(self._done)

    def _done(self, fut: asyncio.Future[list[tuple[str, Message]]]) -> None:
        self._busy = False
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is not None:
            log.error("ground.localizer_failed", error=repr(exc))
        else:
            self.counters["updates"] += 1
            for topic, msg in fut.result():
                self.view.on_message(topic, msg)
                if topic == "state.pose":
                    self._send_pose(topic, msg)
        if self._pending is not None:
            pair, self._pending = self._pending, None
            self._start(pair)

    def _send_pose(self, topic: str, msg: Message) -> None:
        if self._send is None or self._encode is None:
            return
        try:
            self._send(self._encode(topic, msg))
            self.counters["poses_sent"] += 1
        except OSError as exc:
            self.counters["send_errors"] += 1
            log.warning("ground.send_failed", error=str(exc))


class VehicleClock:
    """The vehicle's clock as seen from the ground: local monotonic time plus an offset.

    The inbound link checks a datagram's send time against the *vehicle's* clock, and two
    machines' monotonic clocks share no origin, so the offset is learnt from telemetry: every
    message stamp is a vehicle time at or before its arrival, and the smallest
    ``stamp − local_arrival`` seen (the least-delayed message) is the best offset estimate.
    """

    speed = 1.0

    def __init__(self, local: Callable[[], float]) -> None:
        self._local = local
        self._offset: float | None = None

    @property
    def synced(self) -> bool:
        return self._offset is not None

    def observe(self, stamp: float) -> None:
        """A telemetry message stamped ``stamp`` (vehicle time) arrived now."""
        off = stamp - self._local()
        if self._offset is None or off > self._offset:
            # a later-stamped-than-expected arrival means less delay: the tighter bound wins
            self._offset = off

    def now(self) -> float:
        return self._local() + (self._offset or 0.0)


def udp_sender(host: str, port: int) -> tuple[Callable[[bytes], None], socket.socket]:
    """A non-blocking sender of datagrams to ``host:port`` (drops when the network is down)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    addr = (host, port)

    def send(data: bytes) -> None:
        # a full socket buffer drops this pose; the next one follows in ~0.1 s
        with contextlib.suppress(BlockingIOError):
            sock.sendto(data, addr)

    return send, sock


def status_line(peer: GroundPeer) -> dict[str, Any]:
    """Counters for the periodic log line."""
    return dict(peer.counters, messages=peer.view.messages)
