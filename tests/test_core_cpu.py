"""CPU time per component (quadd.cpu): the accounting loop, bus taps, threads, the breakdown."""

from __future__ import annotations

import asyncio
import selectors
import socket
import threading
import time

import pytest

from quadd import cpu
from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.config.daemon import DaemonConfig
from quadd.daemon import Daemon
from quadd.msg.control import Setpoint
from quadd.topics import TOPICS

BURN_S = 0.06  # CPU seconds each piece of work burns


def burn(seconds: float = BURN_S) -> None:
    t0 = time.thread_time()
    while time.thread_time() - t0 < seconds:
        pass


def charged(acct: cpu.CpuAccount, name: str) -> float:
    return acct.snapshot()["loop"].get(name, 0.0)


def near(value: float, expected: float) -> bool:
    """Within what a loaded 2-core machine allows (thread time is CPU time: no wall noise)."""
    return expected * 0.9 <= value <= expected * 1.5 + 0.02


def run(main):
    return cpu.run(asyncio.wait_for(main(), timeout=30))


def test_task_steps_child_tasks_timers_and_future_callbacks_go_to_their_component():
    async def main():
        acct = cpu.account()
        assert acct is not None
        fired = asyncio.Event()

        async def component():
            cpu.set_component("alpha")
            burn()  # a task step
            await asyncio.create_task(asyncio.to_thread(lambda: None))  # a child task
            loop = asyncio.get_running_loop()
            loop.call_later(0.001, lambda: (burn(), fired.set()))  # a timer
            fut = loop.create_future()
            fut.add_done_callback(lambda f: burn())  # a future's done callback
            fut.set_result(None)
            await fired.wait()
            await asyncio.sleep(0)

        async def other():
            cpu.set_component("beta")
            burn()

        await asyncio.gather(asyncio.create_task(component()), asyncio.create_task(other()))
        return acct

    acct = run(main)
    assert near(charged(acct, "alpha"), 3 * BURN_S)
    assert near(charged(acct, "beta"), BURN_S)
    assert charged(acct, cpu.OTHER) < BURN_S  # the main task's bookkeeping only


def test_a_reader_added_from_a_component_is_charged_to_it():
    async def main():
        acct = cpu.account()
        a, b = socket.socketpair()
        got = asyncio.Event()

        def readable():
            a.recv(100)
            burn()
            got.set()

        async def component():
            cpu.set_component("reader")
            asyncio.get_running_loop().add_reader(a.fileno(), readable)

        try:
            await asyncio.create_task(component())
            b.send(b"x")
            await got.wait()
            asyncio.get_running_loop().remove_reader(a.fileno())
        finally:
            a.close()
            b.close()
        return acct

    acct = run(main)
    assert near(charged(acct, "reader"), BURN_S)


def test_a_bus_tap_is_charged_to_the_component_that_registered_it():
    async def main():
        acct = cpu.account()
        bus = Bus(TOPICS)
        bus.bind_loop()

        async def recorder():
            cpu.set_component("recorder")
            bus.tap(lambda topic, msg: burn(BURN_S / 4))

        async def publisher():
            cpu.set_component("publisher")
            for i in range(4):
                bus.publish("control.setpoint", Setpoint(stamp=float(i), seq=i))

        await asyncio.create_task(recorder())
        await asyncio.create_task(publisher())
        return acct

    acct = run(main)
    assert near(charged(acct, "recorder"), BURN_S)
    assert charged(acct, "publisher") < BURN_S / 4


