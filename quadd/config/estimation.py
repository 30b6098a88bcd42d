"""Configuration of the on-board estimators: ``[estimation.*]``."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import param, section


@dataclass(frozen=True)
class ProjectionConfig:
    """Eq. 1–2: calibration of laser and mirror w.r.t. the IMU."""

    imu_to_laser: tuple[float, float, float, float, float, float] = param(
        (0.0, 0.0, 0.05, 0.0, 0.0, 0.0), unit="m, m, m, rad, rad, rad",
        doc="T_IMU←laser as x, y, z, roll, pitch, yaw",
    )
    imu_to_mirror: tuple[float, float, float, float, float, float] = param(
        (0.02, 0.0, 0.05, 0.0, 1.5707963267948966, 0.0), unit="m, m, m, rad, rad, rad",
        doc="T_IMU←virtual mirror laser as x, y, z, roll, pitch, yaw (pitch π/2 looks down)",
    )
    mirror_first_beam: int = param(0, doc="first beam index deflected by the mirror", ge=0)
    mirror_last_beam: int = param(11, doc="last beam index deflected by the mirror", ge=0)
    min_range_m: float = param(0.06, unit="m", doc="shorter beams are dropped", ge=0)
    max_range_m: float = param(5.5, unit="m", doc="longer (max-range) beams are dropped", gt=0)


@dataclass(frozen=True)
class AltitudeConfig:
    """The altitude Kalman filter (z, v_z, accelerometer bias)."""

    acc_noise_mps2: float = param(0.3, unit="m/s²", doc="accelerometer noise density", gt=0)
    bias_walk_mps3: float = param(0.01, unit="m/s³", doc="accelerometer bias random walk", gt=0)
    range_noise_m: float = param(0.02, unit="m", doc="floor-distance measurement noise", gt=0)
    step_threshold_m: float = param(0.15, unit="m", doc="innovation that means a floor step",
                                    gt=0)
    outlier_sigma: float = param(5.0, doc="innovations beyond this many σ are rejected", gt=0)


@dataclass(frozen=True)
class ScanMatchConfig:
    """Eq. 3: incremental scan matching."""

    max_iterations: int = param(20, doc="hard cap on refinement iterations", ge=1, le=200)
    search_xy_m: float = param(0.3, unit="m", doc="half-width of the coarse search window", gt=0)
    search_yaw_rad: float = param(0.6, unit="rad", doc="half-width of the coarse yaw window",
                                  gt=0)
    max_points: int = param(400, doc="points kept after voxel subsampling", ge=10)
    min_points: int = param(40, doc="fewer points → degenerate", ge=3)


@dataclass(frozen=True)
class McleConfig:
    """Eq. 4–5: Monte Carlo localization."""

    onboard: bool = param(False, doc="run MCL in the daemon's worker (else on `quadd ground`)")
    map_yaml: str = param("", doc="ROS map_server YAML; empty = the bundled default map")
    max_particles: int = param(5000, doc="KLD upper bound (the paper: 5,000)", ge=10)
    min_particles: int = param(500, doc="KLD lower bound", ge=10)
    beams: int = param(60, doc="beams used per likelihood evaluation", ge=1)
    update_min_d_m: float = param(0.1, unit="m", doc="travel before a filter update", ge=0)
    update_min_a_rad: float = param(0.1, unit="rad", doc="rotation before a filter update", ge=0)
    seed: int = param(0, doc="random seed", ge=0)


@dataclass(frozen=True)
class EstimationConfig:
    """The estimators; all run in the estimation worker thread."""

    imu_max_age_s: float = param(0.05, unit="s", doc="IMU attitude older than this is unusable",
                                 gt=0)
    projection: ProjectionConfig = section(ProjectionConfig)
    altitude: AltitudeConfig = section(AltitudeConfig)
    scanmatch: ScanMatchConfig = section(ScanMatchConfig)
    mcl: McleConfig = section(McleConfig)
