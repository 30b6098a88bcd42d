"""A pseudo-terminal that behaves like a USB serial device, for the emulators.

The host (the driver) opens a stable *link path* — a symlink to the pty's slave, like udev's
``/dev/serial/by-id/…`` — so that :meth:`PtyPort.unplug` and :meth:`PtyPort.replug` can make the
device vanish and come back under the same name, as a USB adapter does. The emulator keeps one
slave descriptor open for the port's lifetime, so the host closing its side never makes the
master raise ``EIO`` (see STYLE's notes on pseudo-terminals).

The port counts bytes (``bytes_read`` from the host, ``bytes_written`` handed to the kernel for
the host, over every plug of the port): the lock-step barrier (:mod:`quadd.sim.lockstep`)
announces and awaits these totals.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import tempfile
import tty
from pathlib import Path

#: Bytes we hold for a host that does not read; a real device's FIFO is far smaller, and past
#: this the oldest output is lost exactly as on a UART whose host stopped reading.
WRITE_BUFFER_CAP = 256 * 1024
#: Bytes from the host kept waiting for the lock-step barrier's release (a step's commands are
#: tens of bytes; past this the barrier is broken and the oldest are dropped and counted).
INBOX_CAP = 256 * 1024


class PtyPort:
    """The device side of an emulated serial port.

    Args:
        link_path: where the stable symlink lives; default a fresh temporary directory.
        name: file name of the symlink in that directory (e.g. ``laser``).
    """

    def __init__(self, link_path: str | os.PathLike[str] | None = None, name: str = "tty") -> None:
        if link_path is None:
            self._tmpdir: str | None = tempfile.mkdtemp(prefix="quadd-pty-")
            link_path = Path(self._tmpdir) / name
        else:
            self._tmpdir = None
        self.path = str(link_path)
        self._master: int | None = None
        self._slave: int | None = None
        self._out = bytearray()
        self._readable: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.overflow_bytes = 0
        self.bytes_read = 0
        self.bytes_arrived = 0  # from the host into the port (≥ bytes_read when gated)
        self.bytes_written = 0
        self._drained: asyncio.Event | None = None
        self._read_more: asyncio.Event | None = None
        self._released: int | None = None  # lock-step: read() hands out bytes up to this
        self._inbox = bytearray()  # lock-step: arrived, not yet released

    # -- life cycle ----------------------------------------------------------------------------
    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def slave_name(self) -> str:
        """The ``/dev/pts/N`` the link points at now."""
        assert self._slave is not None
        return os.ttyname(self._slave)

    def open(self) -> str:
        """Create the pty and the link; returns the link path the host should open."""
        if self._master is not None:
            return self.path
        master, slave = os.openpty()
        tty.setraw(slave)  # before anything is written: no echo, no CR→LF translation
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = f"{self.path}.new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)  # atomic: the host never sees a half-made link
        self._loop = asyncio.get_running_loop()
        self._readable = asyncio.Event()
        self._loop.add_reader(master, self._readable.set)
        return self.path

    def unplug(self) -> None:
        """The device disappears: link removed, pty closed (the host's reads fail)."""
        if self._master is None:
            return
        assert self._loop is not None
        self._loop.remove_reader(self._master)
        with contextlib.suppress(OSError):
            self._loop.remove_writer(self._master)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)  # type: ignore[arg-type]
        self._master = self._slave = None
        self._out.clear()
        if self._drained is not None:
            self._drained.set()
        if self._readable is not None:
            self._readable.set()  # wake a reader so it sees the unplug

    def replug(self) -> str:
        """The device comes back under the same link path (a new pty behind it)."""
        self.unplug()
        return self.open()

    def close(self) -> None:
        """Unplug and remove the temporary directory (if we made it)."""
        self.unplug()
        if self._tmpdir is not None:
            with contextlib.suppress(OSError):
                os.rmdir(self._tmpdir)
            self._tmpdir = None

    # -- I/O -----------------------------------------------------------------------------------
    def gate(self) -> None:
        """Lock-step: from now on :meth:`read` hands out only bytes :meth:`release` allowed
        (what arrives meanwhile waits in the port), so the emulator acts on each step's bytes
        at one clock time and in one piece, however the host's writes were split; and what
        the emulator writes goes to the host at :meth:`drain`."""
        if self._released is None:
            self._released = self.bytes_read

    def release(self, total: int) -> None:
        """Let :meth:`read` hand out bytes up to ``total`` read in all (cumulative)."""
        if self._released is not None and total > self._released:
            self._released = total
            if self._readable is not None:
                self._readable.set()

    def _os_read(self) -> bytes | None:
        try:
            return os.read(self._master, 4096)  # type: ignore[arg-type]
        except BlockingIOError:
            return None
        except OSError as exc:
            if exc.errno == errno.EIO:
                return None
            raise

    def _handed(self, data: bytes) -> bytes:
        self.bytes_read += len(data)
        if self._released is None:
            self.bytes_arrived = self.bytes_read
        if self._read_more is not None:
            self._read_more.set()
        return data

    async def read(self) -> bytes:
        """Bytes the host wrote; b"" if the port is unplugged."""
        while True:
            if self._master is None:
                return b""
            data = self._os_read()
            if self._released is None:
                if data:
                    return self._handed(data)
            else:
                if data:
                    self._inbox += data
                    self.bytes_arrived += len(data)
                    if self._read_more is not None:
                        self._read_more.set()
                    if len(self._inbox) > INBOX_CAP:
                        cut = len(self._inbox) - INBOX_CAP
                        del self._inbox[:cut]
                        self.overflow_bytes += cut
                n = min(len(self._inbox), self._released - self.bytes_read)
                if n > 0:
                    out = bytes(self._inbox[:n])
                    del self._inbox[:n]
                    return self._handed(out)
                if data:
                    continue  # there may be more in the pty
            assert self._readable is not None
            self._readable.clear()
            await self._readable.wait()

    def write(self, data: bytes) -> None:
        """Send ``data`` to the host without blocking; dropped when unplugged."""
        if self._master is None or not data:
            return
        self._out += data
        if len(self._out) > WRITE_BUFFER_CAP:
            cut = len(self._out) - WRITE_BUFFER_CAP
            del self._out[:cut]
            self.overflow_bytes += cut
        if self._released is None:
            self._flush()
        # lock-step: held until drain() at the step's end — the host reads it only then, and
        # one write per step wakes it once

    def _flush(self) -> None:
        if self._master is None:
            return
        try:
            n = os.write(self._master, self._out)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            n = 0
        del self._out[:n]
        self.bytes_written += n
        assert self._loop is not None
        if self._out:
            self._loop.add_writer(self._master, self._flush)
        else:
            with contextlib.suppress(OSError, ValueError):
                self._loop.remove_writer(self._master)
            if self._drained is not None:
                self._drained.set()

    async def wait_arrived(self, total: int) -> None:
        """Until ``total`` bytes from the host have arrived (handed out or held)."""
        while self.bytes_arrived < total:
            self._read_more = asyncio.Event()
            await self._read_more.wait()

    async def wait_read(self, total: int) -> None:
        """Until the emulator has read ``total`` bytes from the host (over every plug)."""
        while self.bytes_read < total:
            self._read_more = asyncio.Event()
            await self._read_more.wait()

    async def drain(self) -> None:
        """Until every byte written so far is in the kernel (or the port is unplugged)."""
        if self._out and self._master is not None:
            self._flush()
        while self._out and self._master is not None:
            self._drained = asyncio.Event()
            await self._drained.wait()

    async def __aenter__(self) -> PtyPort:
        self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()
