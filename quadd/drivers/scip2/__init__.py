"""Hokuyo SCIP 2.0: the pure codec (no I/O, no clock), shared by the driver and the emulator.

Layers, bytes → replies → data (spec: ``shared/protocols/scip2.md``):

* :mod:`.chars` — sum chars and the 6-bit encodings (:func:`checksum`, :func:`encode_int` /
  :func:`decode_int`, :func:`encode_values` / :func:`decode_values`; §2, §3);
* :mod:`.framing` — :class:`ReplyParser`: bytes in, complete verified :class:`Reply` objects
  out, resynchronising after a bad reply, buffer capped; :func:`encode_reply` (§2);
* :mod:`.payload` — what replies mean and how commands are written: :func:`parse_info`,
  :class:`Geometry` (PP, plausibility-checked), :func:`check_version` (VV), :func:`parse_state`
  (II), :class:`ScanRequest`, :func:`decode_scan` / :func:`encode_scan`,
  :func:`encode_command` / :func:`parse_command` (§4, §5).

Import from here: ``from quadd.drivers import scip2`` or ``from quadd.drivers.scip2 import …``.
"""

from quadd.drivers.scip2.chars import (
    CHAR_OFFSET,
    DATA_LINE_CHARS,
    ScipError,
    checksum,
    decode_int,
    decode_values,
    encode_int,
    encode_values,
    split_data_lines,
    with_sum,
)
from quadd.drivers.scip2.framing import (
    ECHO_RE,
    INFO_COMMANDS,
    MAX_REPLY_BYTES,
    SCAN_COMMANDS,
    Reply,
    ReplyParser,
    encode_reply,
    split_commands,
)
from quadd.drivers.scip2.payload import (
    DEVICE_TIME_WRAP_MS,
    PP_BOUNDS,
    Command,
    Geometry,
    ScanData,
    ScanRequest,
    SensorState,
    check_version,
    decode_scan,
    encode_command,
    encode_scan,
    parse_command,
    parse_info,
    parse_state,
)

__all__ = [
    "CHAR_OFFSET",
    "DATA_LINE_CHARS",
    "DEVICE_TIME_WRAP_MS",
    "ECHO_RE",
    "INFO_COMMANDS",
    "MAX_REPLY_BYTES",
    "PP_BOUNDS",
    "SCAN_COMMANDS",
    "Command",
    "Geometry",
    "Reply",
    "ReplyParser",
    "ScanData",
    "ScanRequest",
    "ScipError",
    "SensorState",
    "check_version",
    "checksum",
    "decode_int",
    "decode_scan",
    "decode_values",
    "encode_command",
    "encode_int",
    "encode_reply",
    "encode_scan",
    "encode_values",
    "parse_command",
    "parse_info",
    "parse_state",
    "split_commands",
    "split_data_lines",
    "with_sum",
]
