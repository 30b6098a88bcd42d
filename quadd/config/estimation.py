"""Configuration of the on-board estimators: ``[estimation.*]``."""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadd.config.schema import FieldError, param, require_order, section

#: Most beams a scan can have: the UTM-30LX's 1081 steps (the URG-04LX has 682).
MAX_BEAMS = 1081


@dataclass(frozen=True)
class ProjectionConfig:
    """Eq. 1–2: calibration of laser and mirror w.r.t. the IMU."""

    imu_to_laser: tuple[float, float, float, float, float, float] = param(
        (0.0, 0.0, 0.05, 0.0, 0.0, 0.0), unit="m, m, m, rad, rad, rad",
        doc="T_IMU←laser as x, y, z, roll, pitch, yaw",
    )
    # Default: roll π/2 turns the virtual scan plane vertical, pitch = a_mid + π/2 turns the
    # centre of the default mirror beams 0..11 (URG-04LX a_mid = −2.0525 rad) straight down.
    imu_to_mirror: tuple[float, float, float, float, float, float] = param(
        (0.02, 0.0, 0.05, 1.5707963267948966, -0.48166996739609136, 0.0),
        unit="m, m, m, rad, rad, rad",
        doc="T_IMU←virtual mirror laser as x, y, z, roll, pitch, yaw (mirror beams keep their "
        "own beam angle in this frame)",
    )
    mirror_first_beam: int = param(0, doc="first beam index deflected by the mirror", ge=0,
                                   lt=MAX_BEAMS)
    mirror_last_beam: int = param(11, doc="last beam index deflected by the mirror", ge=0,
                                  lt=MAX_BEAMS)
    min_range_m: float = param(0.06, unit="m", doc="shorter beams are dropped", ge=0, le=10)
    max_range_m: float = param(5.5, unit="m", doc="longer (max-range) beams are dropped", gt=0,
                               le=100)

    def __post_init__(self) -> None:
        require_order(self, "mirror_first_beam", "mirror_last_beam")
        require_order(self, "min_range_m", "max_range_m", strict=True)
        for name in ("imu_to_laser", "imu_to_mirror"):
            t = getattr(self, name)
            if any(abs(v) > 1.0 for v in t[:3]) or any(abs(v) > 2 * math.pi for v in t[3:]):
                raise FieldError(name, f"a lever arm beyond 1 m or an angle beyond 2π: {t}")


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

    max_iterations: int = param(20, doc="hard cap on refinement iterations from each start "
                                "(the guess; the wide search's pose when it runs)", ge=1, le=200)
    search_xy_m: float = param(0.3, unit="m", doc="half-width of the coarse search window", gt=0)
    search_yaw_rad: float = param(0.6, unit="rad", doc="half-width of the coarse yaw window "
                                  "(searched when the yaw is not measured by the gyro)", gt=0)
    max_points: int = param(400, doc="points kept after voxel subsampling", ge=10)
    min_points: int = param(40, doc="fewer points → degenerate", ge=3)
    voxel_m: float = param(0.05, unit="m", doc="voxel size of the point subsampling", gt=0)
    fine_radius_m: float = param(0.15, unit="m", gt=0,
                                 doc="final correspondence radius of the refinement")
    degenerate_ratio: float = param(0.02, doc="weakest/strongest information below this → "
                                    "degenerate (corridor)", gt=0, lt=1)
    min_score: float = param(0.3, doc="fewer matched points (fraction) → degenerate", ge=0,
                             le=1)
    recover_score: float = param(
        0.5, doc="a refinement that matches fewer of the scan's points (fraction within "
        "fine_radius_m) than this is checked by a wide correlative search around the guess "
        "(as is every match whose guess has no velocity from valid stamps behind it)",
        ge=0, le=1)
    fail_likelihood: float = param(
        0.4, doc="a match checked by the wide search whose points' mean likelihood in the "
        "search's grid (σ 0.1 m) is below this has failed: flagged, covariance 1 m², 1 rad²",
        ge=0, le=1)
    recover_xy_m: float = param(1.0, unit="m", doc="half-width of the wide search in x and y",
                                gt=0)
    recover_yaw_rad: float = param(0.7854, unit="rad",
                                   doc="half-width of the wide search in yaw (45°)", gt=0)
    max_prior_dt_s: float = param(
        1.0, unit="s", doc="the constant-velocity prior extrapolates over at most this long: "
        "a longer gap between stamps (or one that goes backwards or repeats within 1 ms) "
        "gives no velocity prior, the previous increment is then only a starting point",
        gt=0)
    gyro_rate_sigma_radps: float = param(
        0.002, unit="rad/s",
        doc="1 σ of the gyro's yaw rate (bias and noise) when its yaw increment between scans "
            "is fused into the match as a measurement; 0 = the gyro is only the initial guess",
        ge=0)
    accel_sigma_mps2: float = param(
        1.0, unit="m/s²",
        doc="1 σ of the vehicle's acceleration per axis: the constant-velocity guess of the "
            "translation is fused as a measurement with the previous increment's covariance "
            "plus (σ·dt²)², so along a featureless corridor the estimate keeps the velocity "
            "with an honestly growing variance; 0 = the guess is only a starting point",
        ge=0)
    normal_span_m: float = param(
        0.05, unit="m",
        doc="a surface normal is fitted over scan neighbours spanning at least this (a fixed "
            "count spans millimetres beside the sensor, where range noise randomizes it)",
        ge=0)
    range_sigma_m: float = param(
        0.0, unit="m",
        doc="range noise under which a normal's direction error σ·sqrt(12/n)/L is predicted; "
            "0 = estimated from each scan (median distance of a point to its neighbours' "
            "chord)",
        ge=0)
    normal_max_sigma_rad: float = param(
        0.0524, unit="rad",
        doc="a normal's window is widened (centred, else one-sided at corners) until its "
            "predicted direction error is below this (3°)",
        gt=0)
    keyframe_m: float = param(
        0.3, unit="m",
        doc="scans are matched against a key scan until the vehicle is this far from it or "
            "has turned keyframe_rad, then the scan becomes the key (0 = against the previous "
            "scan, eq. 3 as written; scan to scan, errors the geometry repeats add up)",
        ge=0)
    keyframe_rad: float = param(
        0.2, unit="rad", doc="... or has turned this much from it (see keyframe_m)", ge=0)


