"""Control-loop messages: setpoints and the loop's own status."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadd.msg.base import Message

#: Horizontal position modes of :class:`Setpoint` (``""`` keeps the current one).
MODES = ("off", "hold", "goto")
#: Largest |goal coordinate| [m] a setpoint may carry: beyond 10 km it is no building's, so
#: both the ground peer and the vehicle refuse it as garbage.
MAX_GOAL_M = 1e4


@dataclass(frozen=True, kw_only=True, slots=True)
class Setpoint(Message):
    """Targets for the controllers (topic ``control.setpoint``), e.g. from the ground peer.

    Attributes:
        height_m: target height above the floor [m], in (0, 10], or None to keep the current
            target.
        yaw_rad: target yaw [rad] in the yaw estimate's frame (finite), or None to keep it.
        mode: horizontal position mode: ``"off"`` (the pilot flies nick/roll), ``"hold"``
            (hold the goal if one is given, else where the vehicle is), ``"goto"`` (fly to
            the goal, then hold it), or ``""`` to keep the current mode.
        goal_x_m, goal_y_m: goal position in the map frame [m] (finite, both or neither).
        goal_yaw_rad: heading to hold at the goal, map frame [rad] (finite), or None.
    """

    height_m: float | None = None
    yaw_rad: float | None = None
    mode: str = ""
    goal_x_m: float | None = None
    goal_y_m: float | None = None
    goal_yaw_rad: float | None = None


@dataclass(frozen=True, kw_only=True, slots=True)
class ControlStatus(Message):
    """One tick of the 50 Hz loop (topic ``control.status``).

    Attributes:
        period_s: time since the previous tick [s].
        lateness_s: how late this tick started after its deadline [s] (jitter).
        overruns: ticks so far that missed their deadline entirely.
        engaged: the program's part is applied (autonomy switch on, inputs fresh).
        height_target_m, height_error_m: altitude target and z − z* [m] (NaN if unknown).
        yaw_target_rad, yaw_error_rad: yaw target and wrapped ψ − ψ* [rad] (NaN if unknown).
        program_nick, program_roll, program_yaw, program_gas: the program's part per axis after
            the mixer's clamp, in normalised stick units.
        program_fraction: the largest |program part| / stick range over all axes this tick.
        stale: names of inputs that were too old this tick.
        late_ticks: ticks so far that started more than the late tolerance after their deadline.
        compute_s: time the tick's work took on the injected clock [s].
        yaw_frame: frame of the yaw estimate steered on: ``"odom"``, ``"map"`` or ``""``.
        storm: the overrun-storm failsafe holds the program's part at zero.
        position_mode: ``"off"``, ``"hold"`` or ``"goto"``.
        position_engaged: the position controller commands nick/roll this tick (mode on,
            autonomy on, a converged and fresh map pose).
        target_x_m, target_y_m: the position target in the map frame [m] (NaN if none).
        position_error_m: distance from the map position to the target [m] (NaN if unknown).

    Timing figures are recomputable from a stream of these: period p50/p99/max from
    ``period_s``, jitter from ``lateness_s``, overruns from the last record's ``overruns``.
    """

    period_s: float
    lateness_s: float
    overruns: int
    engaged: bool
    height_target_m: float = float("nan")
    height_error_m: float = float("nan")
    yaw_target_rad: float = float("nan")
    yaw_error_rad: float = float("nan")
    program_nick: float = 0.0
    program_roll: float = 0.0
    program_yaw: float = 0.0
    program_gas: float = 0.0
    program_fraction: float = 0.0
    stale: tuple[str, ...] = ()
    late_ticks: int = 0
    compute_s: float = 0.0
    yaw_frame: str = ""
    storm: bool = False
    position_mode: str = "off"
    position_engaged: bool = False
    target_x_m: float = float("nan")
    target_y_m: float = float("nan")
    position_error_m: float = float("nan")


NAV_STATES = ("following", "reached", "unreachable")


@dataclass(frozen=True, kw_only=True, slots=True)
class NavSetpoint(Message):
    """The path follower's reference for position control (topic ``nav.setpoint``).

    Attributes:
        goal_x_m, goal_y_m: the goal [m] (map frame) this reference leads to (the control
            loop follows it only while that is its own goal).
        state: ``"following"`` (fly the reference), ``"reached"`` (hold the goal) or
            ``"unreachable"`` (no path: hold where the vehicle is).
        x_m, y_m: the reference point on the path [m] (map frame) at ``stamp``.
        vx_mps, vy_mps: the path's velocity there [m/s] (feed-forward; the reference moves so).
        speed_limit_mps: the speed allowed there [m/s] (≥ 0: narrow places, the goal ahead,
            an obstacle the scan sees).
        remaining_m: path length left to the goal [m] (≥ 0).
        reason: why a goal is unreachable (``PlanError.reason``), else "".
    """

    goal_x_m: float
    goal_y_m: float
    state: str
    x_m: float = float("nan")
    y_m: float = float("nan")
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    speed_limit_mps: float = 0.0
    remaining_m: float = 0.0
    reason: str = ""


@dataclass(frozen=True, kw_only=True, slots=True)
class NavPath(Message):
    """A planned path, for the user's view and the flight log (topic ``nav.path``).

    Attributes:
        goal_x_m, goal_y_m: its goal [m] (map frame).
        points_m: (K, 2) float32 corners of the smoothed path [m] (map frame), start first.
        length_m: its length [m].
    """

    goal_x_m: float
    goal_y_m: float
    points_m: np.ndarray
    length_m: float
