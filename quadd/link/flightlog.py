"""The flight log: every bus message's record appended to a file, and its reader.

A flight log file (version 2, :mod:`quadd.link.logread`; layout in ``docs/telemetry.md``) is an
8-byte magic, then the telemetry records (:mod:`quadd.link.codec`) each in a frame of sync
marker, length and CRC-32, so a reader verifies every record and resynchronises at the next
good one after damage. The first record of every file is the effective configuration (topic
``_config``, its table in ``fields``). The writer taps every topic at full rate with a
keeping tap (:meth:`quadd.bus.Bus.tap`: it only appends the message to a list); every
``log.flush_interval_s`` (≤ 0.5 s, so a SIGKILL loses at most that much) it encodes and frames
the messages kept since the last flush, on the loop in slices of :data:`ENCODE_SLICE` records,
and writes them from a worker thread; it starts a new file past ``log.rotate_mb``:
``NAME.qlog``, then ``NAME.1.qlog``, ``NAME.2.qlog`` …, each self-contained. The readers read
version 1 (unframed records) too.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import datetime
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from quadd.component import Context
from quadd.config.link import LogConfig
from quadd.link.codec import CONFIG_TOPIC, CodecError, decode_record, encode, encode_config
from quadd.link.logread import MAGIC, ReadStats, Record, frame, frame_into, read_records
from quadd.msg.base import Message

__all__ = ["MAGIC", "SUFFIX", "FlightLogError", "FlightLogWriter", "ReadStats", "Record",
           "fresh_path", "log_parts", "part_path", "read_config", "read_messages",
           "read_records"]

SUFFIX = ".qlog"
#: Messages kept for the next flush at most, by count and by their records' size (each topic's
#: last record size, :data:`FIRST_RECORD_GUESS` before its first): a stalled SD card must not
#: grow the daemon without bound. Past either, new messages are dropped and counted.
MAX_PENDING = 1 << 15
MAX_PENDING_BYTES = 16 << 20
#: [B] the size assumed for a topic's record until one has been encoded.
FIRST_RECORD_GUESS = 1024
#: Records encoded per loop callback at a flush (a fraction of a flush period's records), so a
#: flush never holds the loop for long.
ENCODE_SLICE = 32


class FlightLogError(ValueError):
    """A file that is not a flight log (no configuration record first)."""


# -- reading --------------------------------------------------------------------------------------
def read_messages(path: str | os.PathLike[str],
                  stats: ReadStats | None = None) -> Iterator[tuple[str, Message]]:
    """The (topic, message) pairs of the flight log at ``path``, in file order.

    The configuration record is skipped; a record that does not validate against its topic's
    message type is counted in ``stats.bad_records`` and skipped.
    """
    stats = stats if stats is not None else ReadStats()
    for rec in read_records(path, stats):
        if rec.topic == CONFIG_TOPIC:
            continue
        try:
            yield decode_record({"v": 1, "topic": rec.topic, "stamp": rec.stamp, "seq": rec.seq,
                                 "fields": rec.fields})
        except CodecError:
            stats.records -= 1
            stats.bad_records += 1


def read_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The effective configuration table stored as the log's first record.

    Raises:
        FlightLogError: the first record is not a configuration record.
    """
    for rec in read_records(path):
        if rec.topic != CONFIG_TOPIC:
            break
        return rec.fields
    raise FlightLogError(f"{path}: does not start with a configuration record")


def part_path(path: str | os.PathLike[str], part: int) -> Path:
    """File ``part`` (0-based) of a rotated log whose first file is ``path``."""
    p = Path(path)
    if part == 0:
        return p
    stem = p.name[: -len(SUFFIX)] if p.name.endswith(SUFFIX) else p.name
    return p.with_name(f"{stem}.{part}{SUFFIX}")