@dataclass(frozen=True)
class MclConfig:
    """Eq. 4–5: Monte Carlo localization."""

    onboard: bool = param(False, doc="run MCL in the daemon's worker (else on `quadd ground`)")
    map_yaml: str = param("", doc="ROS map_server YAML; empty = the bundled default map")
    max_particles: int = param(5000, doc="KLD upper bound (the paper: 5,000)", ge=10,
                                le=1_000_000)
    min_particles: int = param(500, doc="KLD lower bound", ge=10, le=1_000_000)
    beams: int = param(60, doc="beams used per likelihood evaluation", ge=1)
    update_min_d_m: float = param(0.1, unit="m", doc="travel before a filter update", ge=0)
    update_min_a_rad: float = param(0.1, unit="rad", doc="rotation before a filter update", ge=0)
    update_max_interval_s: float = param(
        1.0, unit="s", doc="also update after this long without one (a hovering vehicle "
        "moves too little for the thresholds above while its odometry drifts, and a track "
        "lost while hovering needs updates to settle again; only once converged since the "
        "global initialisation: a uniform cloud learns nothing from a repeated view); "
        "0 = off", ge=0)
    seed: int = param(0, doc="random seed", ge=0)
    sigma_hit_m: float = param(0.1, unit="m", doc="likelihood field: endpoint std. dev.", gt=0)
    z_hit: float = param(0.9, doc="likelihood field: weight of the hit term", ge=0)
    z_rand: float = param(0.1, doc="likelihood field: weight of the random term", gt=0)
    max_beam_range_m: float = param(10.0, unit="m", doc="longer beams are not weighted", gt=0)
    likelihood_exponent: float = param(
        0.5, doc="tempering of the scan likelihood (beams are not independent)", gt=0, le=1)
    resample_ess_ratio: float = param(0.5, doc="resample when ESS < this × particles",
                                      gt=0, le=1)
    min_ess_fraction: float = param(
        0.1, doc="adaptive tempering: an update may not drop the ESS below this × particles"
        " (0 = off)", ge=0, lt=1)
    kld_err: float = param(0.05, doc="KLD sampling: bound on the K-L error", gt=0)
    kld_z: float = param(2.326, doc="KLD sampling: upper standard-normal quantile (99 %)",
                         gt=0)
    kld_bin_xy_m: float = param(0.5, unit="m", doc="KLD histogram bin (x, y)", gt=0)
    kld_bin_yaw_rad: float = param(0.17453292519943295, unit="rad",
                                   doc="KLD histogram bin (yaw)", gt=0)
    recovery_alpha_slow: float = param(0.02, doc="augmented MCL: slow average rate (per update)",
                                       ge=0, le=1)
    recovery_alpha_fast: float = param(0.2, doc="augmented MCL: fast average rate (per update)",
                                       ge=0, le=1)
    recovery_max_fraction: float = param(
        0.2, doc="augmented MCL: cap on the injected fraction per resampling (0 = off)",
        ge=0, lt=1)
    recovery_pool: int = param(20000, doc="free-space poses scored per rival_pool_every "
                               "updates to find rivals (look-alike places, kidnaps)", ge=1)
    rival_pool_every: int = param(4, doc="the rival pool is scored a 1/n slice per update "
                                  "(the rivals found are carried, re-scored and climbed every "
                                  "update)", ge=1)
    rivals: bool = param(True, doc="track rivals (distinct places that explain the scans: "
                         "look-alike rooms, a kidnap into one); off halves the cost of an "
                         "update, and then only the augmented-MCL injection notices a kidnap")
    converged_min_updates: int = param(8, doc="updates since the last >track_jump_m estimate "
                                       "jump before the pose is called converged", ge=0)
    track_jump_m: float = param(1.0, unit="m", doc="an estimate jump this large restarts the "
                                "converged count", gt=0)
    recovery_inlier_fraction: float = param(
        0.9, doc="augmented MCL: inject only while the best particle explains fewer beams",
        ge=0, le=1)
    recovery_ratio: float = param(
        0.8, doc="augmented MCL: inject when w_fast < this × w_slow", gt=0, le=1)
    inlier_distance_m: float = param(0.2, unit="m", doc="a beam ending this near a wall is "
                                     "explained", gt=0)
    short_max_fraction: float = param(
        0.3, doc="a beam ending short of the map's wall along its ray, in free space (an "
        "unmapped obstacle in front), counts neither for nor against a pose's fit, up to this "
        "fraction of the beams (more: none is excused)", ge=0, le=0.5)
    short_max_extent_m: float = param(
        1.0, unit="m", doc="beams ending short are excused only in runs of consecutive beams "
        "whose endpoints span at most this and whose neighbours end farther by more than "
        "inlier_distance_m (an object in front; a wider or attached run is a wall, misplaced "
        "by a wrong pose)", gt=0)
    noise_trans_per_m: float = param(0.1, unit="m/m", doc="proposal σ_xy per metre", ge=0)
    noise_trans_per_rad: float = param(0.05, unit="m/rad", doc="proposal σ_xy per radian", ge=0)
    noise_rot_per_rad: float = param(0.1, unit="rad/rad", doc="proposal σ_yaw per radian", ge=0)
    noise_rot_per_m: float = param(0.05, unit="rad/m", doc="proposal σ_yaw per metre", ge=0)
    noise_floor_xy_m: float = param(0.01, unit="m", doc="proposal σ_xy floor", ge=0)
    noise_floor_yaw_rad: float = param(0.005, unit="rad", doc="proposal σ_yaw floor", ge=0)
    cluster_cell_m: float = param(0.5, unit="m", doc="cell of the clustering histogram", gt=0)
    converged_weight: float = param(0.9, doc="converged: the best cluster holds at least this "
                                    "weight fraction", gt=0, le=1)
    converged_std_xy_m: float = param(0.3, unit="m", doc="converged: largest position std. dev.",
                                      gt=0)
    converged_std_yaw_rad: float = param(0.17453292519943295, unit="rad",
                                         doc="converged: largest yaw std. dev.", gt=0)
    particles_period_s: float = param(1.0, unit="s", doc="mcl.particles publication period",
                                      gt=0)
    particles_shown: int = param(500, doc="particles per mcl.particles message", ge=1)

    def __post_init__(self) -> None:
        if self.min_particles > self.max_particles:
            raise FieldError("min_particles", "must be ≤ max_particles")


