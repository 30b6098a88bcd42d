"""Supervision of one component: log, count, back off, restart (STYLE principle 7).

A failure (an exception out of ``run``) is logged as ``component.failed`` with the traceback,
counted in ``restarts``, and followed by a restart after a delay that doubles from
``backoff_min_s`` up to ``backoff_max_s`` and resets after the component has run for
``backoff_max_s`` without failing. ``storm_restarts`` failures within ``storm_window_s`` of a
*critical* component are a restart storm: the supervisor asks the daemon to stop with a
non-zero exit instead of restarting again.
"""

from __future__ import annotations

import asyncio
import collections
from collections.abc import Callable
from dataclasses import dataclass

from quadd.component import Component, Context
from quadd.cpu import set_component

EXIT_RESTART_STORM = 3


@dataclass(frozen=True)
class RestartPolicy:
    """Backoff and storm rule, from ``[daemon]``."""

    backoff_min_s: float = 0.1
    backoff_max_s: float = 5.0
    storm_restarts: int = 5
    storm_window_s: float = 10.0


class Supervisor:
    """Runs ``component`` until cancelled, restarting it on failure.

    Args:
        component: what to run.
        ctx: its context (counters live here and survive restarts).
        policy: backoff and storm rule.
        on_storm: called with (component name, exit code) on a critical restart storm.
    """

    def __init__(
        self,
        component: Component,
        ctx: Context,
        policy: RestartPolicy,
        on_storm: Callable[[str, int], None],
    ) -> None:
        self.component = component
        self.ctx = ctx
        self.policy = policy
        self._on_storm = on_storm
        self._failures: collections.deque[float] = collections.deque()
        ctx.counters.setdefault("restarts", 0)
        ctx.counters.setdefault("running", 0)

    @property
    def name(self) -> str:
        return self.component.name

    async def run(self) -> None:
        # this task's context, copied into every task and callback the component starts: the
        # event loop's CPU time of all of them is charged to the component (quadd.cpu)
        set_component(self.name)
        clock, log, pol = self.ctx.clock, self.ctx.log, self.policy
        delay = pol.backoff_min_s
        while True:
            started = clock.now()
            self.ctx.counters["running"] = 1
            try:
                await self.component.run(self.ctx)
            except asyncio.CancelledError:
                self.ctx.counters["running"] = 0
                raise
            except Exception as exc:
                self.ctx.counters["running"] = 0
                now = clock.now()
                if now - started >= pol.backoff_max_s:
                    delay = pol.backoff_min_s  # it ran healthily for a while: start over
                self._failures.append(now)
                while self._failures and now - self._failures[0] > pol.storm_window_s:
                    self._failures.popleft()
                self.ctx.count("restarts")
                log.error(
                    "component.failed", error=repr(exc), restart_in_s=round(delay, 3),
                    restarts=int(self.ctx.counters["restarts"]), exc_info=exc,
                )
                if self.component.critical and len(self._failures) >= pol.storm_restarts:
                    log.critical(
                        "component.restart_storm", failures=len(self._failures),
                        window_s=pol.storm_window_s,
                    )
                    self._on_storm(self.name, EXIT_RESTART_STORM)
                    return
                await clock.sleep(delay)
                delay = min(delay * 2.0, pol.backoff_max_s)
            else:
                self.ctx.counters["running"] = 0
                log.info("component.finished")
                return
