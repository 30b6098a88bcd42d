"""The descriptor port (quadd.drivers.fdport) over a real pty and a real TCP socket, and the
one-timer read deadline (quadd.clock.Deadline) it is read with."""

from __future__ import annotations

import asyncio
import contextlib
import os

import pytest

from quadd.clock import Deadline, ManualClock, SimClock
from quadd.drivers import fdport
from quadd.drivers.fdport import FdPort, PortClosed, open_fd_port
from quadd.drivers.transport import Backoff, Link, LinkLost
from quadd.sim.pty import PtyPort

T = 5.0  # every await's timeout [s]


async def test_bytes_both_ways_over_a_pty():
    async with PtyPort() as dev:
        port = await asyncio.wait_for(open_fd_port(dev.path, 115200), T)
        try:
            port.write(b"QT\n")
            assert await asyncio.wait_for(dev.read(), T) == b"QT\n"
            dev.write(b"QT\n00P\n\n")
            got = b""
            while len(got) < 8:
                got += await asyncio.wait_for(port.read(4096), T)
            assert got == b"QT\n00P\n\n"
            dev.write(b"abcdef")
            first = await asyncio.wait_for(port.read(2), T)  # at most n, the rest stays
            rest = b""
            while len(first + rest) < 6:
                rest += await asyncio.wait_for(port.read(4096), T)
            assert (first, first + rest) == (b"ab", b"abcdef")
            await asyncio.wait_for(port.drain(), T)
        finally:
            port.close()


async def test_unplugged_device_ends_the_read_with_an_error():
    async with PtyPort() as dev:
        port = await asyncio.wait_for(open_fd_port(dev.path, 115200), T)
        try:
            dev.write(b"last")
            await asyncio.sleep(0.05)
            dev.unplug()
            data, err = b"", None
            with contextlib.suppress(OSError):
                for _ in range(10):  # the pending bytes first (if the pty kept them), then EIO
                    chunk = await asyncio.wait_for(port.read(4096), T)
                    if not chunk:
                        break
                    data += chunk
            err = port._error
            assert data in (b"", b"last")
            assert err is not None or port.at_eof()
            port.write(b"dropped")  # after a failure: dropped, never raises
        finally:
            port.close()


