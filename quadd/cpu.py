"""CPU time per component: who spends the event loop's thread, and the other threads'.

asyncio has no per-task CPU time, so the time is attributed where the loop hands control out.
Every callback the loop runs — a task's step, a ready file descriptor's reader, a timer, a
future's done callback — is scheduled through one of the loop's ``call_soon``,
``call_soon_threadsafe``, ``call_at`` (``call_later``), ``_add_reader`` or ``_add_writer``.
:class:`AccountingLoop` wraps the callback there, and the wrapper, running in the callback's
context, charges the loop thread's CPU time (``time.thread_time``) from its start to the start
of whatever runs next (the next callback, or the loop's next selector wait) to the context's
:data:`COMPONENT`. The supervisor sets it (:func:`set_component`) in each component's task
before running it, and a context is copied into every task and callback scheduled from it, so
all the work a component starts — its child tasks, its transports' readers (added from its
task), its timers, its futures' callbacks — is charged to it. The time from each selector wait
to the first callback after it (the wait's syscall, the timers, the ready events) is charged
to :data:`LOOP`; callbacks of no component (the daemon's health loop, the simulator's harness)
to :data:`OTHER`.

A bus tap is called synchronously inside the publisher's callback but is another component's
work (the flight log encodes every message in its tap): the bus charges each tap's time to the
component that registered it (:meth:`CpuAccount.switch`, nested like a stack). So is a
publish's subscriber wake-up: that is the publisher's.

Threads are measured by their own CPU clocks (``time.pthread_getcpuclockid``), sampled every
:data:`THREAD_SAMPLE_S` on the loop and once more at :meth:`CpuAccount.snapshot`, keyed by the
thread's name (``estimation_0`` → ``estimation``): the estimation worker's job time is split
further by the worker itself (scan matching and MCL, with ``time.thread_time`` in the thread).

The cost of the accounting: one ``thread_time`` call (a system call: no vDSO for a thread's
CPU clock) per change of component and one per loop iteration, and one Python frame per
callback (≈ 1–2 µs a switch; measured at start-up, :attr:`CpuAccount.switch_cost_s`, and
reported as ``accounting``), two per bus tap call of another component.
"""

from __future__ import annotations

import asyncio
import contextvars
import selectors
import threading
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar, TypeVarTuple, Unpack

T = TypeVar("T")
Ts = TypeVarTuple("Ts")

#: The component the current context's work is charged to ("" → :data:`OTHER`).
COMPONENT: contextvars.ContextVar[str] = contextvars.ContextVar("quadd_component", default="")
#: The event loop's own time between callbacks (selector waits, scheduling).
LOOP = "loop"
#: Callbacks that belong to no component.
OTHER = "other"
#: Period of the thread CPU-clock samples [real s].
THREAD_SAMPLE_S = 1.0
_thread_time = time.thread_time


