"""The MTData (MID 0x32) payload of the legacy MTi-G, float32 format (``xsens-mt.md`` §5, §6).

The output mode (u16, SetOutputMode) and output settings (u32, SetOutputSettings) choose the
fields; enabled ones follow each other in this fixed order with no padding, big-endian::

    raw inertial 10×u16 | raw GPS (44 B) | temperature f | acc 3f, gyr 3f, mag 3f |
    quaternion 4f / Euler 3f / matrix 9f | analog ≤ 2×u16 | position 3f | velocity 3f |
    status u8 | sample counter u16 / UTC (12 B)

:class:`MtLayout` computes, once per configuration, the :class:`struct.Struct` of the whole
payload and where each field sits; :func:`decode_mtdata` / :func:`encode_mtdata` use it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from quadd.drivers.xbus.framing import XbusError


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
            # the number of values this field unpacks to: unpack zeros of its size
            count = len(struct.unpack(">" + fmt, bytes(struct.calcsize(">" + fmt))))
            slices.append((name, k, count))
            k += count
        self.slices: tuple[tuple[str, int, int], ...] = tuple(slices)

    def index(self, name: str) -> int | None:
        """The first value index of field ``name`` in ``struct.unpack``'s tuple (None: the
        layout has no such field); a streaming reader takes its fields from there directly."""
        for field, k, _ in self.slices:
            if field == name:
                return k
        return None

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
