"""In-process publish/subscribe of immutable messages (docs/design.md, rule 3; like PX4's uORB).

A topic holds its latest message and a *generation* counter (how many messages were published
on it). A subscriber takes either

* :meth:`Bus.latest` — a :class:`Latest` view: the newest message and its generation, so a
  reader can tell how many it missed; or
* :meth:`Bus.queue` — a bounded :class:`Queue`: when full, the *oldest* message is dropped and
  counted; the publisher never blocks and never waits for a subscriber.

Publishing happens on the event loop. The estimation worker thread uses
:meth:`Bus.publish_threadsafe`, which hands the message to the loop with
``call_soon_threadsafe``.

On a loop that accounts CPU time per component (:class:`quadd.cpu.AccountingLoop`) each tap's
time is charged to the component that registered it, not to the publisher; a *keeping* tap
(``bus.tap(fn, keep=True)``: one that only keeps the message for later, like the flight log's)
runs in the publisher's account, because the two clock reads of a switch would cost more than
it does. A batch
(:meth:`Bus.batch_publisher`: the samples of one read) costs each tap one switch, not one a
message.
"""

from __future__ import annotations

import asyncio
import collections
import contextvars
import functools
import threading
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any, Generic, TypeVar

from quadd.cpu import COMPONENT, OTHER, CpuAccount
from quadd.msg.base import Message

M = TypeVar("M", bound=Message)


class TopicError(LookupError):
    """An undeclared topic, or a message of the wrong type for its topic."""


class Latest(Generic[M]):
    """Latest-value view of one topic."""

    __slots__ = ("_topic",)

    def __init__(self, topic: _Topic) -> None:
        self._topic = topic

    @property
    def value(self) -> M | None:
        """The newest message, or None before the first publish."""
        return self._topic.value  # type: ignore[return-value]

    @property
    def generation(self) -> int:
        """Number of messages published on the topic so far."""
        return self._topic.generation

    async def wait_newer(self, generation: int) -> M:
        """Wait until the topic's generation exceeds ``generation``; return the newest message."""
        while self._topic.generation <= generation:
            await self._topic.changed()
        return self._topic.value  # type: ignore[return-value]


