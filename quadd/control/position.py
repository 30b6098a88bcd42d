"""Horizontal position controller: a cascade after PX4's multicopter position control.

Pure code, time passed in as ``dt_s``. Frames: positions and velocities in the map frame [m,
m/s]; the output in the vehicle's heading frame as nick/roll stick offsets (normalised, quadd's
signs: positive nick = nose down = accelerate forward, positive roll = right side down =
accelerate to the left's opposite, see :mod:`quadd.msg.fc`).

    v*  = sat_vmax( Kp_pos · (p* − p) + v_ff )                  position P, feed-forward
    a*  = sat_amax( Kp_vel · (v* − v) + Ki_vel · ∫(v* − v) dt )  velocity PI
    nick, roll = heading-frame a* / (g · tan(tilt at full stick))

The velocity feed-forward ``v_ff`` is the path's velocity at the reference point (a path
follower sets it, a hold leaves it zero), so following a path needs no position error to move.
Anti-windup: the integral is clamped to ``integral_limit_mps2`` and is not integrated while
the output is saturated in the direction of the error (conditional integration), so a long
saturation (a wall of gust, a pilot pushing back) leaves no windup behind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadd.config.control import PositionControlConfig
from quadd.msg.control import MODES, NavSetpoint

GRAVITY_MPS2 = 9.81


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class PositionOutput:
    """One step: ``nick``, ``roll`` offsets (normalised stick, clamped to ±limit); the
    velocity setpoint ``vx_sp``, ``vy_sp`` [m/s] and acceleration ``ax_sp``, ``ay_sp``
    [m/s²] (map frame) after their limits; ``saturated``: the output hit its limit."""

    nick: float
    roll: float
    vx_sp: float
    vy_sp: float
    ax_sp: float
    ay_sp: float
    saturated: bool


class PositionController:
    """Position P → velocity PI → tilt, with feed-forward and anti-windup.

    Args:
        kp_pos_per_s: position gain [1/s].
        kp_vel_per_s: velocity gain [1/s].
        ki_vel_per_s2: velocity integral gain [1/s²].
        max_speed_mps: limit of the velocity setpoint's norm [m/s].
        max_accel_mps2: limit of the acceleration setpoint's norm [m/s²].
        integral_limit_mps2: limit of the integral term's norm [m/s²].
        accel_full_stick_mps2: horizontal acceleration at full nick/roll stick [m/s²]
            (g·tan of the FlightCtrl's tilt at full stick).
        limit: largest |nick|, |roll| output (the mixer's ±max_fraction).

    Raises:
        ValueError: a non-positive limit or full-stick acceleration.
    """

    def __init__(self, kp_pos_per_s: float, kp_vel_per_s: float, ki_vel_per_s2: float,
                 max_speed_mps: float, max_accel_mps2: float, integral_limit_mps2: float,
                 accel_full_stick_mps2: float, limit: float) -> None:
        if not (accel_full_stick_mps2 > 0 and limit > 0 and max_speed_mps > 0
                and max_accel_mps2 > 0):
            raise ValueError("limits and the full-stick acceleration must be > 0")
        self.kp_pos = kp_pos_per_s
        self.kp_vel = kp_vel_per_s
        self.ki_vel = ki_vel_per_s2
        self.max_speed = max_speed_mps
        self.max_accel = max_accel_mps2
        self.i_limit = integral_limit_mps2
        self.per_stick = accel_full_stick_mps2
        self.limit = limit
        self._ix = self._iy = 0.0  # the integral term [m/s²], map frame

    @classmethod
    def from_config(cls, cfg: PositionControlConfig, limit: float) -> PositionController:
        return cls(cfg.kp_pos_per_s, cfg.kp_vel_per_s, cfg.ki_vel_per_s2, cfg.max_speed_mps,
                   cfg.max_accel_mps2, cfg.integral_limit_mps2,
                   GRAVITY_MPS2 * math.tan(cfg.tilt_full_rad), limit)

    def reset(self) -> None:
        """Forget the integral (on disengage: a new engagement starts without old windup)."""
        self._ix = self._iy = 0.0

    @property
    def integral(self) -> tuple[float, float]:
        """The integral term (x, y) [m/s²], map frame."""
        return self._ix, self._iy

    def step(self, x_m: float, y_m: float, vx_mps: float, vy_mps: float, yaw_rad: float,
             target_x_m: float, target_y_m: float, dt_s: float, ff_vx_mps: float = 0.0,
             ff_vy_mps: float = 0.0, speed_limit_mps: float | None = None) -> PositionOutput:
        """One control step of ``dt_s`` [s]; ``speed_limit_mps`` lowers ``max_speed_mps``
        for this step (narrow places, collision prevention)."""
        vmax = self.max_speed if speed_limit_mps is None else min(self.max_speed,
                                                                  max(0.0, speed_limit_mps))
        vx_sp, vy_sp = _sat(self.kp_pos * (target_x_m - x_m) + ff_vx_mps,
                            self.kp_pos * (target_y_m - y_m) + ff_vy_mps, vmax)
        ex, ey = vx_sp - vx_mps, vy_sp - vy_mps
        ax_raw = self.kp_vel * ex + self._ix
        ay_raw = self.kp_vel * ey + self._iy
        ax, ay = _sat(ax_raw, ay_raw, self.max_accel)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        a_fwd, a_left = c * ax + s * ay, -s * ax + c * ay
        nick, roll = a_fwd / self.per_stick, -a_left / self.per_stick
        big = max(abs(nick), abs(roll))
        saturated = big > self.limit or (ax, ay) != (ax_raw, ay_raw)
        if big > self.limit:  # keep the direction, shorten the tilt
            nick, roll = nick * self.limit / big, roll * self.limit / big
            ax, ay = ax * self.limit / big, ay * self.limit / big
        # conditional integration: not while saturated in the direction of the error
        if not saturated or ex * ax_raw + ey * ay_raw < 0:
            self._ix, self._iy = _sat(self._ix + self.ki_vel * ex * dt_s,
                                      self._iy + self.ki_vel * ey * dt_s, self.i_limit)
        return PositionOutput(nick=nick, roll=roll, vx_sp=vx_sp, vy_sp=vy_sp, ax_sp=ax,
                              ay_sp=ay, saturated=saturated)


def _sat(x: float, y: float, limit: float) -> tuple[float, float]:
    """(x, y) shortened to norm ``limit`` if longer (direction kept)."""
    n = math.hypot(x, y)
    if n <= limit or n == 0.0:
        return x, y
    return x * limit / n, y * limit / n


#: Half the laser's field of view [rad] (the URG-04LX's 240°): behind it the vehicle is blind.
LASER_HALF_FOV_RAD = math.radians(120.0)
#: Directions of travel within this of the heading [rad] are seen well enough for full speed.
SEEN_HALF_ANGLE_RAD = math.radians(60.0)
#: Speed always allowed for correcting the cross-track error [m/s], even where the path's limit
#: is zero (stopped before an obstacle): a gust must not carry the vehicle off unopposed.
MIN_CORRECTION_MPS = 0.1


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class NavDemand:
    """What position control asks of the mixer this tick.

    Attributes:
        nick, roll: the offsets, or None (the pilot alone flies nick/roll this tick).
        stamp: ``stamp`` of the velocity estimate they came from [s] (the mixer ages it).
        engaged: ``nick``/``roll`` are set.
        lost: the mode is on and the pilot wants the program, but the map pose is not usable
            (not converged, too old, no velocity): the alarm ``position_lost``.
        target: the target (x, y) in the map frame [m], or None.
        error_m: distance to the target [m] (NaN if unknown).
        event: ``"reached"`` or ``"unreachable"`` when a go-to ended on this tick (the mode
            is now hold), else "".
    """

    nick: float | None
    roll: float | None
    stamp: float
    engaged: bool
    lost: bool
    target: tuple[float, float] | None
    error_m: float
    event: str = ""


class PositionHold:
    """Modes and engagement around :class:`PositionController` (pure).

    The controller engages only while the map pose is usable
    (:class:`~quadd.control.posegate.PoseGate`: ``ok``, or ``unconfirmed``) and
    ``state.velocity`` is valid, carries a map position and is at most
    ``max_velocity_age_s`` old; on the first tick that fails it returns no demand (the
    mixer gives nick/roll back to the pilot on that tick) and ``lost``. An ``unconfirmed``
    pose (MCL's claim withdrawn over an unmapped thing in view, the filter still tight and
    agreeing with the odometry) steers as an ``ok`` one: a hold holds, a go-to flies on past
    what hid the map (no new plan is made on it: the navigation plans on converged poses).
    As in PX4's position mode, the pilot's nick/roll sticks outside ``stick_deadband`` mean
    he flies: no demand then. ``hold`` without a goal holds where the vehicle is when the
    program engages (again after the pilot flew or the autonomy switch was off); after a pose
    loss it returns to the held position. ``goto`` follows the path follower's
    ``nav.setpoint`` for its goal (reference, feed-forward velocity, speed limit); without a
    fresh one it holds where it is; ``reached`` turns it into a hold of the goal,
    ``unreachable`` into a hold where it is.

    Args:
        cfg: the ``[control.position]`` section.
        limit: the mixer's max_fraction (the controller's output limit).
    """

    def __init__(self, cfg: PositionControlConfig, limit: float) -> None:
        self.cfg = cfg
        self.ctrl = PositionController.from_config(cfg, limit)
        self.mode = cfg.mode
        self.goal: tuple[float, float] | None = None  # the goal sent (goto, or hold at it)
        self.target: tuple[float, float] | None = None  # what is held (or the reference)
        self._was_wanted = False

    def set_mode(self, mode: str, goal: tuple[float, float] | None) -> None:
        """Switch to ``mode`` (one of :data:`MODES`) with an optional map-frame goal [m].

        Raises:
            ValueError: an unknown mode, or ``goto`` without a goal.
        """
        if mode not in MODES:
            raise ValueError(f"unknown position mode {mode!r}")
        if mode == "goto" and goal is None:
            raise ValueError("goto needs a goal")
        self.mode = mode
        self.goal = goal if mode != "off" else None
        self.target = goal if mode == "hold" else None
        self.ctrl.reset()

    def step(self, now: float, wanted: bool, pose_state: str, vel: NavState | None,
             dt_s: float, ref: NavSetpoint | None = None) -> NavDemand:
        """One tick: ``wanted`` = the pilot's autonomy switch is on, his nick/roll sticks are
        centred and the loop may command; ``pose_state`` = the pose gate's verdict on the
        latest map pose (``ok``, ``unconfirmed`` or ``lost``); ``vel`` the latest velocity
        estimate (map fields); ``ref`` the latest ``nav.setpoint``."""
        if self.mode == "off" or not wanted:
            if not wanted and self._was_wanted and self.mode == "hold" and self.goal is None:
                self.target = None  # the pilot flew by hand: hold where he lets go next
            self._was_wanted = wanted
            self.ctrl.reset()
            return NavDemand(None, None, math.nan, False, False, self.target, math.nan)
        self._was_wanted = True
        if not self._usable(now, pose_state, vel):
            self.ctrl.reset()
            return NavDemand(None, None, math.nan, False, True, self.target, math.nan)
        assert vel is not None
        ff, limit, event = (0.0, 0.0), None, ""
        if self.mode == "goto":
            ff, limit, event = self._follow(now, vel, ref)
        if self.target is None:
            self.target = (vel.x_m, vel.y_m)
        tx, ty = self.target
        out = self.ctrl.step(vel.x_m, vel.y_m, vel.vx_mps, vel.vy_mps, vel.yaw_rad, tx, ty,
                             dt_s, ff[0], ff[1], limit)
        err = math.hypot(tx - vel.x_m, ty - vel.y_m)
        if self.mode == "goto" and self.goal is not None:
            err = math.hypot(self.goal[0] - vel.x_m, self.goal[1] - vel.y_m)
        return NavDemand(out.nick, out.roll, vel.stamp, True, False, self.target, err, event)

    def _usable(self, now: float, pose_state: str, vel: NavState | None) -> bool:
        cfg = self.cfg
        return (pose_state in ("ok", "unconfirmed") and vel is not None and vel.valid
                and (vel.converged or pose_state == "unconfirmed")
                and 0.0 <= now - vel.stamp <= cfg.max_velocity_age_s
                and vel.pose_age_s <= cfg.max_pose_age_s
                and all(map(math.isfinite, (vel.x_m, vel.y_m, vel.vx_mps, vel.vy_mps,
                                            vel.yaw_rad))))

    def _follow(self, now: float, vel: NavState, ref: NavSetpoint | None
                ) -> tuple[tuple[float, float], float | None, str]:
        """Go-to: the target, feed-forward and speed limit from the path follower's reference
        for this goal; the event (``reached``/``unreachable``) when it ends the go-to."""
        goal = self.goal
        assert goal is not None
        fresh = (ref is not None and (ref.goal_x_m, ref.goal_y_m) == goal
                 and 0.0 <= now - ref.stamp <= self.cfg.max_reference_age_s)
        if not fresh:  # no path (yet): hold where it is
            if self.target is None or self.target == goal:
                self.target = (vel.x_m, vel.y_m)
            return (0.0, 0.0), None, ""
        assert ref is not None
        if ref.state == "reached":
            self.mode, self.target = "hold", goal
            return (0.0, 0.0), None, "reached"
        if ref.state != "following":  # unreachable: hold where it is, the goal dropped
            self.mode, self.goal, self.target = "hold", None, (vel.x_m, vel.y_m)
            return (0.0, 0.0), None, "unreachable"
        age = now - ref.stamp
        self.target = (ref.x_m + ref.vx_mps * age, ref.y_m + ref.vy_mps * age)
        k = seen_ahead(ref.vx_mps, ref.vy_mps, vel.yaw_rad)
        # the cross-track correction needs some speed even where the path allows none
        return ((k * ref.vx_mps, k * ref.vy_mps),
                max(k * ref.speed_limit_mps, MIN_CORRECTION_MPS), "")


def seen_ahead(vx_mps: float, vy_mps: float, yaw_rad: float) -> float:
    """The share of the path's speed allowed for the direction of travel (vx, vy) [m/s] at
    heading ``yaw_rad`` (map frame): 1 within :data:`SEEN_HALF_ANGLE_RAD` of the heading,
    falling with the cosine to 0 at :data:`LASER_HALF_FOV_RAD`, where the laser no longer
    sees what the vehicle flies into (collision prevention and the path check only know what
    it sees)."""
    if vx_mps == 0.0 and vy_mps == 0.0:
        return 1.0
    err = math.atan2(vy_mps, vx_mps) - yaw_rad
    lo, hi = math.cos(LASER_HALF_FOV_RAD), math.cos(SEEN_HALF_ANGLE_RAD)
    return min(1.0, max(0.0, (math.cos(err) - lo) / (hi - lo)))


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class NavState:
    """The map-frame state position control steers on (from ``state.velocity``): position
    [m], velocity [m/s], yaw [rad], its ``stamp``, ``valid`` (odometry fused lately),
    ``converged`` and ``pose_age_s`` of the map pose behind it."""

    stamp: float
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    yaw_rad: float
    valid: bool
    converged: bool
    pose_age_s: float
