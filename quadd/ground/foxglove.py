"""``quadd ground --foxglove``: the flight live in Foxglove, through ``foxglove-sdk``'s
WebSocket server (the Foxglove WebSocket protocol; Foxglove connects to ``ws://HOST:PORT``).

The channels are the MCAP export's (:mod:`quadd.export.fxg`): the telemetry as it arrives and
the ground's own MCL output, with log time = the vehicle's stamp. A vehicle that also runs MCL
on board sends its own ``state.pose``: both go to ``/pose`` (``/state/pose.source`` tells them
apart). The map is logged when the
first message arrives and again whenever a client subscribes to ``/map``, so a client that
joins mid-flight sees it too.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import foxglove
import structlog
from foxglove.websocket import ServerListener

from quadd.export.frames import Transform
from quadd.export.fxg import FoxgloveChannels
from quadd.gridmap import GridMap
from quadd.msg.base import Message

log = structlog.get_logger().bind(component="ground.foxglove")


class FoxgloveLive(ServerListener):
    """A Foxglove WebSocket server fed with :meth:`on_message` (call it on the event loop).

    Args:
        host, port: where the server listens (port 0: any free port, see :attr:`port`).
        grid: the map for ``/map``.
        mount: the static ``base_link → laser`` transform.
    """

    def __init__(self, host: str, port: int, grid: GridMap | None, mount: Transform) -> None:
        self._loop = asyncio.get_running_loop()
        self.context = foxglove.Context()
        self.channels = FoxgloveChannels(self.context, grid, mount)
        self._last_stamp = 0.0
        self.server = foxglove.start_server(name="quadd", host=host, port=port,
                                            context=self.context, server_listener=self)
        self.port: int = self.server.port
        self.url = f"ws://{host}:{self.port}"
        log.info("foxglove.started", url=self.url)

    def on_message(self, topic: str, msg: Message) -> None:
        self._last_stamp = msg.stamp
        self.channels.publish(topic, msg)

    # -- foxglove.websocket.ServerListener (called on the server's thread) -----------------------
    def on_subscribe(self, client: Any, channel: Any) -> None:
        if channel.topic == "/map":
            with contextlib.suppress(RuntimeError):  # the loop closed: the ground is stopping
                self._loop.call_soon_threadsafe(self._republish_map)

    def _republish_map(self) -> None:
        if self.channels.started:
            self.channels.publish_map(self._last_stamp)

    def close(self) -> None:
        self.server.stop()
