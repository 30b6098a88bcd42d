"""Estimator outputs: projected scans, floor distance, height, odometry, pose."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadd.msg.base import Message


@dataclass(frozen=True, kw_only=True, slots=True)
class PlanarScan(Message):
    """A scan projected to the level plane (eq. 1) (topic ``laser.planar``).

    Attributes:
        points_m: (N, 2) float64 beam endpoints [m] in the *level* frame (laser frame rotated by
            roll and pitch so z is along gravity; yaw kept), invalid beams dropped.
        scan_seq: ``seq`` of the :class:`~quadd.msg.sensors.LaserScan` it came from.
        roll_rad, pitch_rad: the attitude used for the projection.
        attitude_valid: False when no IMU sample was fresh enough (projected level instead).
        imu_seq: ``seq`` of the newest :class:`~quadd.msg.sensors.ImuSample` the estimator had
            seen when it projected this scan (−1: none); replay uses it to rebuild the snapshot.
    """

    points_m: np.ndarray
    scan_seq: int
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    attitude_valid: bool = True
    imu_seq: int = -1


@dataclass(frozen=True, kw_only=True, slots=True)
class FloorRange(Message):
    """Distance to the surface below from the mirror beams (eq. 2) (topic ``laser.floor``).

    Attributes:
        distance_m: vertical distance [m] from the IMU origin to the surface below, along
            gravity (NaN if no mirror beam was valid).
        n_valid: number of mirror beams used.
        spread_m: spread (max − min) of the per-beam vertical distances [m].
        scan_seq: ``seq`` of the source scan.
    """

    distance_m: float
    n_valid: int
    spread_m: float
    scan_seq: int


@dataclass(frozen=True, kw_only=True, slots=True)
class Height(Message):
    """Altitude filter output (topic ``state.height``).

    Attributes:
        z_m: height of the IMU origin above the floor [m] (the floor of the level the vehicle
            took off from, even while an object is under the mirror beams).
        vz_mps: vertical velocity [m/s], up positive.
        variance_m2: variance of ``z_m`` [m²].
        acc_bias_mps2: estimated vertical accelerometer bias [m/s²].
        surface_offset_m: height of the surface currently under the mirror beams above the
            floor [m] (0 over the bare floor; a table top ≈ 0.75).
        level_change: True on the update where a step in the floor (an object entering or
            leaving) was detected.
    """

    z_m: float
    vz_mps: float
    variance_m2: float
    acc_bias_mps2: float = 0.0
    surface_offset_m: float = 0.0
    level_change: bool = False


@dataclass(frozen=True, kw_only=True, slots=True)
class Odometry(Message):
    """Scan-matching odometry (eq. 3) (topic ``state.odometry``).

    Attributes:
        x_m, y_m, yaw_rad: pose of the level frame in the *odom* frame.
        dx_m, dy_m, dyaw_rad: increment since the previous scan, in the previous scan's level
            frame.
        covariance: (3, 3) covariance of the increment (x, y, yaw) [m², m·rad, rad²].
        degenerate: the match is poorly constrained (corridor, too few points); the
            covariance's large eigen-direction says along what.
        n_points: points of the current scan used.
        iterations: refinement iterations used (≤ the hard cap per start: the guess, and the
            wide search's pose when the match was checked by it).
        score: fraction of points that found a correspondence [0, 1].
        scan_seq: ``seq`` of the :class:`~quadd.msg.sensors.LaserScan` it came from.
        failed: the match found no pose that explains the scan (even after the wide search):
            the increment is a guess and its covariance is large.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    dx_m: float
    dy_m: float
    dyaw_rad: float
    covariance: np.ndarray
    degenerate: bool
    n_points: int
    iterations: int
    score: float
    scan_seq: int
    failed: bool = False


@dataclass(frozen=True, kw_only=True, slots=True)
class Pose(Message):
    """Global pose from Monte Carlo localization (topic ``state.pose``).

    Attributes:
        x_m, y_m, yaw_rad: pose of the level frame in the *map* frame.
        covariance: (3, 3) covariance (x, y, yaw) of the best cluster.
        converged: the filter is confident (one dominant cluster, small covariance).
        n_particles: current particle count (KLD-adaptive).
        odom_seq: ``seq`` of the :class:`Odometry` the estimate corresponds to.
        source: ``"onboard"`` or ``"ground"``.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    covariance: np.ndarray
    converged: bool
    n_particles: int
    odom_seq: int = -1
    source: str = "onboard"


@dataclass(frozen=True, kw_only=True, slots=True)
class Particles(Message):
    """A subsample of the particle set, for the user's view (topic ``mcl.particles``).

    Attributes:
        poses: (M, 3) float32, (x_m, y_m, yaw_rad) in the map frame.
        weights: (M,) float32, normalised weights of the subsample.
    """

    poses: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True, kw_only=True, slots=True)
class Velocity(Message):
    """Horizontal state at IMU rate (topic ``state.velocity``): the IMU's accelerations fused
    with the scan-matching odometry, and the map pose carried to ``stamp`` with them.

    ``stamp`` is the IMU sample's. The *odom* frame is the scan matcher's; the map fields are
    NaN until a map pose (``state.pose``) could be paired with its odometry.

    Attributes:
        x_m, y_m, yaw_rad: pose of the level frame in the odom frame [m, rad].
        vx_mps, vy_mps: velocity in the odom frame [m/s].
        sigma_v_mps: 1 σ of each velocity component [m/s] (≥ 0).
        bias_fwd_mps2, bias_left_mps2: horizontal accelerometer bias in the heading frame
            (x forward, y left) [m/s²].
        odom_age_s: time since the stamp of the last fused odometry [s] (≥ 0).
        valid: an odometry was fused within ``estimation.velocity.max_odom_age_s``.
        map_x_m, map_y_m, map_yaw_rad: pose of the level frame in the map frame at ``stamp``.
        map_vx_mps, map_vy_mps: velocity in the map frame [m/s].
        pose_age_s: ``stamp`` minus the stamp of the map pose used [s] (inf: none yet).
        map_converged: that pose was converged.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    sigma_v_mps: float
    bias_fwd_mps2: float = 0.0
    bias_left_mps2: float = 0.0
    odom_age_s: float = 0.0
    valid: bool = False
    map_x_m: float = float("nan")
    map_y_m: float = float("nan")
    map_yaw_rad: float = float("nan")
    map_vx_mps: float = float("nan")
    map_vy_mps: float = float("nan")
    pose_age_s: float = float("inf")
    map_converged: bool = False
