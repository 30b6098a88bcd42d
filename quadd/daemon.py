"""The daemon: one event loop, one TaskGroup, every component supervised (docs/design.md, rule 1).

Start-up: the ``main`` stage starts in list order; the daemon waits (up to
``daemon.ready_timeout_s``) for every *required* component to call ``ctx.ready()``, then starts
the ``control`` stage and tells systemd ``READY=1``. A missing device does not stop the start:
after the timeout the control stage starts anyway (the mixer gives the program no authority
while its inputs are stale) and systemd's status line says what is missing.

Shutdown (SIGTERM/SIGINT, a restart storm, or :meth:`Daemon.request_stop`): components are
cancelled one at a time in reverse start order, each given ``daemon.stop_timeout_s``, so the
control loop stops first and the FlightCtrl driver, stopping after it, leaves a neutral command.

Real-time habits (docs/design.md, rule 2: the control loop is never starved), set for the run
and undone after it:

* the GIL switch interval is :data:`GIL_SWITCH_S` (divided by the clock's speed, since the wait
  is real time): a worker thread computing in Python gives the loop's thread the GIL back
  within that, not within CPython's 5 ms default (a quarter of a control period);
* once every component has started, the garbage collector freezes what start-up allocated (the
  map, the likelihood table's owners, modules, configuration), so a full collection walks only
  what flying allocates and stays far shorter than a control period, where walking the
  start-up heap costs a missed deadline or two. Generation-2 collections are also made rarer
  (:data:`GC_THRESHOLDS`): the steady state allocates messages that die young.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import signal
import sys
from collections.abc import Sequence
from typing import Any

from quadd.bus import Bus
from quadd.clock import Clock
from quadd.component import Component, Context, Host
from quadd.config.daemon import DaemonConfig
from quadd.logsetup import get_logger
from quadd.msg.health import Health
from quadd.sdnotify import Notifier
from quadd.supervisor import RestartPolicy, Supervisor

STAGES = ("main", "control")
#: GIL switch interval at speed 1 [s]: a thread in a Python loop yields the GIL to the event
#: loop's thread within this (CPython's default is 5 ms, a quarter of a 50 Hz period).
GIL_SWITCH_S = 0.001
#: Garbage-collector thresholds (gen 0 allocations, gen-0 runs per gen 1, gen-1 runs per gen 2)
#: while flying: CPython's (700, 10, 10) with gen 2 ten times rarer; gen 0/1 stay cheap.
GC_THRESHOLDS = (700, 10, 100)


class Daemon:
    """Owns the components' lifetimes.

    Args:
        components: in start order; each has ``name``, ``critical``, ``required``, ``stage``.
        bus: the bus every component shares.
        clock: the injected clock.
        config: the ``[daemon]`` section.
        notifier: systemd notifier (default: from the environment).
        handle_signals: install SIGTERM/SIGINT handlers on the running loop.
        host: how components reach device ports and worker threads (default: the machine's).
    """

    def __init__(
        self,
        components: Sequence[Component],
        bus: Bus,
        clock: Clock,
        config: DaemonConfig | None = None,
        notifier: Notifier | None = None,
        handle_signals: bool = True,
        host: Host | None = None,
    ) -> None:
        names = [c.name for c in components]
        if len(set(names)) != len(names):
            raise ValueError(f"component names must be unique: {names}")
        for c in components:
            if c.stage not in STAGES:
                raise ValueError(f"component {c.name}: unknown stage {c.stage!r}")
        self.components = list(components)
        self.bus = bus
        self.clock = clock
        self.config = config or DaemonConfig()
        self.notifier = notifier or Notifier(clock)
        self.handle_signals = handle_signals
        self.host = host or Host()
        self.log = get_logger("daemon")
        self.contexts: dict[str, Context] = {}
        self.ready = asyncio.Event()
        self._stop = asyncio.Event()
        self._exit_code = 0
        self._stop_reason = ""
        self._health_seq = 0
        feeders = [c for c in components if getattr(c, "feeds_watchdog", False)]
        self._self_feeds_watchdog = not feeders

    # -- control -------------------------------------------------------------------------------
    def request_stop(self, code: int = 0, reason: str = "requested") -> None:
        """Ask the daemon to stop; the first non-zero code wins."""
        if code and not self._exit_code:
            self._exit_code = code
        if not self._stop_reason:
            self._stop_reason = reason
        self._stop.set()

    def _on_storm(self, name: str, code: int) -> None:
        self.request_stop(code, f"restart storm in {name}")

    # -- the run -------------------------------------------------------------------------------
    async def run(self) -> int:
        """Run until stopped; returns the process exit code (0 on a clean signal stop)."""
        loop = asyncio.get_running_loop()
        self.bus.bind_loop(loop)
        policy = RestartPolicy(
            self.config.backoff_min_s, self.config.backoff_max_s,
            self.config.storm_restarts, self.config.storm_window_s,
        )
        installed = self._install_signals(loop) if self.handle_signals else []
        started: list[tuple[Component, asyncio.Task[None]]] = []
        switch0, gc0 = sys.getswitchinterval(), gc.get_threshold()
        sys.setswitchinterval(min(switch0, GIL_SWITCH_S / self.clock.speed))
        gc.set_threshold(*GC_THRESHOLDS)
        frozen = False
        try:
            async with asyncio.TaskGroup() as tg:
                health = tg.create_task(self._health_loop(), name="health")
                for stage in STAGES:
                    if self._stop.is_set():
                        break
                    for comp in (c for c in self.components if c.stage == stage):
                        started.append((comp, self._start(comp, tg, policy)))
                    if stage == "main":
                        await self._wait_ready()
                # start-up's objects (map, tables, config) live for the flight: out of the
                # collector's sight, so a full collection walks only what flying allocates.
                # No gc.collect() first: in a large process (a test run) it stalled the loop
                # for longer than a backoff; the little start-up garbage frozen with the rest
                # stays until unfreeze (bounded, once).
                gc.freeze()
                frozen = True
                if not self._stop.is_set():
                    self.ready.set()
                    missing = [n for n, c in self.contexts.items() if not c.ready_event.is_set()
                               and self._by_name(n).required]
                    status = f"degraded: waiting for {', '.join(missing)}" if missing else "flying"
                    self.notifier.ready(status)
                    self.log.info("daemon.ready", missing=missing)
                await self._stop.wait()
                self.log.info("daemon.stopping", reason=self._stop_reason, code=self._exit_code)
                self.notifier.stopping()
                for comp, task in reversed(started):
                    await self._stop_one(comp, task)
                health.cancel()
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
            self.notifier.close()
            sys.setswitchinterval(switch0)
            gc.set_threshold(*gc0)
            if frozen:
                gc.unfreeze()
        self.log.info("daemon.stopped", code=self._exit_code)
        return self._exit_code

    def _install_signals(self, loop: asyncio.AbstractEventLoop) -> list[signal.Signals]:
        """SIGTERM and SIGINT request a stop; returns the signals whose handler was set."""
        installed: list[signal.Signals] = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop, 0, signal.Signals(sig).name)
                installed.append(sig)
        return installed

    def _start(self, comp: Component, tg: asyncio.TaskGroup, policy: RestartPolicy
               ) -> asyncio.Task[None]:
        """The component's context and its supervised task in ``tg``."""
        ctx = Context(name=comp.name, bus=self.bus, clock=self.clock,
                      log=get_logger(comp.name), watchdog=self.notifier.watchdog,
                      host=self.host)
        self.contexts[comp.name] = ctx
        sup = Supervisor(comp, ctx, policy, self._on_storm)
        task = tg.create_task(sup.run(), name=comp.name)
        self.log.info("component.started", name=comp.name, stage=comp.stage)
        return task

    def _by_name(self, name: str) -> Component:
        return next(c for c in self.components if c.name == name)

    async def _wait_ready(self) -> None:
        required = [self.contexts[c.name] for c in self.components
                    if c.required and c.name in self.contexts]
        if not required:
            return
        waits = [asyncio.ensure_future(c.ready_event.wait()) for c in required]
        stop = asyncio.ensure_future(self._stop.wait())
        try:
            all_ready = asyncio.gather(*waits)
            done: set[asyncio.Future[Any]] = set()
            either: set[asyncio.Future[Any]] = {all_ready, stop}
            with contextlib.suppress(TimeoutError):
                async with self.clock.timeout(self.config.ready_timeout_s):  # on the clock
                    done, _ = await asyncio.wait(either, return_when=asyncio.FIRST_COMPLETED)
            if not done:
                missing = [c.name for c in required if not c.ready_event.is_set()]
                self.log.warning("daemon.ready_timeout", missing=missing,
                                 timeout_s=self.config.ready_timeout_s)
        finally:
            for f in (*waits, stop):
                f.cancel()
            all_ready.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await all_ready

    async def _stop_one(self, comp: Component, task: asyncio.Task[None]) -> None:
        if task.done():
            return
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=self.config.stop_timeout_s)
        if not done:
            self.log.error("component.stop_timeout", name=comp.name,
                           timeout_s=self.config.stop_timeout_s)
        else:
            self.log.info("component.stopped", name=comp.name)

    async def _health_loop(self) -> None:
        period = 1.0 / self.config.health_rate_hz
        next_t = self.clock.now() + period
        while True:
            await self.clock.sleep_until(next_t)
            next_t += period
            if next_t < self.clock.now():  # we were starved: do not burst to catch up
                next_t = self.clock.now() + period
            self.publish_health()
            if self._self_feeds_watchdog:
                self.notifier.watchdog()

    def publish_health(self) -> None:
        """Publish one ``health`` message with every component's counters now."""
        alarms: set[str] = set()
        comps = {}
        for name, ctx in self.contexts.items():
            comps[name] = dict(ctx.counters)
            alarms |= {f"{name}.{a}" for a in ctx.alarms}
        comps["bus"] = {"tap_errors": self.bus.tap_errors}
        msg = Health(stamp=self.clock.now(), seq=self._health_seq, components=comps,
                     alarms=tuple(sorted(alarms)), bus_drops=self.bus.drops())
        self._health_seq += 1
        self.bus.publish("health", msg)