def test_a_keeping_tap_runs_first_in_the_publishers_account_with_no_switch():
    async def main():
        acct = cpu.account()
        bus = Bus(TOPICS)
        bus.bind_loop()
        order: list[str] = []

        async def recorders():
            cpu.set_component("recorder")
            bus.tap(lambda topic, msg: order.append("charged"))
            cpu.set_component("keeper")
            bus.tap(lambda topic, msg: (order.append("kept"), burn(BURN_S / 4)), keep=True)

        async def publisher():
            cpu.set_component("publisher")
            switches = acct.switches
            bus.publish("control.setpoint", Setpoint(stamp=0.0, seq=0))
            # one switch to the charged tap's component and one back, none for the keeper
            assert acct.switches - switches == 2
            for i in range(1, 4):
                bus.publish("control.setpoint", Setpoint(stamp=float(i), seq=i))

        await asyncio.create_task(recorders())
        await asyncio.create_task(publisher())
        return acct, order

    acct, order = run(main)
    assert order == ["kept", "charged"] * 4
    assert near(charged(acct, "publisher"), BURN_S)
    assert charged(acct, "keeper") < BURN_S / 10  # (registering the tap only)


def _taps_then_publish(register, publish):
    """``register(bus)`` in one task, then ``publish(bus, acct)`` in another (each sets its
    own component); the loop's account."""
    async def main():
        acct = cpu.account()
        bus = Bus(TOPICS)
        bus.bind_loop()

        async def first():
            register(bus)

        async def second():
            publish(bus, acct)

        await asyncio.create_task(first())
        await asyncio.create_task(second())
        return acct

    return run(main)


def test_a_batch_costs_each_tap_one_switch_and_is_charged_to_it():
    def register(bus):
        for name in ("first", "second"):
            cpu.set_component(name)
            bus.tap(lambda topic, msg: burn(BURN_S / 4))

    def publish(bus, acct):
        cpu.set_component("publisher")
        publish_all = bus.batch_publisher("control.setpoint", Setpoint)
        switches = acct.switches
        publish_all([Setpoint(stamp=float(i), seq=i) for i in range(4)])
        assert acct.switches - switches == 3  # to each tap's component once, and back

    acct = _taps_then_publish(register, publish)
    assert near(charged(acct, "first"), BURN_S) and near(charged(acct, "second"), BURN_S)
    assert charged(acct, "publisher") < BURN_S / 4


def test_threads_are_measured_by_their_own_clocks_even_after_they_exit():
    burnt, release = threading.Event(), threading.Event()

    def crunch():
        burn(2 * BURN_S)
        burnt.set()
        release.wait(10)

    async def main():
        acct = cpu.account()
        first = acct.snapshot()
        t = threading.Thread(target=crunch, name="crunch_0")
        t.start()
        while not burnt.is_set():  # sampled while it runs (as the loop's 1 s sampler does)
            acct.sample_threads()
            await asyncio.sleep(0.005)
        acct.sample_threads()  # its last sample, taken before it exits
        release.set()
        await asyncio.to_thread(t.join, 10)
        assert not t.is_alive()
        acct.sample_threads()  # an exited thread keeps what it had
        return first, acct.snapshot()

    first, last = run(main)
    assert near(last["threads"].get("crunch", 0.0) - first["threads"].get("crunch", 0.0),
                2 * BURN_S)


def test_the_supervisor_charges_each_component_in_a_daemon():
    """The daemon's components each get their own figure (the supervisor sets the context)."""

    class Burner:
        critical, required, stage = False, False, "main"

        def __init__(self, name: str, share: int) -> None:
            self.name, self.share = name, share

        async def run(self, ctx) -> None:
            for _ in range(self.share):
                burn(BURN_S / 2)
                await asyncio.sleep(0)
            await asyncio.Event().wait()

    async def main():
        acct = cpu.account()
        clock = SimClock(1.0)
        daemon = Daemon([Burner("one", 2), Burner("two", 4)], Bus(TOPICS), clock,
                        DaemonConfig(ready_timeout_s=0.01, stop_timeout_s=1.0),
                        handle_signals=False)
        task = asyncio.create_task(daemon.run())
        await asyncio.sleep(0.5)
        daemon.request_stop()
        assert await task == 0
        return acct

    acct = run(main)
    assert near(charged(acct, "one"), BURN_S)
    assert near(charged(acct, "two"), 2 * BURN_S)


