"""A device port read and written by the event loop on the device's file descriptor.

:class:`FdPort` is the vehicle's :class:`~quadd.component.Port`: pyserial opens and configures
the device (a serial line, a pty, ``socket://`` for the Ethernet Hokuyo: its ``fileno()`` is
non-blocking in every case), and the port then does its own I/O on that descriptor:

* reading: one loop reader for the port's whole life; each ready event is one ``os.read`` into
  the port's buffer and, when a driver is waiting, one wake-up of that driver — or, while a
  *consumer* is attached (:meth:`FdPort.attach`, a driver's streaming phase), a direct call of
  the consumer with the bytes: no buffer, no task to wake, one loop callback per event;
* reading on a schedule: :meth:`FdPort.poll` reads what the descriptor holds now, as a ready
  event would (the driver calls it at each control tick, :class:`~quadd.clock.TickHooks`), and
  :meth:`FdPort.set_wake_bytes` makes a terminal ready only once that many bytes wait (the
  line's ``VMIN``, ``VTIME`` 0: the kernel's poll then reports input only from ``VMIN``
  bytes on, while a non-blocking read still returns whatever is there). A port read at the
  ticks thus wakes the loop by itself only when more than a tick's bytes wait, and the IMU's
  samples wake it once per two, at the second's true arrival. A hang-up or error is still
  reported at once;
* writing: straight to the descriptor with ``os.write`` when nothing is queued (a device line
  almost always takes a command whole); only what the kernel did not take is queued, and only
  then is a loop writer added, until the queue is empty.

This is what ``serial_asyncio`` plus asyncio streams do, without the per-event machinery: no
``select`` inside ``Serial.read`` on every ready event, no epoll writer added and removed around
every write, no stream reader between the bytes and the driver.

Errors: a read or write ``OSError`` (``EIO`` when a pty's other side closed, ``ECONNRESET``)
ends the stream; the driver's next read raises it. End of file (a socket closed, a hung-up
line) makes reads return ``b""`` once the buffer is empty. Both buffers are bounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import functools
import os
import termios
from collections.abc import Callable
from typing import Any

import serial

#: Bytes one ready event reads at most (a few UTM-30LX scans; a pty hands over ≤ 4 KiB).
READ_SIZE = 65536
#: Unread bytes above which the port stops reading until the driver catches up (asyncio
#: streams' default limit, twice): a stalled driver costs memory bounded by this.
READ_LIMIT = 2 * 2**16
#: Largest wake threshold a terminal takes (``VMIN`` is one byte).
MAX_WAKE_BYTES = 255
#: With ``VMIN`` above this, Linux (6.x: the tty layer copies through a 64-byte buffer) hands
#: a read at most this many bytes however many wait; such a port reads on until a shorter read.
TTY_READ_CHUNK = 64
#: Unsent bytes above which the device counts as gone: at 57600 bit/s this is over 10 s of
#: traffic the device did not take, and a command that old must never reach a flight controller.
WRITE_LIMIT = 2**16
#: [s] A port closed with bytes the device has not taken yet waits this long for it to take
#: them, then drops them and closes: a device that stopped reading must not keep the descriptor
#: (one more on every reconnect) nor get stale frames later.
CLOSE_DRAIN_S = 1.0


def check_wake_bytes(n: int) -> None:
    """Raise ValueError unless ``n`` is a wake threshold a terminal takes (1 …
    :data:`MAX_WAKE_BYTES`, its ``VMIN``)."""
    if not 1 <= n <= MAX_WAKE_BYTES:
        raise ValueError(f"wake_bytes must be 1 … {MAX_WAKE_BYTES}, got {n}")


class PortClosed(ConnectionError):
    """The port was closed, or a write found it full (:data:`WRITE_LIMIT`)."""


class FdPort:
    """A :class:`~quadd.component.Port` on the non-blocking descriptor of ``device`` (see the
    module docstring). One reader at a time; every method runs on the loop's thread.

    Args:
        device: an open pyserial port (``serial.Serial`` or a URL handler) with ``fileno()``;
            the port owns it and closes it.
    """

    def __init__(self, device: Any, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._device = device
        self._fd: int = device.fileno()
        self._loop = loop or asyncio.get_running_loop()
        self._in = bytearray()
        self._out = bytearray()
        self._waiter: asyncio.Future[None] | None = None
        self._drained: asyncio.Future[None] | None = None
        self._error: BaseException | None = None
        self._eof = False
        self._closing = False
        self._reading = False
        self._writing = False
        self._consumer: Callable[[bytes], None] | None = None
        self._wake_bytes = 1
        self._on_end: Callable[[BaseException | None], None] | None = None
        # a terminal waits for one byte (pyserial's timeout=0 leaves VMIN 0, where a read of
        # an empty line returns b"" like a hang-up: a poll could not tell them apart)
        self.set_wake_bytes(1)
        self._resume_reading()

    def attach(self, consumer: Callable[[bytes], None],
               on_end: Callable[[BaseException | None], None]) -> None:
        """From now on hand every chunk read to ``consumer(data)`` on the loop (what is
        buffered first, at once) instead of to :meth:`read`; at the end of the stream call
        ``on_end(None)``, on a failure ``on_end(exc)`` (at once if the port has ended).
        ``consumer`` must not raise. :meth:`detach` goes back to reads."""
        if self._waiter is not None:
            raise RuntimeError("FdPort.attach: a reader is waiting")
        self._consumer, self._on_end = consumer, on_end
        if self._in:
            data = bytes(self._in)
            self._in.clear()
            if not self._reading and not self._eof and self._error is None:
                self._resume_reading()
            consumer(data)
        if self._consumer is consumer and (self._eof or self._error is not None):
            self._ended()

    def detach(self) -> None:
        """Stop handing bytes to the consumer; they are buffered for :meth:`read` again."""
        self._consumer = self._on_end = None

    def poll(self) -> None:
        """Read what the descriptor holds now, without waiting, exactly as a ready event
        does (to the consumer, or into the buffer); nothing when the port is not reading."""
        if self._reading:
            self._on_readable()

    def set_wake_bytes(self, n: int) -> bool:
        """Let the loop see the port ready only once ``n`` bytes (1 … :data:`MAX_WAKE_BYTES`)
        wait: the terminal's ``VMIN`` with ``VTIME`` 0 (1 is a plain serial line's setting).
        Reads are unchanged (non-blocking: they return what is there). Returns False, and
        changes nothing, on a descriptor that is no terminal (a socket) or that failed.

        Raises:
            ValueError: ``n`` out of range.
        """
        check_wake_bytes(n)
        if self._fd < 0 or not os.isatty(self._fd):
            return False
        try:
            attrs = termios.tcgetattr(self._fd)
            cc = attrs[6]
            if cc[termios.VMIN] != n or cc[termios.VTIME] != 0:
                cc[termios.VMIN], cc[termios.VTIME] = n, 0
                termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        except (termios.error, OSError):  # the line went away: the next read reports it
            return False
        self._wake_bytes = n
        return True

    # -- the Port protocol ---------------------------------------------------------------------
    async def read(self, n: int) -> bytes:
        """Up to ``n`` bytes as soon as some are there; ``b""`` at the end of the stream.

        Raises:
            OSError: the descriptor failed (the pending bytes were read first).
            RuntimeError: another read is waiting.
        """
        if not self._in and not self._eof and self._error is None:
            if self._waiter is not None:
                raise RuntimeError("FdPort.read: another reader is waiting")
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        buf = self._in
        if buf:
            if n >= len(buf):
                data = bytes(buf)
                buf.clear()
            else:
                data = bytes(buf[:n])
                del buf[:n]
            if not self._reading and not self._eof and self._error is None:
                self._resume_reading()
            return data
        if self._error is not None:
            raise self._error
        return b""

    def write(self, data: bytes) -> None:
        """Send ``data``: at once as far as the descriptor takes it, the rest from the loop.

        Writes after close, or after the port failed, are dropped (the next read reports the
        failure).
        """
        if self._closing or self._error is not None or not data:
            return
        if self._out:
            self._out += data
        else:
            try:
                sent = os.write(self._fd, data)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._fail(exc)
                return
            if sent == len(data):
                return
            self._out += memoryview(data)[sent:]
            self._writing = True
            self._loop.add_writer(self._fd, self._on_writable)
        if len(self._out) > WRITE_LIMIT:
            self._fail(PortClosed(f"{len(self._out)} bytes the device did not take"))

    async def drain(self) -> None:
        """Until every written byte was handed to the operating system.

        Raises:
            OSError: the port failed before that.
        """
        if self._out and self._error is None:
            if self._drained is None:
                self._drained = self._loop.create_future()
            await asyncio.shield(self._drained)
        if self._error is not None:
            raise self._error

    def at_eof(self) -> bool:
        return self._eof and not self._in

    def close(self) -> None:
        """Stop reading and close the device once what was written has been sent, at most
        :data:`CLOSE_DRAIN_S` later (or at once if the port failed)."""
        if self._closing:
            return
        self._closing = True
        self._pause_reading()
        self._eof = True
        self._wake()
        self._ended()
        if not self._out or self._error is not None:
            self._close_device()
        else:
            self._loop.call_later(CLOSE_DRAIN_S, self._give_up_output)

    def _give_up_output(self) -> None:
        if self._fd >= 0 and self._out:
            self._fail(PortClosed(f"closed with {len(self._out)} bytes the device did not take"))

    # -- the loop's side -----------------------------------------------------------------------
    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._fail(exc)
            return
        if self._wake_bytes > TTY_READ_CHUNK and len(data) >= TTY_READ_CHUNK:
            data = self._read_on(data)
        if data:
            consumer = self._consumer
            if consumer is not None:
                consumer(data)
                return
            self._in += data
            if len(self._in) > READ_LIMIT:
                self._pause_reading()
        else:  # ready but nothing: the other side hung up
            self._eof = True
            self._pause_reading()
            self._ended()
        self._wake()

    def _read_on(self, first: bytes) -> bytes:
        """``first`` and what further reads find, until one is shorter than
        :data:`TTY_READ_CHUNK` (a failure or end of file is left for the next ready event,
        which reports it)."""
        parts = [first]
        while True:
            try:
                more = os.read(self._fd, READ_SIZE)
            except OSError:
                break
            if more:
                parts.append(more)
            if len(more) < TTY_READ_CHUNK:
                break
        return b"".join(parts)

    def _ended(self) -> None:
        on_end = self._on_end
        if on_end is not None:
            self.detach()
            on_end(self._error)

    def _on_writable(self) -> None:
        try:
            sent = os.write(self._fd, self._out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._fail(exc)
            return
        del self._out[:sent]
        if self._out:
            return
        self._stop_writing()
        d, self._drained = self._drained, None
        if d is not None and not d.done():
            d.set_result(None)
        if self._closing:
            self._close_device()

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def _fail(self, exc: BaseException) -> None:
        if self._error is None:
            self._error = exc
        self._pause_reading()
        self._stop_writing()
        self._out.clear()
        self._wake()
        self._ended()
        d, self._drained = self._drained, None
        if d is not None and not d.done():
            d.set_result(None)  # drain() raises self._error
        if self._closing:
            self._close_device()

    def _resume_reading(self) -> None:
        if not self._reading:
            self._reading = True
            self._loop.add_reader(self._fd, self._on_readable)

    def _pause_reading(self) -> None:
        if self._reading:
            self._reading = False
            self._loop.remove_reader(self._fd)

    def _stop_writing(self) -> None:
        if self._writing:
            self._writing = False
            self._loop.remove_writer(self._fd)

    def _close_device(self) -> None:
        self._stop_writing()
        if self._fd >= 0:
            self._fd = -1
            # already gone: nothing left to release
            with contextlib.suppress(OSError, serial.SerialException):
                self._device.close()


async def open_fd_port(url: str, baudrate: int) -> FdPort:
    """Open a pyserial URL (device, pty path, ``socket://host:port``) as an :class:`FdPort`.

    The open runs on a thread: for ``socket://`` pyserial connects with a blocking
    ``create_connection`` (up to its 5 s timeout for an unreachable Ethernet Hokuyo), which on
    the loop would stall the control loop for that long on every reconnect attempt.

    Raises:
        serial.SerialException, OSError: the device cannot be opened, or has no descriptor.
    """
    loop = asyncio.get_running_loop()
    device = await loop.run_in_executor(
        None, functools.partial(serial.serial_for_url, url, baudrate=baudrate, timeout=0))
    try:
        fd = device.fileno()
    except (AttributeError, NotImplementedError, ValueError, OSError) as exc:
        device.close()
        raise OSError(errno.EBADF, f"{url}: the port has no file descriptor ({exc})") from None
    os.set_blocking(fd, False)
    return FdPort(device, loop)
