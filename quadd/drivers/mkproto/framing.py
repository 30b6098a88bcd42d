"""MikroKopter framing: bytes ⇄ checked frames (``protocols/mikrokopter.md`` §2–§4).

A frame is printable ASCII between two sync characters that never occur inside it::

    '#'  addr  cmd  data…  crc1  crc2  '\r'

``addr`` = ``'a'`` + board address (``b`` = FlightCtrl); ``cmd`` one ASCII letter (lower case =
request, upper case = answer); ``data`` the payload in the MikroKopter base-64 variant (§3:
3 bytes → 4 chars of 6 bits offset by ``'='``, the last group zero padded, no padding marker,
so the receiver knows the size from the command); ``crc1 crc2`` the 12-bit sum of every byte
from ``#`` to the last data char, 6 bits per char (§4). At most 160 bytes (the FC's buffers).

:func:`build_frame` / :func:`parse_frame` code one frame (:class:`FrameEncoder`: the frames of
one command); :class:`FrameParser` cuts a byte stream into frames (resync on ``#``, capped
buffer). Pure code: no I/O, no clock.
"""

from __future__ import annotations

import binascii
from dataclasses import dataclass

#: Start of every frame, '#'; never inside one (data and CRC chars are '=' … '|').
START = 0x23
#: End of every frame, '\r'; never inside one.
END = 0x0D
#: Lowest and highest char of coded data and CRC (§2): '=' … '|'; '#' and '\r' never occur.
CHAR_MIN, CHAR_MAX = 0x3D, 0x7C
#: The FC's receive and transmit buffers are 160 bytes (§2), so no valid frame is longer; a
#: parser holding more is reading garbage.
MAX_FRAME_LEN = 160
#: The CRC is the byte sum modulo 2^12, sent as two 6-bit chars (§4).
CRC_MODULUS = 4096
#: Shortest frame without its '\r': '#', addr, cmd, two CRC chars (no data).
MIN_FRAME_LEN = 5

ADDR_ANY = "a"  # any board; the FC executes the common command group for it (§5)
ADDR_FC = "b"  # the FlightCtrl; frames from the FC carry it
ADDR_NC = "c"  # the NaviCtrl
_ADDR_RANGE = (ord("a"), ord("z"))  # board addresses 'a' + 0 … 25 (§2)
_CHR = tuple(chr(i) for i in range(128))  # a frame's address and command chars by byte


class ProtocolError(ValueError):
    """Bytes that are not a well-formed frame or payload."""


class ChecksumError(ProtocolError):
    """A well-formed frame whose CRC does not match its contents."""


# -- §3 payload coding ----------------------------------------------------------------------------
# The coding is standard base 64's bit layout (3 bytes → four 6-bit values, most significant
# first) with another alphabet: value v is the char '=' + v. So it runs in C as binascii's
# base 64 through two translation tables; every byte outside '=' … '|' maps to '!', which the
# strict base-64 decoder rejects.
_B64 = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"
_TO_MK = bytes.maketrans(_B64, bytes(range(CHAR_MIN, CHAR_MIN + 64)))
_FROM_MK = bytes(_B64[c - CHAR_MIN] if CHAR_MIN <= c <= CHAR_MAX else ord("!")
                 for c in range(256))


def encode64(payload: bytes) -> bytes:
    """Payload bytes → coded chars (4·ceil(n/3) chars, last group zero padded)."""
    padded = payload + bytes(-len(payload) % 3)
    return binascii.b2a_base64(padded, newline=False).translate(_TO_MK)


def decode64(chars: bytes) -> bytes:
    """Coded chars → payload bytes (3 per 4 chars, padding included: the caller knows the size).

    Raises:
        ProtocolError: length not a multiple of 4, or a char outside '=' … '|'.
    """
    if len(chars) % 4:
        raise ProtocolError(f"coded data length {len(chars)} is not a multiple of 4")
    try:
        return binascii.a2b_base64(bytes(chars).translate(_FROM_MK), strict_mode=True)
    except binascii.Error:
        bad = next(i for i, c in enumerate(chars) if not CHAR_MIN <= c <= CHAR_MAX)
        raise ProtocolError(f"coded data char out of range at {bad - bad % 4}") from None


