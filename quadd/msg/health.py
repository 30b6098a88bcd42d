"""The daemon's health report (topic ``health``), published at 1 Hz."""

from __future__ import annotations

from dataclasses import dataclass, field

from quadd.msg.base import Message


@dataclass(frozen=True, kw_only=True, slots=True)
class Health(Message):
    """Per-component counters and alarms.

    Attributes:
        components: component name → {counter name → value}; every component has at least
            ``restarts`` and ``running`` (0/1).
        alarms: active alarms, e.g. ``("fc.link_lost",)``.
        bus_drops: topic → messages dropped by full subscriber queues since start.
    """

    components: dict[str, dict[str, float]] = field(default_factory=dict)
    alarms: tuple[str, ...] = ()
    bus_drops: dict[str, int] = field(default_factory=dict)
