"""Splitting records into datagrams no larger than the MTU allows, and putting them back.

A telemetry datagram is one msgpack value (see ``docs/telemetry.md``):

* a **map** — a whole record (:mod:`quadd.link.codec`), when it fits; or
* an **array** ``[msg_id, index, count, data, crc]`` — chunk ``index`` (0-based) of ``count``
  of the record with id ``msg_id`` (uint32, per sender, wrapping); ``data`` is a slice of the
  record's bytes; ``crc`` is the CRC-32 (``zlib.crc32``) of the whole record, the same in
  every chunk. Concatenating the ``count`` slices in index order gives the record.

A lost chunk loses its one record only: chunks of different records never mix — a chunk
whose ``count`` or ``crc`` differs from the pending record of its id starts a new record (the
id was reused; the old one is lost and counted), and a reassembled record whose CRC-32 does
not match is dropped — and an incomplete record expires from the bounded reassembly table.
Pure code: time is passed in.
"""

from __future__ import annotations

import collections
import zlib
from collections.abc import Hashable
from dataclasses import dataclass

import msgpack

#: No IP fragmentation on a 1500-byte MTU: 1500 − 20 (IPv4) − 8 (UDP).
MAX_DATAGRAM = 1472
#: Worst-case msgpack overhead of a chunk around its data: fixarray(1) + uint32(5) + uint16(3)
#: ×2 + bin16 header(3) + uint32(5) = 20 bytes; rounded up.
CHUNK_OVERHEAD = 24
#: Most chunks a record may have: 1024 × ~1.4 kB ≈ 1.4 MB, above codec.MAX_RECORD_BYTES.
MAX_CHUNKS = 1024
MSG_ID_MOD = 1 << 32


class ChunkError(ValueError):
    """A datagram that is neither a record nor a well-formed chunk."""


def split(record: bytes, msg_id: int, max_datagram: int = MAX_DATAGRAM) -> list[bytes]:
    """The datagrams carrying ``record`` (the record itself if it fits in ``max_datagram``).

    Raises:
        ValueError: ``max_datagram`` too small, or the record needs more than MAX_CHUNKS.
    """
    if len(record) <= max_datagram:
        return [bytes(record)]
    payload = max_datagram - CHUNK_OVERHEAD
    if payload < 64:
        raise ValueError(f"max_datagram {max_datagram} too small to chunk")
    count = -(-len(record) // payload)
    if count > MAX_CHUNKS:
        raise ValueError(f"record of {len(record)} B needs {count} chunks (> {MAX_CHUNKS})")
    mid = msg_id % MSG_ID_MOD
    crc = zlib.crc32(record)
    return [msgpack.packb([mid, i, count, record[i * payload:(i + 1) * payload], crc],
                          use_bin_type=True) for i in range(count)]


def is_chunk(datagram: bytes) -> bool:
    """True if ``datagram`` starts like a chunk (a 5-element msgpack array)."""
    return len(datagram) > 0 and datagram[0] == 0x95


def parse_chunk(datagram: bytes) -> tuple[int, int, int, bytes, int]:
    """(msg_id, index, count, data, crc) of a chunk datagram.

    Raises:
        ChunkError: not a well-formed chunk.
    """
    try:
        obj = msgpack.unpackb(datagram, raw=False, use_list=True)
    except Exception:  # msgpack raises several unrelated types for garbage
        raise ChunkError("not msgpack") from None
    if not isinstance(obj, list) or len(obj) != 5:
        raise ChunkError("not a 5-element array")
    mid, idx, count, data, crc = obj
    if not all(type(x) is int for x in (mid, idx, count, crc)) or not isinstance(data, bytes):
        raise ChunkError("chunk members of wrong types")
    if not (0 <= mid < MSG_ID_MOD and 2 <= count <= MAX_CHUNKS and 0 <= idx < count
            and 0 <= crc < 1 << 32) or not data:
        raise ChunkError(f"chunk header out of range: id={mid} index={idx} count={count}")
    return mid, idx, count, data, crc


@dataclass
class _Partial:
    count: int
    crc: int
    parts: dict[int, bytes]
    first_seen: float


class Reassembler:
    """Collects chunks into records; bounded in entries and expiring incomplete ones.

    Args:
        max_pending: incomplete records kept at once (oldest evicted past it) — caps memory
            at about max_pending × MAX_CHUNKS × MTU against a peer that never completes.
        expiry_s: an incomplete record older than this is dropped [s].

    Counters (attributes): ``completed``, ``expired`` (incomplete records dropped by age or
    eviction), ``bad`` (malformed or inconsistent chunks), ``duplicates``, ``reused`` (an id
    reused by another record while one was pending: the pending one is dropped),
    ``crc_errors`` (a reassembled record whose CRC-32 did not match: dropped).
    """

    def __init__(self, max_pending: int = 32, expiry_s: float = 1.0) -> None:
        if max_pending < 1 or not expiry_s > 0:
            raise ValueError("max_pending must be ≥ 1 and expiry_s > 0")
        self.max_pending = max_pending
        self.expiry_s = expiry_s
        self._pending: collections.OrderedDict[Hashable, _Partial] = collections.OrderedDict()
        self.completed = 0
        self.expired = 0
        self.bad = 0
        self.duplicates = 0
        self.reused = 0
        self.crc_errors = 0

    def __len__(self) -> int:
        return len(self._pending)

    def feed(self, datagram: bytes, now: float, source: Hashable = None) -> bytes | None:
        """Feed one datagram from ``source`` at time ``now`` [s].

        Returns the complete record if this datagram completes one (or is a whole record),
        else None. Malformed chunks are counted in ``bad`` and dropped (never raised).
        """
        self._expire(now)
        if not is_chunk(datagram):
            return datagram
        try:
            mid, idx, count, data, crc = parse_chunk(datagram)
        except ChunkError:
            self.bad += 1
            return None
        key = (source, mid)
        p = self._pending.get(key)
        if p is None:
            while len(self._pending) >= self.max_pending:
                self._pending.popitem(last=False)
                self.expired += 1
            p = self._pending[key] = _Partial(count, crc, {}, now)
        elif p.count != count or p.crc != crc:  # the id reused: the old record is lost
            self.reused += 1
            self.expired += 1
            p = self._pending[key] = _Partial(count, crc, {}, now)
            self._pending.move_to_end(key)
        if idx in p.parts:
            self.duplicates += 1
            return None
        p.parts[idx] = data
        if len(p.parts) < p.count:
            return None
        del self._pending[key]
        record = b"".join(p.parts[i] for i in range(p.count))
        if zlib.crc32(record) != p.crc:
            self.crc_errors += 1
            return None
        self.completed += 1
        return record

    def _expire(self, now: float) -> None:
        while self._pending:
            key, p = next(iter(self._pending.items()))
            if now - p.first_seen <= self.expiry_s:
                break
            del self._pending[key]
            self.expired += 1
