"""MikroKopter FlightCtrl serial protocol: pure codec (no I/O, no clock).

Spec: ``shared/protocols/mikrokopter.md``. A frame is ``'#' addr cmd data crc1 crc2 '\\r'``
(§2): ``addr`` = ``'a'`` + board address, ``cmd`` one ASCII letter, ``data`` the payload in the
MikroKopter base-64 variant (§3: 6-bit values offset by ``'='``, 3 bytes → 4 chars, zero
padded, no padding marker), and a 12-bit sum of every byte from ``#`` to the last data char as
two chars (§4). All multi-byte integers are little-endian (the FC is an AVR).

Layers: :func:`encode64` / :func:`decode64` → :func:`build_frame` / :func:`parse_frame` →
:class:`FrameParser` (bytes in, frames out, resync, capped buffer) → payload structs
(:class:`ExternControl`, :class:`ExternControl210`, :class:`DebugData`, :class:`DebugLabel`,
:class:`Version`, :func:`decode_rc_channels`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

START = 0x23  # '#'
END = 0x0D  # '\r'
#: Lowest and highest char of coded data and CRC (§2): '=' … '|'; '#' and '\r' never occur.
CHAR_MIN, CHAR_MAX = 0x3D, 0x7C
#: The FC's receive and transmit buffers are 160 bytes (§2), so no valid frame is longer; a
#: parser holding more is reading garbage.
MAX_FRAME_LEN = 160

ADDR_ANY = "a"  # any board; the FC executes the common command group for it (§5)
ADDR_FC = "b"  # the FlightCtrl; frames from the FC carry it
ADDR_NC = "c"  # the NaviCtrl


class ProtocolError(ValueError):
    """Bytes that are not a well-formed frame or payload."""


class ChecksumError(ProtocolError):
    """A well-formed frame whose CRC does not match its contents."""


# -- §3 payload coding ----------------------------------------------------------------------------
def encode64(payload: bytes) -> bytes:
    """Payload bytes → coded chars (4·ceil(n/3) chars, last group zero padded)."""
    out = bytearray()
    for i in range(0, len(payload), 3):
        g = payload[i:i + 3].ljust(3, b"\0")
        b0, b1, b2 = g[0], g[1], g[2]
        out += bytes((
            CHAR_MIN + (b0 >> 2),
            CHAR_MIN + (((b0 & 0x03) << 4) | (b1 >> 4)),
            CHAR_MIN + (((b1 & 0x0F) << 2) | (b2 >> 6)),
            CHAR_MIN + (b2 & 0x3F),
        ))
    return bytes(out)


def decode64(chars: bytes) -> bytes:
    """Coded chars → payload bytes (3 per 4 chars, padding included: the caller knows the size).

    Raises:
        ProtocolError: length not a multiple of 4, or a char outside '=' … '|'.
    """
    if len(chars) % 4:
        raise ProtocolError(f"coded data length {len(chars)} is not a multiple of 4")
    out = bytearray()
    for i in range(0, len(chars), 4):
        c = chars[i:i + 4]
        if min(c) < CHAR_MIN or max(c) > CHAR_MAX:
            raise ProtocolError(f"coded data char out of range at {i}")
        c0, c1, c2, c3 = (x - CHAR_MIN for x in c)
        out += bytes((
            ((c0 << 2) | (c1 >> 4)) & 0xFF,
            (((c1 & 0x0F) << 4) | (c2 >> 2)) & 0xFF,
            (((c2 & 0x03) << 6) | c3) & 0xFF,
        ))
    return bytes(out)


# -- §4 CRC and §2 framing ----------------------------------------------------------------------
def crc(head: bytes) -> bytes:
    """The two CRC chars of ``head`` (``#``, addr, cmd and the coded data)."""
    s = sum(head) % 4096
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
    if len(addr) != 1 or not "a" <= addr <= "z":
        raise ProtocolError(f"address must be one char 'a'…'z', got {addr!r}")
    if len(cmd) != 1 or not cmd.isascii() or not cmd.isalpha():
        raise ProtocolError(f"command must be one ASCII letter, got {cmd!r}")
    head = b"#" + addr.encode() + cmd.encode() + encode64(payload)
    frame = head + crc(head) + b"\r"
    if len(frame) > MAX_FRAME_LEN:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds the FC's {MAX_FRAME_LEN}")
    return frame


def parse_frame(raw: bytes) -> Frame:
    """Decode one frame (``#`` … CRC, with or without the trailing ``\\r``).

    Raises:
        ChecksumError: well formed, but the CRC does not match.
        ProtocolError: anything else that is not a frame.
    """
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    if len(raw) < 5 or raw[0] != START:
        raise ProtocolError("too short or no '#'")
    addr, cmd = raw[1], raw[2]
    if not 0x61 <= addr <= 0x7A:
        raise ProtocolError(f"bad address byte 0x{addr:02x}")
    if not (0x41 <= cmd <= 0x5A or 0x61 <= cmd <= 0x7A):
        raise ProtocolError(f"bad command byte 0x{cmd:02x}")
    body, check = raw[3:-2], raw[-2:]
    if min(check) < CHAR_MIN or max(check) > CHAR_MAX:
        raise ProtocolError("CRC char out of range")
    data = decode64(body)  # raises ProtocolError on bad length or chars
    if crc(raw[:-2]) != check:
        raise ChecksumError("CRC mismatch")
    return Frame(chr(addr), chr(cmd), data)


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
        if max_len < 6:
            raise ValueError("max_len must be ≥ 6")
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
                j = data.find(b"#", i)
                if j < 0:
                    self._lost = True
                    break
                if j > i:
                    self._lost = True
                buf.append(START)
                i = j + 1
                continue
            r = data.find(b"\r", i)
            h = data.find(b"#", i)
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


# -- payload structs (§6, §9) -------------------------------------------------------------------
def _need(data: bytes, n: int, what: str) -> None:
    if len(data) < n:
        raise ProtocolError(f"{what} needs {n} bytes, got {len(data)}")


_EXTERN_07 = struct.Struct("<BBBbbbBbBBB")
_EXTERN_210 = struct.Struct("<bbbbBBB")

CONFIG_VALID = 0x01  # ExternControl Config bit 0: external control active (both layouts)
CONFIG_GAS_ADD = 0x02  # 2.10a+: Gas is added to the pilot's throttle instead of limiting it
CONFIG_IGNORE_RC = 0x80  # 2.10a+: keep flying on external control when the RC signal is lost


@dataclass(frozen=True, slots=True)
class ExternControl:
    """ExternControl of FC V0.7x–V2.08 (§6.1), 11 bytes.

    Attributes:
        nick, roll, gier: s8 offsets added to the pilot's sticks [FC stick units].
        gas: u8 throttle limit [StickGas units, 0 … 255].
        hight: s8 height setpoint for the FC's barometric altitude hold.
        frame: u8; ≠ 0 → the FC answers ``#bB`` with it.
        config: u8; bit 0 = external control valid.
        digital0, digital1, remote_keys, free: unused by the FC.
    """

    nick: int = 0
    roll: int = 0
    gier: int = 0
    gas: int = 0
    hight: int = 0
    frame: int = 0
    config: int = 0
    digital0: int = 0
    digital1: int = 0
    remote_keys: int = 0
    free: int = 0

    SIZE = _EXTERN_07.size

    def pack(self) -> bytes:
        """The 11 payload bytes; raises :class:`ProtocolError` if a field is out of range."""
        try:
            return _EXTERN_07.pack(self.digital0, self.digital1, self.remote_keys, self.nick,
                                   self.roll, self.gier, self.gas, self.hight, self.free,
                                   self.frame, self.config)
        except struct.error as exc:
            raise ProtocolError(f"ExternControl field out of range: {exc}") from None

    @classmethod
    def unpack(cls, data: bytes) -> ExternControl:
        """From ≥ 11 decoded bytes (padding ignored)."""
        _need(data, cls.SIZE, "ExternControl")
        d0, d1, keys, nick, roll, gier, gas, hight, free, frame, config = _EXTERN_07.unpack(
            data[:cls.SIZE])
        return cls(nick=nick, roll=roll, gier=gier, gas=gas, hight=hight, frame=frame,
                   config=config, digital0=d0, digital1=d1, remote_keys=keys, free=free)


@dataclass(frozen=True, slots=True)
class ExternControl210:
    """ExternControl of FC V2.10a and later (§9), 7 bytes.

    Attributes:
        nick, roll, gier: s8 offsets added to the RC channel values [PPM units].
        gas: s8 throttle [PPM units]: a maximum, or an addition with :data:`CONFIG_GAS_ADD`.
        frame: u8; ≠ 0 → confirm ``#bB``.
        config: u8 flags :data:`CONFIG_VALID`, :data:`CONFIG_GAS_ADD`, :data:`CONFIG_IGNORE_RC`.
    """

    nick: int = 0
    roll: int = 0
    gier: int = 0
    gas: int = 0
    frame: int = 0
    config: int = 0
    free: int = 0

    SIZE = _EXTERN_210.size

    def pack(self) -> bytes:
        """The 7 payload bytes; raises :class:`ProtocolError` if a field is out of range."""
        try:
            return _EXTERN_210.pack(self.nick, self.roll, self.gier, self.gas, self.frame,
                                    self.config, self.free)
        except struct.error as exc:
            raise ProtocolError(f"ExternControl210 field out of range: {exc}") from None

    @classmethod
    def unpack(cls, data: bytes) -> ExternControl210:
        """From ≥ 7 decoded bytes (padding ignored)."""
        _need(data, cls.SIZE, "ExternControl210")
        return cls(*_EXTERN_210.unpack(data[:cls.SIZE]))


def decode_confirm(data: bytes) -> int:
    """The Frame byte echoed by a ``B`` confirm."""
    _need(data, 1, "confirm")
    return data[0]


DEBUG_CHANNELS = 32  # Analog[32] of the debug struct (§6.2)
_DEBUG = struct.Struct("<BB32h")


@dataclass(frozen=True, slots=True)
class DebugData:
    """``D`` debug data (§6.2), 66 bytes: ``status`` (2 flag bytes) and ``analog`` (32 × s16)."""

    status: tuple[int, int] = (0, 0)
    analog: tuple[int, ...] = (0,) * DEBUG_CHANNELS

    SIZE = _DEBUG.size

    def pack(self) -> bytes:
        if len(self.analog) != DEBUG_CHANNELS:
            raise ProtocolError(f"debug data needs {DEBUG_CHANNELS} analog values")
        try:
            return _DEBUG.pack(*self.status, *self.analog)
        except struct.error as exc:
            raise ProtocolError(f"debug value out of range: {exc}") from None

    @classmethod
    def unpack(cls, data: bytes) -> DebugData:
        _need(data, cls.SIZE, "debug data")
        v = _DEBUG.unpack(data[:cls.SIZE])
        return cls(status=(v[0], v[1]), analog=tuple(v[2:]))


LABEL_CHARS = 16  # label text length of an ``A`` answer (space padded, no NUL)


@dataclass(frozen=True, slots=True)
class DebugLabel:
    """``A`` answer: ``index`` (0–31) and its 16-char ``text`` (trailing spaces stripped)."""

    index: int
    text: str

    SIZE = 1 + LABEL_CHARS

    def pack(self) -> bytes:
        raw = self.text.encode("latin-1")
        if len(raw) > LABEL_CHARS or not 0 <= self.index <= 255:
            raise ProtocolError("label index or text out of range")
        return bytes((self.index,)) + raw.ljust(LABEL_CHARS, b" ")

    @classmethod
    def unpack(cls, data: bytes) -> DebugLabel:
        _need(data, cls.SIZE, "debug label")
        text = data[1:cls.SIZE].decode("latin-1").rstrip(" \0")
        return cls(data[0], text)


@dataclass(frozen=True, slots=True)
class Version:
    """``V`` answer (§6.4), 10 bytes.

    Attributes:
        sw_major, sw_minor: firmware version (0.70 → 0, 70).
        proto_major, proto_minor: serial protocol version.
        sw_patch: 0 = 'a', 1 = 'b', …
        reserved: the 5 version-dependent bytes after them.
    """

    sw_major: int
    sw_minor: int
    proto_major: int = 0
    proto_minor: int = 0
    sw_patch: int = 0
    reserved: tuple[int, ...] = (0, 0, 0, 0, 0)

    SIZE = 10

    @property
    def text(self) -> str:
        """``0.70d`` style version string."""
        patch = chr(ord("a") + self.sw_patch) if self.sw_patch < 26 else f"+{self.sw_patch}"
        return f"{self.sw_major}.{self.sw_minor:02d}{patch}"

    @property
    def number(self) -> tuple[int, int]:
        """(major, minor), for comparisons."""
        return (self.sw_major, self.sw_minor)

    def pack(self) -> bytes:
        vals = (self.sw_major, self.sw_minor, self.proto_major, self.proto_minor,
                self.sw_patch, *self.reserved)
        if len(vals) != self.SIZE or not all(0 <= v <= 255 for v in vals):
            raise ProtocolError("version fields out of range")
        return bytes(vals)

    @classmethod
    def unpack(cls, data: bytes) -> Version:
        _need(data, cls.SIZE, "version")
        return cls(data[0], data[1], data[2], data[3], data[4], tuple(data[5:10]))


def encode_rc_channels(channels: tuple[int, ...]) -> bytes:
    """``P`` payload: PPM_in as s16 LE (index 0 unused)."""
    try:
        return struct.pack(f"<{len(channels)}h", *channels)
    except struct.error as exc:
        raise ProtocolError(f"RC channel out of range: {exc}") from None


def decode_rc_channels(data: bytes) -> tuple[int, ...]:
    """``P`` payload → PPM_in values; floor(len/2) entries (one may be a padding 0, §6.3)."""
    n = len(data) // 2
    return struct.unpack(f"<{n}h", data[:2 * n])
