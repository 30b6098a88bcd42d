"""Configuration of the simulator: ``[sim]``, ``[sim.vehicle]``, ``[sim.sensors]`` (`quadd sim`).

The vehicle model is the FlightCtrl's own attitude loop seen from outside: first-order lags
from stick to roll/pitch angle and to yaw rate, thrust proportional to gas (hover at
``hover_gas`` StickGas units), linear drag and a hard floor. Sensor noise keys carry units.
"""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import param, section


@dataclass(frozen=True)
class VehicleSimConfig:
    """The simulated quadrotor as the FlightCtrl's closed attitude loop."""

    step_hz: float = param(400.0, unit="Hz", doc="dynamics integration rate", ge=200, le=5000)
    tilt_full_rad: float = param(0.35, unit="rad", doc="roll/pitch at full nick/roll stick", gt=0,
                                 le=1.0)
    tau_att_s: float = param(0.12, unit="s", doc="stick → roll/pitch first-order lag", gt=0)
    yaw_rate_full_radps: float = param(3.0, unit="rad/s", doc="yaw rate at full yaw stick", gt=0)
    tau_yaw_s: float = param(0.1, unit="s", doc="yaw stick → yaw rate first-order lag", gt=0)
    hover_gas: float = param(120.0, doc="StickGas (0–240) that balances gravity", gt=0, le=240)
    idle_gas: float = param(10.0, doc="below this StickGas the motors are off", ge=0, le=240)
    tau_thrust_s: float = param(0.08, unit="s", doc="gas → thrust first-order lag (motors)", gt=0)
    rest_height_m: float = param(0.08, unit="m", doc="IMU origin height when standing on the floor",
                                 ge=0, le=1)
    drag_xy_per_s: float = param(0.6, unit="1/s", doc="horizontal linear drag coefficient", ge=0)
    drag_z_per_s: float = param(0.8, unit="1/s", doc="vertical linear drag coefficient", ge=0)
    mag_declination_rad: float = param(0.0, unit="rad", doc="magnetic north vs map x", ge=-3.15,
                                       le=3.15)
    gust_mps2: float = param(0.0, unit="m/s²", doc="gusts: RMS magnitude of a random horizontal "
                             "force per mass (Ornstein-Uhlenbeck, 1 σ = this/√2 per axis); 0 = "
                             "still air", ge=0, le=5)
    gust_tau_s: float = param(2.0, unit="s", doc="gusts: correlation time", gt=0, le=60)


@dataclass(frozen=True)
class SensorSimConfig:
    """Noise models of the emulated laser and IMU (seeded by ``sim.seed``)."""

    ceiling_m: float = param(2.6, unit="m", doc="ceiling height above the floor", gt=0)
    range_noise_m: float = param(0.01, unit="m", doc="laser range noise (1 σ)", ge=0)
    dropout_prob: float = param(0.01, doc="probability a beam returns no echo", ge=0, le=1)
    acc_noise_mps2: float = param(0.05, unit="m/s²", doc="accelerometer noise (1 σ per sample)",
                                  ge=0)
    acc_bias_mps2: float = param(0.02, unit="m/s²", doc="accelerometer bias scale (1 σ, fixed)",
                                 ge=0)
    gyro_noise_radps: float = param(0.005, unit="rad/s", doc="gyro noise (1 σ per sample)", ge=0)
    gyro_bias_radps: float = param(0.002, unit="rad/s", doc="gyro bias scale (1 σ, fixed)", ge=0)
    attitude_noise_rad: float = param(0.002, unit="rad", doc="MTi-G roll/pitch output noise",
                                      ge=0)
    yaw_noise_rad: float = param(0.005, unit="rad", doc="MTi-G yaw output noise", ge=0)
    truth_rate_hz: float = param(50.0, unit="Hz", doc="rate of the sim.truth stream", gt=0,
                                 le=400)


@dataclass(frozen=True)
class SimConfig:
    """World and vehicle of the simulator."""

    map_yaml: str = param("", doc="ROS map_server YAML of the world; empty = bundled Yujin map")
    seed: int = param(0, doc="random seed of the world, sensors and scenario", ge=0)
    speed: float = param(1.0, doc="simulated time per real time", gt=0, le=50)
    laser_model: str = param("URG-04LX", doc="emulated Hokuyo", choices=("URG-04LX", "UTM-30LX"))
    lockstep_step_s: float = param(0.005, unit="s", doc="simulated time per lock-step barrier "
                                   "step (`quadd sim --lockstep`): the cross-process latency "
                                   "quantum; ≥ 1 ms, as each step is a cross-process round "
                                   "trip (a finer step would take hours per simulated second)",
                                   ge=0.001, le=0.02)
    vehicle: VehicleSimConfig = section(VehicleSimConfig)
    sensors: SensorSimConfig = section(SensorSimConfig)