async def test_socket_url_and_peer_close_is_end_of_stream():
    accepted: asyncio.Future[asyncio.StreamWriter] = asyncio.get_running_loop().create_future()

    async def serve(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        accepted.set_result(w)

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    host, tcp_port = server.sockets[0].getsockname()[:2]
    try:
        port = await asyncio.wait_for(open_fd_port(f"socket://{host}:{tcp_port}", 0), T)
        w = await asyncio.wait_for(accepted, T)
        w.write(b"VV\n")
        assert await asyncio.wait_for(port.read(100), T) == b"VV\n"
        w.close()
        assert await asyncio.wait_for(port.read(100), T) == b""
        assert port.at_eof()
        port.close()
    finally:
        server.close()
        await server.wait_closed()


class _Fd:
    """A pyserial-like device on one end of a socket pair (to fill the kernel's buffer)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.closed = False

    def fileno(self) -> int:
        return self.fd

    def close(self) -> None:
        self.closed = True
        os.close(self.fd)


async def test_writes_the_kernel_refuses_are_queued_drained_and_bounded(monkeypatch):
    import socket

    a, b = socket.socketpair()
    a.setblocking(False)
    b.setblocking(False)
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    monkeypatch.setattr(fdport, "WRITE_LIMIT", 1 << 20)
    port = FdPort(_Fd(os.dup(a.fileno())))
    a.close()
    try:
        blob = bytes(range(256)) * 1024  # 256 KiB: far more than the socket buffer takes
        port.write(blob)
        assert port._out  # the rest waits for the loop's writer
        got = bytearray()

        async def reader() -> None:
            while len(got) < len(blob):
                try:
                    got.extend(b.recv(65536))
                except BlockingIOError:
                    await asyncio.sleep(0.001)

        await asyncio.wait_for(asyncio.gather(port.drain(), reader()), T)
        assert bytes(got) == blob and not port._out
        # a device that takes nothing: past WRITE_LIMIT the port fails, drain reports it
        monkeypatch.setattr(fdport, "WRITE_LIMIT", 4096)
        with contextlib.suppress(PortClosed):
            for _ in range(1000):
                port.write(blob[:4096])
                if port._error is not None:
                    break
        assert isinstance(port._error, PortClosed)
        with pytest.raises(PortClosed):
            await asyncio.wait_for(port.drain(), T)
        with pytest.raises(PortClosed):
            await asyncio.wait_for(port.read(10), T)
    finally:
        port.close()
        b.close()


async def test_close_sends_what_was_written_first():
    import socket

    a, b = socket.socketpair()
    a.setblocking(False)
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    dev = _Fd(os.dup(a.fileno()))
    a.close()
    port = FdPort(dev)
    blob = b"x" * 60_000  # below WRITE_LIMIT, above what the socket buffer takes at once
    port.write(blob)
    assert port._out
    port.close()  # QT on stop: flushed before the device closes
    assert not dev.closed
    got = bytearray()
    b.setblocking(False)
    for _ in range(5000):
        try:
            chunk = b.recv(65536)
        except BlockingIOError:
            await asyncio.sleep(0.001)
            continue
        if not chunk:
            break
        got += chunk
    b.close()
    assert bytes(got) == blob and dev.closed


async def test_close_gives_up_on_a_device_that_takes_nothing(monkeypatch):
    import socket

    monkeypatch.setattr(fdport, "CLOSE_DRAIN_S", 0.05)
    a, b = socket.socketpair()  # b never reads
    a.setblocking(False)
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    dev = _Fd(os.dup(a.fileno()))
    a.close()
    port = FdPort(dev)
    port.write(b"x" * 60_000)
    assert port._out
    port.close()
    assert not dev.closed  # still trying to send it ...
    async with asyncio.timeout(T):
        while not dev.closed:  # ... until CLOSE_DRAIN_S: dropped, the descriptor released
            await asyncio.sleep(0.01)
    assert not port._out and not port._writing
    b.close()


async def test_reader_pauses_at_its_limit(monkeypatch):
    monkeypatch.setattr(fdport, "READ_LIMIT", 1000)
    async with PtyPort() as dev:
        port = await asyncio.wait_for(open_fd_port(dev.path, 115200), T)
        try:
            dev.write(b"y" * 3000)
            for _ in range(200):
                await asyncio.sleep(0.005)
                if not port._reading:
                    break
            assert not port._reading  # paused: the driver has not read
            total = 0
            while total < 3000:
                total += len(await asyncio.wait_for(port.read(4096), T))
            assert total == 3000 and port._reading
        finally:
            port.close()


# -- Deadline: asyncio.timeout's semantics with one timer ------------------------------------
async def test_deadline_times_out_on_clock_time_and_rearms_lazily():
    clock = SimClock(speed=1.0)
    d = Deadline(clock)
    armed = []
    real_call_at = clock.call_at

    def counting_call_at(deadline, cb):
        armed.append(deadline)
        return real_call_at(deadline, cb)

    clock.call_at = counting_call_at  # type: ignore[method-assign]
    q: asyncio.Queue[int] = asyncio.Queue()

    async def feed() -> None:
        for i in range(20):
            await asyncio.sleep(0.005)
            q.put_nowait(i)

    feeder = asyncio.create_task(feed())
    try:
        got = [await d.wait(q.get(), 0.2) for _ in range(20)]
        assert got == list(range(20))
        assert len(armed) <= 3  # not one timer per wait
        t0 = clock.now()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(d.wait(q.get(), 0.1), T)
        assert clock.now() - t0 >= 0.1 - 1e-3
    finally:
        d.close()
        await feeder


async def test_deadline_outside_cancellation_is_not_a_timeout():
    d = Deadline(SimClock())
    ev = asyncio.Event()
    task = asyncio.create_task(d.wait(ev.wait(), 10.0))
    await asyncio.sleep(0.01)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(task, T)
    d.close()


async def test_deadline_on_a_manual_clock():
    clock = ManualClock()
    d = Deadline(clock)
    ev = asyncio.Event()
    task = asyncio.create_task(d.wait(ev.wait(), 1.0))
    await asyncio.sleep(0)
    clock.advance(0.5)
    await asyncio.sleep(0)
    assert not task.done()
    clock.advance(0.6)
    with pytest.raises(TimeoutError):
        await asyncio.wait_for(task, T)
    assert asyncio.current_task().cancelling() == 0  # type: ignore[union-attr]
    d.close()


async def test_link_read_timeout_and_data_over_a_pty():
    async with PtyPort() as dev:
        port = await asyncio.wait_for(open_fd_port(dev.path, 115200), T)
        link = Link(port, dev.path, SimClock(), Backoff(0.1, 1.0))
        try:
            dev.write(b"1")
            assert await asyncio.wait_for(link.read(1.0), T) == b"1"
            with pytest.raises(LinkLost, match="no data"):
                await asyncio.wait_for(link.read(0.05), T)
            dev.write(b"2")  # the port still works after a timeout
            assert await asyncio.wait_for(link.read(1.0), T) == b"2"
        finally:
            link.deadline.close()
            port.close()


class _Chunks:
    """A port without ``attach``: :meth:`Link.stream` falls back to reads."""

    def __init__(self) -> None:
        self.q: asyncio.Queue[bytes] = asyncio.Queue()

    async def read(self, n: int) -> bytes:
        return await self.q.get()

    def at_eof(self) -> bool:
        return False


@pytest.mark.parametrize("direct", [True, False])
async def test_link_stream_stops_raises_and_times_out(direct):
    async with PtyPort() as dev:
        fd_port = await asyncio.wait_for(open_fd_port(dev.path, 115200), T)
        chunks = _Chunks()
        port = fd_port if direct else chunks
        clock = SimClock()
        link = Link(port, dev.path, clock, Backoff(0.1, 1.0))  # type: ignore[arg-type]

        def send(data: bytes) -> None:
            if direct:
                dev.write(data)
            else:
                chunks.q.put_nowait(data)

        try:
            seen: list[bytes] = []
            last = [clock.now()]

            def consume(data: bytes) -> bool:
                seen.append(data)
                last[0] = clock.now()
                if b"!" in data:
                    raise ValueError("bad byte")
                return b"." in data

            send(b"ab")
            task = asyncio.create_task(link.stream(consume, 1.0, lambda: last[0], "sample"))
            await asyncio.sleep(0.05)
            send(b"c.")
            await asyncio.wait_for(task, T)  # consume said stop
            assert b"".join(seen) == b"abc."
            send(b"x!")
            with pytest.raises(ValueError, match="bad byte"):
                await asyncio.wait_for(link.stream(consume, 1.0, lambda: last[0], "sample"), T)
            t0 = clock.now()
            with pytest.raises(LinkLost, match=r"no sample for 0\.1 s"):
                await asyncio.wait_for(link.stream(lambda d: False, 0.1, lambda: t0, "sample"), T)
            assert clock.now() - t0 >= 0.1 - 1e-3
            assert not fd_port._consumer  # detached: reads work again
            send(b"z")
            assert await asyncio.wait_for(link.read(1.0), T) == b"z"
        finally:
            link.deadline.close()
            fd_port.close()


def test_parser_counts_count_what_each_counter_grew_by():
    from types import SimpleNamespace

    import structlog

    from quadd.bus import Bus
    from quadd.component import Context
    from quadd.drivers.transport import ParserCounts
    from quadd.topics import TOPICS

    ctx = Context(name="dev", bus=Bus(TOPICS), clock=SimClock(), log=structlog.get_logger())
    counts = ParserCounts(ctx, ("checksum_errors", "resyncs"))
    parser = SimpleNamespace(frames=0, checksum_errors=0, resyncs=0)
    counts.update(parser)
    assert ctx.counters == {}
    parser.frames, parser.resyncs = 5, 1
    counts.update(parser)
    parser.frames, parser.checksum_errors = 7, 2
    counts.update(parser)
    assert ctx.counters == {"frames": 7, "resyncs": 1, "checksum_errors": 2}
    with pytest.raises(ValueError, match="two or more"):
        ParserCounts(ctx, ("resyncs",))