def fresh_path(path: str | os.PathLike[str]) -> Path:
    """``path`` if no part of a log by that name exists, else the first free ``NAME-k.qlog``
    (k = 1, 2, …): a new flight never appends to an old flight's log (a re-used ``--out`` or
    ``--flight-log``, a restart within the second that names the file)."""
    p = Path(path)
    stem = p.name[: -len(SUFFIX)] if p.name.endswith(SUFFIX) else p.name
    k = 0
    while log_parts(p):
        k += 1
        p = p.with_name(f"{stem}-{k}{SUFFIX}")
    return p


def log_parts(path: str | os.PathLike[str]) -> list[Path]:
    """The existing files of the rotated log whose first file is ``path``, in order."""
    parts: list[Path] = []
    while part_path(path, len(parts)).exists():
        parts.append(part_path(path, len(parts)))
    return parts


# -- writing --------------------------------------------------------------------------------------
class FlightLogWriter:
    """Component ``flightlog``: appends every bus message to the flight log.

    Args:
        cfg: the ``[log]`` section (flush period, rotation size, directory).
        path: the first file's path; None → ``cfg.flight_log_dir/flight-<UTC time>.qlog``.
            If a log by that name exists, ``NAME-1.qlog`` (…) is written instead: never
            appended to, never overwritten (``self.path`` is the file written).
        config_table: the effective configuration (``quadd.config.as_table``), first record.

    Counters: ``records``, ``bytes``, ``dropped`` (buffer full), ``encode_errors``,
    ``write_errors``, ``files``.

    Raises:
        ValueError: neither ``path`` nor ``cfg.flight_log_dir`` given.
    """

    name = "flightlog"
    critical = False
    required = False
    stage = "main"

    def __init__(self, cfg: LogConfig, path: str | None, config_table: dict[str, Any]) -> None:
        if not path:
            if not cfg.flight_log_dir:
                raise ValueError("flight log needs a path or log.flight_log_dir")
            # The wall-clock time only names the file, so logs sort by flight; no stamp uses it.
            t = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
            path = os.path.join(cfg.flight_log_dir, f"flight-{t}{SUFFIX}")
        self.requested_path = Path(path)
        self.path = fresh_path(path)  # what is written (another name if that log exists)
        self.cfg = cfg
        self.config_table = config_table
        self.files: list[Path] = []
        self._pending: list[tuple[str, Message]] = []  # kept by the tap, not yet encoded
        self._pending_bytes = 0  # their records' size, estimated by topic
        self._sizes: dict[str, int] = {}  # topic → its last record's size [B]
        self._file: Any = None
        self._inflight: bytes | None = None
        self._ctx: Context | None = None

    def _tap(self, topic: str, msg: Message) -> None:
        """The keeping tap (in the publisher's account: an append, no accounting switch)."""
        pending = self._pending
        size = self._sizes.get(topic, FIRST_RECORD_GUESS)
        if len(pending) < MAX_PENDING and self._pending_bytes + size <= MAX_PENDING_BYTES:
            pending.append((topic, msg))
            self._pending_bytes += size
        else:
            self._ctx.count("dropped")  # type: ignore[union-attr]

    async def _encode_pending(self) -> bytes:
        """The frames of the messages kept so far, encoded on the loop in slices (messages
        published meanwhile wait for the next flush). The messages stay kept until all are
        encoded: a stop in between encodes them at the stop (:meth:`_encode_rest`)."""
        pending = self._pending
        n = len(pending)
        out = bytearray()
        errors = 0
        for i in range(0, n, ENCODE_SLICE):
            if i:
                await asyncio.sleep(0)  # let the loop run between slices
            errors += _frame_into(out, pending[i:min(i + ENCODE_SLICE, n)], self._sizes)
        del pending[:n]
        sizes = self._sizes  # what was kept meanwhile
        self._pending_bytes = sum(sizes.get(t, FIRST_RECORD_GUESS) for t, _ in pending)
        self._count(n, errors)
        return bytes(out)

    def _count(self, n: int, errors: int) -> None:
        ctx = self._ctx
        assert ctx is not None
        if errors:
            ctx.count("encode_errors", errors)
        ctx.count("records", n - errors)

    async def run(self, ctx: Context) -> None:
        self._ctx = ctx
        loop = asyncio.get_running_loop()
        # One thread of our own: a slow disk stalls it, never the event loop or other executors.
        # The thread alone touches the file (self._file), in submission order.
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="flightlog")
        # first, so that nothing published from now is missed
        untap = ctx.bus.tap(self._tap, keep=True)
        try:
            await loop.run_in_executor(pool, self._open, ctx.clock.now())
            ctx.count("files")
            ctx.log.info("flightlog.open", path=str(self.files[-1]))
            if self.path != self.requested_path:
                ctx.log.warning(
                    "flightlog.exists", requested=str(self.requested_path), path=str(self.path))
            ctx.ready()
            # flushes at fixed deadlines, so that encoding and writing a batch do not stretch
            # the period (a crash loses at most one period and the write in flight); after an
            # overrun the next flush is at once
            due = ctx.clock.now()
            while True:
                due = max(due + self.cfg.flush_interval_s, ctx.clock.now())
                await ctx.clock.sleep_until(due)
                data = await self._encode_pending()
                if data:
                    # kept until the worker wrote it: a cancel may drop the job before it ran
                    self._inflight = data
                    rotated = await loop.run_in_executor(pool, self._flush, self._inflight,
                                                         ctx.clock.now())
                    ctx.count("bytes", len(data))
                    if rotated:
                        ctx.count("files")
                        ctx.log.info("flightlog.rotate",
                                     path=str(self.files[-1]))
        finally:
            untap()
            # Stop time: let a flush in flight finish, then write what is left, here.
            pool.shutdown(wait=True)
            rest = (self._inflight or b"") + self._encode_rest()
            with contextlib.suppress(OSError, ValueError):
                self._flush(rest, None)
            if self._file is not None:
                with contextlib.suppress(OSError):
                    self._file.close()
                self._file = None

    def _encode_rest(self) -> bytes:
        """At the stop: the frames of every message still kept, at once (no awaiting)."""
        batch, self._pending, self._pending_bytes = self._pending, [], 0
        out = bytearray()
        self._count(len(batch), _frame_into(out, batch, self._sizes))
        return bytes(out)

    def _open(self, stamp: float) -> None:
        """Open the next part and write its configuration record (worker thread)."""
        p = part_path(self.path, len(self.files))
        p.parent.mkdir(parents=True, exist_ok=True)
        f = open(p, "ab")  # noqa: SIM115 - kept open for the flight, closed in run()
        f.write(MAGIC + frame(encode_config(self.config_table, stamp)))
        f.flush()
        self.files.append(p)
        self._file = f

    def _flush(self, data: bytes, stamp: float | None) -> bool:
        """Append ``data`` and flush it to the OS (a SIGKILL then loses nothing written); past
        the rotation size start the next part unless ``stamp`` is None. Worker thread.

        Returns True if a new part was started.
        """
        f = self._file
        if f is None:
            return False
        try:
            if data:
                f.write(data)
                f.flush()
            self._inflight = None
            if stamp is None or f.tell() < self.cfg.rotate_mb * 1e6:
                return False
            f.close()
            self._file = None
            self._open(stamp)
        except OSError:
            if self._ctx is not None:
                self._ctx.count("write_errors")
            raise
        return True


def _frame_into(out: bytearray, batch: list[tuple[str, Message]],
                sizes: dict[str, int]) -> int:
    """Append the frames of ``batch`` to ``out``, noting each topic's last frame size in
    ``sizes`` [B]; returns how many failed to encode.

    A message that cannot be encoded costs only its own record, whatever it raises (a
    ``CodecError`` for a schema mismatch; msgpack's ``OverflowError`` or ``TypeError``, or a
    ``ValueError`` from a field's conversion, for a value it cannot pack)."""
    errors = 0
    for topic, msg in batch:
        try:
            record = encode(topic, msg)
        except Exception:  # one bad message must not cost the batch
            errors += 1
            continue
        sizes[topic] = frame_into(out, record)
    return errors
