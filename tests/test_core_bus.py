"""The bus: declared topics, latest values with generations, bounded queues, thread hand-off."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from quadd.bus import Bus, TapEvents, TopicError
from quadd.msg.control import Setpoint
from quadd.msg.health import Health
from quadd.topics import TOPICS


def sp(seq: int) -> Setpoint:
    return Setpoint(stamp=float(seq), seq=seq, height_m=1.0)


def test_every_declared_type_is_a_frozen_message():
    import dataclasses

    for name, t in TOPICS.items():
        assert dataclasses.is_dataclass(t), name
        assert t.__dataclass_params__.frozen, name
        names = {f.name for f in dataclasses.fields(t)}
        assert {"stamp", "seq"} <= names, name


def test_undeclared_topic_and_wrong_type_fail_at_start():
    bus = Bus(TOPICS)
    with pytest.raises(TopicError, match="undeclared"):
        bus.latest("laser.scna")
    with pytest.raises(TopicError, match="undeclared"):
        bus.queue("nope", 4)
    with pytest.raises(TopicError, match="carries Setpoint"):
        bus.latest("control.setpoint", Health)
    with pytest.raises(TopicError):
        bus.publish("control.setpoint", Health(stamp=0.0, seq=0))
    with pytest.raises(TopicError):
        bus.publish("no.such", sp(0))


def test_messages_are_immutable():
    m = sp(1)
    with pytest.raises(AttributeError):
        m.seq = 2  # type: ignore[misc]


def test_latest_and_generation():
    bus = Bus(TOPICS)
    view = bus.latest("control.setpoint", Setpoint)
    assert view.value is None and view.generation == 0
    for i in range(5):
        bus.publish("control.setpoint", sp(i))
    assert view.value.seq == 4
    assert view.generation == 5  # the reader can tell it missed four


def test_queue_drops_oldest_and_counts_exactly():
    bus = Bus(TOPICS)
    q = bus.queue("control.setpoint", 3, Setpoint)
    for i in range(10):
        bus.publish("control.setpoint", sp(i))
    assert q.dropped == 7
    assert [m.seq for m in q.drain()] == [7, 8, 9]
    assert bus.drops() == {"control.setpoint": 7}


async def test_slow_subscriber_never_blocks_publisher():
    bus = Bus(TOPICS)
    bus.bind_loop()
    slow = bus.queue("control.setpoint", 8)
    fast = bus.queue("control.setpoint", 100_000)
    got_slow: list[int] = []

    async def slow_reader():
        while True:
            m = await slow.get()
            got_slow.append(m.seq)
            await asyncio.sleep(0.01)  # a subscriber that takes 10 ms per message

    reader = asyncio.create_task(slow_reader())
    t0 = time.perf_counter()
    for i in range(20_000):
        bus.publish("control.setpoint", sp(i))
    elapsed = time.perf_counter() - t0
    await asyncio.sleep(0.05)
    reader.cancel()
    await asyncio.gather(reader, return_exceptions=True)
    # 20k publishes with a 10 ms/message reader: a blocking bus would need 200 s.
    assert elapsed < 2.0
    assert len(fast) == 20_000
    # the publisher never yielded, so the slow queue kept exactly its newest 8 and dropped the rest
    assert slow.dropped == 20_000 - 8
    assert got_slow[0] == 20_000 - 8
    assert slow.dropped + len(slow) + len(got_slow) == 20_000


async def test_queue_get_waits_for_publish():
    bus = Bus(TOPICS)
    q = bus.queue("control.setpoint", 2)
    waiter = asyncio.create_task(q.get())
    await asyncio.sleep(0)
    bus.publish("control.setpoint", sp(42))
    async with asyncio.timeout(1):
        assert (await waiter).seq == 42


async def test_publish_threadsafe_from_worker_thread():
    bus = Bus(TOPICS)
    bus.bind_loop()
    view = bus.latest("control.setpoint")
    q = bus.queue("control.setpoint", 1000)

    def worker():
        for i in range(100):
            bus.publish_threadsafe("control.setpoint", sp(i))

    th = threading.Thread(target=worker)
    th.start()
    async with asyncio.timeout(5):
        while view.generation < 100:
            await view.wait_newer(view.generation)
    th.join()
    assert [m.seq for m in q.drain()] == list(range(100))
    with pytest.raises(TopicError):
        bus.publish_threadsafe("control.setpoint", Health(stamp=0.0, seq=0))


def test_tap_sees_every_message_and_can_be_removed():
    bus = Bus(TOPICS)
    seen: list[tuple[str, int]] = []
    remove = bus.tap(lambda topic, m: seen.append((topic, m.seq)))
    bus.publish("control.setpoint", sp(1))
    remove()
    bus.publish("control.setpoint", sp(2))
    assert seen == [("control.setpoint", 1)]


def test_a_tap_on_some_topics_sees_only_those_in_order_with_the_others():
    bus = Bus(TOPICS)
    seen: list[tuple[str, str, int]] = []
    every = bus.tap(lambda topic, m: seen.append(("all", topic, m.seq)))
    some = bus.tap(lambda topic, m: seen.append(("sp", topic, m.seq)), ("control.setpoint",))
    bus.publish("control.setpoint", sp(1))
    bus.publish("health", Health(stamp=0.0, seq=7))
    some()
    bus.publish("control.setpoint", sp(2))
    every()
    bus.publish("control.setpoint", sp(3))
    assert seen == [("all", "control.setpoint", 1), ("sp", "control.setpoint", 1),
                    ("all", "health", 7), ("all", "control.setpoint", 2)]
    with pytest.raises(TopicError):
        bus.tap(lambda topic, m: None, ("control.setpoint", "no.such.topic"))
    bus.publish("control.setpoint", sp(4))  # the refused tap was not registered in part
    assert len(seen) == 4


def test_a_raising_tap_never_breaks_the_publisher():
    bus = Bus(TOPICS)
    seen: list[int] = []

    def bad(topic, m):
        raise RuntimeError("broken recorder")

    bus.tap(bad)
    bus.tap(lambda topic, m: seen.append(m.seq))
    bus.publish("control.setpoint", sp(1))
    bus.publish("control.setpoint", sp(2))
    assert seen == [1, 2]
    assert bus.tap_errors == 2
    assert bus.latest("control.setpoint").value.seq == 2


def test_a_publisher_checks_its_topic_once_and_publishes_like_publish():
    bus = Bus(TOPICS)
    seen: list[int] = []
    bus.tap(lambda topic, m: seen.append(m.seq), ("control.setpoint",), keep=True)
    publish = bus.publisher("control.setpoint", Setpoint)
    publish(sp(1))
    publish(sp(2))
    assert seen == [1, 2] and bus.latest("control.setpoint").generation == 2
    with pytest.raises(TopicError):
        bus.publisher("control.setpoint", Health)
    with pytest.raises(TopicError):
        bus.publisher("no.such.topic", Setpoint)


def test_a_batch_goes_to_each_tap_whole_in_order_and_to_the_keepers_first():
    bus = Bus(TOPICS)
    seen: list[tuple[str, int]] = []
    bus.tap(lambda topic, m: seen.append(("a", m.seq)), ("control.setpoint",))
    bus.tap(lambda topic, m: seen.append(("kept", m.seq)), ("control.setpoint",), keep=True)
    bus.tap(lambda topic, m: seen.append(("b", m.seq)), ("control.setpoint",))
    q = bus.queue("control.setpoint", 8)
    publish_all = bus.batch_publisher("control.setpoint", Setpoint)
    publish_all([sp(1), sp(2), sp(3)])
    assert seen == [("kept", 1), ("kept", 2), ("kept", 3), ("a", 1), ("a", 2), ("a", 3),
                    ("b", 1), ("b", 2), ("b", 3)]
    assert [m.seq for m in q.drain()] == [1, 2, 3]
    assert bus.latest("control.setpoint").generation == 3
    seen.clear()
    publish_all([sp(4)])  # one message: as publish
    assert seen == [("kept", 4), ("a", 4), ("b", 4)]
    with pytest.raises(TopicError):
        bus.batch_publisher("control.setpoint", Health)


async def test_a_batch_reaches_a_tap_events_consumer_as_one_burst():
    bus = Bus(TOPICS)
    bursts: list[list[int]] = []
    dropped: list[int] = []
    events = TapEvents(2, lambda: dropped.append(1))
    bus.tap(events, ("control.setpoint",))

    def handle() -> None:
        burst = []
        while (e := events.pop()) is not None:
            burst.append(e[1].seq)
        bursts.append(burst)

    serving = asyncio.create_task(events.serve(handle, at_once=True))
    await asyncio.sleep(0)
    try:
        publish_all = bus.batch_publisher("control.setpoint", Setpoint)
        publish_all([sp(1), sp(2)])
        bus.publish("control.setpoint", sp(3))
        publish_all([sp(4), sp(5), sp(6)])  # over the cap of 2: the oldest dropped
    finally:
        serving.cancel()
    assert bursts == [[1, 2], [3], [5, 6]] and dropped == [1]


async def test_tap_events_keep_bus_order_and_drop_the_oldest_when_full():
    bus = Bus(TOPICS)
    dropped: list[int] = []
    events = TapEvents(3, lambda: dropped.append(1))
    untap = bus.tap(events, ("control.setpoint",))
    for i in range(5):
        bus.publish("control.setpoint", sp(i))
    bus.publish("health", Health(stamp=0.0, seq=0))  # not tapped
    async with asyncio.timeout(1):
        await events.wait()
    got = []
    while (event := events.pop()) is not None:
        got.append(event)
    assert [(t, m.seq) for t, m in got] == [("control.setpoint", 2), ("control.setpoint", 3),
                                            ("control.setpoint", 4)]
    assert len(dropped) == 2 and len(events) == 0
    untap()
    bus.publish("control.setpoint", sp(9))
    assert events.pop() is None


async def test_tap_events_poke_wakes_without_a_message():
    events = TapEvents(4, lambda: None)
    waiter = asyncio.create_task(events.wait())
    await asyncio.sleep(0)
    assert not waiter.done()
    events.poke()
    async with asyncio.timeout(1):
        await waiter
    assert events.pop() is None
    with pytest.raises(ValueError, match="cap"):
        TapEvents(0, lambda: None)


async def test_tap_events_serve_calls_the_handler_once_per_burst_in_bus_order():
    bus = Bus(TOPICS)
    events = TapEvents(16, lambda: None)
    bus.tap(events, ("control.setpoint",))
    bus.publish("control.setpoint", sp(0))  # queued before serve: handled at once
    bursts: list[list[int]] = []

    def handle() -> None:
        got = []
        while (event := events.pop()) is not None:
            got.append(event[1].seq)
        bursts.append(got)

    server = asyncio.create_task(events.serve(handle))
    await asyncio.sleep(0)
    assert bursts == [[0]]
    for i in (1, 2, 3):  # one burst: one call
        bus.publish("control.setpoint", sp(i))
    await asyncio.sleep(0)
    events.poke()  # a poke alone: a call with nothing queued
    await asyncio.sleep(0)
    assert bursts == [[0], [1, 2, 3], []]
    server.cancel()
    with pytest.raises(asyncio.CancelledError):
        await server
    bus.publish("control.setpoint", sp(4))  # after serve: wait() is woken again
    async with asyncio.timeout(1):
        await events.wait()


async def test_tap_events_serve_ends_with_the_handlers_exception():
    events = TapEvents(4, lambda: None)

    def handle() -> None:
        raise RuntimeError("broken consumer")

    server = asyncio.create_task(events.serve(handle))
    await asyncio.sleep(0)
    events.poke()
    with pytest.raises(RuntimeError, match="broken consumer"):
        async with asyncio.timeout(1):
            await server


async def test_tap_events_served_at_once_run_in_the_tap_in_order_never_nested():
    bus = Bus(TOPICS)
    events = TapEvents(16, lambda: None)
    bus.tap(events, ("control.setpoint", "health"))
    seen: list[tuple[str, int]] = []
    calls = 0

    def handle() -> None:
        nonlocal calls
        calls += 1
        while (event := events.pop()) is not None:
            topic, msg = event
            seen.append((topic, msg.seq))
            if topic == "control.setpoint" and msg.seq == 1:  # a message it taps itself
                bus.publish("health", Health(stamp=0.0, seq=7))

    server = asyncio.create_task(events.serve(handle, at_once=True))
    await asyncio.sleep(0)
    bus.publish("control.setpoint", sp(0))
    assert seen == [("control.setpoint", 0)]  # before publish returned: no loop callback
    bus.publish("control.setpoint", sp(1))
    assert seen[1:] == [("control.setpoint", 1), ("health", 7)]  # bus order, one call
    assert calls == 3  # (the nested one ran after, with nothing left)
    server.cancel()
    with pytest.raises(asyncio.CancelledError):
        await server


async def test_tap_events_at_once_failure_ends_serve_not_the_publisher():
    bus = Bus(TOPICS)
    events = TapEvents(4, lambda: None)
    bus.tap(events, ("control.setpoint",))

    def handle() -> None:
        raise RuntimeError("broken consumer")

    server = asyncio.create_task(events.serve(handle, at_once=True))
    await asyncio.sleep(0)
    bus.publish("control.setpoint", sp(0))  # does not raise here
    assert bus.tap_errors == 0
    with pytest.raises(RuntimeError, match="broken consumer"):
        async with asyncio.timeout(1):
            await server
