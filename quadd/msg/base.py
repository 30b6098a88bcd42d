"""The base of every bus message."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True, slots=True)
class Message:
    """Base of all bus messages.

    Attributes:
        stamp: host time of the measurement [s] on the injected clock.
        seq: the publisher's message counter (starts at 0, +1 per message).
    """

    stamp: float
    seq: int
