"""Xbus messages other than MTData: identifiers, configuration builders, replies (§3, §4, §7).

* :class:`MID` — the message identifiers of the legacy MTi-G; a host message is acknowledged by
  MID + 1, a failure by Error (0x42) with a 1-byte code (:func:`error_message`);
* :func:`period_ticks`, :func:`set_period`, :func:`set_output_mode`, :func:`set_output_settings`
  — the frames that configure the measurement (sent in the Config state);
* :class:`Configuration` — the 118-byte Configuration (0x0D) payload (§7): the host reads
  mode, settings and MTData length from it.

Every multi-byte field is big-endian (§1).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum

from quadd.drivers.xbus.framing import XbusError, encode_frame

#: Period unit of SetPeriod: 1/115200 s (§4).
PERIOD_CLOCK_HZ = 115200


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

#: Error codes of the Error message (0x42), §4.
ERROR_CODES: Mapping[int, str] = {
    0x03: "period invalid",
    0x04: "message invalid or not implemented",
    0x1E: "timer overflow",
    0x20: "baud rate invalid",
    0x21: "parameter invalid",
}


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
    """The SetOutputMode (0xD0) frame for the u16 ``mode`` (:class:`~.mtdata.Mode` bits)."""
    return encode_frame(MID.SET_OUTPUT_MODE, struct.pack(">H", mode))


def set_output_settings(settings: int) -> bytes:
    """The SetOutputSettings (0xD2) frame for the u32 ``settings`` (:class:`~.mtdata.Settings`)."""
    return encode_frame(MID.SET_OUTPUT_SETTINGS, struct.pack(">I", settings))


def set_period(ticks: int) -> bytes:
    """The SetPeriod (0x04) frame for a u16 period [1/115200 s] (see :func:`period_ticks`)."""
    return encode_frame(MID.SET_PERIOD, struct.pack(">H", ticks))


def error_message(data: bytes) -> tuple[int, str]:
    """(code, description) of an Error (0x42) payload; unknown codes are named as such."""
    if len(data) < 1:
        return -1, "empty error message"
    code = data[0]
    return code, ERROR_CODES.get(code, f"unknown error 0x{code:02X}")


#: Size of the Configuration message (0x0D) payload, §7.
CONFIGURATION_LEN = 118
#: §7 field by field: master id u32, period u16, skip factor u16, SyncIn mode u16, SyncIn skip
#: u16, SyncIn offset u32, date 8 s, time 8 s, reserved 32 s + 32 s, number of devices u16
#: (index 10), device id u32 (11), MTData length u16 (12), mode u16 (13), settings u32 (14),
#: reserved 8 s.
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
