"""Sensor models: what the laser and the IMU measure in the world, at the vehicle's true state.

* :class:`LaserModel` — ray casting at the vehicle's full 3-D pose: the scan plane is the
  laser's x-y plane through T_world←IMU · T_IMU←laser, so roll and pitch tilt it and a tilted
  beam changes height along its length (it may hit the floor, the ceiling or an object's top).
  The beams the mirror deflects (indices ``mirror_first_beam..mirror_last_beam`` counted from
  the device's first step AMIN, as the driver streams them by default) are cast from the
  *virtual laser* T_IMU←mirror with their own beam angle — exactly the model eq. 2 of the
  estimator inverts (:mod:`quadd.estimation.projection`), so the two agree by construction.
  Range noise (Gaussian) and dropouts (no echo) come from a seeded generator.
* :class:`ImuModel` — specific force (gravity included) and angular rate in the body frame,
  with a fixed per-run bias and white noise; the magnetic field; the MTi-G's own attitude
  output with a little noise.

Pure code: the vehicle state and the time come in; the random generator is injected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadd.config.sim import SensorSimConfig
from quadd.sim.sources import GRAVITY_MPS2, ImuTruth
from quadd.sim.vehicle import VehicleState, body_rates, rotation
from quadd.sim.world import World


@dataclass(frozen=True)
class LaserGeometry:
    """A Hokuyo's PP parameters (``protocols/scip2.md`` §PP)."""

    model: str
    ares: int
    amin: int
    amax: int
    afrt: int
    scan_rpm: int
    dmin_m: float
    dmax_m: float

    def angle(self, step: float) -> float:
        """Beam angle [rad] of ``step``, CCW from the front (scip2.md: (step − AFRT)·2π/ARES)."""
        return (step - self.afrt) * 2.0 * math.pi / self.ares

    def angles(self) -> np.ndarray:
        """(AMAX − AMIN + 1,) angles [rad] of every measurable step."""
        steps = np.arange(self.amin, self.amax + 1, dtype=np.float64)
        return (steps - self.afrt) * 2.0 * math.pi / self.ares

    @property
    def scan_period_s(self) -> float:
        return 60.0 / self.scan_rpm


#: The two emulated models (scip2.md's PP table). The UTM-30LX's rated range is 30 m.
GEOMETRIES = {
    "URG-04LX": LaserGeometry("URG-04LX", 1024, 44, 725, 384, 600, 0.02, 5.6),
    "UTM-30LX": LaserGeometry("UTM-30LX", 1440, 0, 1080, 540, 2400, 0.023, 30.0),
}