@dataclass(frozen=True)
class VelocityConfig:
    """Horizontal velocity: IMU accelerations fused with the odometry, at IMU rate."""

    acc_noise_mps2: float = param(0.1, unit="m/s²·√s", doc="white noise of the horizontal "
                                  "acceleration (the attitude's error included)", gt=0)
    bias_walk_mps3: float = param(0.02, unit="m/s³·√s", doc="accelerometer bias random walk",
                                  gt=0)
    odom_noise_m: float = param(0.01, unit="m", doc="1 σ of an odometry position", gt=0)
    reset_gate_m: float = param(0.5, unit="m", doc="a larger odometry innovation restarts the "
                                "filter at the odometry", gt=0)
    history: int = param(64, doc="IMU samples kept ahead of the last odometry (≥ the scan "
                         "latency × IMU rate)", ge=2, le=1024)
    max_odom_age_s: float = param(0.5, unit="s", doc="without an odometry this long the "
                                  "velocity is flagged invalid", gt=0)


@dataclass(frozen=True)
class EstimationConfig:
    """The estimators; all run in the estimation worker thread."""

    imu_max_age_s: float = param(0.05, unit="s", doc="IMU attitude older than this is unusable",
                                 gt=0, le=1.0)
    projection: ProjectionConfig = section(ProjectionConfig)
    altitude: AltitudeConfig = section(AltitudeConfig)
    scanmatch: ScanMatchConfig = section(ScanMatchConfig)
    mcl: MclConfig = section(MclConfig)
    velocity: VelocityConfig = section(VelocityConfig)
