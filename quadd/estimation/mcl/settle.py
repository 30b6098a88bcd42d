"""When the particle filter's change of mind is believed.

The filter's estimate may jump to another place (its best cluster's mean moves more than
``track_jump_m`` from one update to the next): after a kidnap, onto the true place, or, when
lost, onto a place that only looks right for a while. A jump is believed — the estimate may
be called converged — once it has held for ``min_updates`` updates, or earlier on evidence:

1. the rival search swept the map once since the jump (``sweep_updates`` updates, one full
   pass of the rival pool) and, at every one of those updates, no carried rival farther than
   ``track_jump_m`` contested the estimate (:meth:`~.rivals.Rivals.contested`: a place at
   least 1/8 as likely as the track, by its history or by the last scan); and
2. a second witness that knows the look-alikes the pool may never hold: the look-alike
   search along the corridor's axis (:class:`~.aliases.AliasSearch`, run by the caller on
   the estimate and its recent scans) found none, at every update from then on until the
   claim is made (:meth:`Settling.looked`). One look-alike found refuses the early belief
   for this jump: it then waits the full ``min_updates``, as without evidence.

Pure state, no random numbers, no I/O.
"""

from __future__ import annotations

import numpy as np


class Settling:
    """The count of updates since the filter last changed its mind, and the evidence.

    Args:
        min_updates: updates a jump holds before it is believed without evidence
            (``converged_min_updates``).
        sweep_updates: uncontested updates that make one sweep of the rival pool
            (``rival_pool_every``); 0: no early belief (no rival search).

    Attributes:
        settled: updates since the last jump.
        uncontested: of them, the last ones at which no far rival contested the estimate.
        jump: (3,) the last jump of the estimate (new mean − tracked mean) [m, m, rad].
        verdict: the look-alike search's verdict on this jump: None (not looked yet), True
            (every look found none), False (one found a look-alike: no early belief).
    """

    def __init__(self, min_updates: int, sweep_updates: int) -> None:
        self.min_updates = min_updates
        self.sweep_updates = sweep_updates
        self.settled = 0
        self.uncontested = 0
        self.jump = np.zeros(3)
        self.verdict: bool | None = None

    def follow(self, jump: np.ndarray | None, clear: bool, *, first: bool = False) -> None:
        """Record one update: ``jump`` (3,) when the estimate jumped at it, else None (it
        held); ``clear`` whether no far rival contested it; ``first``: the first estimate
        (nothing to have held since)."""
        if jump is not None:
            self.settled = self.uncontested = 0
            self.jump = jump
            self.verdict = None
        elif not first:
            self.settled += 1
        self.uncontested = self.uncontested + 1 if clear else 0

    @property
    def swept(self) -> bool:
        """The rival pool has swept the map since the jump with no far place contesting it,
        and the jump has not yet held ``min_updates``."""
        return (0 < self.sweep_updates <= self.uncontested
                and self.settled < self.min_updates)

    @property
    def pending(self) -> bool:
        """The caller's look-alike search decides now (:meth:`looked`): :attr:`swept`, and
        no look-alike found since the jump."""
        return self.swept and self.verdict is not False

    def looked(self, found: bool) -> None:
        """The look-alike search's result at this update (``found``: a place along the
        corridor explains the recent scans as well as the estimate)."""
        if found:
            self.verdict = False
        elif self.verdict is None:
            self.verdict = True

    @property
    def believed(self) -> bool:
        """The jump may be believed: held ``min_updates`` updates, or :attr:`swept` with every
        look-alike search since finding none."""
        return self.settled >= self.min_updates or (self.swept and self.verdict is True)