class CpuAccount:
    """CPU seconds of the loop's thread per component, and of every other thread by name.

    Only the loop's thread calls :meth:`switch`; :meth:`sample_threads` may run anywhere.
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.switches = 0
        #: the loop's selector waits (each a system call, and a wake-up when it had to wait)
        self.waits = 0
        self._current = LOOP
        self._since = _thread_time()
        #: thread → (name, CPU seconds at its last sample); keyed by the Thread object, not
        #: its ident, which a new thread may reuse once this one has exited
        self._threads: dict[threading.Thread, tuple[str, float]] = {}
        self._lock = threading.Lock()
        self.loop_thread = threading.get_ident()
        self.switch_cost_s = _calibrate()

    def switch(self, name: str) -> str:
        """Charge the loop thread's CPU time since the last switch to the component running so
        far and make ``name`` the running one; returns the previous name (to switch back)."""
        cur = self._current
        if name == cur:  # nothing to tell apart: the time is charged at the next real switch
            return cur
        now = _thread_time()
        self.seconds[cur] = self.seconds.get(cur, 0.0) + (now - self._since)
        self._since = now
        self._current = name
        self.switches += 1
        return cur

    @property
    def current(self) -> str:
        """The component the loop thread's time is charged to now."""
        return self._current

    def run_callback(self, callback: Callable[..., object], *args: object) -> None:
        """Run ``callback(*args)`` charged to the current context's component.

        The charge runs on past the callback's end, until the next callback's component (or
        the loop, at its next selector wait) takes over: the loop's bookkeeping between two
        callbacks of one iteration (a few hundred ns) goes to the one before, and two
        callbacks of one component in a row cost one clock read, not four."""
        self.switch(COMPONENT.get() or OTHER)
        callback(*args)

    def sample_threads(self) -> None:
        """Read every live thread's CPU clock but the loop's (kept per thread: a thread that
        has exited keeps its last sample)."""
        for t in threading.enumerate():
            ident = t.ident
            if ident is None or ident == self.loop_thread:
                continue
            try:
                s = time.clock_gettime(time.pthread_getcpuclockid(ident))
            except (OSError, AttributeError):  # exited meanwhile, or no per-thread clocks
                continue
            with self._lock:
                self._threads[t] = (t.name, s)

    def threads(self) -> dict[str, float]:
        """Thread name (without its pool index: ``flightlog_0`` → ``flightlog``) → CPU s."""
        out: dict[str, float] = {}
        with self._lock:
            for name, s in self._threads.values():
                key = name.rsplit("_", 1)[0] if name.rsplit("_", 1)[-1].isdigit() else name
                out[key] = out.get(key, 0.0) + s
        return out

    def snapshot(self) -> dict[str, Any]:
        """Now: ``loop`` (component → loop-thread CPU s, the running callback's time so far
        included), ``threads`` (name → CPU s), ``switches``, ``process_s`` (the process's CPU
        time), ``wall_s`` (monotonic). Call it on the loop's thread."""
        if threading.get_ident() == self.loop_thread:  # the running component's time so far
            now = _thread_time()
            cur = self._current
            self.seconds[cur] = self.seconds.get(cur, 0.0) + (now - self._since)
            self._since = now
        self.sample_threads()
        return {"loop": dict(self.seconds), "threads": self.threads(),
                "switches": self.switches, "waits": self.waits, "process_s": time.process_time(),
                "wall_s": time.monotonic(), "switch_cost_s": self.switch_cost_s}


