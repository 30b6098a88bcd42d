"""The flight log: every bus message's record appended to a file (issue 4.4), and its reader.

A flight log file is the telemetry records (:mod:`quadd.link.codec`) back to back, with no
other framing: a plain ``msgpack.Unpacker`` reads it. The first record of every file is the
effective configuration (topic ``_config``, its table in ``fields``). The writer taps every
topic at full rate, buffers in memory and writes the buffer from a worker thread at least every
``log.flush_interval_s`` (so a SIGKILL loses at most that much), and starts a new file past
``log.rotate_mb``: ``NAME.qlog``, then ``NAME.1.qlog``, ``NAME.2.qlog`` …, each self-contained.

The reader stops at a truncated or corrupt tail and reports how many bytes it could not read.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import datetime
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from quadd.component import Context
from quadd.config.link import LogConfig
from quadd.link.codec import (
    CONFIG_TOPIC,
    MAX_RECORD_BYTES,
    CodecError,
    check_envelope,
    decode_record,
    encode,
    encode_config,
)
from quadd.msg.base import Message

SUFFIX = ".qlog"
#: In-memory buffer cap: a stalled SD card must not grow the daemon without bound; 16 MiB is
#: about a minute of every topic at full rate. Past it new records are dropped and counted.
MAX_BUFFER_BYTES = 16 << 20


class FlightLogError(ValueError):
    """A file that is not a flight log (no configuration record first)."""


# -- reading --------------------------------------------------------------------------------------
@dataclass
class ReadStats:
    """What a read found: good records, bad records skipped, bytes at the end not readable."""

    records: int = 0
    bad_records: int = 0
    unreadable_bytes: int = 0
    size_bytes: int = 0
    corrupt_bytes: int = 0  # skipped in the middle of the file to resynchronise


@dataclass(frozen=True)
class Record:
    """One raw record of a flight log (fields not yet validated against a message type).

    Attributes:
        topic: bus topic, or ``_config`` for the configuration record.
        stamp: message stamp [s]; seq: its sequence number; fields: field name → plain value.
        offset: byte offset of the record in the file.
    """

    topic: str
    stamp: float
    seq: int
    fields: dict[str, Any]
    offset: int


def read_records(path: str | os.PathLike, stats: ReadStats | None = None) -> Iterator[Record]:
    """The records of the flight log file at ``path``, in file order.

    A corrupt byte costs the records it is in, not the rest of the file: after bytes that do
    not parse, the reader resynchronises on the next record start (every record is a 5-key
    map beginning with the key ``v``) and goes on; those bytes are counted in
    ``stats.corrupt_bytes``. A truncated tail ends the read quietly (``unreadable_bytes``).

    Raises:
        OSError: the file cannot be opened.
    """
    stats = stats if stats is not None else ReadStats()
    with open(path, "rb") as f:
        stats.size_bytes = os.fstat(f.fileno()).st_size
        base = 0  # file offset where the current unpacker started
        offset = 0
        while True:
            f.seek(base)
            # max_buffer_size also caps every str/bin/array length, so a corrupt length prefix
            # cannot make the reader allocate gigabytes.
            unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False,
                                        max_buffer_size=2 * MAX_RECORD_BYTES)
            corrupt = False
            while True:
                try:
                    obj = unpacker.unpack()
                except msgpack.OutOfData:
                    break
                except Exception:  # FormatError, StackError, BufferFull, ValueError …: corrupt
                    corrupt = True
                    break
                start, offset = offset, base + unpacker.tell()
                try:
                    check_envelope(obj)
                except CodecError:
                    stats.bad_records += 1
                    continue
                stats.records += 1
                yield Record(obj["topic"], float(obj["stamp"]), obj["seq"], obj["fields"], start)
            if not corrupt:
                break
            nxt = _next_record_start(f, offset + 1)
            if nxt is None:
                break
            stats.corrupt_bytes += nxt - offset
            base = offset = nxt
        stats.unreadable_bytes = stats.size_bytes - offset


#: How every record begins: a 5-key fixmap (0x85) whose first key is the 1-char string "v".
RECORD_START = b"\x85\xa1v"
#: Bytes read at a time while looking for the next record start after corruption.
RESYNC_CHUNK = 1 << 16


def _next_record_start(f, pos: int) -> int | None:
    """File offset of the next :data:`RECORD_START` at or after ``pos``, or None."""
    while True:
        f.seek(pos)
        chunk = f.read(RESYNC_CHUNK + len(RECORD_START) - 1)
        if len(chunk) < len(RECORD_START):
            return None
        i = chunk.find(RECORD_START)
        if i >= 0:
            return pos + i
        pos += RESYNC_CHUNK


def read_messages(path: str | os.PathLike,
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


def read_config(path: str | os.PathLike) -> dict[str, Any]:
    """The effective configuration table stored as the log's first record.

    Raises:
        FlightLogError: the first record is not a configuration record.
    """
    for rec in read_records(path):
        if rec.topic != CONFIG_TOPIC:
            break
        return rec.fields
    raise FlightLogError(f"{path}: does not start with a configuration record")


def part_path(path: str | os.PathLike, part: int) -> Path:
    """File ``part`` (0-based) of a rotated log whose first file is ``path``."""
    p = Path(path)
    if part == 0:
        return p
    stem = p.name[: -len(SUFFIX)] if p.name.endswith(SUFFIX) else p.name
    return p.with_name(f"{stem}.{part}{SUFFIX}")


def fresh_path(path: str | os.PathLike) -> Path:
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


def log_parts(path: str | os.PathLike) -> list[Path]:
    """The existing files of the rotated log whose first file is ``path``, in order."""
    parts = []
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
        self._buf = bytearray()
        self._file: Any = None
        self._inflight: bytes | None = None
        self._ctx: Context | None = None

    def _tap(self, topic: str, msg: Message) -> None:
        ctx = self._ctx
        assert ctx is not None
        try:
            rec = encode(topic, msg)
        except CodecError:
            ctx.count("encode_errors")
            return
        if len(self._buf) + len(rec) > MAX_BUFFER_BYTES:
            ctx.count("dropped")
            return
        self._buf += rec
        ctx.count("records")

    async def run(self, ctx: Context) -> None:
        self._ctx = ctx
        loop = asyncio.get_running_loop()
        # One thread of our own: a slow disk stalls it, never the event loop or other executors.
        # The thread alone touches the file (self._file), in submission order.
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="flightlog")
        untap = ctx.bus.tap(self._tap)  # first, so that nothing published from now is missed
        try:
            await loop.run_in_executor(pool, self._open, ctx.clock.now())
            ctx.count("files")
            ctx.log.info("flightlog.open", path=str(self.files[-1]))
            if self.path != self.requested_path:
                ctx.log.warning("flightlog.exists", requested=str(self.requested_path),
                                path=str(self.path))
            ctx.ready()
            while True:
                await ctx.clock.sleep(self.cfg.flush_interval_s)
                data, self._buf = self._buf, bytearray()
                if data:
                    # kept until the worker wrote it: a cancel may drop the job before it ran
                    self._inflight = bytes(data)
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
            data, self._buf = (self._inflight or b"") + self._buf, bytearray()
            with contextlib.suppress(OSError, ValueError):
                self._flush(bytes(data), None)
            if self._file is not None:
                with contextlib.suppress(OSError):
                    self._file.close()
                self._file = None

    def _open(self, stamp: float) -> None:
        """Open the next part and write its configuration record (worker thread)."""
        p = part_path(self.path, len(self.files))
        p.parent.mkdir(parents=True, exist_ok=True)
        f = open(p, "ab")  # noqa: SIM115 - kept open for the flight, closed in run()
        f.write(encode_config(self.config_table, stamp))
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
