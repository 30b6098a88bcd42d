"""MikroKopter FlightCtrl serial protocol: the pure codec (no I/O, no clock).

Spec: ``shared/protocols/mikrokopter.md``. Layers, bytes → frames → payloads:

* :mod:`.framing` — :func:`encode64` / :func:`decode64` (§3), :func:`crc` (§4),
  :func:`build_frame` / :func:`parse_frame`, :class:`FrameEncoder` (one command's frames) and
  :class:`FrameParser` (bytes in, frames out, resync, capped buffer) for
  ``'#' addr cmd data crc1 crc2 '\\r'`` (§2);
* :mod:`.payload` — the FC's structs, little-endian: :class:`ExternControl`,
  :class:`ExternControl210`, :class:`DebugData`, :class:`DebugLabel`, :class:`Version`,
  :func:`decode_rc_channels`, :func:`decode_confirm`, :func:`pack_extern` (§6, §9).

Import from here: ``from quadd.drivers import mkproto as mk``.
"""

from quadd.drivers.mkproto.framing import (
    ADDR_ANY,
    ADDR_FC,
    ADDR_NC,
    CHAR_MAX,
    CHAR_MIN,
    END,
    MAX_FRAME_LEN,
    START,
    ChecksumError,
    Frame,
    FrameEncoder,
    FrameParser,
    ProtocolError,
    build_frame,
    crc,
    decode64,
    encode64,
    parse_frame,
)
from quadd.drivers.mkproto.payload import (
    CONFIG_GAS_ADD,
    CONFIG_IGNORE_RC,
    CONFIG_VALID,
    DEBUG_CHANNELS,
    LABEL_CHARS,
    DebugData,
    DebugLabel,
    ExternControl,
    ExternControl210,
    Version,
    decode_confirm,
    decode_rc_channels,
    encode_rc_channels,
    pack_extern,
)

__all__ = [
    "ADDR_ANY",
    "ADDR_FC",
    "ADDR_NC",
    "CHAR_MAX",
    "CHAR_MIN",
    "CONFIG_GAS_ADD",
    "CONFIG_IGNORE_RC",
    "CONFIG_VALID",
    "DEBUG_CHANNELS",
    "END",
    "LABEL_CHARS",
    "MAX_FRAME_LEN",
    "START",
    "ChecksumError",
    "DebugData",
    "DebugLabel",
    "ExternControl",
    "ExternControl210",
    "Frame",
    "FrameEncoder",
    "FrameParser",
    "ProtocolError",
    "Version",
    "build_frame",
    "crc",
    "decode64",
    "decode_confirm",
    "decode_rc_channels",
    "encode64",
    "encode_rc_channels",
    "pack_extern",
    "parse_frame",
]
