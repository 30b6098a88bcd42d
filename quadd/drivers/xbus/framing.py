"""Xbus framing: bytes ⇄ checked frames (``protocols/xsens-mt.md`` §2).

Frame layout, every multi-byte field big-endian (§1)::

    FA  BID  MID  LEN  [EXT_H EXT_L]  DATA…  CS
    preamble; BID 0xFF = a directly connected device; LEN 0…254 data bytes, or 0xFF and a
    u16 extended length (255…8192, CMT's limit); CS makes (BID+MID+LEN[+EXT]+ΣDATA+CS) & 0xFF
    == 0 (the preamble is not summed). 5 + LEN bytes (standard), 7 + length (extended).

:func:`encode_frame` writes one; :class:`XbusParser` reads them from bytes in any split: it
resynchronises on the preamble discarding only a rejected 0xFA (a real frame may start inside
the candidate), drops spliced frames (a truncated frame completed by the next one's bytes), and
caps its buffer. Pure code: no I/O, no clock.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

#: First byte of every frame (§2); it may also occur inside DATA.
PREAMBLE = 0xFA
#: Bus identifier of a directly connected device ("master device", §2).
BID_MASTER = 0xFF
#: LEN value announcing a 2-byte extended length (§2).
LEN_EXTENDED = 0xFF
#: Largest standard LEN (0xFF is the extension marker).
MAX_STANDARD_LEN = 254
#: Largest DATA length the Xsens CMT library accepts (§2); anything longer is corrupt.
MAX_DATA_LEN = 8192
#: Longest possible frame: preamble, BID, MID, 0xFF, 2 length bytes, data, checksum.
MAX_FRAME_LEN = 7 + MAX_DATA_LEN


class XbusError(ValueError):
    """Bytes or values that are not a valid Xbus frame / MTData payload."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One checked Xbus frame: bus id, message id, data bytes (checksum already verified)."""

    bid: int
    mid: int
    data: bytes


def checksum(body: bytes | bytearray) -> int:
    """The CS byte for ``body`` = BID, MID, LEN [, EXT] and DATA (no preamble)."""
    return -sum(body) & 0xFF


def encode_frame(mid: int, data: bytes = b"", bid: int = BID_MASTER) -> bytes:
    """One complete frame; the extended length is used for ``len(data) > 254``.

    Raises:
        XbusError: ``mid``/``bid`` not a byte, or more than :data:`MAX_DATA_LEN` data bytes.
    """
    if not (0 <= mid <= 0xFF and 0 <= bid <= 0xFF):
        raise XbusError(f"mid/bid must be bytes, got mid={mid!r} bid={bid!r}")
    n = len(data)
    if n > MAX_DATA_LEN:
        raise XbusError(f"{n} data bytes exceed the Xbus maximum of {MAX_DATA_LEN}")
    if n <= MAX_STANDARD_LEN:
        body = bytes((bid, mid, n)) + data
    else:
        body = bytes((bid, mid, LEN_EXTENDED, n >> 8, n & 0xFF)) + data
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