def test_breakdown_sums_to_the_process_and_splits_mcl_off_the_worker():
    first = {"loop": {"laser": 1.0, cpu.LOOP: 0.5}, "threads": {"estimation": 2.0},
             "switches": 100, "process_s": 10.0, "wall_s": 100.0, "switch_cost_s": 1e-6}
    last = {"loop": {"laser": 2.0, "imu": 0.5, "control": 1.0, cpu.LOOP: 1.0,
                     "flightlog": 0.5, "sim.truth": 0.25},
            "threads": {"estimation": 6.0, "flightlog": 0.25, "asyncio": 0.05},
            "switches": 1_000_100, "process_s": 19.0, "wall_s": 200.0, "switch_cost_s": 1e-6}
    b = cpu.breakdown(first, last, {"mcl_cpu_s": 3.0})
    assert b["drivers_percent"] == pytest.approx(1.5)  # laser +1.0, imu +0.5 over 100 s
    assert b["mcl_percent"] == pytest.approx(3.0)
    assert b["estimation_percent"] == pytest.approx(1.0)  # 4 s of worker thread, 3 of MCL
    assert b["logging_percent"] == pytest.approx(0.75)  # the tap and the writer thread
    assert b["event_loop_percent"] == pytest.approx(0.5)
    assert b["sim_percent"] == pytest.approx(0.25)
    assert b["threads_other_percent"] == pytest.approx(0.05)
    assert b["loop.laser_percent"] == pytest.approx(1.0)
    parts = sum(v for k, v in b.items() if "." not in k and k.endswith("_percent") and k
                not in ("unaccounted_percent", "accounting_percent"))
    assert parts + b["unaccounted_percent"] == pytest.approx(9.0)  # 9 s of process CPU
    assert b["accounting_percent"] == pytest.approx(1.0)
    assert b["switches_per_s"] == pytest.approx(10_000.0)
    assert b["selector_waits_per_s"] == 0.0  # (snapshots without the count)
    assert list(b)[:len(cpu.ORDER)] == [f"{c}_percent" for c in cpu.ORDER]


def test_the_selector_wait_is_the_loops_own_time_not_the_last_callbacks():
    seen: list[str] = []

    class Recording(selectors.DefaultSelector):
        def select(self, timeout=None):
            acct = cpu.account()
            if acct is not None:
                seen.append(acct.current)
            return super().select(timeout)

    async def main():
        async def component():
            cpu.set_component("busy")
            for _ in range(3):
                burn(BURN_S / 3)
                await asyncio.sleep(0.001)

        await asyncio.create_task(component())
        return cpu.account()

    with asyncio.Runner(loop_factory=lambda: cpu.AccountingLoop(Recording())) as runner:
        acct = runner.run(asyncio.wait_for(main(), timeout=30))
    assert seen and set(seen) == {cpu.LOOP}
    assert near(charged(acct, "busy"), BURN_S)


def test_lockstep_and_periodic_timers_are_charged_to_the_component_that_armed_them():
    """A lock-step clock's timers run where the barrier advances the clock (another task);
    their time still belongs to the component that armed them, as the loop's own timers'
    does — and so does each step of a :func:`~quadd.clock.run_timed` job."""
    from quadd.clock import run_timed
    from quadd.sim.eventclock import LockstepClock

    async def main():
        acct = cpu.account()
        assert acct is not None
        clock = LockstepClock()
        steps: list[float] = []

        def step() -> float:
            burn()
            steps.append(clock.now())
            return clock.now() + 0.01

        async def component():
            cpu.set_component("ticker")
            clock.call_at(0.005, burn)
            await run_timed(clock, 0.01, step)

        job = asyncio.create_task(component())
        cpu.set_component("barrier")
        await clock.settle()
        await clock.advance_to(0.025)
        job.cancel()
        await asyncio.gather(job, return_exceptions=True)
        assert steps == pytest.approx([0.01, 0.02])
        return acct

    acct = run(main)
    assert near(charged(acct, "ticker"), 3 * BURN_S)
    assert charged(acct, "barrier") < BURN_S
