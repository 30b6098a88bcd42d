"""The FlightCtrl's commands and sticks as quadd messages: ExternControl payloads, ``fc.rc``.

Pure functions of a message and the ``[fc]`` configuration (codec in
:mod:`quadd.drivers.mkproto`, protocol in ``shared/protocols/mikrokopter.md``).

Stick conventions (quadd normalised units ↔ FC stick units, same sign on every axis):

* Nick/Roll/Gier: ``fc = round(normalised × fc.stick_full_scale)``; FcCommand nick/roll/yaw are
  *offsets* the FC adds to the pilot's sticks (ExternControl Nick/Roll/Gier, clipped to s8).
* ``fc.rc``: nick/roll/yaw = PPM value / ``stick_full_scale`` clipped to [-1, 1];
  gas = (PPM + 120) / 240 clipped to [0, 1] (StickGas = PPM + 120 in the firmware);
  autonomy = the autonomy channel's value > 0.
* Gas, 0.7x layout: ExternControl Gas = round(gas × 240) clipped to 0…255 (StickGas units).
  Stock firmware uses it as a limit, ``min(pilot, gas)`` (``fc.gas_mode = "limit"``); a fork
  that sets it directly is ``"direct"`` — the bytes are the same, only the FC differs.
* Gas, 2.10a layout (§9, s8 in channel units): ``"limit"`` sends Gas = round(gas × 240) − 120
  as a maximum (Config = 0x01); ``"direct"`` uses the gas-add flag (Config = 0x03) with the
  difference to the pilot's last reported throttle, so that the FC's sum is the program's gas.
"""

from __future__ import annotations

import math

from quadd.config.devices import FcConfig
from quadd.drivers import mkproto as mk
from quadd.msg.fc import FcCommand, FcRc

#: StickGas = PPM throttle + 120 (fc.c); full throttle range is 240 StickGas units.
GAS_OFFSET = 120
GAS_RANGE = 240
#: Largest ExternControl s8 value (2.10a Gas: no limit in stock limit mode).
S8_MAX = 127


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _s8(x: float) -> int:
    r = round(x)
    return -128 if r < -128 else 127 if r > 127 else r


def extern_payload(cmd: FcCommand | None, layout: str, gas_mode: str, stick_full_scale: int,
                   frame: int, pilot_gas_ppm: int | None = None) -> bytes:
    """The ExternControl payload for ``cmd`` (None = neutral) — see the module docstring.

    Args:
        layout: ``"0.7x"`` (11 bytes) or ``"2.10a"`` (7 bytes).
        frame: Frame byte 0–255 (≠ 0 asks for a confirm).
        pilot_gas_ppm: the pilot's throttle channel [PPM units], for 2.10a ``"direct"``;
            None falls back to the limit rule.
    """
    if cmd is None or not cmd.active:
        return mk.pack_extern(0, 0, 0, 0, frame, 0, layout)
    fs = stick_full_scale
    nick, roll, gier = _s8(cmd.nick * fs), _s8(cmd.roll * fs), _s8(cmd.yaw * fs)
    gas_stick = round(_clip(cmd.gas, 0.0, 1.0) * GAS_RANGE)
    if layout == "0.7x":
        # limit mode: gas 1.0 is "no limit" — 255, above any StickGas, not the nominal 240,
        # which would cut a stick held past full scale
        no_limit = gas_mode == "limit" and cmd.gas >= 1.0
        gas_byte = 255 if no_limit else int(_clip(gas_stick, 0, 255))
        return mk.pack_extern(nick, roll, gier, gas_byte, frame, mk.CONFIG_VALID)
    if gas_mode == "direct" and (math.isfinite(cmd.pilot_gas) or pilot_gas_ppm is not None):
        # gas-add is an offset to the pilot's stick: take it against the stick the mixer
        # bounded the command with, not a newer reading, or a moving stick adds to the ±20 %
        if math.isfinite(cmd.pilot_gas):
            pilot_stick = round(_clip(cmd.pilot_gas, 0.0, 1.0) * GAS_RANGE)
        else:
            assert pilot_gas_ppm is not None  # the branch's condition
            pilot_stick = pilot_gas_ppm + GAS_OFFSET
        gas = _s8(gas_stick - pilot_stick)
        config = mk.CONFIG_VALID | mk.CONFIG_GAS_ADD
    elif gas_mode == "limit" and cmd.gas >= 1.0:
        gas, config = S8_MAX, mk.CONFIG_VALID  # no limit, as 255 in the 0.7x layout
    else:
        gas, config = _s8(gas_stick - GAS_OFFSET), mk.CONFIG_VALID
    return mk.pack_extern(nick, roll, gier, gas, frame, config, "2.10a")


def rc_from_channels(channels: tuple[int, ...], cfg: FcConfig, stamp: float, seq: int,
                     signal_ok: bool) -> FcRc:
    """The pilot's sticks (``fc.rc``) from PPM_in values (index 0 unused; a channel beyond
    them reads 0)."""
    n = len(channels)
    nick, roll, yaw, gas, autonomy = (channels[k] if k < n else 0 for k in (
        cfg.channel_nick, cfg.channel_roll, cfg.channel_yaw, cfg.channel_gas,
        cfg.channel_autonomy))
    fs = cfg.stick_full_scale
    return FcRc(
        stamp=stamp, seq=seq,
        nick=_clip(nick / fs, -1.0, 1.0),
        roll=_clip(roll / fs, -1.0, 1.0),
        yaw=_clip(yaw / fs, -1.0, 1.0),
        gas=_clip((gas + GAS_OFFSET) / GAS_RANGE, 0.0, 1.0),
        autonomy=autonomy > 0,
        channels=tuple(channels), signal_ok=signal_ok,
    )
