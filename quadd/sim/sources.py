"""Where the emulators' data comes from: the world simulator, or a static scene.

Each emulator asks its source for the device's physical truth at a time on the injected
clock; the emulator alone turns it into the device's bytes (units, encodings, timing, faults).
The simulator's world implements these protocols; the static scenes below serve tests and
``quadd emulate`` without a world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

GRAVITY_MPS2 = 9.80665


class LaserSource(Protocol):
    """Ranges the laser measures."""

    def ranges(self, t: float, angles_rad: np.ndarray) -> np.ndarray:
        """Ranges [m] at time ``t`` [s] for beams at ``angles_rad`` (laser frame, CCW from x).

        Returns (N,) float64; NaN or inf where the beam gets no echo.
        """
        ...


@dataclass(frozen=True)
class ImuTruth:
    """What the IMU's sensors feel at one instant (body frame, x fwd, y left, z up).

    Attributes:
        acc_mps2: (3,) specific force [m/s²] (level at rest: (0, 0, +g)).
        gyro_radps: (3,) angular rate [rad/s].
        mag: (3,) magnetic field [a.u., earth field = 1].
        roll_rad, pitch_rad, yaw_rad: orientation (Z-Y-X Euler) — what the MTi-G's own
            filter reports.
    """

    acc_mps2: tuple[float, float, float]
    gyro_radps: tuple[float, float, float]
    mag: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


class ImuSource(Protocol):
    def imu(self, t: float) -> ImuTruth:
        """The IMU truth at time ``t`` [s] (noise is the source's business)."""
        ...


@dataclass(frozen=True)
class Sticks:
    """Stick values as the FlightCtrl's receiver sees them (PPM units, neutral 0, ±120)."""

    channels: tuple[int, ...]  # index 0 unused, like the FC's PPM_in[]


@dataclass(frozen=True)
class MixedControl:
    """What the FlightCtrl's own controller is commanded after mixing external control.

    Attributes:
        nick, roll, yaw: stick values after adding the external offsets [FC stick units].
        gas: throttle after the firmware's gas rule [0 … 240, StickGas units].
        external_active: external control was applied this cycle.
    """

    nick: float
    roll: float
    yaw: float
    gas: float
    external_active: bool


class VehicleSource(Protocol):
    """The vehicle as the FlightCtrl emulator sees it: the pilot's sticks in, mixed sticks out."""

    def rc(self, t: float) -> Sticks:
        """The pilot's sticks at time ``t`` [s]."""
        ...

    def command(self, t: float, mixed: MixedControl) -> None:
        """The FC's mixed control from time ``t`` on (drives the vehicle dynamics)."""
        ...


# -- static scenes -------------------------------------------------------------------------------
class RectangularRoom:
    """A level laser at ``(x, y)`` with yaw ``yaw_rad`` in an axis-aligned ``w × h`` room [m]."""

    def __init__(self, width_m: float = 8.0, depth_m: float = 5.0, x_m: float = 3.0,
                 y_m: float = 2.0, yaw_rad: float = 0.0) -> None:
        self.width_m, self.depth_m = width_m, depth_m
        self.x_m, self.y_m, self.yaw_rad = x_m, y_m, yaw_rad

    def ranges(self, t: float, angles_rad: np.ndarray) -> np.ndarray:
        a = np.asarray(angles_rad, dtype=np.float64) + self.yaw_rad
        c, s = np.cos(a), np.sin(a)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(c > 0, (self.width_m - self.x_m) / c, np.where(c < 0, -self.x_m / c,
                                                                           np.inf))
            ty = np.where(s > 0, (self.depth_m - self.y_m) / s, np.where(s < 0, -self.y_m / s,
                                                                           np.inf))
        return np.minimum(tx, ty)


class LevelAtRest:
    """An IMU lying level and still, heading ``yaw_rad``."""

    def __init__(self, yaw_rad: float = 0.0) -> None:
        self.yaw_rad = yaw_rad

    def imu(self, t: float) -> ImuTruth:
        return ImuTruth(
            acc_mps2=(0.0, 0.0, GRAVITY_MPS2), gyro_radps=(0.0, 0.0, 0.0),
            mag=(math.cos(self.yaw_rad), -math.sin(self.yaw_rad), 0.0),
            roll_rad=0.0, pitch_rad=0.0, yaw_rad=self.yaw_rad,
        )


class StaticPilot:
    """A pilot holding fixed sticks (default: neutral, gas low, autonomy switch on).

    Records the last mixed control so that tests can see what the FC would do.
    """

    def __init__(self, channels: tuple[int, ...] = (0, 0, 0, -120, 0, 120, 0, 0, 0)) -> None:
        self.channels = channels
        self.last: MixedControl | None = None
        self.history: list[tuple[float, MixedControl]] = []

    def rc(self, t: float) -> Sticks:
        return Sticks(self.channels)

    def command(self, t: float, mixed: MixedControl) -> None:
        self.last = mixed
        if len(self.history) < 10000:
            self.history.append((t, mixed))
