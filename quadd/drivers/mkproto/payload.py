"""MikroKopter payloads: the structs carried in FlightCtrl frames (``mikrokopter.md`` §6, §9).

Every payload is a packed little-endian C struct of the FC (an AVR), decoded from a frame's
data (:class:`~quadd.drivers.mkproto.framing.Frame`), which includes the 0–2 zero padding bytes of
the base-64 coding: ``unpack`` reads the struct's size and ignores the rest.

==========================  ====  =====  ===============================================
struct                      cmd   bytes  what
==========================  ====  =====  ===============================================
:class:`ExternControl`      b     11     host → FC stick offsets, FC V0.7x–V2.08 (§6.1)
:class:`ExternControl210`   b     7      the same for FC V2.10a and later (§9)
confirm                     B     1      the Frame byte of an ExternControl, echoed
:class:`DebugData`          D     66     status flags and 32 analog s16 values (§6.2)
:class:`DebugLabel`         A     17     the name of one analog value
RC channels                 P     2·n    PPM inputs, s16 (§6.3)
:class:`Version`            V     10     firmware and protocol version (§6.4)
==========================  ====  =====  ===============================================
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from quadd.drivers.mkproto.framing import ProtocolError


def _need(data: bytes, n: int, what: str) -> None:
    """Raise :class:`ProtocolError` unless ``data`` holds the ``n`` bytes of a ``what``."""
    if len(data) < n:
        raise ProtocolError(f"{what} needs {n} bytes, got {len(data)}")


#: §6.1 in order: Digital[0] u8, Digital[1] u8, RemoteTasten u8, Nick s8, Roll s8, Gier s8,
#: Gas u8, Hight s8, free u8, Frame u8, Config u8.
_EXTERN_07 = struct.Struct("<BBBbbbBbBBB")
#: §9 (V2.10a+) in order: Nick s8, Roll s8, Gier s8, Gas s8, Frame u8, Config u8, free u8.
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


def pack_extern(nick: int, roll: int, gier: int, gas: int, frame: int, config: int,
                layout: str = "0.7x") -> bytes:
    """The payload of ``ExternControl`` (``layout`` ``"0.7x"``) or ``ExternControl210``
    (``"2.10a"``) with these fields and the others 0, without building the struct: the
    bytes of its :meth:`~ExternControl.pack`.

    Raises:
        ProtocolError: a field out of range.
    """
    try:
        if layout == "2.10a":
            return _EXTERN_210.pack(nick, roll, gier, gas, frame, config, 0)
        return _EXTERN_07.pack(0, 0, 0, nick, roll, gier, gas, 0, 0, frame, config)
    except struct.error as exc:
        raise ProtocolError(f"ExternControl field out of range: {exc}") from None


def decode_confirm(data: bytes) -> int:
    """The Frame byte echoed by a ``B`` confirm."""
    if not data:  # (_need's check in line: a confirm a control tick)
        raise ProtocolError("confirm needs 1 bytes, got 0")
    return data[0]


DEBUG_CHANNELS = 32  # Analog[32] of the debug struct (§6.2)
#: §6.2: Status[2] u8, Analog[32] s16.
_DEBUG = struct.Struct(f"<BB{DEBUG_CHANNELS}h")


@dataclass(frozen=True, slots=True)
class DebugData:
    """``D`` debug data (§6.2), 66 bytes: ``status`` (2 flag bytes) and ``analog`` (32 × s16)."""

    status: tuple[int, int] = (0, 0)
    analog: tuple[int, ...] = (0,) * DEBUG_CHANNELS

    SIZE = _DEBUG.size

    def pack(self) -> bytes:
        """The 66 payload bytes; raises :class:`ProtocolError` on a wrong count or range."""
        if len(self.analog) != DEBUG_CHANNELS:
            raise ProtocolError(f"debug data needs {DEBUG_CHANNELS} analog values")
        try:
            return _DEBUG.pack(*self.status, *self.analog)
        except struct.error as exc:
            raise ProtocolError(f"debug value out of range: {exc}") from None

    @classmethod
    def unpack(cls, data: bytes) -> DebugData:
        """From ≥ 66 decoded bytes (padding ignored)."""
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
        """Index byte and the text space padded to 16 chars (latin-1)."""
        raw = self.text.encode("latin-1")
        if len(raw) > LABEL_CHARS or not 0 <= self.index <= 255:
            raise ProtocolError("label index or text out of range")
        return bytes((self.index,)) + raw.ljust(LABEL_CHARS, b" ")

    @classmethod
    def unpack(cls, data: bytes) -> DebugLabel:
        """From ≥ 17 decoded bytes (padding ignored)."""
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
        """The 10 payload bytes; raises :class:`ProtocolError` if a field is not a u8."""
        vals = (self.sw_major, self.sw_minor, self.proto_major, self.proto_minor,
                self.sw_patch, *self.reserved)
        if len(vals) != self.SIZE or not all(0 <= v <= 255 for v in vals):
            raise ProtocolError("version fields out of range")
        return bytes(vals)

    @classmethod
    def unpack(cls, data: bytes) -> Version:
        """From ≥ 10 decoded bytes (padding ignored)."""
        _need(data, cls.SIZE, "version")
        return cls(data[0], data[1], data[2], data[3], data[4], tuple(data[5:10]))


def encode_rc_channels(channels: tuple[int, ...]) -> bytes:
    """``P`` payload: PPM_in as s16 LE (index 0 unused)."""
    try:
        return struct.pack(f"<{len(channels)}h", *channels)
    except struct.error as exc:
        raise ProtocolError(f"RC channel out of range: {exc}") from None


#: ``P`` payload layouts by channel count, each built once (a frame of 160 bytes holds ≤ 57).
_RC_STRUCTS: dict[int, struct.Struct] = {}


def decode_rc_channels(data: bytes) -> tuple[int, ...]:
    """``P`` payload → PPM_in values; floor(len/2) entries (one may be a padding 0, §6.3)."""
    n = len(data) // 2
    layout = _RC_STRUCTS.get(n)
    if layout is None:
        layout = _RC_STRUCTS[n] = struct.Struct(f"<{n}h")
    return layout.unpack_from(data)
