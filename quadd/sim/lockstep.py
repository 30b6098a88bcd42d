"""Lock-step simulation: the world process is the master of simulated time.

Both processes run on a :class:`quadd.sim.eventclock.LockstepClock`; the daemon still speaks
real bytes over the real pseudo-terminals. A barrier per step of ``sim.lockstep_step_s`` makes a run
independent of how the host schedules the two processes, so the same seed gives the same
flight bit for bit. The control channel is the world process's stdin/stdout (JSON lines):

1. world → daemon ``{"step": k, "t": t_k, "rx": {device: bytes written in total},
   "truth": [SimTruth fields, …]}`` — the world has advanced its clock to ``t_k`` (every
   emulator event up to it, in time order), and every byte it wrote is in the kernel;
2. the daemon advances its own clock to ``t_k`` (its sleepers, e.g. the 50 Hz control tick, in
   deadline order), publishes the truth records (stamped by the world), waits until each
   device link has *received* its total, releases those bytes to the drivers in a fixed device
   order, and settles (every task idle, the estimation thread idle: a scan job takes zero
   simulated time) → ``{"done": k, "t": t_k, "tx": {device: bytes the drivers wrote}}``;
3. the world releases those bytes to its emulators (they are held in the ports meanwhile, in a
   fixed device order), waits until each emulator has *read* its ``tx`` total and settles (the
   commands are acted on at ``t_k``, all of a step's at once), paces itself (at most ``speed``
   × real time; 0 = flat out), and steps.

The daemon's answer also names ``"next"``: its earliest clock deadline (or the run's end). A
step in which the world wrote no byte and made no truth record, ending before ``next``, is not
announced: the daemon would do nothing in it, so skipping it changes nothing (the same
results as announcing every step, with fewer round trips).

Before the first step the daemon waits until every driver has its port open and sends
``{"done": -1, "t": 0, "tx": …}``; the world only then powers its emulators up, so no byte is
written to a port nobody has opened (pyserial flushes the input on open). The run ends when the
daemon, at ``t_k ≥ duration``, answers nothing and closes the world's stdin.

What lock-step does not model: cross-process latency is quantised to the step (a byte written
at 12.3 ms reaches the other side at the end of its step); the control period and every
timing figure are simulated time (a tick is exactly 20 ms). The off-board MCL peer
(``quadd ground``, a third process on UDP) is not in the barrier: lock-step refuses a scenario
that needs it. Waits for the *other process* (a wedged peer) are in real time, deliberately:
they are the barrier's watchdog, not simulated behaviour.

Each side holds what it writes during a step and writes it at the step's end (one write per
port, so the other process wakes once); each side also holds what it *receives* until the
barrier releases it, so a split write can never be acted on in two pieces.

Limits: :meth:`~quadd.sim.eventclock.LockstepClock.settle` waits for the whole event loop to be
idle, so one lock-step daemon per event loop. UDP inbound (a ``quadd ground`` peer's poses) is not
gated. A driver reconnect loses the bytes in flight and breaks the barrier (a clear
:class:`LockstepError`; the simulator injects no faults). The flight log's writer thread is
not held (it only writes what the bus already carried): its flush deadlines follow that
thread, so the number of announced steps may differ run to run — not the flight.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from quadd.bus import Bus
from quadd.sim.eventclock import LockstepClock
from quadd.sim.gates import GatedHost
from quadd.sim.pty import PtyPort
from quadd.sim.truth import truth_from_map

#: Real seconds one side waits for the other's step message or bytes: far beyond any step
#: (a 64 s flight has 12 800), so only a wedged or dead peer trips it.
STEP_TIMEOUT_S = 60.0
#: Real seconds the daemon's drivers get to open their ports before the first step.
START_TIMEOUT_S = 30.0
#: Truth records carried per step message at most (50 Hz truth, 5 ms steps: one in four
#: steps carries one); more means a corrupt world and is refused.
MAX_TRUTH_PER_STEP = 1024


class LockstepError(RuntimeError):
    """The barrier broke: a peer went away, answered nonsense, or bytes went missing."""


def encode(obj: dict[str, Any]) -> bytes:
    """One control-channel line (floats round-trip exactly through JSON's repr)."""
    return (json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n").encode()


async def read_message(reader: asyncio.StreamReader, timeout_s: float = STEP_TIMEOUT_S,
                       want: str | None = None) -> dict[str, Any] | None:
    """The next JSON object line from ``reader`` (non-JSON lines skipped); None at the end of
    the stream. With ``want``, also None at an object without that key (e.g. the world's
    final ``{"done": true …}`` statistics line).

    Raises:
        LockstepError: nothing within ``timeout_s`` real seconds.
    """
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                line = await reader.readline()
                if not line:
                    return None
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                if isinstance(obj, dict):
                    if want is not None and want not in obj:
                        return None
                    return obj
    except TimeoutError:
        raise LockstepError(f"no control message for {timeout_s:.0f} s") from None


def _totals(obj: dict[str, Any], key: str) -> dict[str, int]:
    raw = obj.get(key)
    if not isinstance(raw, dict) or not all(
            isinstance(k, str) and isinstance(v, int) and v >= 0 for k, v in raw.items()):
        raise LockstepError(f"control message without a valid {key!r}: {obj!r:.200}")
    return raw


@dataclass
class BarrierStats:
    """What one side of the barrier did (wall-clock fields vary run to run)."""

    steps: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    wait_s: float = 0.0  # real seconds waiting for the other process (or pacing)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def achieved_speed(self) -> float | None:
        return self.sim_s / self.wall_s if self.wall_s > 0 else None

    def as_dict(self) -> dict[str, Any]:
        sp = self.achieved_speed
        return {"steps": self.steps, "sim_s": self.sim_s, "wall_s": round(self.wall_s, 3),
                "wait_s": round(self.wait_s, 3),
                "achieved_speed": None if sp is None else round(sp, 3), **self.extra}


class DaemonBarrier:
    """The daemon's side: moves the daemon's :class:`LockstepClock` when the world says so.

    Args:
        host: the daemon's host, its device links registered with ``host.add_gate``; its
            clock is the daemon's.
        reader: the world's stdout; ``writer``: the world's stdin.
        bus: where the truth records go (``sim.truth``).
        duration_s: simulated seconds of the run; :meth:`run` returns at the first step ≥ it.
    """

    def __init__(self, host: GatedHost, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter, bus: Bus, duration_s: float) -> None:
        self.host, self.clock = host, host.clock
        self.reader, self.writer, self.bus = reader, writer, bus
        self.duration_s = float(duration_s)
        self.stats = BarrierStats()
        self._truth_seq = 0

    def describe(self) -> str:
        """The gates' byte counters (for an error message)."""
        return ", ".join(f"{n}: rx {g.received} released {g.released} read {g.consumed} "
                         f"tx {g.written} conn {g.connections}"
                         for n, g in sorted(self.host.gates.items()))

    def _done(self, k: int) -> dict[str, Any]:
        for g in self.host.gates.values():
            g.flush()  # the drivers' bytes of this step, one write per link
        return {"done": k, "t": self.clock.now(), "tx": self._tx(),
                "next": min(self.clock.next_deadline(), self.duration_s)}

    def _tx(self) -> dict[str, int]:
        return {name: g.written for name, g in sorted(self.host.gates.items())}

    async def _send(self, obj: dict[str, Any]) -> None:
        self.writer.write(encode(obj))
        await self.writer.drain()

    def _publish_truth(self, records: Any) -> None:
        if not isinstance(records, list) or len(records) > MAX_TRUTH_PER_STEP:
            raise LockstepError("step message with a bad truth list")
        for rec in records:
            try:
                msg = truth_from_map(rec, self._truth_seq)
            except (ValueError, TypeError) as exc:
                raise LockstepError(f"bad truth record: {exc}") from None
            self._truth_seq += 1
            self.bus.publish("sim.truth", msg)

    async def _await_connected(self) -> None:
        """Until every gated device link has its port open."""
        gates = self.host.gates
        try:
            async with asyncio.timeout(START_TIMEOUT_S):
                for g in gates.values():
                    await g.wait_connected()
        except TimeoutError:
            missing = [n for n, g in gates.items() if not g.connections]
            raise LockstepError(f"device links never opened: {missing}") from None

    async def _await_received(self, rx: dict[str, int], t: float) -> None:
        """Until each gated link has received the total the world announced at ``t``."""
        gates = self.host.gates
        for name, total in sorted(rx.items()):
            gate = gates.get(name)
            if gate is None:
                continue  # a device the daemon does not drive (its bytes go unread)
            try:
                async with asyncio.timeout(STEP_TIMEOUT_S):
                    await gate.wait_received(total)
            except TimeoutError:
                raise LockstepError(
                    f"{name}: received {gate.received} of {total} bytes at t={t:.3f} s "
                    "(a reconnect loses the bytes in flight)") from None

    async def run(self) -> BarrierStats:
        """Step until ``duration_s``; returns the statistics.

        Raises:
            LockstepError: a driver never opened its port, the world went away, or a device's
                bytes never arrived.
        """
        clock, st = self.clock, self.stats
        gates = self.host.gates
        await self._await_connected()
        wall0 = time.monotonic()
        await clock.settle()
        await self._send(self._done(-1))
        k_last = -1
        while True:
            w0 = time.monotonic()
            try:
                msg = await read_message(self.reader, want="step")
            except LockstepError as exc:
                raise LockstepError(f"{exc} at t={clock.now():.3f} s; links "
                                    f"{self.describe()}") from None
            if msg is None:
                raise LockstepError("the world process ended the run early")
            k, t = msg.get("step"), msg.get("t")
            if not isinstance(k, int) or k != k_last + 1 or not isinstance(t, float | int) \
                    or not math.isfinite(t) or t < clock.now():
                raise LockstepError(f"bad step message {msg!r:.200}")
            rx = _totals(msg, "rx")
            st.wait_s += time.monotonic() - w0
            await clock.advance_to(float(t))
            self._publish_truth(msg.get("truth", []))
            w0 = time.monotonic()
            await self._await_received(rx, float(t))
            st.wait_s += time.monotonic() - w0
            for name, total in sorted(rx.items()):  # a fixed order: the same wake-up order
                if name in gates:
                    gates[name].release(total)
            await clock.settle()
            k_last = k
            st.steps, st.sim_s = k + 1, float(t)
            st.wall_s = time.monotonic() - wall0
            if t >= self.duration_s:
                st.extra["settle_rounds"] = clock.settle_rounds
                return st
            await self._send(self._done(k))


class WorldBarrier:
    """The world's side: steps the world's :class:`LockstepClock` and announces each step.

    Args:
        clock: the world's clock (the emulators' and the truth stream's).
        ports: the emulators' ports by device name.
        reader: the control channel from the daemon (the world's stdin).
        write: sends one encoded line to the daemon (the world's stdout).
        step_s: simulated seconds per step.
        speed: at most this many simulated seconds per real second; 0 = as fast as it goes.
        truth: takes the truth records made since the last call (list of SimTruth dicts).
    """

    def __init__(self, clock: LockstepClock, ports: dict[str, PtyPort],
                 reader: asyncio.StreamReader, write: Callable[[bytes], None], step_s: float,
                 speed: float, truth: Callable[[], list[dict[str, Any]]]) -> None:
        if not step_s > 0:
            raise ValueError(f"step_s must be > 0, got {step_s!r}")
        if not speed >= 0:
            raise ValueError(f"speed must be ≥ 0 (0 = flat out), got {speed!r}")
        self.clock, self.ports, self.reader, self.write = clock, ports, reader, write
        self.step_s, self.speed, self.truth = float(step_s), float(speed), truth
        self.stats = BarrierStats()

    async def _await_reads(self, tx: dict[str, int]) -> None:
        """Until every emulator has read what the daemon wrote to it."""
        ports = [(name, self.ports[name], total) for name, total in sorted(tx.items())
                 if name in self.ports]
        try:
            async with asyncio.timeout(STEP_TIMEOUT_S):
                for _, port, total in ports:  # all there first: each is handed out whole
                    await port.wait_arrived(total)
                for _, port, total in ports:  # a fixed order: the same wake-up order
                    port.release(total)
                for _, port, total in ports:
                    await port.wait_read(total)
        except TimeoutError:
            raise LockstepError("emulators got " + ", ".join(
                f"{n}: {p.bytes_arrived} arrived, {p.bytes_read} read of {t}"
                for n, p, t in ports)) from None

    async def run(self, power_up: Callable[[], None]) -> BarrierStats:
        """Wait for the daemon's first answer, call ``power_up()`` (start the emulators at
        the clock's start), then step until the daemon closes the channel."""
        clock, st = self.clock, self.stats
        msg = await read_message(self.reader, START_TIMEOUT_S + STEP_TIMEOUT_S, want="done")
        if msg is None:
            return st
        wall0 = time.monotonic()
        for p in self.ports.values():
            p.gate()  # the emulators get the daemon's bytes at the step's end, all at once
        power_up()
        k = n = 0
        rx_sent: dict[str, int] | None = None
        fresh = True  # a daemon answer not yet acted on
        while True:
            if fresh:
                tx = _totals(msg, "tx")
                nxt = msg.get("next", 0.0)
                if not isinstance(nxt, float | int):
                    raise LockstepError(f"bad 'next' in {msg!r:.200}")
                await self._await_reads(tx)
                fresh = False
            await clock.settle()
            t = k * self.step_s + self.step_s  # k·dt with an integer k: no drift
            if self.speed > 0:
                ahead = wall0 + t / self.speed - time.monotonic()
                if ahead > 0:
                    st.wait_s += ahead
                    await asyncio.sleep(ahead)
            await clock.advance_to(t)
            await clock.settle()
            for name, p in self.ports.items():
                try:
                    async with asyncio.timeout(STEP_TIMEOUT_S):
                        await p.drain()
                except TimeoutError:
                    raise LockstepError(f"{name}: the host does not read its port") from None
            rx = {name: p.bytes_written for name, p in sorted(self.ports.items())}
            k += 1
            truth = self.truth()
            st.sim_s, st.wall_s = t, time.monotonic() - wall0
            if rx == rx_sent and not truth and t < nxt:
                continue  # nothing for the daemon to do in this step (see the docstring)
            self.write(encode({"step": n, "t": t, "rx": rx, "truth": truth}))
            rx_sent, fresh = rx, True
            n += 1
            st.steps = n
            w0 = time.monotonic()
            msg = await read_message(self.reader, want="done")
            st.wait_s += time.monotonic() - w0
            if msg is None:
                return st
