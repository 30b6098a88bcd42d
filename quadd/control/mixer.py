"""The mixer: the only producer of :class:`~quadd.msg.fc.FcCommand` (docs/design.md, rule 8).

Pure code, time passed in. Per axis the program's *part* — what the FlightCtrl ends up
commanding minus what the pilot's stick alone would command — is at most ``max_fraction`` of
full deflection (nick/roll/yaw: of ±1; gas: of the 0..1 travel), and zero when

* the pilot's sticks (``fc.rc``) are missing, older than ``max_age_rc_s``, out of range,
  non-finite or the receiver reports no signal (then the command is neutral: ``active=False``);
* the pilot's autonomy switch is off, or the caller inhibits the program (overrun storm);
* that axis's demand is missing or non-finite, or the estimate it came from is older than the
  axis's maximum age (height for gas, yaw for yaw; nick and roll use the yaw age).

The FlightCtrl's own rules (protocols/mikrokopter.md §6.1) are modelled so the bound holds on
the vehicle, not only here: Nick/Roll/Gier are s8 offsets in stick units added to the pilot's
sticks (``stick_full_scale`` units = full deflection), and gas is a u8 in StickGas units
(0 … 2·stick_full_scale) that stock firmware applies as ``min(pilot, gas)`` (``"limit"``) and
some forks apply directly (``"direct"``). The mixer works on that integer grid, so the driver's
rounding reproduces the values exactly, and reports the part the FC will really apply. In limit
mode a command gas of 1.0 means "no limit" (the driver sends the u8 maximum), so gas can only
be taken *off* the pilot's stick: the window is [pilot − f, pilot]; in direct mode it is
[pilot − f, pilot + f].

When an axis becomes active its authority ramps from 0 to ``max_fraction`` over
``engage_ramp_s`` (bumpless engage and return from a stale input).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadd.config.control import MixerConfig
from quadd.config.devices import FcConfig
from quadd.msg.fc import FcCommand, FcRc

MAX_FRACTION_CAP = 0.20  # the program may never have more than ±20 % whatever the config says
RC_STICK_SLACK = 0.1  # receivers overshoot full scale a little (±132 of ±120 PPM is plausible)
RC_GAS_MAX = 1.05  # StickGas = PPM + 120 reaches ≈ 247/240; beyond that the reading is bogus
U8_MAX = 255  # the ExternControl Gas byte; in limit mode the maximum lifts the limit
EPS = 1e-9  # float slack when converting a fraction to whole FC units
AXES = ("nick", "roll", "yaw", "gas")
DEMAND_CLIP = 2.0  # demands are clipped to ±2 before any rounding: a huge value cannot overflow

#: The parameters' defaults: the configuration's, declared there once.
_MIX, _FC = MixerConfig(), FcConfig()


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class Demand:
    """What the controllers want this tick; None means no demand on that axis.

    Attributes:
        nick, roll, yaw: wanted offsets, normalised stick units.
        gas: wanted absolute throttle [0, 1].
        nick_stamp, roll_stamp, yaw_stamp, gas_stamp: ``stamp`` of the estimate each demand
            was computed from [s] (height for gas); the mixer checks its age.
    """

    nick: float | None = None
    nick_stamp: float = math.nan
    roll: float | None = None
    roll_stamp: float = math.nan
    yaw: float | None = None
    yaw_stamp: float = math.nan
    gas: float | None = None
    gas_stamp: float = math.nan


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class MixResult:
    """The command and what it means on the vehicle.

    Attributes:
        command: the FcCommand to publish.
        nick, roll, yaw, gas: the program's part per axis as the FC will apply it, normalised.
        fraction: max |part| over the axes (stick range 1.0 on every axis).
        stale: names of too-old or invalid inputs (``rc``, ``height``, ``yaw``, ``nick``,
            ``roll``) among those this tick needed.
        engaged: at least one axis had program authority this tick.
    """

    command: FcCommand
    nick: float
    roll: float
    yaw: float
    gas: float
    fraction: float
    stale: tuple[str, ...]
    engaged: bool


class Mixer:
    """Clamps and ages the controllers' demands into the one FcCommand.

    Args:
        max_fraction: program part limit, (0, 0.20].
        gas_mode: ``"limit"`` (stock firmware) or ``"direct"``.
        max_age_rc_s, max_age_height_s, max_age_yaw_s: input ages [s] beyond which the
            dependent parts are zero.
        engage_ramp_s: authority ramp time [s] when an axis becomes active; 0 = at once.
        stick_full_scale: FC stick units of full deflection (``fc.stick_full_scale``).

    Raises:
        ValueError: a limit outside (0, 0.20], an unknown gas mode, a non-positive age.

    The parameters default to ``[control.mixer]``'s and ``[fc]``'s values.
    """

    def __init__(self, max_fraction: float = _MIX.max_fraction, gas_mode: str = _FC.gas_mode,
                 max_age_rc_s: float = _MIX.max_age_rc_s,
                 max_age_height_s: float = _MIX.max_age_height_s,
                 max_age_yaw_s: float = _MIX.max_age_yaw_s,
                 engage_ramp_s: float = _MIX.engage_ramp_s,
                 stick_full_scale: int = _FC.stick_full_scale) -> None:
        if not 0 < max_fraction <= MAX_FRACTION_CAP:
            raise ValueError(f"max_fraction must be in (0, {MAX_FRACTION_CAP}], "
                             f"got {max_fraction!r}")
        if gas_mode not in ("limit", "direct"):
            raise ValueError(f"gas_mode must be 'limit' or 'direct', got {gas_mode!r}")
        for name, v in (("max_age_rc_s", max_age_rc_s), ("max_age_height_s", max_age_height_s),
                        ("max_age_yaw_s", max_age_yaw_s)):
            if not v > 0:
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not engage_ramp_s >= 0:
            raise ValueError(f"engage_ramp_s must be ≥ 0, got {engage_ramp_s!r}")
        if stick_full_scale < 1:
            raise ValueError(f"stick_full_scale must be ≥ 1, got {stick_full_scale!r}")
        self.max_fraction = max_fraction
        self.gas_mode = gas_mode
        self.max_age_rc_s = max_age_rc_s
        self.max_age = {"nick": max_age_yaw_s, "roll": max_age_yaw_s, "yaw": max_age_yaw_s,
                        "gas": max_age_height_s}
        self._age_yaw, self._age_gas = max_age_yaw_s, max_age_height_s  # (the mix's look-ups)
        self.engage_ramp_s = engage_ramp_s
        self.stick_fs = stick_full_scale
        self.gas_fs = 2 * stick_full_scale  # StickGas = PPM + full scale: 0 … 2·full scale
        self._since: dict[str, float | None] = dict.fromkeys(AXES)

    @classmethod
    def from_config(cls, cfg: MixerConfig, gas_mode: str,
                    stick_full_scale: int = _FC.stick_full_scale) -> Mixer:
        """The mixer of ``[control.mixer]`` with ``fc.gas_mode`` and ``fc.stick_full_scale``."""
        return cls(cfg.max_fraction, gas_mode, cfg.max_age_rc_s, cfg.max_age_height_s,
                   cfg.max_age_yaw_s, cfg.engage_ramp_s, stick_full_scale)

    # -- queries (no state change) ---------------------------------------------------------------
    def rc_usable(self, now: float, rc: FcRc | None) -> bool:
        """The pilot's sticks are present, fresh, finite, in range and the receiver has signal."""
        if rc is None or not rc.signal_ok or not _fresh(now, rc.stamp, self.max_age_rc_s):
            return False
        # |v| <= limit is False for a NaN, and an infinity exceeds the limit: finite and in range
        lim = 1 + RC_STICK_SLACK
        return (abs(rc.nick) <= lim and abs(rc.roll) <= lim and abs(rc.yaw) <= lim
                and 0.0 <= rc.gas <= RC_GAS_MAX)

    def fresh(self, axis: str, now: float, stamp: float) -> bool:
        """The estimate behind ``axis`` (stamped ``stamp``) is young enough at ``now``."""
        age, max_age_s = now - stamp, self.max_age[axis]  # (:func:`_fresh` in line)
        return math.isfinite(age) and -max_age_s <= age <= max_age_s

    def authority(self, axis: str, now: float) -> float:
        """|part| allowed on ``axis`` now (0 if it is not active yet)."""
        since = self._since[axis]
        if since is None:
            return 0.0
        if self.engage_ramp_s <= 0:
            return self.max_fraction
        return self.max_fraction * min(1.0, max(0.0, now - since) / self.engage_ramp_s)

    def gas_window(self, now: float, pilot_gas: float) -> tuple[float, float]:
        """The throttle range [0, 1] the gas demand will be clamped into now."""
        lo_u, hi_u = self._gas_window_units(round(pilot_gas * self.gas_fs),
                                            self.authority("gas", now))
        return lo_u / self.gas_fs, min(1.0, hi_u / self.gas_fs)

    def _gas_window_units(self, pilot_u: int, authority: float) -> tuple[int, int]:
        """[lo, hi] of the Gas byte around the pilot's StickGas ``pilot_u``."""
        a_u = authority * self.gas_fs
        # a reading at full scale may be a clipped one: the true StickGas can be higher
        # (PPM overshoot), so the floor of the window assumes the worst case
        true_max_u = U8_MAX if pilot_u >= self.gas_fs else pilot_u
        hi = pilot_u if self.gas_mode == "limit" else min(U8_MAX, math.floor(pilot_u + a_u + EPS))
        return min(hi, max(0, math.ceil(true_max_u - a_u - EPS))), hi

    # -- the mix ---------------------------------------------------------------------------------
    def mix(self, now: float, seq: int, rc: FcRc | None, demand: Demand,
            inhibit: bool = False, rc_ok: bool | None = None) -> MixResult:
        """The command for this tick (stamped ``now``, sequence ``seq``).

        Args:
            now: current time [s] on the injected clock.
            rc: the latest pilot sticks, or None.
            demand: the controllers' outputs and the stamps of their inputs.
            inhibit: hold every part at zero (the loop's overrun-storm failsafe).
            rc_ok: :meth:`rc_usable` of ``now`` and ``rc`` if the caller has it already
                (None: checked here).
        """
        if not (self.rc_usable(now, rc) if rc_ok is None else rc_ok):
            return self._neutral(now, seq, ("rc",))
        assert rc is not None
        if not rc.autonomy or inhibit:
            return self._neutral(now, seq, ())
        stale: list[str] = []
        fs, age = self.stick_fs, self._age_yaw
        nick = self._stick_units("nick", age, now, demand.nick, demand.nick_stamp, stale) / fs
        roll = self._stick_units("roll", age, now, demand.roll, demand.roll_stamp, stale) / fs
        yaw = self._stick_units("yaw", age, now, demand.yaw, demand.yaw_stamp, stale) / fs
        # gas, in StickGas units, as the firmware applies it
        pilot_u = round(rc.gas * self.gas_fs)
        authority = self._authority("gas", self._age_gas, now, demand.gas, demand.gas_stamp,
                                    stale)
        if authority is not None:
            lo, hi = self._gas_window_units(pilot_u, authority)
            assert demand.gas is not None
            want_gas = max(-DEMAND_CLIP, min(DEMAND_CLIP, demand.gas))
            gas_u = max(lo, min(hi, round(want_gas * self.gas_fs)))
        else:
            gas_u = U8_MAX if self.gas_mode == "limit" else pilot_u
        if self.gas_mode == "limit":
            # ≥ full scale means no limit: the driver sends U8_MAX
            gas_cmd = 1.0 if gas_u >= self.gas_fs else gas_u / self.gas_fs
            applied_u = min(pilot_u, U8_MAX if gas_u >= self.gas_fs else gas_u)
        else:
            gas_cmd = gas_u / self.gas_fs
            applied_u = gas_u
        gas = (applied_u - pilot_u) / self.gas_fs
        cmd = FcCommand(stamp=now, seq=seq, nick=nick, roll=roll, yaw=yaw, gas=gas_cmd,
                        active=True, pilot_gas=pilot_u / self.gas_fs)
        since = self._since
        engaged = (since["nick"] is not None or since["roll"] is not None
                   or since["yaw"] is not None or since["gas"] is not None)
        return MixResult(command=cmd, nick=nick, roll=roll, yaw=yaw, gas=gas,
                         fraction=max(abs(nick), abs(roll), abs(yaw), abs(gas)),
                         stale=tuple(stale), engaged=engaged)

    def neutral(self, now: float, seq: int) -> FcCommand:
        """The neutral command (pilot has full authority); resets every ramp."""
        return self._neutral(now, seq, ()).command

    def _stick_units(self, axis: str, max_age_s: float, now: float, want: float | None,
                     stamp: float, stale: list[str]) -> int:
        """The part of stick axis ``axis`` in whole FC stick units (0 without a usable
        demand)."""
        authority = self._authority(axis, max_age_s, now, want, stamp, stale)
        if authority is None:
            return 0
        assert want is not None
        lim = math.floor(authority * self.stick_fs + EPS)
        want = max(-DEMAND_CLIP, min(DEMAND_CLIP, want))
        return max(-lim, min(lim, round(want * self.stick_fs)))

    def _authority(self, axis: str, max_age_s: float, now: float, want: float | None,
                   stamp: float, stale: list[str]) -> float | None:
        """:meth:`authority` on ``axis`` now if it has a usable demand (finite, from an
        estimate at most ``max_age_s`` old: :meth:`fresh` in line), else None; keeps its
        ramp start."""
        if want is None or not math.isfinite(want):
            self._since[axis] = None
            return None
        age = now - stamp
        if not (math.isfinite(age) and -max_age_s <= age <= max_age_s):
            stale.append("height" if axis == "gas" else axis)
            self._since[axis] = None
            return None
        since = self._since[axis]
        if since is None:
            self._since[axis] = since = now
        if self.engage_ramp_s <= 0:
            return self.max_fraction
        return self.max_fraction * min(1.0, max(0.0, now - since) / self.engage_ramp_s)

    def _neutral(self, now: float, seq: int, stale: tuple[str, ...]) -> MixResult:
        self._since = dict.fromkeys(AXES)
        cmd = FcCommand(stamp=now, seq=seq, active=False)
        return MixResult(command=cmd, nick=0.0, roll=0.0, yaw=0.0, gas=0.0, fraction=0.0,
                         stale=stale, engaged=False)


def _fresh(now: float, stamp: float, max_age_s: float) -> bool:
    """``stamp`` is at most ``max_age_s`` old at ``now`` (and not from the far future)."""
    age = now - stamp
    return math.isfinite(age) and -max_age_s <= age <= max_age_s
