"""``quadd ground`` wired together: telemetry subscription, localizer, pose sender, web view."""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass

import structlog

from quadd.clock import Clock, MonotonicClock
from quadd.config.estimation import McleConfig
from quadd.estimation.mcl.onboard import OnboardLocalizer
from quadd.gridmap import GridMap
from quadd.ground.peer import GroundPeer, VehicleClock, udp_sender
from quadd.ground.view import map_payload
from quadd.link import Subscription, subscribe
from quadd.link.inbound import InboundSender

log = structlog.get_logger().bind(component="ground")

#: Period of the ground's status log line [s].
STATUS_EVERY_S = 10.0


@dataclass(frozen=True)
class GroundOptions:
    """Where the peer listens and sends.

    Attributes:
        listen_host, listen_port: the telemetry port (the vehicle's ``--telemetry`` target).
        vehicle: ``(host, port)`` of the vehicle's inbound channel, or None (view only).
        key: the shared HMAC key (required to send poses).
        http_host, http_port: the web view (0 = any free port; None = no web view).
    """

    listen_host: str = "0.0.0.0"
    listen_port: int = 9870
    vehicle: tuple[str, int] | None = None
    key: bytes | None = None
    http_host: str = "127.0.0.1"
    http_port: int | None = 8080


class Ground:
    """The running peer; :attr:`url` is the web page once :meth:`started` is set."""

    def __init__(self, opts: GroundOptions, grid: GridMap, mcl: McleConfig,
                 clock: Clock | None = None) -> None:
        self.opts = opts
        self.grid = grid
        self.clock = clock or MonotonicClock()
        self.vclock = VehicleClock(self.clock.now)
        send = encode = None
        self._sock = None
        if opts.vehicle is not None and opts.key is not None:
            send, self._sock = udp_sender(*opts.vehicle)
            encode = InboundSender(opts.key, "ground", self.vclock).datagram
        self.peer = GroundPeer(OnboardLocalizer(mcl, grid, source="ground"), send, encode)
        self.url = ""
        self.listen_port = opts.listen_port
        self.started = asyncio.Event()

    async def run(self) -> None:
        """Run until cancelled."""
        web_task = None
        try:
            async with subscribe(host=self.opts.listen_host, port=self.opts.listen_port) as sub:
                self.listen_port = sub.port
                if self.opts.http_port is not None:
                    from quadd.ground.web import WebView  # the optional extra

                    web = WebView(self.peer.view.snapshot, map_payload(self.grid),
                                  self.opts.http_host, self.opts.http_port)
                    self.url = await web.start()
                    web_task = asyncio.create_task(web.run(), name="ground.web")
                self.started.set()
                log.info("ground.started", telemetry_port=self.listen_port, view=self.url,
                         vehicle=self.opts.vehicle)
                status = asyncio.create_task(self._status(sub), name="ground.status")
                try:
                    async for topic, msg in sub:
                        self.vclock.observe(msg.stamp)
                        self.peer.on_message(topic, msg)
                finally:
                    status.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await status
        finally:
            if web_task is not None:
                web_task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await web_task
            self.peer.close()
            if self._sock is not None:
                self._sock.close()

    async def _status(self, sub: Subscription) -> None:
        while True:
            await self.clock.sleep(STATUS_EVERY_S)
            log.info("ground.status", **self.peer.counters, messages=self.peer.view.messages,
                     bad_records=sub.stats.bad_records, lost_chunked=sub.stats.lost_chunked)
