"""The simulated quadrotor: the FlightCtrl's own attitude loop as first-order lags.

The FlightCtrl stabilises attitude itself; what the rest of the system sees is

* roll and pitch that follow the (mixed) roll and nick sticks through a first-order lag
  (``tau_att_s``), full stick = ``tilt_full_rad``;
* a yaw *rate* that follows the yaw stick through a lag (``tau_yaw_s``), full stick =
  ``yaw_rate_full_radps``;
* thrust along body z proportional to gas through a motor lag: ``hover_gas`` StickGas units
  balance gravity, below ``idle_gas`` the motors are off;
* linear drag, and the floor: standing on it the IMU origin is ``rest_height_m`` above it.

Sign conventions (quadd's, see :mod:`quadd.msg.fc`): positive nick = nose down → accelerate
forward (+x body) = positive pitch; positive roll = right side down → accelerate to −y body =
positive roll; positive yaw stick = counter-clockwise yaw rate. Attitude is Z-Y-X Euler
(yaw about z up, then pitch, then roll); body frame x forward, y left, z up.

Pure code: :meth:`VehicleModel.step` integrates ``dt`` seconds (semi-implicit Euler); time is
passed in by :class:`~quadd.sim.worldproc.WorldSim`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from quadd.config.sim import VehicleSimConfig
from quadd.sim.sources import GRAVITY_MPS2, MixedControl

#: FlightCtrl stick units of full nick/roll/yaw deflection (PPM ±120, Stick_P = 1).
STICK_FULL = 120.0


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_world←body (3, 3) of Z-Y-X Euler angles [rad].

    Written apart from ``estimation.transforms.rot_zyx`` on purpose: the simulator is the truth
    the estimator is judged against, so a convention bug shared by both must not cancel out.
    """
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def wrap(a: float) -> float:
    """Angle wrapped to (−π, π]."""
    w = math.fmod(a + math.pi, 2 * math.pi)
    if w <= 0:
        w += 2 * math.pi
    return w - math.pi


@dataclass(frozen=True)
class VehicleState:
    """The vehicle's true state (map frame, z above the floor).

    Attributes:
        x_m, y_m, z_m: IMU origin [m]; vx/vy/vz [m/s]; ax/ay/az the last acceleration [m/s²].
        roll_rad, pitch_rad, yaw_rad: attitude; *_rate_radps their time derivatives.
        thrust_mps2: current thrust per mass along body z [m/s²].
    """

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    vz_mps: float = 0.0
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0
    az_mps2: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    roll_rate_radps: float = 0.0
    pitch_rate_radps: float = 0.0
    yaw_rate_radps: float = 0.0
    thrust_mps2: float = 0.0


NEUTRAL = MixedControl(nick=0.0, roll=0.0, yaw=0.0, gas=0.0, external_active=False)


def _unit_stick(v: float) -> float:
    """A stick in FC units as a fraction of full deflection, clipped to [−1, 1]."""
    return max(-1.0, min(1.0, v / STICK_FULL))


class VehicleModel:
    """Integrates :class:`VehicleState` under a :class:`MixedControl` input.

    Args:
        cfg: the ``[sim.vehicle]`` section.
        state: the initial state (default: at the origin, standing on the floor).
    """

    def __init__(self, cfg: VehicleSimConfig, state: VehicleState | None = None) -> None:
        self.cfg = cfg
        self.state = state or VehicleState(z_m=cfg.rest_height_m)

    def teleport(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Move the vehicle instantly (a kidnap): same height and speed, new position and yaw."""
        self.state = replace(self.state, x_m=x_m, y_m=y_m, yaw_rad=wrap(yaw_rad))

    def step(self, dt: float, u: MixedControl) -> VehicleState:
        """Advance ``dt`` seconds under input ``u`` (FC stick units); returns the new state."""
        c, s = self.cfg, self.state
        k_att = 1.0 - math.exp(-dt / c.tau_att_s)
        k_yaw = 1.0 - math.exp(-dt / c.tau_yaw_s)
        k_thr = 1.0 - math.exp(-dt / c.tau_thrust_s)
        roll_t = _unit_stick(u.roll) * c.tilt_full_rad
        pitch_t = _unit_stick(u.nick) * c.tilt_full_rad
        rate_t = _unit_stick(u.yaw) * c.yaw_rate_full_radps
        gas = max(0.0, min(240.0, u.gas))
        thrust_t = GRAVITY_MPS2 * gas / c.hover_gas if gas >= c.idle_gas else 0.0

        roll = s.roll_rad + (roll_t - s.roll_rad) * k_att
        pitch = s.pitch_rad + (pitch_t - s.pitch_rad) * k_att
        yaw_rate = s.yaw_rate_radps + (rate_t - s.yaw_rate_radps) * k_yaw
        thrust = s.thrust_mps2 + (thrust_t - s.thrust_mps2) * k_thr

        r = rotation(roll, pitch, s.yaw_rad)
        ax = r[0, 2] * thrust - c.drag_xy_per_s * s.vx_mps
        ay = r[1, 2] * thrust - c.drag_xy_per_s * s.vy_mps
        az = r[2, 2] * thrust - GRAVITY_MPS2 - c.drag_z_per_s * s.vz_mps
        vx, vy, vz = s.vx_mps + ax * dt, s.vy_mps + ay * dt, s.vz_mps + az * dt
        x, y, z = s.x_m + vx * dt, s.y_m + vy * dt, s.z_m + vz * dt
        if z <= c.rest_height_m:  # on the floor: resting contact, no bounce, friction
            z, vz = c.rest_height_m, max(0.0, vz)
            az = max(0.0, az) if vz > 0 else 0.0
            if thrust < GRAVITY_MPS2:
                vx = vy = ax = ay = 0.0
                x, y = s.x_m, s.y_m
        self.state = VehicleState(
            x_m=x, y_m=y, z_m=z, vx_mps=vx, vy_mps=vy, vz_mps=vz,
            ax_mps2=ax, ay_mps2=ay, az_mps2=az,
            roll_rad=roll, pitch_rad=pitch, yaw_rad=wrap(s.yaw_rad + yaw_rate * dt),
            roll_rate_radps=(roll - s.roll_rad) / dt, pitch_rate_radps=(pitch - s.pitch_rad) / dt,
            yaw_rate_radps=yaw_rate, thrust_mps2=thrust,
        )
        return self.state


def body_rates(s: VehicleState) -> tuple[float, float, float]:
    """Angular rate (p, q, r) [rad/s] in the body frame from the Euler angle rates."""
    sr, cr = math.sin(s.roll_rad), math.cos(s.roll_rad)
    sp, cp = math.sin(s.pitch_rad), math.cos(s.pitch_rad)
    dr, dp, dy = s.roll_rate_radps, s.pitch_rate_radps, s.yaw_rate_radps
    return (dr - sp * dy, cr * dp + sr * cp * dy, -sr * dp + cr * cp * dy)
