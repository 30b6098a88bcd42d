"""Messages of the MikroKopter FlightCtrl link.

Stick units are normalised: nick, roll and yaw in [-1, 1] (±1 = full deflection, ±120 FC stick
units), gas in [0, 1] (0 = stick fully down, StickGas 0; 1 = fully up, StickGas ≈ 240).
Positive nick = nose down (forward), positive roll = right side down, positive yaw = turn
counter-clockwise seen from above (the quadd convention). FC stick units have the same signs:
``fc = round(normalised × fc.stick_full_scale)`` (see ``quadd.drivers.mikrokopter``); a vehicle
whose FC is configured with other signs needs its RC channels reversed, not a driver change.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from quadd.msg.base import Message


@dataclass(frozen=True, kw_only=True, slots=True)
class FcRc(Message):
    """The pilot's sticks and switches as the FlightCtrl receives them (topic ``fc.rc``).

    Attributes:
        nick, roll, yaw: stick positions in [-1, 1].
        gas: throttle stick in [0, 1].
        autonomy: the pilot's autonomy switch (the RC channel named in config) is on.
        channels: raw PPM_in values (index 0 unused), FC stick units (≈ ±120).
        signal_ok: the receiver reports a valid signal.
    """

    nick: float
    roll: float
    yaw: float
    gas: float
    autonomy: bool
    channels: tuple[int, ...] = ()
    signal_ok: bool = True


@dataclass(frozen=True, kw_only=True, slots=True)
class FcStatus(Message):
    """FlightCtrl state from the debug data and the link (topic ``fc.status``).

    Attributes:
        firmware: version string from ``V`` (e.g. ``0.70d``), "" before it arrived.
        link_ok: frames arrive and ExternControl confirms come back.
        confirm_latency_s: last round trip of an ExternControl frame to its ``B`` confirm [s],
            to the read that found the confirm (the driver reads at the control ticks).
        battery_v: battery voltage [V].
        angle_nick_deg, angle_roll_deg: the FC's own integrated attitude [deg].
        receiver_level: RC signal quality (0–200).
        analog: all 32 debug values by label.
    """

    firmware: str = ""
    link_ok: bool = False
    confirm_latency_s: float = float("nan")
    battery_v: float = float("nan")
    angle_nick_deg: float = float("nan")
    angle_roll_deg: float = float("nan")
    receiver_level: int = 0
    analog: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True, slots=True)
class FcCommand(Message):
    """What the mixer asks the FlightCtrl to do (topic ``fc.command``); only the mixer publishes.

    Attributes:
        nick, roll, yaw: the program's offsets added to the pilot's sticks, in [-1, 1] stick
            units (the FC adds ExternControl Nick/Roll/Gier to its sticks).
        gas: the throttle the program wants, in [0, 1]; how the FC applies it depends on
            ``fc.gas_mode`` (stock firmware: a limit, ``min(pilot, gas)``; there 1.0 means
            "no limit").
        active: ExternControl Config bit 0; False = the pilot has full authority.
        pilot_gas: the pilot's throttle [0, 1] the mixer bounded ``gas`` against (NaN if
            unknown); a layout that sends gas as an *offset* to the pilot's stick (2.10a
            gas-add) must use this value, not a newer stick reading, so the ±20 % holds.
    """

    nick: float = 0.0
    roll: float = 0.0
    yaw: float = 0.0
    gas: float = 1.0
    active: bool = False
    pilot_gas: float = float("nan")
