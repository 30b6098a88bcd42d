"""The flight log's file formats: framing a record (version 2) and reading either version.

**Version 2** (what :class:`~quadd.link.flightlog.FlightLogWriter` writes; ``docs/telemetry.md``
has the byte layout) starts with the 8-byte :data:`MAGIC`, then one frame per record::

    SYNC (4 bytes: a5 51 4c 52) | length (uint32 LE) | record (length bytes) | crc (uint32 LE)

``crc`` is the CRC-32 (``zlib.crc32``) of the bytes between SYNC and it (the 4 length bytes
and the record), so a frame with a changed byte, or that lost or gained bytes, does not
verify. The reader takes a
frame only if its CRC-32 matches; otherwise it looks for the next :data:`SYNC` one byte
further on and tries again there, so damage costs the frames it touches and no other.

**Version 1** (older logs) is the records back to back with no framing: read with msgpack,
and after bytes that do not parse resynchronised on the next byte sequence that starts a
record (:data:`RECORD_START`); it has no integrity check, so a changed byte inside a value
reads back as a changed value.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any

import msgpack

from quadd.link.codec import MAX_RECORD_BYTES, CodecError, check_envelope, unpack

#: First 8 bytes of a version-2 file: "\x89QLOG\r\n" and the version byte 2 (the 0x89 and
#: CR LF, as in PNG, show a file mangled as text).
MAGIC = b"\x89QLOG\r\n\x02"
#: Start of every version-2 frame.
SYNC = b"\xa5QLR"
#: SYNC, length.
FRAME_HEADER = struct.Struct("<4sI")
#: The CRC-32 after the record.
FRAME_CRC = struct.Struct("<I")
#: Bytes of a frame around its record.
FRAME_OVERHEAD = FRAME_HEADER.size + FRAME_CRC.size
#: How every version-1 record begins: a 5-key fixmap (0x85) whose first key is "v".
RECORD_START = b"\x85\xa1v"
#: A file is version 2 if it starts with MAGIC, or (a damaged magic) if it does not start like
#: a version-1 file and a SYNC shows within its first SNIFF_BYTES.
SNIFF_BYTES = 4096
#: Bytes read at a time while looking for the next version-1 record start.
RESYNC_CHUNK = 1 << 16


def frame(record: bytes) -> bytes:
    """The version-2 frame of one record (its msgpack bytes)."""
    out = bytearray()
    frame_into(out, record)
    return bytes(out)


def frame_into(out: bytearray, record: bytes) -> int:
    """Append the version-2 frame of ``record`` to ``out`` (no frame object of its own, so the
    record is copied once); returns the frame's size [B]."""
    length = FRAME_CRC.pack(len(record))  # (the same layout: one little-endian uint32)
    out += SYNC
    out += length
    out += record
    out += FRAME_CRC.pack(zlib.crc32(record, zlib.crc32(length)))
    return len(record) + FRAME_OVERHEAD


@dataclass
class ReadStats:
    """What a read found.

    Attributes:
        version: the file's format version (1 or 2; 0 before reading).
        records: good records read; bad_records: frames that verified (or, version 1, parsed)
            but are not a valid record.
        crc_errors: version 2: frames that began with SYNC but did not verify.
        corrupt_bytes: bytes skipped in the middle of the file to resynchronise.
        unreadable_bytes: bytes at the end after the last good record (a cut-short tail).
        size_bytes: the file's size.
    """

    records: int = 0
    bad_records: int = 0
    unreadable_bytes: int = 0
    size_bytes: int = 0
    corrupt_bytes: int = 0
    crc_errors: int = 0
    version: int = 0


@dataclass(frozen=True)
class Record:
    """One raw record of a flight log (fields not yet validated against a message type).

    Attributes:
        topic: bus topic, or ``_config`` for the configuration record.
        stamp: message stamp [s]; seq: its sequence number; fields: field name → plain value.
        offset: byte offset of the record (version 2: of its frame) in the file.
    """

    topic: str
    stamp: float
    seq: int
    fields: dict[str, Any]
    offset: int


