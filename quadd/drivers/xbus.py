"""XSens MT binary protocol (Xbus) for the legacy MTi-G: frames, incremental parser, MTData.

Pure code over bytes (no I/O, no clock). Spec: ``protocols/xsens-mt.md`` (MT0100P message
structure p. 25–29; CMT/ethz field layouts). Layers:

* :func:`encode_frame` / :class:`XbusParser` — ``FA BID MID LEN [EXT_H EXT_L] DATA… CS``, with
  extended length (§2), checksum ``(BID+MID+LEN[+EXT]+ΣDATA+CS) & 0xFF == 0``, resync on the
  preamble discarding only the rejected 0xFA (§2), and a capped buffer.
* :class:`MtLayout` / :func:`decode_mtdata` / :func:`encode_mtdata` — the MTData (0x32)
  payload for an output mode (u16) and output settings (u32), float32 format only (§5, §6).
* Small builders for the configuration messages and the Error message (§4).

Every multi-byte field is big-endian (§1).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum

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
#: Period unit of SetPeriod: 1/115200 s (§4).
PERIOD_CLOCK_HZ = 115200


class XbusError(ValueError):
    """Bytes or values that are not a valid Xbus frame / MTData payload."""


class MID(IntEnum):
    """Message identifiers used with the legacy MTi-G (§4). Acks are MID + 1."""

    REQ_DID = 0x00
    DEVICE_ID = 0x01
    SET_PERIOD = 0x04
    PERIOD_ACK = 0x05
    REQ_CONFIGURATION = 0x0C
    CONFIGURATION = 0x0D
    GOTO_MEASUREMENT = 0x10
    GOTO_MEASUREMENT_ACK = 0x11
    REQ_FW_REV = 0x12
    FIRMWARE_REV = 0x13
    SET_BAUDRATE = 0x18
    BAUDRATE_ACK = 0x19
    REQ_PRODUCT_CODE = 0x1C
    PRODUCT_CODE = 0x1D
    GOTO_CONFIG = 0x30
    GOTO_CONFIG_ACK = 0x31
    MTDATA = 0x32
    REQ_DATA = 0x34
    WAKEUP = 0x3E
    WAKEUP_ACK = 0x3F
    RESET = 0x40
    RESET_ACK = 0x41
    ERROR = 0x42
    SET_OUTPUT_MODE = 0xD0
    OUTPUT_MODE_ACK = 0xD1
    SET_OUTPUT_SETTINGS = 0xD2
    OUTPUT_SETTINGS_ACK = 0xD3
    SET_OUTPUT_SKIP_FACTOR = 0xD4
    OUTPUT_SKIP_FACTOR_ACK = 0xD5


#: MIDs a device sends to the host (what a host-side parser accepts).
DEVICE_MIDS = frozenset({
    MID.DEVICE_ID, MID.PERIOD_ACK, MID.CONFIGURATION, MID.GOTO_MEASUREMENT_ACK,
    MID.FIRMWARE_REV, MID.BAUDRATE_ACK, MID.PRODUCT_CODE, MID.GOTO_CONFIG_ACK, MID.MTDATA,
    MID.WAKEUP, MID.RESET_ACK, MID.ERROR, MID.OUTPUT_MODE_ACK, MID.OUTPUT_SETTINGS_ACK,
    MID.OUTPUT_SKIP_FACTOR_ACK,
})
#: MIDs a host sends to the device (what the emulator's parser accepts).
HOST_MIDS = frozenset({
    MID.REQ_DID, MID.SET_PERIOD, MID.REQ_CONFIGURATION, MID.GOTO_MEASUREMENT, MID.REQ_FW_REV,
    MID.SET_BAUDRATE, MID.REQ_PRODUCT_CODE, MID.GOTO_CONFIG, MID.REQ_DATA, MID.WAKEUP_ACK,
    MID.RESET, MID.SET_OUTPUT_MODE, MID.SET_OUTPUT_SETTINGS, MID.SET_OUTPUT_SKIP_FACTOR,
})

#: Error codes of the Error message (0x42), §4.
ERROR_CODES: Mapping[int, str] = {
    0x03: "period invalid",
    0x04: "message invalid or not implemented",
    0x1E: "timer overflow",
    0x20: "baud rate invalid",
    0x21: "parameter invalid",
}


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
        self.discarded_bytes += n
        self._discarding = True

    def _header_ok(self, bid: int, mid: int, n: int, extended: bool) -> bool:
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


# -- MTData (MID 0x32) ---------------------------------------------------------------------
class Mode(IntEnum):
    """Output mode bits (SetOutputMode, u16), §5."""

    TEMPERATURE = 0x0001
    CALIBRATED = 0x0002
    ORIENTATION = 0x0004
    AUXILIARY = 0x0008
    POSITION = 0x0010
    VELOCITY = 0x0020
    STATUS = 0x0800
    RAW_GPS = 0x1000
    RAW_INERTIAL = 0x4000


class Settings(IntEnum):
    """Output settings bits and fields (SetOutputSettings, u32), §5."""

    TIMESTAMP_MASK = 0x0003
    TIMESTAMP_COUNTER = 0x0001
    TIMESTAMP_UTC = 0x0002
    ORIENT_MASK = 0x000C
    ORIENT_QUATERNION = 0x0000
    ORIENT_EULER = 0x0004
    ORIENT_MATRIX = 0x0008
    NO_ACC = 0x0010
    NO_GYR = 0x0020
    NO_MAG = 0x0040
    FORMAT_MASK = 0x0300
    NO_AIN1 = 0x0400
    NO_AIN2 = 0x0800
    NED = 0x80000000


#: Mode 0x0006 + settings 0x05: calibrated acc/gyr/mag, Euler, sample counter (§5, 50 bytes).
MODE_CALIBRATED_ORIENTATION = Mode.CALIBRATED | Mode.ORIENTATION


@dataclass(frozen=True, slots=True)
class MtData:
    """One decoded MTData payload; fields absent from the layout are None.

    Units as sent by the device (§6): ``temperature_c`` [°C]; ``acc`` [m/s²], ``gyr`` [rad/s],
    ``mag`` [a.u.] in the sensor frame; ``quaternion`` (w, x, y, z); ``euler_deg`` (roll,
    pitch, yaw) [deg]; ``matrix`` (a … i) as sent; ``analog`` (ain1, ain2) u16 (absent ones
    omitted); ``position`` (lat [deg], lon [deg], alt [m]); ``velocity`` [m/s], global frame;
    ``status`` u8; ``sample_counter`` u16; ``utc`` (ns, year, month, day, hour, minute, second,
    flags); ``raw_inertial`` 10 × u16; ``raw_gps`` 13 raw values (§6 row 2).
    """

    raw_inertial: tuple[int, ...] | None = None
    raw_gps: tuple[int, ...] | None = None
    temperature_c: float | None = None
    acc: tuple[float, float, float] | None = None
    gyr: tuple[float, float, float] | None = None
    mag: tuple[float, float, float] | None = None
    quaternion: tuple[float, float, float, float] | None = None
    euler_deg: tuple[float, float, float] | None = None
    matrix: tuple[float, ...] | None = None
    analog: tuple[int, ...] | None = None
    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    status: int | None = None
    sample_counter: int | None = None
    utc: tuple[int, ...] | None = None


#: Fields decoded as a single value rather than a tuple.
_SCALARS = frozenset({"temperature_c", "status", "sample_counter"})


class MtLayout:
    """Where each MTData field sits for one output mode and settings (float32 format).

    Attributes:
        mode, settings: the u16 mode and u32 settings.
        length: payload length [bytes] the device sends.
        struct: the big-endian :class:`struct.Struct` of the whole payload.
        slices: (field name, first value index, value count) in payload order.

    Raises:
        XbusError: a combination the device refuses or this codec does not decode
            (fixed-point/double formats, raw inertial with calibrated/orientation, the reserved
            timestamp/orientation codes).
    """

    def __init__(self, mode: int, settings: int) -> None:
        if not (0 <= mode <= 0xFFFF and 0 <= settings <= 0xFFFFFFFF):
            raise XbusError("mode must be u16 and settings u32")
        if settings & Settings.FORMAT_MASK:
            raise XbusError(f"number format {(settings >> 8) & 3} not supported (float32 only)")
        if mode & Mode.RAW_INERTIAL and mode & (Mode.CALIBRATED | Mode.ORIENTATION):
            raise XbusError("raw inertial output cannot be combined with calibrated/orientation")
        self.mode, self.settings = mode, settings
        parts: list[tuple[str, str]] = []
        if mode & Mode.RAW_INERTIAL:
            parts.append(("raw_inertial", "10H"))
        if mode & Mode.RAW_GPS:
            parts.append(("raw_gps", "HBI6i3IB"))
        if mode & Mode.TEMPERATURE:
            parts.append(("temperature_c", "f"))
        if mode & Mode.CALIBRATED:
            for name, bit in (("acc", Settings.NO_ACC), ("gyr", Settings.NO_GYR),
                              ("mag", Settings.NO_MAG)):
                if not settings & bit:
                    parts.append((name, "3f"))
        if mode & Mode.ORIENTATION:
            orient = settings & Settings.ORIENT_MASK
            if orient == Settings.ORIENT_QUATERNION:
                parts.append(("quaternion", "4f"))
            elif orient == Settings.ORIENT_EULER:
                parts.append(("euler_deg", "3f"))
            elif orient == Settings.ORIENT_MATRIX:
                parts.append(("matrix", "9f"))
            else:
                raise XbusError("orientation mode 11 is reserved")
        if mode & Mode.AUXILIARY:
            ain = 2 - bool(settings & Settings.NO_AIN1) - bool(settings & Settings.NO_AIN2)
            if ain:
                parts.append(("analog", f"{ain}H"))
        if mode & Mode.POSITION:
            parts.append(("position", "3f"))
        if mode & Mode.VELOCITY:
            parts.append(("velocity", "3f"))
        if mode & Mode.STATUS:
            parts.append(("status", "B"))
        stamp = settings & Settings.TIMESTAMP_MASK
        if stamp == Settings.TIMESTAMP_COUNTER:
            parts.append(("sample_counter", "H"))
        elif stamp == Settings.TIMESTAMP_UTC:
            parts.append(("utc", "IH6B"))
        elif stamp:
            raise XbusError("timestamp mode 11 is reserved")
        self.struct = struct.Struct(">" + "".join(f for _, f in parts))
        self.length = self.struct.size
        slices = []
        k = 0
        for name, fmt in parts:
            count = len(struct.unpack(">" + fmt, bytes(struct.calcsize(">" + fmt))))
            slices.append((name, k, count))
            k += count
        self.slices: tuple[tuple[str, int, int], ...] = tuple(slices)

    def __repr__(self) -> str:
        return f"MtLayout(mode=0x{self.mode:04X}, settings=0x{self.settings:08X}, " \
               f"length={self.length})"


def decode_mtdata(layout: MtLayout, data: bytes) -> MtData:
    """Decode an MTData payload laid out by ``layout``.

    Raises:
        XbusError: ``len(data)`` is not ``layout.length`` (another configuration, or corrupt).
    """
    if len(data) != layout.length:
        raise XbusError(f"MTData of {len(data)} bytes, expected {layout.length} for {layout!r}")
    values = layout.struct.unpack(data)
    kw: dict[str, object] = {}
    for name, k, count in layout.slices:
        kw[name] = values[k] if name in _SCALARS else values[k:k + count]
    return MtData(**kw)  # type: ignore[arg-type]


def encode_mtdata(layout: MtLayout, sample: MtData) -> bytes:
    """The MTData payload of ``sample`` for ``layout`` (floats rounded to float32).

    Raises:
        XbusError: a field the layout needs is None, has the wrong count, or is out of range.
    """
    values: list[object] = []
    for name, _, count in layout.slices:
        v = getattr(sample, name)
        if v is None:
            raise XbusError(f"MTData field {name!r} required by {layout!r} is missing")
        if name in _SCALARS:
            v = (v,)
        if len(v) != count:
            raise XbusError(f"MTData field {name!r} needs {count} values, got {len(v)}")
        values.extend(v)
    try:
        return layout.struct.pack(*values)
    except struct.error as exc:
        raise XbusError(f"MTData value out of range: {exc}") from None


# -- configuration and status messages (§4) -------------------------------------------------
def period_ticks(rate_hz: float) -> int:
    """The SetPeriod value [1/115200 s] nearest to ``rate_hz``.

    Raises:
        XbusError: the rate does not give a u16 period ≥ 1.
    """
    if not rate_hz > 0:
        raise XbusError(f"rate must be > 0 Hz, got {rate_hz!r}")
    ticks = round(PERIOD_CLOCK_HZ / rate_hz)
    if not 1 <= ticks <= 0xFFFF:
        raise XbusError(f"rate {rate_hz} Hz gives period {ticks}, outside 1…65535")
    return ticks


def set_output_mode(mode: int) -> bytes:
    return encode_frame(MID.SET_OUTPUT_MODE, struct.pack(">H", mode))


def set_output_settings(settings: int) -> bytes:
    return encode_frame(MID.SET_OUTPUT_SETTINGS, struct.pack(">I", settings))


def set_period(ticks: int) -> bytes:
    return encode_frame(MID.SET_PERIOD, struct.pack(">H", ticks))


def error_message(data: bytes) -> tuple[int, str]:
    """(code, description) of an Error (0x42) payload; unknown codes are named as such."""
    if len(data) < 1:
        return -1, "empty error message"
    code = data[0]
    return code, ERROR_CODES.get(code, f"unknown error 0x{code:02X}")


#: Size of the Configuration message (0x0D) payload, §7.
CONFIGURATION_LEN = 118
_CONFIG = struct.Struct(">IHHHHI8s8s32s32sHIHHI8s")


@dataclass(frozen=True, slots=True)
class Configuration:
    """The fields of the Configuration message (§7) a host needs."""

    master_id: int
    period: int
    skip_factor: int
    device_id: int
    data_length: int
    mode: int
    settings: int


def encode_configuration(c: Configuration) -> bytes:
    """The 118-byte Configuration payload (SyncIn, date/time and reserved fields zero)."""
    return _CONFIG.pack(c.master_id, c.period, c.skip_factor, 0, 0, 0, b"", b"", b"", b"", 1,
                        c.device_id, c.data_length, c.mode, c.settings, b"")


def decode_configuration(data: bytes) -> Configuration:
    """Decode a Configuration payload.

    Raises:
        XbusError: not 118 bytes.
    """
    if len(data) != CONFIGURATION_LEN:
        raise XbusError(f"Configuration of {len(data)} bytes, expected {CONFIGURATION_LEN}")
    v = _CONFIG.unpack(data)
    return Configuration(master_id=v[0], period=v[1], skip_factor=v[2], device_id=v[11],
                         data_length=v[12], mode=v[13], settings=v[14])
