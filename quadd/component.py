"""What every long-lived part of the daemon is: a :class:`Component` run under supervision.

A component is an object with a ``name``, two flags and one coroutine, ``run(ctx)``. It gets
everything from its :class:`Context`: the bus, the clock, a bound logger, its counters, and
``ready()`` to tell the daemon it is up (a driver after its handshake). ``run`` should run until
cancelled; an exception is a failure that the supervisor logs, counts and restarts with
backoff.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from quadd.bus import Bus
from quadd.clock import Clock


class Component(Protocol):
    """The contract of a supervised task.

    Attributes:
        name: short unique name (``laser``, ``imu``, ``fc``, ``estimation``, ``control`` …).
        critical: flight-critical — a restart storm stops the daemon (neutral command first).
        required: the daemon waits for its ``ready()`` before starting the control stage.
        stage: ``"main"`` (started first) or ``"control"`` (started once required components
            are ready, or their ready timeout passed).
    """

    name: str
    critical: bool
    required: bool
    stage: str

    async def run(self, ctx: Context) -> None: ...


@dataclass
class Context:
    """What a component may use. Counters survive restarts (they belong to the supervisor)."""

    name: str
    bus: Bus
    clock: Clock
    log: object
    counters: dict[str, float] = field(default_factory=dict)
    ready_event: asyncio.Event = field(default_factory=asyncio.Event)
    alarms: set[str] = field(default_factory=set)
    watchdog: Callable[[], None] = lambda: None

    def ready(self) -> None:
        """Tell the daemon this component is up (idempotent)."""
        self.ready_event.set()

    def count(self, key: str, n: float = 1) -> None:
        """Add ``n`` to counter ``key`` (published in ``health``)."""
        self.counters[key] = self.counters.get(key, 0) + n

    def alarm(self, name: str, active: bool = True) -> None:
        """Raise or clear alarm ``name`` (published in ``health``)."""
        (self.alarms.add if active else self.alarms.discard)(name)