def _transform(pose6: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    x, y, z, roll, pitch, yaw = (float(v) for v in pose6)
    return rotation(roll, pitch, yaw), np.array([x, y, z])


class LaserModel:
    """Ranges of one scan at a vehicle state.

    Args:
        world: what the beams hit.
        geometry: the laser's PP geometry.
        imu_to_laser, imu_to_mirror: T_IMU←laser and T_IMU←virtual mirror laser as
            (x, y, z, roll, pitch, yaw) [m, rad] (the ``[estimation.projection]`` values).
        mirror_beams: (first, last) beam indices deflected by the mirror, or None.
        range_noise_m: Gaussian range noise (1 σ) [m]; dropout_prob: chance of no echo.
        rng: the seeded generator.
    """

    def __init__(self, world: World, geometry: LaserGeometry, imu_to_laser: Sequence[float],
                 imu_to_mirror: Sequence[float], mirror_beams: tuple[int, int] | None,
                 range_noise_m: float, dropout_prob: float, rng: np.random.Generator) -> None:
        self.world = world
        self.geometry = geometry
        self._r_il, self._t_il = _transform(imu_to_laser)
        self._r_im, self._t_im = _transform(imu_to_mirror)
        self.range_noise_m = range_noise_m
        self.dropout_prob = dropout_prob
        self.rng = rng
        if mirror_beams is None:
            self._mirror = (math.inf, -math.inf)
        else:  # angular sector of the mirror beams, half a step of margin each side
            half = math.pi / geometry.ares
            self._mirror = (geometry.angle(geometry.amin + mirror_beams[0]) - half,
                            geometry.angle(geometry.amin + mirror_beams[1]) + half)

    def mirror_mask(self, angles_rad: np.ndarray) -> np.ndarray:
        """(N,) bool: which of these beam angles the mirror deflects."""
        a = np.asarray(angles_rad, dtype=np.float64)
        return (a >= self._mirror[0]) & (a <= self._mirror[1])

    def rays(self, state: VehicleState, angles_rad: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) origins and (N, 3) unit directions in the map frame of each beam."""
        a = np.asarray(angles_rad, dtype=np.float64)
        r_wi = rotation(state.roll_rad, state.pitch_rad, state.yaw_rad)
        p = np.array([state.x_m, state.y_m, state.z_m])
        local = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
        mirror = self.mirror_mask(a)
        dirs = np.empty_like(local)
        origins = np.empty_like(local)
        r_l, r_m = r_wi @ self._r_il, r_wi @ self._r_im
        dirs[~mirror] = local[~mirror] @ r_l.T
        dirs[mirror] = local[mirror] @ r_m.T
        origins[~mirror] = p + r_wi @ self._t_il
        origins[mirror] = p + r_wi @ self._t_im
        return origins, dirs

    def true_ranges(self, state: VehicleState, angles_rad: np.ndarray) -> np.ndarray:
        """Noise-free ranges [m] (inf = nothing within DMAX)."""
        o, d = self.rays(state, angles_rad)
        return self.world.cast(o, d, self.geometry.dmax_m)

    def ranges(self, state: VehicleState, angles_rad: np.ndarray) -> np.ndarray:
        """Measured ranges [m]: noise, dropouts (NaN), NaN below DMIN, inf past DMAX."""
        r = self.true_ranges(state, angles_rad)
        n = r.shape[0]
        noisy = r + self.rng.normal(0.0, self.range_noise_m, n) if self.range_noise_m else r
        drop = self.rng.random(n) < self.dropout_prob
        noisy[drop] = np.nan
        with np.errstate(invalid="ignore"):
            noisy[noisy < self.geometry.dmin_m] = np.nan
        noisy[noisy >= self.geometry.dmax_m] = np.inf
        return noisy


class ImuModel:
    """What the MTi-G measures at a vehicle state.

    Args:
        cfg: the ``[sim.sensors]`` noise section.
        rng: the seeded generator (biases are drawn once, here).
        declination_rad: angle of magnetic north from the map's x axis [rad].
    """

    def __init__(self, cfg: SensorSimConfig, rng: np.random.Generator,
                 declination_rad: float = 0.0) -> None:
        self.cfg = cfg
        self.rng = rng
        self.acc_bias = rng.normal(0.0, cfg.acc_bias_mps2, 3)
        self.gyro_bias = rng.normal(0.0, cfg.gyro_bias_radps, 3)
        self._mag_w = np.array([math.cos(declination_rad), -math.sin(declination_rad), 0.0])

    def sample(self, s: VehicleState) -> ImuTruth:
        """Body-frame specific force, rate, field and attitude at state ``s``."""
        c, rng = self.cfg, self.rng
        r = rotation(s.roll_rad, s.pitch_rad, s.yaw_rad)
        f_w = np.array([s.ax_mps2, s.ay_mps2, s.az_mps2 + GRAVITY_MPS2])
        acc = r.T @ f_w + self.acc_bias + rng.normal(0.0, c.acc_noise_mps2, 3)
        gyro = np.array(body_rates(s)) + self.gyro_bias + rng.normal(0.0, c.gyro_noise_radps, 3)
        mag = r.T @ self._mag_w
        att = rng.normal(0.0, 1.0, 3) * (c.attitude_noise_rad, c.attitude_noise_rad,
                                         c.yaw_noise_rad)
        yaw = math.remainder(s.yaw_rad + att[2], 2 * math.pi)
        return ImuTruth(
            acc_mps2=(float(acc[0]), float(acc[1]), float(acc[2])),
            gyro_radps=(float(gyro[0]), float(gyro[1]), float(gyro[2])),
            mag=(float(mag[0]), float(mag[1]), float(mag[2])),
            roll_rad=s.roll_rad + float(att[0]), pitch_rad=s.pitch_rad + float(att[1]),
            yaw_rad=yaw,
        )