class Queue(Generic[M]):
    """Bounded FIFO of one topic's messages; full → drop oldest and count it."""

    def __init__(self, topic: _Topic, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError("queue maxsize must be ≥ 1")
        self.topic = topic.name
        self.maxsize = maxsize
        self.dropped = 0
        self._items: collections.deque[Message] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None
        self._owner = topic

    def _put(self, msg: Message) -> None:
        if len(self._items) >= self.maxsize:
            self._items.popleft()
            self.dropped += 1
            self._owner.dropped += 1
        self._items.append(msg)
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def __len__(self) -> int:
        return len(self._items)

    def get_nowait(self) -> M | None:
        """The oldest queued message, or None if empty."""
        return self._items.popleft() if self._items else None  # type: ignore[return-value]

    def drain(self) -> list[M]:
        """All queued messages, oldest first, emptying the queue."""
        items = list(self._items)
        self._items.clear()
        return items  # type: ignore[return-value]

    async def get(self) -> M:
        """Wait for and return the oldest queued message."""
        while not self._items:
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._items.popleft()  # type: ignore[return-value]

    def close(self) -> None:
        """Stop receiving messages."""
        self._owner.queues.discard(self)


class TapEvents:
    """The (topic, message) pairs a multi-topic tap hands to one consumer, in bus order.

    The instance is the tap (``bus.tap(events, topics)``): it runs inside the publisher's
    call, so it only queues and wakes the consumer. Bounded at ``cap``: when full the oldest
    pair is dropped and ``on_drop`` called (only a loop stalled for the whole queue fills it).

    The consumer either awaits :meth:`wait` and pops, or hands a handler to :meth:`serve`:
    called by the loop once per burst (everything queued by one callback), as a plain callback
    in the consumer's context (no task to wake, no future per burst; woken at the same point of
    the loop's queue as a waiting task), or with ``at_once`` right in the tap, for a consumer
    whose work per message is short: the publisher's subscribers then see its results before
    the publisher's callback ends, and the loop runs no callback for it at all.
    """

    def __init__(self, cap: int, on_drop: Callable[[], None]) -> None:
        if cap < 1:
            raise ValueError("tap events cap must be ≥ 1")
        self.cap = cap
        self._on_drop = on_drop
        self._items: collections.deque[tuple[str, Message]] = collections.deque()
        self._wake = asyncio.Event()
        self._runner: _SoonRunner | None = None  # set while serve() runs
        self._at_once = False

    def __call__(self, topic: str, msg: Message) -> None:
        if len(self._items) >= self.cap:
            self._items.popleft()
            self._on_drop()
        self._items.append((topic, msg))
        self.poke()

    def take_all(self, topic: str, msgs: Sequence[Message]) -> None:
        """A batch of ``topic`` (:meth:`Bus.batch_publisher`): queued in order, then one wake
        of the consumer for all of it."""
        items = self._items
        for msg in msgs:
            if len(items) >= self.cap:
                items.popleft()
                self._on_drop()
            items.append((topic, msg))
        self.poke()

    def __len__(self) -> int:
        return len(self._items)

    def poke(self) -> None:
        """Wake the consumer without a message (e.g. a thread's job ended)."""
        runner = self._runner
        if runner is None:
            self._wake.set()
        elif self._at_once:
            runner.run_inline()
        else:
            runner.schedule()

    async def wait(self) -> None:
        """Until a pair is queued or :meth:`poke` is called since the last wait."""
        await self._wake.wait()
        self._wake.clear()

    async def serve(self, handle: Callable[[], None], at_once: bool = False) -> None:
        """Until cancelled, call ``handle()`` on the loop after each burst of pairs or pokes
        (``handle`` pops them), or with ``at_once`` inside each tap call and poke (never
        nested: what arrives while it runs is handled by the same call, or one more right
        after it); returns never. ``handle`` runs in the context ``serve`` was called in. An
        exception from ``handle`` ends ``serve`` with it, as if ``handle`` had run in the
        awaiting task (the publisher never sees it)."""
        runner = self._runner = _SoonRunner(handle)
        self._at_once = at_once
        try:
            if self._items or self._wake.is_set():  # queued before: handled now, as wait() would
                self._wake.clear()
                runner.run_now()
            await runner.failed
        finally:
            runner.close()
            self._runner = None

    def pop(self) -> tuple[str, Message] | None:
        """The oldest pair, or None when empty."""
        return self._items.popleft() if self._items else None


class _SoonRunner:
    """Calls ``fn`` from the loop, in the context that created the runner (its component is
    charged), once per :meth:`schedule` however often it is asked before it runs. An exception
    from ``fn`` ends :attr:`failed` with it and stops the runner."""

    def __init__(self, fn: Callable[[], object]) -> None:
        self._fn = fn
        self._loop = asyncio.get_running_loop()
        self._context = contextvars.copy_context()
        self._handle: asyncio.Handle | None = None
        self._running = self._again = False  # run_inline's guard against nesting
        self.failed: asyncio.Future[None] = self._loop.create_future()

    def schedule(self) -> None:
        if self._handle is None and not self.failed.done():
            self._handle = self._loop.call_soon(self._run, context=self._context)

    def run_now(self) -> None:
        """Run ``fn`` now, in the caller's context (a scheduled run stays scheduled)."""
        self._call()

    def run_inline(self) -> None:
        """Run ``fn`` now in the runner's context; asked again while it runs (a tap of a
        message ``fn`` itself published), run it once more after it instead of nesting."""
        if self._running:
            self._again = True
            return
        self._running = True
        try:
            while not self.failed.done():
                self._again = False
                self._context.run(self._call)
                if not self._again:
                    break
        finally:
            self._running = False

    def _run(self) -> None:
        self._handle = None
        self._call()

    def _call(self) -> None:
        try:
            self._fn()
        except Exception as exc:  # a bug or a failure of the consumer: its task gets it
            if not self.failed.done():
                self.failed.set_exception(exc)

    def close(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None


class _Topic:
    __slots__ = ("_event", "dropped", "generation", "keepers", "msg_type", "name", "queues",
                 "taps", "value")

    def __init__(self, name: str, msg_type: type[Message]) -> None:
        self.name = name
        self.msg_type = msg_type
        self.value: Message | None = None
        self.generation = 0
        self.dropped = 0
        self.queues: set[Queue[Any]] = set()
        #: (tap, the component that registered it), in registration order
        self.taps: list[tuple[Callable[[str, Message], None], str]] = []
        #: keeping taps (run first, in the publisher's account), in registration order
        self.keepers: list[Callable[[str, Message], None]] = []
        self._event: asyncio.Event | None = None

    async def changed(self) -> None:
        if self._event is None:
            self._event = asyncio.Event()
        await self._event.wait()

    def publish(self, msg: Message) -> None:
        self.value = msg
        self.generation += 1
        for q in self.queues:
            q._put(msg)
        ev = self._event
        if ev is not None:
            self._event = None
            ev.set()


class Bus:
    """The topic registry and its messages.

    Args:
        topics: topic name → message type; everything that may be published or subscribed.
    """

    def __init__(self, topics: Mapping[str, type[Message]]) -> None:
        self._topics = {name: _Topic(name, t) for name, t in topics.items()}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._account: CpuAccount | None = None
        #: Exceptions raised by taps (counted, swallowed: see :meth:`tap`).
        self.tap_errors = 0

    # -- declaration checks --------------------------------------------------------------------
    def topic_type(self, name: str) -> type[Message]:
        """The message type of topic ``name``; raises :class:`TopicError` if undeclared."""
        try:
            return self._topics[name].msg_type
        except KeyError:
            raise TopicError(f"undeclared topic {name!r}") from None

    def check(self, name: str, msg_type: type[Message]) -> None:
        """Raise :class:`TopicError` unless ``name`` is declared with type ``msg_type``."""
        declared = self.topic_type(name)
        if declared is not msg_type:
            raise TopicError(
                f"topic {name!r} carries {declared.__name__}, not {msg_type.__name__}"
            )

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._topics)

    # -- publishing ----------------------------------------------------------------------------
    def bind_loop(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Remember the event loop that owns the bus (needed by :meth:`publish_threadsafe`)."""
        self._loop = loop or asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._account = getattr(self._loop, "cpu_account", None)

    def publish(self, name: str, msg: Message) -> None:
        """Publish ``msg`` on topic ``name`` (on the loop's thread). Never blocks."""
        topic = self._topics.get(name)
        if topic is None:
            raise TopicError(f"undeclared topic {name!r}")
        if type(msg) is not topic.msg_type:
            raise TopicError(
                f"topic {name!r} carries {topic.msg_type.__name__}, not {type(msg).__name__}"
            )
        self._deliver(topic, msg)

    def publisher(self, name: str, msg_type: type[M]) -> Callable[[M], None]:
        """``publish(msg)`` for topic ``name``, whose type ``msg_type`` is checked here, once
        (for a publisher of one topic at a high rate: no look-up and no check per message).

        Raises:
            TopicError: ``name`` is not declared with type ``msg_type``.
        """
        self.check(name, msg_type)
        return functools.partial(self._deliver, self._topics[name])

    def _deliver(self, topic: _Topic, msg: Message) -> None:
        """The publish of a checked message: the topic, the keeping taps, then the others."""
        name = topic.name
        self._keep(topic, msg)
        taps = topic.taps
        if not taps:
            return
        acct = self._account
        if acct is None:
            for tap, _ in taps:
                try:
                    tap(name, msg)
                except Exception:  # a broken recorder must never break the publisher
                    self.tap_errors += 1
            return
        prev = acct.current
        try:
            for tap, owner in taps:
                try:
                    acct.switch(owner)  # (free when the owner is the one running already)
                    tap(name, msg)
                except Exception:
                    self.tap_errors += 1
        finally:
            acct.switch(prev)

    def _keep(self, topic: _Topic, msg: Message) -> None:
        """``msg`` to the topic (its latest value, queues, waiters) and its keeping taps."""
        topic.publish(msg)
        for keep in topic.keepers:
            try:
                keep(topic.name, msg)
            except Exception:  # a broken recorder must never break the publisher
                self.tap_errors += 1

    def batch_publisher(self, name: str, msg_type: type[M]
                        ) -> Callable[[Sequence[M]], None]:
        """``publish_all(msgs)`` for topic ``name`` (checked here, once, as
        :meth:`publisher`): each message goes to the topic and the keeping taps in order,
        then each tap takes them all, in order, before the next tap (one accounting switch a
        tap for the batch, and its code warm for all but the first; a tap with a
        ``take_all(topic, msgs)`` method, :class:`TapEvents`, takes the batch in one call, so its
        consumer handles it as one burst). For a driver that reads
        several samples at once: every consumer sees each topic's messages in the same order
        as from single publishes, but the topic's latest value is the batch's last while the
        taps run, and what the taps publish follows the whole batch."""
        self.check(name, msg_type)
        return functools.partial(self._deliver_all, self._topics[name])

    def _deliver_all(self, topic: _Topic, msgs: Sequence[Message]) -> None:
        if len(msgs) == 1:
            self._deliver(topic, msgs[0])
            return
        name = topic.name
        for msg in msgs:
            self._keep(topic, msg)
        if not topic.taps:
            return
        acct = self._account
        prev = acct.current if acct is not None else OTHER
        try:
            for tap, owner in topic.taps:
                if acct is not None:
                    acct.switch(owner)
                take_all = getattr(tap, "take_all", None)
                if take_all is not None:
                    try:
                        take_all(name, msgs)
                    except Exception:
                        self.tap_errors += 1
                    continue
                for msg in msgs:
                    try:
                        tap(name, msg)
                    except Exception:
                        self.tap_errors += 1
        finally:
            if acct is not None:
                acct.switch(prev)

    def publish_threadsafe(self, name: str, msg: Message) -> None:
        """Publish from another thread: type-checked here, delivered on the loop."""
        self.check(name, type(msg))
        if self._loop is None:
            raise RuntimeError("bus not bound to a loop; call bind_loop() first")
        if threading.get_ident() == self._loop_thread:
            self.publish(name, msg)
        else:
            self._loop.call_soon_threadsafe(self.publish, name, msg)

    def tap(self, fn: Callable[[str, Message], None], topics: Collection[str] | None = None,
            keep: bool = False) -> Callable[[], None]:
        """Call ``fn(topic, msg)`` synchronously for every message on ``topics`` (every topic
        if None: the flight log, telemetry).

        ``fn`` must be fast and should not raise; an exception is counted in
        :attr:`tap_errors` and the message goes on to the other taps and the publisher returns
        normally. Returns a function that removes the tap. The tap's CPU time is charged to
        the component running now (the context's :data:`quadd.cpu.COMPONENT`); a message on
        a topic no tap wants costs no accounting switch. With ``keep`` the tap only keeps the
        message (appends it to a queue; its component does the work later, in its own
        callbacks): such taps run before the others, in the publisher's account, with no
        accounting switch (two clock reads, far more than an append).

        Raises:
            TopicError: a name in ``topics`` is not declared.
        """
        names = tuple(self._topics) if topics is None else tuple(topics)
        for name in names:
            self.topic_type(name)
        entry: Any = fn if keep else (fn, COMPONENT.get() or OTHER)
        lists = [t.keepers if keep else t.taps for t in (self._topics[n] for n in names)]
        for taps in lists:
            taps.append(entry)

        def untap() -> None:
            for taps in lists:
                taps.remove(entry)
        return untap

    # -- subscribing ---------------------------------------------------------------------------
    def latest(self, name: str, msg_type: type[M] | None = None) -> Latest[M]:
        """A latest-value view of topic ``name`` (type-checked if ``msg_type`` is given)."""
        if msg_type is not None:
            self.check(name, msg_type)
        return Latest(self._topic(name))

    def queue(self, name: str, maxsize: int, msg_type: type[M] | None = None) -> Queue[M]:
        """A bounded queue of topic ``name``'s messages from now on."""
        if msg_type is not None:
            self.check(name, msg_type)
        topic = self._topic(name)
        q: Queue[M] = Queue(topic, maxsize)
        topic.queues.add(q)
        return q

    def drops(self) -> dict[str, int]:
        """Topic → messages dropped from full queues since start (only topics with drops)."""
        return {n: t.dropped for n, t in self._topics.items() if t.dropped}

    def _topic(self, name: str) -> _Topic:
        try:
            return self._topics[name]
        except KeyError:
            raise TopicError(f"undeclared topic {name!r}") from None
