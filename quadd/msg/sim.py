"""Ground truth from the simulator (topic ``sim.truth``), recorded in the flight log."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.msg.base import Message


@dataclass(frozen=True, kw_only=True, slots=True)
class SimTruth(Message):
    """The simulated vehicle's true state.

    Attributes:
        x_m, y_m, z_m: position of the IMU origin in the map frame [m] (z above the floor).
        roll_rad, pitch_rad, yaw_rad: true attitude.
        vx_mps, vy_mps, vz_mps: velocity in the map frame [m/s].
        surface_z_m: height of the surface under the vehicle above the floor [m].
        event: scenario event starting at this instant ("" if none), e.g. ``yaw_disturbance``,
            ``release``, ``kidnap``.
    """

    x_m: float
    y_m: float
    z_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    vz_mps: float = 0.0
    surface_z_m: float = 0.0
    event: str = ""