class XbusParser:
    """Incremental frame parser with resync on the preamble and a capped buffer.

    Args:
        bid: the only bus id accepted (None = any); a directly connected MTi-G uses 0xFF.
        mids: the message ids accepted (None = any); a header with another MID is rejected at
            once instead of waiting for a length that a corrupt byte made up.
        max_data_len: longest DATA accepted [bytes], ≤ :data:`MAX_DATA_LEN`. A corrupt LEN
            delays the stream by at most this many bytes (no frame is lost: only the bad 0xFA
            is discarded and the buffered bytes are rescanned).
        lengths: MID → the one DATA length accepted for it (e.g. the configured MTData
            length); mutable, the driver sets it once the output mode is known.

    Splices: a truncated frame keeps its real header, so the parser reads the next frame's first
    bytes as its tail and only the 8-bit checksum guards it (passes 1 in 256). A candidate whose
    MID has a pinned length (``lengths``: the streamed MTData) is therefore dropped as a splice
    when a complete, header- and checksum-valid frame starts inside it and ends at or beyond
    its end; the scan goes on from the byte after its preamble, so the embedded frame is found.
    Deciding may need bytes past the candidate (its CS byte is 0xFA for 1 frame in 256), so
    such a candidate is held until they arrive: in a stream that is the next frame's first
    byte(s). Unpinned MIDs (replies in a request/reply exchange, after which the device may
    send nothing) are not held, and so not checked.

    Counters: ``frames`` (accepted), ``checksum_errors``, ``header_errors`` (bad BID/MID/length),
    ``spliced`` (candidates dropped by the splice rule), ``resyncs`` (times the stream had to be
    re-synchronised: a run of discarded bytes that ended at an accepted frame),
    ``discarded_bytes``.
    """

    def __init__(self, bid: int | None = BID_MASTER, mids: frozenset[int] | None = None,
                 max_data_len: int = MAX_DATA_LEN,
                 lengths: Mapping[int, int] | None = None) -> None:
        if not 0 <= max_data_len <= MAX_DATA_LEN:
            raise ValueError(f"max_data_len must be in 0…{MAX_DATA_LEN}")
        self.bid = bid
        self.mids = mids
        self.max_data_len = max_data_len
        self.lengths: dict[int, int] = dict(lengths or {})
        # Holds at most one candidate frame, a frame embedded in it (a held splice check), and
        # one fed slice: feed() cuts its input into slices of MAX_FRAME_LEN, and _scan()
        # leaves < 2 max frame lengths behind.
        self._buf = bytearray()
        self._discarding = False
        self.frames = 0
        self.checksum_errors = 0
        self.header_errors = 0
        self.spliced = 0
        self.resyncs = 0
        self.discarded_bytes = 0

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame or of a splice check (< 2·MAX_FRAME_LEN)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (a new connection); counters are kept."""
        self._buf.clear()
        self._discarding = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add received bytes; return the frames completed by them, in order. Never raises."""
        out: list[Frame] = []
        for start in range(0, len(data), MAX_FRAME_LEN):
            self._buf += data[start:start + MAX_FRAME_LEN]
            self._scan(out)
        return out

    def _discard(self, n: int) -> None:
        """Count ``n`` bytes dropped; the next accepted frame ends a resync."""
        self.discarded_bytes += n
        self._discarding = True

    def _header_ok(self, bid: int, mid: int, n: int, extended: bool) -> bool:
        """Whether a header (``n`` DATA bytes, ``extended`` length form) may start a frame."""
        if self.bid is not None and bid != self.bid:
            return False
        if self.mids is not None and mid not in self.mids:
            return False
        if n > self.max_data_len or (extended and n <= MAX_STANDARD_LEN):
            return False  # extended length is only used for > 254 bytes
        want = self.lengths.get(mid)
        return want is None or want == n

    def _embedded_len(self, buf: bytearray, k: int, end: int) -> int:
        """Length of a header-valid frame whose 0xFA is ``buf[k]``: 0 none, -1 bytes missing."""
        # refuse on the first header byte already present: a CS of 0xFA followed by the next
        # frame's 0xFA is decided by one byte
        if k + 1 < end and self.bid is not None and buf[k + 1] != self.bid:
            return 0
        if k + 2 < end and self.mids is not None and buf[k + 2] not in self.mids:
            return 0
        if end - k < 4:
            return -1
        n, head = buf[k + 3], 4
        extended = n == LEN_EXTENDED
        if extended:
            if end - k < 6:
                return -1
            n, head = (buf[k + 4] << 8) | buf[k + 5], 6
        if not self._header_ok(buf[k + 1], buf[k + 2], n, extended):
            return 0
        return head + n + 1

    def _splice(self, buf: bytearray, i: int, total: int, end: int) -> int:
        """For the checksum-valid candidate ``buf[i:i+total]``: 1 splice, 0 clean, -1 undecided.

        A splice is a complete, checksum-valid frame starting inside the candidate and ending
        at or beyond its end (a frame nested wholly inside the payload is just payload).
        """
        stop = i + total
        k = buf.find(PREAMBLE, i + 1, stop)
        while k >= 0:
            t = self._embedded_len(buf, k, end)
            if t < 0 or (t and k + t >= stop and k + t > end):
                return -1
            if t and k + t >= stop and not sum(buf[k + 1:k + t]) & 0xFF:
                return 1
            k = buf.find(PREAMBLE, k + 1, stop)
        return 0

    def _scan(self, out: list[Frame]) -> None:
        """Append the complete frames in the buffer to ``out``; keep the undecided tail."""
        buf = self._buf
        end = len(buf)
        i = 0
        while i < end:
            j = buf.find(PREAMBLE, i)
            if j < 0:
                self._discard(end - i)
                i = end
                break
            if j > i:
                self._discard(j - i)
                i = j
            if end - i < 4:
                break
            bid, mid, n = buf[i + 1], buf[i + 2], buf[i + 3]
            head = 4
            extended = n == LEN_EXTENDED
            if extended:
                if end - i < 6:
                    break
                n = (buf[i + 4] << 8) | buf[i + 5]
                head = 6
            if not self._header_ok(bid, mid, n, extended):
                self.header_errors += 1
                self._discard(1)
                i += 1
                continue
            total = head + n + 1
            if end - i < total:
                break
            if sum(buf[i + 1:i + total]) & 0xFF:
                self.checksum_errors += 1
                self._discard(1)  # only this 0xFA: a real frame may start inside (§2)
                i += 1
                continue
            if mid in self.lengths:
                verdict = self._splice(buf, i, total, end)
                if verdict < 0:
                    break  # hold: the frame starting inside is not complete yet
                if verdict:
                    self.spliced += 1
                    self._discard(1)  # as for a bad checksum: rescan from the next byte
                    i += 1
                    continue
            out.append(Frame(bid, mid, bytes(buf[i + head:i + head + n])))
            self.frames += 1
            if self._discarding:
                self.resyncs += 1
                self._discarding = False
            i += total
        del buf[:i]
