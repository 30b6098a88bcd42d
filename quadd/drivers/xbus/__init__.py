"""XSens MT binary protocol (Xbus) for the legacy MTi-G: the pure codec (no I/O, no clock).

Spec: ``shared/protocols/xsens-mt.md`` (MT0100P message structure p. 25–29; CMT/ethz field
layouts). Layers, bytes → frames → messages:

* :mod:`.framing` — :func:`encode_frame` / :class:`XbusParser`:
  ``FA BID MID LEN [EXT_H EXT_L] DATA… CS`` with resync on the preamble and a capped buffer (§2);
* :mod:`.messages` — :class:`MID`, the configuration builders (:func:`set_period`, …), the
  Error and Configuration payloads (§3, §4, §7);
* :mod:`.mtdata` — :class:`MtLayout` / :func:`decode_mtdata` / :func:`encode_mtdata`: the
  MTData (0x32) payload for an output mode and settings, float32 format (§5, §6).

Import from here: ``from quadd.drivers import xbus`` or ``from quadd.drivers.xbus import …``.
"""

from quadd.drivers.xbus.framing import (
    BID_MASTER,
    LEN_EXTENDED,
    MAX_DATA_LEN,
    MAX_FRAME_LEN,
    MAX_STANDARD_LEN,
    PREAMBLE,
    Frame,
    XbusError,
    XbusParser,
    checksum,
    encode_frame,
)
from quadd.drivers.xbus.messages import (
    CONFIGURATION_LEN,
    DEVICE_MIDS,
    ERROR_CODES,
    MID,
    PERIOD_CLOCK_HZ,
    Configuration,
    decode_configuration,
    encode_configuration,
    error_message,
    period_ticks,
    set_output_mode,
    set_output_settings,
    set_period,
)
from quadd.drivers.xbus.mtdata import Mode, MtData, MtLayout, Settings, decode_mtdata, encode_mtdata

__all__ = [
    "BID_MASTER",
    "CONFIGURATION_LEN",
    "DEVICE_MIDS",
    "ERROR_CODES",
    "LEN_EXTENDED",
    "MAX_DATA_LEN",
    "MAX_FRAME_LEN",
    "MAX_STANDARD_LEN",
    "MID",
    "PERIOD_CLOCK_HZ",
    "PREAMBLE",
    "Configuration",
    "Frame",
    "Mode",
    "MtData",
    "MtLayout",
    "Settings",
    "XbusError",
    "XbusParser",
    "checksum",
    "decode_configuration",
    "decode_mtdata",
    "encode_configuration",
    "encode_frame",
    "encode_mtdata",
    "error_message",
    "period_ticks",
    "set_output_mode",
    "set_output_settings",
    "set_period",
]