def read_records(path: str | os.PathLike[str],
                 stats: ReadStats | None = None) -> Iterator[Record]:
    """The records of the flight log file at ``path`` (either version), in file order.

    Damage costs the records it touches: bytes skipped to resynchronise are counted in
    ``stats.corrupt_bytes``, a cut-short tail in ``stats.unreadable_bytes``.

    Raises:
        OSError: the file cannot be opened.
    """
    stats = stats if stats is not None else ReadStats()
    with open(path, "rb") as f:
        stats.size_bytes = os.fstat(f.fileno()).st_size
        head = f.read(SNIFF_BYTES)
        if head.startswith(MAGIC) or (not head.startswith(RECORD_START) and SYNC in head):
            stats.version = 2
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                yield from _read_v2(mm, stats, len(MAGIC) if head.startswith(MAGIC) else 0)
        else:
            stats.version = 1
            yield from _read_v1(f, stats)


def _read_v2(buf: mmap.mmap, stats: ReadStats, pos: int) -> Iterator[Record]:
    """Version 2 from ``pos`` (after the magic; 0 if the magic is damaged)."""
    n = len(buf)
    skip_from: int | None = None  # start of bytes being skipped, until the next good frame
    while pos < n:
        rec, end, whole = _verified_frame(buf, pos, n)
        if rec is None:
            stats.crc_errors += whole
            if skip_from is None:
                skip_from = pos
            nxt = buf.find(SYNC, pos + 1)
            if nxt < 0:
                break
            pos = nxt
            continue
        if skip_from is not None:
            stats.corrupt_bytes += pos - skip_from
            skip_from = None
        start, pos = pos, end
        try:
            obj = unpack(rec)
        except CodecError:
            stats.bad_records += 1
            continue
        stats.records += 1
        yield Record(obj["topic"], float(obj["stamp"]), obj["seq"], obj["fields"], start)
    stats.unreadable_bytes = n - skip_from if skip_from is not None else 0


def _verified_frame(buf: mmap.mmap, pos: int, n: int) -> tuple[bytes | None, int, bool]:
    """(the record of the frame at ``pos`` if its CRC-32 verifies, else None; the frame's end
    offset; whether a whole frame with a sync marker and a length in range was there, so a
    None is a CRC failure and not a cut-short tail or bytes that are no frame at all).

    The CRC covers the length bytes and the record; it is computed over the two in turn, so
    the record is copied out of the map once, for the check and the decoding alike."""
    if pos + FRAME_OVERHEAD > n:
        return None, pos, False
    sync, length = FRAME_HEADER.unpack_from(buf, pos)
    end = pos + FRAME_OVERHEAD + length
    if sync != SYNC or not 0 < length <= MAX_RECORD_BYTES or end > n:
        return None, pos, False
    (crc,) = FRAME_CRC.unpack_from(buf, end - FRAME_CRC.size)
    rec = buf[pos + FRAME_HEADER.size:end - FRAME_CRC.size]
    ok = zlib.crc32(rec, zlib.crc32(buf[pos + len(SYNC):pos + FRAME_HEADER.size])) == crc
    return (rec if ok else None), end, True


def _read_v1(f: IO[bytes], stats: ReadStats) -> Iterator[Record]:
    """Version 1: msgpack records back to back, resynchronised on :data:`RECORD_START`."""
    base = 0  # file offset where the current unpacker started
    offset = 0  # end of the last record read
    while True:
        f.seek(base)
        # max_buffer_size also caps every str/bin/array length, so a corrupt length prefix
        # cannot make the reader allocate gigabytes.
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False,
                                    max_buffer_size=2 * MAX_RECORD_BYTES)
        while True:
            try:
                obj = unpacker.unpack()
            except msgpack.OutOfData:  # the end, or a length prefix that swallowed the rest
                break
            except Exception:  # FormatError, StackError, BufferFull, ValueError …: corrupt
                break
            start = offset
            try:
                check_envelope(obj)
            except CodecError:  # not a record (e.g. garbage that swallowed records): resync
                stats.bad_records += 1
                break
            offset = base + unpacker.tell()
            stats.records += 1
            yield Record(obj["topic"], float(obj["stamp"]), obj["seq"], obj["fields"], start)
        nxt = _next_record_start(f, offset + 1)
        if nxt is None:
            break
        stats.corrupt_bytes += nxt - offset
        base = offset = nxt
    stats.unreadable_bytes = stats.size_bytes - offset


def _next_record_start(f: IO[bytes], pos: int) -> int | None:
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
