"""Raw sensor messages published by the drivers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadd.msg.base import Message


@dataclass(frozen=True, kw_only=True, slots=True)
class LaserScan(Message):
    """One scan of the Hokuyo (topic ``laser.scan``), in the laser frame.

    Attributes:
        ranges_m: (N,) float32, range of each beam [m]; 0 or NaN where the device reported an
            error code (no echo, too near, …).
        angles_rad: (N,) float64, beam angle [rad] counter-clockwise from the laser's x axis
            (the device's front step), from the PP geometry.
        intensity: (N,) float32 or None — the device's intensity values when requested (ME).
        range_min_m, range_max_m: the device's valid range (PP DMIN/DMAX) [m].
        scan_time_s: duration of one full revolution [s] (PP SCAN); beams are spread over the
            fraction ``len/ARES`` of it.
        device_stamp_ms: the device's own time stamp of the scan [ms] (wraps at 2**24).
        model: the device's model string (PP MODL), e.g. ``URG-04LX``.

    ``stamp`` is the host time of the first beam of the scan, from TM time synchronisation.
    """

    ranges_m: np.ndarray
    angles_rad: np.ndarray
    intensity: np.ndarray | None = None
    range_min_m: float = 0.02
    range_max_m: float = 5.6
    scan_time_s: float = 0.1
    device_stamp_ms: int = 0
    model: str = ""


@dataclass(frozen=True, kw_only=True, slots=True)
class ImuSample(Message):
    """One sample of the XSens MTi-G (topic ``imu.sample``), in the IMU body frame.

    Attributes:
        acc_mps2: (3,) specific force [m/s²] (at rest, level: ≈ (0, 0, +9.81)).
        gyro_radps: (3,) angular rate [rad/s].
        mag: (3,) magnetic field, normalised to the earth field at calibration [a.u.].
        roll_rad, pitch_rad, yaw_rad: orientation of the body frame w.r.t. the local level
            frame (Z-Y-X Euler, yaw about z up).
        sample_counter: the device's 16-bit sample counter (wraps at 65536).
    """

    acc_mps2: tuple[float, float, float]
    gyro_radps: tuple[float, float, float]
    mag: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    sample_counter: int = 0