def _calibrate(n: int = 2000) -> float:
    """CPU seconds one :meth:`CpuAccount.switch` costs (measured on a scratch account)."""
    acct = CpuAccount.__new__(CpuAccount)
    acct.seconds, acct.switches, acct._current, acct._since = {}, 0, LOOP, _thread_time()
    t0 = _thread_time()
    for _ in range(n // 2):
        acct.switch(OTHER)
        acct.switch(LOOP)
    return (_thread_time() - t0) / (2 * (n // 2))


class AccountingLoop(asyncio.SelectorEventLoop):
    """A selector event loop that charges every callback's CPU time to its component (see the
    module docstring); :attr:`cpu_account` holds the figures."""

    def __init__(self, selector: selectors.BaseSelector | None = None) -> None:
        # before the base class's __init__: it adds the self-pipe's reader through _add_reader
        self.cpu_account = CpuAccount()
        super().__init__(selector)
        self._sampler: asyncio.TimerHandle | None = None
        # the loop's own time starts at each selector wait (callbacks do not switch back)
        sel: Any = self._selector  # type: ignore[attr-defined]  # private: not in typeshed
        acct = self.cpu_account
        select, switch = sel.select, acct.switch

        def select_as_loop(timeout: float | None = None) -> Any:
            switch(LOOP)
            acct.waits += 1
            return select(timeout)

        sel.select = select_as_loop

    def call_soon(self, callback: Callable[[Unpack[Ts]], object], *args: *Ts,
                  context: contextvars.Context | None = None) -> asyncio.Handle:
        return super().call_soon(self.cpu_account.run_callback, callback, *args,
                                 context=context)

    def call_soon_threadsafe(self, callback: Callable[[Unpack[Ts]], object], *args: *Ts,
                             context: contextvars.Context | None = None) -> asyncio.Handle:
        return super().call_soon_threadsafe(self.cpu_account.run_callback, callback, *args,
                                            context=context)

    def call_at(self, when: float, callback: Callable[[Unpack[Ts]], object], *args: *Ts,
                context: contextvars.Context | None = None) -> asyncio.TimerHandle:
        return super().call_at(when, self.cpu_account.run_callback, callback, *args,
                               context=context)

    def _add_reader(self, fd: Any, callback: Callable[..., object], *args: Any) -> Any:
        return super()._add_reader(  # type: ignore[misc]  # private: not in typeshed
            fd, self.cpu_account.run_callback, callback, *args)

    def _add_writer(self, fd: Any, callback: Callable[..., object], *args: Any) -> Any:
        return super()._add_writer(  # type: ignore[misc]  # private: not in typeshed
            fd, self.cpu_account.run_callback, callback, *args)

    def run_forever(self) -> None:
        self._sample()
        try:
            super().run_forever()
        finally:
            if self._sampler is not None:
                self._sampler.cancel()
                self._sampler = None

    def _sample(self) -> None:
        self.cpu_account.sample_threads()
        self._sampler = self.call_later(THREAD_SAMPLE_S, self._sample)


def set_component(name: str) -> None:
    """Charge the current context's work to ``name`` from now on: the rest of the running
    callback too (setting :data:`COMPONENT` alone would take effect at the next one)."""
    COMPONENT.set(name)
    acct = account()
    if acct is not None and threading.get_ident() == acct.loop_thread:
        acct.switch(name)


def account() -> CpuAccount | None:
    """The running loop's account (None when no loop runs or it is not an
    :class:`AccountingLoop`)."""
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:
        return None
    return getattr(loop, "cpu_account", None)


def run_in(context: contextvars.Context, fn: Callable[[], object],
           acct: CpuAccount | None) -> None:
    """Run ``fn()`` in ``context``, charged to that context's component when ``acct`` (the
    loop's :func:`account`) counts; the caller switches back when its run of calls ends (one
    switch for many, as the loop's own callbacks do)."""
    if acct is None:
        context.run(fn)
    else:
        context.run(acct.run_callback, fn)


def run(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on an :class:`AccountingLoop`."""
    with asyncio.Runner(loop_factory=AccountingLoop) as runner:
        return runner.run(main)


#: Component → the budget's category. A component not named here is its own category.
CATEGORIES = {"laser": "drivers", "imu": "drivers", "fc": "drivers",
              "estimation": "estimation", "control": "control",
              "telemetry": "link", "inbound": "link", "flightlog": "logging",
              "sim.truth": "sim", OTHER: "other", LOOP: "event_loop"}
#: Thread name → category (the estimation worker's thread is split by its own counters).
THREAD_CATEGORIES = {"flightlog": "logging", "estimation": "estimation"}
#: The categories every breakdown reports, in this order (others follow).
ORDER = ("drivers", "estimation", "mcl", "control", "link", "logging", "event_loop", "sim",
         "other", "threads_other")


def breakdown(first: dict[str, Any], last: dict[str, Any],
              worker: dict[str, float] | None = None) -> dict[str, float]:
    """Percent of one core per category and per component between two snapshots.

    Args:
        first, last: :meth:`CpuAccount.snapshot` at the window's start and end.
        worker: the estimation worker's counters: ``mcl_cpu_s`` (the localizer's thread time,
            moved from ``estimation`` to ``mcl``) since the window's start.

    Returns:
        ``<category>_percent`` (drivers, estimation, mcl, control, link, logging, event_loop,
        sim, other, and ``threads_other`` for unnamed threads), ``loop.<component>_percent``
        (the loop thread alone), ``unaccounted_percent`` (process CPU that no loop callback
        and no live thread's clock showed: threads gone before their last sample),
        ``accounting_percent`` (the accounting's own estimated cost, inside the figures).
    """
    wall = last["wall_s"] - first["wall_s"]
    if wall <= 0:
        return {}
    pct = 100.0 / wall
    out: dict[str, float] = {f"{c}_percent": 0.0 for c in ORDER}
    per_component: dict[str, float] = {}

    def add(key: str, seconds: float) -> None:
        out[key] = out.get(key, 0.0) + seconds * pct

    loop_total = 0.0
    for name, s in last["loop"].items():
        d = s - first["loop"].get(name, 0.0)
        loop_total += d
        add(f"{CATEGORIES.get(name, name)}_percent", d)
        if name not in (LOOP, OTHER):
            per_component[f"loop.{name}_percent"] = d * pct
    thread_total = 0.0
    for name, s in last["threads"].items():
        d = s - first["threads"].get(name, 0.0)
        thread_total += d
        add(f"{THREAD_CATEGORIES.get(name, 'threads_other')}_percent", d)
    mcl = (worker or {}).get("mcl_cpu_s", 0.0)
    add("estimation_percent", -mcl)
    add("mcl_percent", mcl)
    out.update(sorted(per_component.items()))
    process = last["process_s"] - first["process_s"]
    out["unaccounted_percent"] = max(0.0, process - loop_total - thread_total) * pct
    out["accounting_percent"] = (last["switches"] - first["switches"]) \
        * last["switch_cost_s"] * pct
    out["switches_per_s"] = (last["switches"] - first["switches"]) / wall
    out["selector_waits_per_s"] = (last.get("waits", 0) - first.get("waits", 0)) / wall
    return out
