"""Configuration of the 50 Hz loop, the controllers and the mixer: ``[control.*]``."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import param, section


@dataclass(frozen=True)
class AltitudeControlConfig:
    """Eq. 6: C_h = Kp(z − z*) + Ki·e_z + Kd·v_z, output in gas stick units."""

    target_m: float = param(0.60, unit="m", doc="target height above the floor", gt=0, le=10)
    kp: float = param(0.50, unit="1/m", doc="proportional gain", ge=0)
    ki: float = param(0.20, unit="1/(m·s)", doc="integral gain", ge=0)
    kd: float = param(0.35, unit="s/m", doc="derivative gain on measured v_z", ge=0)
    hover_gas: float = param(0.5, doc="hover throttle feed-forward [0..1]", ge=0, le=1)
    # default off: with stock firmware (fc.gas_mode "limit") the pilot holds the stick *above*
    # hover to give the program room, so the stick at engage is not the hover throttle
    hover_from_pilot: bool = param(False, doc="take the feed-forward from the pilot's stick "
                                   "at engage (direct gas mode, or engage while hovering)")
    integral_limit: float = param(0.20, doc="|Ki·∫e dt| cap, gas stick units (anti-windup)",
                                  ge=0, le=1)
    target_rate_mps: float = param(0.5, unit="m/s", doc="reference speed limit after engage "
                                   "and on a new target; 0 = step (eq. 6 exactly)", ge=0)


@dataclass(frozen=True)
class YawControlConfig:
    """Eq. 7: C_ψ = Kp(ψ − ψ*), output in yaw stick units."""

    target_deg: float = param(0.0, unit="deg", doc="target yaw", ge=-180, le=180)
    kp: float = param(1.0, unit="1/rad", doc="proportional gain", ge=0)
    use_pose: bool = param(True, doc="steer on the MCL pose's yaw while it is fresh and converged")
    fusion_tau_s: float = param(
        3.0, unit="s", doc="time constant of the map−odometry yaw offset low pass (the map yaw "
        "steered on is odometry yaw + offset); 0 = steer on MCL's raw yaw", ge=0, le=60)
    predict_with_gyro: bool = param(
        True, doc="carry the yaw estimate from its scan stamp to the tick with the latest IMU "
        "yaw rate (the scan's ≈0.1–0.2 s latency would otherwise make the return overshoot)")


@dataclass(frozen=True)
class PositionControlConfig:
    """Horizontal position hold and go-to on the map pose (a PX4-style cascade)."""

    mode: str = param("off", doc="mode at start: off (the pilot flies nick/roll), hold (hold "
                      "the position where the program engages); a setpoint changes it",
                      choices=("off", "hold"))
    kp_pos_per_s: float = param(1.5, unit="1/s", doc="position error → velocity setpoint",
                                ge=0, le=10)
    kp_vel_per_s: float = param(5.0, unit="1/s", doc="velocity error → acceleration", ge=0,
                                le=20)
    ki_vel_per_s2: float = param(3.0, unit="1/s²", doc="integral of the velocity error", ge=0,
                                 le=20)
    max_speed_mps: float = param(0.5, unit="m/s", doc="velocity setpoint limit", gt=0, le=3)
    max_accel_mps2: float = param(1.0, unit="m/s²", doc="acceleration setpoint limit", gt=0,
                                  le=10)
    integral_limit_mps2: float = param(0.7, unit="m/s²", doc="|integral term| cap "
                                       "(anti-windup)", ge=0, le=10)
    tilt_full_rad: float = param(0.35, unit="rad", doc="the FlightCtrl's roll/pitch at full "
                                 "nick/roll stick (its stick gain)", gt=0, le=1.2)
    max_pose_age_s: float = param(0.5, unit="s", doc="engage only on a converged map pose at "
                                  "most this old (the ground peer's latency included)", gt=0,
                                  le=5)
    lost_std_xy_m: float = param(0.15, unit="m", doc="a map pose whose σ_xy is larger is "
                                 "lost: nick/roll back to the pilot on that tick", gt=0, le=5)
    lost_std_yaw_rad: float = param(0.1, unit="rad", doc="a map pose whose σ_yaw is larger "
                                    "is lost", gt=0, le=3.2)
    unconfirmed_max_s: float = param(15.0, unit="s", doc="MCL's converged claim withdrawn "
                                     "while its pose stays tight and agrees with the "
                                     "odometry (an unmapped person, a box): steer on it at "
                                     "most this long after the last converged pose, then "
                                     "lost; 0 = lost at once", ge=0, le=120)
    unconfirmed_jump_m: float = param(0.2, unit="m", doc="while the claim is withdrawn, a map "
                                      "pose this far from the odometry carried from the last "
                                      "converged one is lost (the filter jumped)", gt=0, le=5)
    max_velocity_age_s: float = param(0.1, unit="s", doc="older state.velocity → nick/roll "
                                      "part zero", gt=0, le=1)
    max_reference_age_s: float = param(0.3, unit="s", doc="goto follows a nav.setpoint at "
                                       "most this old (else it holds where it is)", gt=0,
                                       le=5)
    stick_deadband: float = param(0.05, doc="the pilot's nick/roll sticks within this "
                                  "(normalised) are centred; beyond it he flies and the "
                                  "position part is zero (a hold re-captures on release)",
                                  ge=0, le=0.5)
    pushback_gain_per_s: float = param(1.5, unit="1/s", doc="while the pilot flies nick/roll: "
                                       "deceleration asked per m/s of closing speed on a scan "
                                       "point beyond what can still stop (0 = no push-back)",
                                       ge=0, le=20)
    pushback_radius_m: float = param(0.25, unit="m", doc="push-back: the vehicle's radius",
                                     gt=0, le=2)
    pushback_safety_m: float = param(0.3, unit="m", doc="push-back: stop this far short of "
                                     "what the scan sees (beyond the radius)", ge=0, le=5)
    pushback_decel_mps2: float = param(0.5, unit="m/s²", doc="push-back: the deceleration a "
                                       "stop may use", gt=0, le=5)
    max_scan_age_s: float = param(0.3, unit="s", doc="push-back acts on a planar scan at most "
                                  "this old", gt=0, le=2)


@dataclass(frozen=True)
class MixerConfig:
    """The only path to ``fc.command``: the program's part is at most ±max_fraction."""

    max_fraction: float = param(0.20, doc="program part limit, fraction of stick range", gt=0,
                                le=0.20)
    # at most 2 s: an input older than that steering a 50 Hz loop is a typo, not a setting
    max_age_height_s: float = param(0.3, unit="s", doc="older height → gas part zero", gt=0,
                                    le=2.0)
    max_age_yaw_s: float = param(0.3, unit="s", doc="older yaw → yaw part zero", gt=0, le=2.0)
    max_age_rc_s: float = param(0.2, unit="s", doc="older RC → all parts zero", gt=0, le=2.0)
    engage_ramp_s: float = param(0.5, unit="s", doc="authority ramps 0 → max_fraction over this "
                                 "time when an axis engages; 0 = at once", ge=0, le=10)


@dataclass(frozen=True)
class ControlConfig:
    """The 50 Hz control loop."""

    rate_hz: float = param(50.0, unit="Hz", doc="control loop rate", gt=0, le=500)
    overrun_storm: int = param(10, doc="overruns within 1 s that zero the program part", ge=1)
    late_tolerance_s: float = param(0.002, unit="s", doc="a tick starting later than this after "
                                    "its deadline is late (no watchdog feed)", gt=0)
    altitude: AltitudeControlConfig = section(AltitudeControlConfig)
    yaw: YawControlConfig = section(YawControlConfig)
    position: PositionControlConfig = section(PositionControlConfig)
    mixer: MixerConfig = section(MixerConfig)