# -- §4 CRC and §2 framing ----------------------------------------------------------------------
def crc(head: bytes) -> bytes:
    """The two CRC chars of ``head`` (``#``, addr, cmd and the coded data)."""
    s = sum(head) % CRC_MODULUS
    return bytes((CHAR_MIN + s // 64, CHAR_MIN + s % 64))


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame.

    Attributes:
        addr: the address char (``'a'`` any, ``'b'`` FC, …).
        cmd: the command letter (lower case = request, upper case = answer).
        data: the decoded payload, *including* the 0–2 zero padding bytes of the last group.
    """

    addr: str
    cmd: str
    data: bytes = b""


def build_frame(addr: str, cmd: str, payload: bytes = b"") -> bytes:
    """A complete frame, ``\\r`` included.

    Raises:
        ProtocolError: a bad address or command char, or a frame longer than 160 bytes.
    """
    if len(addr) != 1 or not _ADDR_RANGE[0] <= ord(addr) <= _ADDR_RANGE[1]:
        raise ProtocolError(f"address must be one char 'a'…'z', got {addr!r}")
    if len(cmd) != 1 or not cmd.isascii() or not cmd.isalpha():
        raise ProtocolError(f"command must be one ASCII letter, got {cmd!r}")
    head = bytes((START,)) + addr.encode() + cmd.encode() + encode64(payload)
    frame = head + crc(head) + bytes((END,))
    if len(frame) > MAX_FRAME_LEN:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds the FC's {MAX_FRAME_LEN}")
    return frame


class FrameEncoder:
    """:func:`build_frame` for one address and command, checked once: the head (``#``, addr,
    cmd) and its share of the CRC sum are kept, so a frame costs the payload's coding and its
    sum (a sender of the same command at a high rate: the ExternControl frames).

    Raises:
        ProtocolError: as :func:`build_frame`, at construction for a bad address or command,
            at a call for a frame longer than 160 bytes.
    """

    __slots__ = ("_head", "_head_sum")

    def __init__(self, addr: str, cmd: str) -> None:
        self._head = build_frame(addr, cmd)[:3]  # '#' addr cmd, checked there
        self._head_sum = sum(self._head)

    def __call__(self, payload: bytes = b"") -> bytes:
        """The frame of ``payload``, ``\\r`` included: the bytes of :func:`build_frame`."""
        data = encode64(payload)
        s = (self._head_sum + sum(data)) % CRC_MODULUS
        frame = self._head + data + bytes((CHAR_MIN + s // 64, CHAR_MIN + s % 64, END))
        if len(frame) > MAX_FRAME_LEN:
            raise ProtocolError(f"frame of {len(frame)} bytes exceeds the FC's {MAX_FRAME_LEN}")
        return frame


def parse_frame(raw: bytes) -> Frame:
    """Decode one frame (``#`` … CRC, with or without the trailing ``\\r``).

    Raises:
        ChecksumError: well formed, but the CRC does not match.
        ProtocolError: anything else that is not a frame.
    """
    if raw and raw[-1] == END:
        raw = raw[:-1]
    if len(raw) < MIN_FRAME_LEN or raw[0] != START:
        raise ProtocolError("too short or no '#'")
    addr, cmd = raw[1], raw[2]
    if not _ADDR_RANGE[0] <= addr <= _ADDR_RANGE[1]:
        raise ProtocolError(f"bad address byte 0x{addr:02x}")
    if not (0x41 <= cmd <= 0x5A or 0x61 <= cmd <= 0x7A):  # 'A'…'Z' or 'a'…'z'
        raise ProtocolError(f"bad command byte 0x{cmd:02x}")
    c1, c2 = raw[-2], raw[-1]
    if not (CHAR_MIN <= c1 <= CHAR_MAX and CHAR_MIN <= c2 <= CHAR_MAX):
        raise ProtocolError("CRC char out of range")
    data = decode64(raw[3:-2])  # raises ProtocolError on bad length or chars
    s = sum(raw[:-2]) % CRC_MODULUS  # (crc() in line: a few frames every control tick)
    if c1 != CHAR_MIN + s // 64 or c2 != CHAR_MIN + s % 64:
        raise ChecksumError("CRC mismatch")
    return Frame(_CHR[addr], _CHR[cmd], data)


class FrameParser:
    """Incremental frame parser: cut at ``\\r``, resync on the last ``#``, buffer capped.

    Counters (cumulative):
        frames: good frames returned.
        checksum_errors: well-formed frames dropped for a CRC mismatch.
        resyncs: frames (good or CRC-failed) that followed discarded bytes — junk between
            frames, a frame cut short by a new ``#``, a malformed or over-long frame. A run of
            lost bytes counts once, when the parser is back in step.
        malformed: ``#`` … ``\\r`` candidates that were not frames (bad chars, bad length).
        overflows: candidates longer than :data:`MAX_FRAME_LEN`, dropped.

    Args:
        max_len: largest frame kept, ``\\r`` included (the buffer never holds more).
    """

    def __init__(self, max_len: int = MAX_FRAME_LEN) -> None:
        if max_len < MIN_FRAME_LEN + 1:
            raise ValueError(f"max_len must be ≥ {MIN_FRAME_LEN + 1}")
        self.max_len = max_len
        self._buf = bytearray()  # empty = between frames; else starts with '#'
        self._lost = False
        self.frames = 0
        self.checksum_errors = 0
        self.resyncs = 0
        self.malformed = 0
        self.overflows = 0

    def reset(self) -> None:
        """Forget a partial frame (a new connection); counters are kept."""
        self._buf.clear()
        self._lost = False

    def feed(self, data: bytes) -> list[Frame]:
        """Consume ``data``; return the frames completed in it, oldest first. Never raises."""
        out: list[Frame] = []
        buf, n, i = self._buf, len(data), 0
        while i < n:
            if not buf:
                j = data.find(START, i)
                if j < 0:
                    self._lost = True
                    break
                if j > i:
                    self._lost = True
                r = data.find(END, j + 1)
                if 0 <= r - j < self.max_len and data.find(START, j + 1, r) < 0:
                    # a whole frame in this read, no '#' inside, not over-long: parsed from
                    # the read's bytes (what the buffer below would hold), not copied there
                    self._complete(data[j:r], out)
                    i = r + 1
                    continue
                buf.append(START)
                i = j + 1
                continue
            r = data.find(END, i)
            h = data.find(START, i)
            if h >= 0 and (r < 0 or h < r):
                buf.clear()  # a new start inside a frame: the one in progress was cut
                self._lost = True
                i = h
                continue
            end = r if r >= 0 else n
            if len(buf) + (end - i) > self.max_len - 1:
                buf.clear()
                self._lost = True
                self.overflows += 1
                i = end  # the rest of this over-long candidate is junk until the next '#'
                continue
            buf += data[i:end]
            if r < 0:
                break
            i = r + 1
            self._complete(bytes(buf), out)
            buf.clear()
        return out

    def _complete(self, raw: bytes, out: list[Frame]) -> None:
        """Parse one ``#`` … candidate (its ``\\r`` cut off); count it, append it if good."""
        try:
            frame = parse_frame(raw)
        except ChecksumError:
            self.checksum_errors += 1
        except ProtocolError:
            self.malformed += 1
            self._lost = True
            return
        else:
            self.frames += 1
            out.append(frame)
        if self._lost:
            self.resyncs += 1
            self._lost = False
