"""The user's view served on localhost: one page, one WebSocket (aiohttp, the ``ground`` extra).

``GET /`` the page, ``GET /app.js`` its script, ``GET /map`` the map (JSON), ``GET /state`` one
snapshot (JSON, for scripts), ``GET /ws`` a WebSocket pushing a snapshot every
``push_interval_s``, ``POST /goal`` a goal for the vehicle: a JSON object ``{"x_m", "y_m"}``
(map frame, finite numbers) with optional ``"yaw_deg"`` and ``"mode"`` (``goto``, default, or
``hold``/``off``); the answer is ``202`` and ``{"sent": true, ...}``, ``400`` for a bad goal
and ``503`` when the goal cannot be sent (no vehicle link or key, clock not synchronised yet),
each with ``{"error": why}``. A client that cannot keep up is skipped, never waited for: its
socket's send buffer is capped, and a snapshot is dropped for it while the previous one is
unsent.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Callable
from importlib import resources
from typing import Any

try:
    from aiohttp import WSMsgType, web
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "the ground web view needs aiohttp: pip install 'quadd[ground]'"
    ) from exc

import structlog

log = structlog.get_logger().bind(component="ground.web")

#: A goal is a handful of numbers: a larger body is refused unread.
MAX_GOAL_BYTES = 1024


def _static(name: str) -> bytes:
    return (resources.files("quadd.ground") / "static" / name).read_bytes()


class WebView:
    """Serves the page and pushes ``snapshot()`` to every connected browser.

    Args:
        snapshot: returns the current view state (JSON-able dict).
        map_payload: the map for the page (see :func:`quadd.ground.view.map_payload`).
        host, port: where to listen (default localhost only; port 0 = any free port).
        push_interval_s: period of WebSocket pushes [s].
    """

    def __init__(self, snapshot: Callable[[], dict[str, Any]], map_payload: dict[str, Any],
                 host: str = "127.0.0.1", port: int = 8080, push_interval_s: float = 0.2,
                 on_goal: Callable[[dict[str, Any]], tuple[int, dict[str, Any]]] | None = None
                 ) -> None:
        self._snapshot = snapshot
        self._on_goal = on_goal
        self._map = json.dumps(map_payload)
        self.host, self.port = host, port
        self.push_interval_s = push_interval_s
        self._clients: set[web.WebSocketResponse] = set()
        self._runner: web.AppRunner | None = None
        self.url = ""

    async def start(self) -> str:
        """Start listening; returns the page's URL."""
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/app.js", self._script)
        app.router.add_get("/map", self._map_json)
        app.router.add_get("/state", self._state)
        app.router.add_get("/ws", self._ws)
        app.router.add_post("/goal", self._goal)
        self._runner = web.AppRunner(app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        sockets = site._server.sockets  # type: ignore[union-attr]
        self.port = sockets[0].getsockname()[1]
        self.url = f"http://{self.host}:{self.port}/"
        log.info("ground.web.listening", url=self.url)
        return self.url

    async def run(self) -> None:
        """Push snapshots until cancelled; then close every client and the server."""
        try:
            while True:
                await asyncio.sleep(self.push_interval_s)
                if self._clients:
                    text = json.dumps(self._snapshot())
                    for ws in list(self._clients):
                        await self._send(ws, text)
        finally:
            for ws in list(self._clients):
                with contextlib.suppress(Exception):
                    await ws.close()
            if self._runner is not None:
                await self._runner.cleanup()

    async def _send(self, ws: web.WebSocketResponse, text: str) -> None:
        try:
            # a browser tab that stopped reading must not stall the view for the others
            await asyncio.wait_for(ws.send_str(text), timeout=self.push_interval_s)
        except (TimeoutError, ConnectionError, RuntimeError):
            self._clients.discard(ws)

    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(body=_static("index.html"), content_type="text/html")

    async def _script(self, request: web.Request) -> web.Response:
        return web.Response(body=_static("app.js"), content_type="application/javascript")

    async def _map_json(self, request: web.Request) -> web.Response:
        return web.Response(text=self._map, content_type="application/json")

    async def _state(self, request: web.Request) -> web.Response:
        return web.json_response(self._snapshot())

    async def _goal(self, request: web.Request) -> web.Response:
        if self._on_goal is None:
            return web.json_response({"error": "this view sends no goals"}, status=503)
        if (request.content_length or 0) > MAX_GOAL_BYTES:
            return web.json_response({"error": "body too large"}, status=400)
        try:
            body = json.loads(await request.text())
        except ValueError:
            return web.json_response({"error": "body is not JSON"}, status=400)
        if not isinstance(body, dict):
            return web.json_response({"error": "body is not a JSON object"}, status=400)
        status, answer = self._on_goal(body)
        return web.json_response(answer, status=status)

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=5.0, max_msg_size=4096)
        await ws.prepare(request)
        self._clients.add(ws)
        try:
            async for msg in ws:  # the page sends nothing we act on; read to see the close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(ws)
        return ws
