"""``quadd emulate DEVICE``: one emulator on its own, until SIGINT or SIGTERM.

The emulators' ``run_cli`` functions share this: print the one line a client needs (the pty's
path, or the TCP address), serve until a signal, let a failing emulator's error through.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any

from quadd.sim.pty import PtyPort


def say(line: str) -> None:
    """The one line of command output (the address a client should open)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def stop_on_signals() -> asyncio.Event:
    """An event set by SIGINT or SIGTERM (on the running loop)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    return stop


async def first(aw: Awaitable[object], task: asyncio.Task[None]) -> None:
    """Wait for ``aw`` or for ``task`` to end (its error then propagates)."""
    waiter = asyncio.ensure_future(aw)
    await asyncio.wait({waiter, task}, return_when=asyncio.FIRST_COMPLETED)
    if not waiter.done():
        waiter.cancel()
    if task.done() and not task.cancelled():
        task.result()


async def serve_pty_until_signal(serve: Callable[[PtyPort], Coroutine[Any, Any, None]],
                                 port: PtyPort, announce: bool = True) -> int:
    """Open ``port`` (printing its path if ``announce``), run ``serve(port)`` until a signal
    or until it fails (the error propagates); the exit status 0."""
    stop = stop_on_signals()
    try:
        path = port.open()
        if announce:
            say(path)
        task = asyncio.create_task(serve(port), name="emulator")
        try:
            await first(stop.wait(), task)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    finally:
        port.close()
    return 0
