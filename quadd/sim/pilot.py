"""The scenario's human pilot: the RC sticks, from the scenario and the true state (by sight).

What he does, in the order of a flight:

* the autonomy switch (an RC channel) on at ``autonomy_on_s`` (and off at ``autonomy_off_s``);
* take-off by hand: gas up (within ``takeoff_ramp_s``) to hold ``manual_height_m`` by sight;
* when the autonomy switch goes on, he raises the gas stick (within :data:`GAS_RAISE_S`) to
  ``gas_hold`` and holds it there — above hover, because with stock firmware the program can
  only *reduce* gas (the controller takes its hover feed-forward from his stick at that
  instant); if the vehicle climbs past ``safety_height_m`` or faster than
  :data:`SAFETY_CLIMB_MPS` he takes the gas back and flies by hand (a program that stopped
  taking gas off: with stock firmware its dropout gives the vehicle his full throttle);
* from ``path_start_s`` he flies the waypoints with nick and roll, as a pilot does by sight: a
  position → velocity → tilt loop on the truth (capped at ``cruise_mps`` and ``max_stick``), and
  holds position at the last one; before the path he holds the start position;
* from ``hands_off_s`` on he leaves nick and roll centred (position hold flies);
* yaw disturbances: the yaw stick pushed to ``yaw_stick`` for ``duration_s``, then released;
* after a kidnap he holds wherever the vehicle now is (the rest of the path is dropped) and
  flies the ``after_kidnap`` waypoints from there.

Pure code: :meth:`Pilot.sticks` takes time and state; the result is the receiver's PPM channels
(index 0 unused, neutral 0, ±``full_scale``), with the channel map of ``[fc]``.
"""

from __future__ import annotations

import math

from quadd.config.devices import FcConfig
from quadd.sim.scenario import Scenario
from quadd.sim.sources import GRAVITY_MPS2
from quadd.sim.vehicle import VehicleState

#: Height above the resting height at which the pilot considers the vehicle airborne [m].
AIRBORNE_M = 0.1
#: Pilot's manual height-hold gains (stick fraction per metre, per m/s) and hover estimate.
MANUAL_KP, MANUAL_KD, MANUAL_HOVER = 0.15, 0.2, 0.5
#: Time the pilot takes to raise the gas stick to gas_hold once autonomy is on [s].
GAS_RAISE_S = 1.0
#: A climb faster than this makes the pilot take the gas back [m/s] (the controller's own
#: climbs stay below about 0.6 m/s).
SAFETY_CLIMB_MPS = 0.8
#: The pilot gives the gas back this far above his manual height [m].
SAFETY_HYSTERESIS_M = 0.2
#: Receiver channels reported (index 0 unused), like a 8-channel receiver.
N_CHANNELS = 9


class Pilot:
    """Sticks of the scenario's pilot.

    Args:
        scenario: what to fly.
        fc: the ``[fc]`` section (channel map, full-scale PPM value).
        tilt_full_rad: the vehicle's tilt at full stick (to turn accelerations into stick).
        rest_height_m: IMU height when standing on the floor.
    """

    def __init__(self, scenario: Scenario, fc: FcConfig, tilt_full_rad: float,
                 rest_height_m: float) -> None:
        self.sc = scenario
        self.p = scenario.pilot
        self.fc = fc
        self.tilt_full_rad = tilt_full_rad
        self.rest_height_m = rest_height_m
        self._wp = [(w.x_m, w.y_m) for w in scenario.waypoints if not w.after_kidnap]
        self._wp_after = [(w.x_m, w.y_m) for w in scenario.waypoints if w.after_kidnap]
        self._hold = (scenario.start.x_m, scenario.start.y_m)
        self._manual = False  # the pilot took over the gas (vehicle above safety height)
        self._auto_since: float | None = None  # when the autonomy switch went on
        self._auto_gas0 = self._last_gas = 0.0
        self._pulses = [(e.t_s, e.t_s + e.duration_s, e.yaw_stick) for e in scenario.events
                        if e.kind == "yaw_disturbance"]

    def kidnapped(self, x_m: float, y_m: float) -> None:
        """The vehicle was moved: drop the path, hold the new position, then fly the
        ``after_kidnap`` waypoints (if any)."""
        self._wp = self._wp_after
        self._wp_after = []
        self._hold = (x_m, y_m)

    def autonomy(self, t: float) -> bool:
        p = self.p
        return t >= p.autonomy_on_s and not (p.autonomy_off_s >= 0 and t >= p.autonomy_off_s)

    def gas(self, t: float, s: VehicleState) -> float:
        """Gas stick [0..1]."""
        p = self.p
        if t < p.takeoff_s:
            self._last_gas = 0.0
            return 0.0
        ramp = min(1.0, (t - p.takeoff_s) / p.takeoff_ramp_s)
        if s.z_m > p.safety_height_m or s.vz_mps > SAFETY_CLIMB_MPS:  # climbing away: a
            # pilot takes the gas back (stock firmware: a program dropout = his full throttle)
            self._manual = True
        elif self._manual and s.z_m < p.manual_height_m + SAFETY_HYSTERESIS_M:
            self._manual = False
        if self.autonomy(t) and not self._manual:
            if self._auto_since is None:  # the switch just went on: raise the stick smoothly
                self._auto_since, self._auto_gas0 = t, self._last_gas
            k = min(1.0, (t - self._auto_since) / GAS_RAISE_S)
            gas = min(ramp * p.gas_hold, self._auto_gas0 + k * (p.gas_hold - self._auto_gas0))
        else:
            self._auto_since = None
            err = p.manual_height_m - s.z_m  # flying by hand: a pilot's height hold
            manual = MANUAL_HOVER + MANUAL_KP * err - MANUAL_KD * s.vz_mps
            gas = min(ramp, max(0.0, min(1.0, manual)))
        self._last_gas = gas
        return gas

    def yaw(self, t: float) -> float:
        """Yaw stick [-1..1]: the scenario's disturbance pulses."""
        return max(-1.0, min(1.0, sum(k for a, b, k in self._pulses if a <= t < b)))

    def nick_roll(self, t: float, s: VehicleState) -> tuple[float, float]:
        """Nick and roll sticks [-1..1] to fly the path (or hold position) by sight."""
        p = self.p
        if s.z_m < self.rest_height_m + AIRBORNE_M or 0 <= p.hands_off_s <= t:
            return 0.0, 0.0
        if t >= p.path_start_s and self._wp:
            tx, ty = self._wp[0]
            if math.hypot(tx - s.x_m, ty - s.y_m) < p.reach_m:
                self._hold = self._wp.pop(0)
                if self._wp:
                    tx, ty = self._wp[0]
        else:
            tx, ty = self._hold
        ex, ey = tx - s.x_m, ty - s.y_m
        vx, vy = p.position_gain_per_s * ex, p.position_gain_per_s * ey
        v = math.hypot(vx, vy)
        if v > p.cruise_mps:
            vx, vy = vx * p.cruise_mps / v, vy * p.cruise_mps / v
        ax = p.velocity_gain_per_s * (vx - s.vx_mps)
        ay = p.velocity_gain_per_s * (vy - s.vy_mps)
        c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        abx, aby = c * ax + sn * ay, -sn * ax + c * ay  # into the body frame
        per_stick = GRAVITY_MPS2 * math.tan(self.tilt_full_rad)  # accel at full stick
        lim = p.max_stick
        nick = max(-lim, min(lim, abx / per_stick))  # + nick → + x body
        roll = max(-lim, min(lim, -aby / per_stick))  # + roll → − y body
        return nick, roll

    def sticks(self, t: float, s: VehicleState) -> tuple[int, ...]:
        """PPM channels (index 0 unused) at time ``t`` [s] for state ``s``."""
        fs = self.fc.stick_full_scale
        nick, roll = self.nick_roll(t, s)
        fc = self.fc
        n = max(N_CHANNELS, 1 + max(fc.channel_nick, fc.channel_roll, fc.channel_yaw,
                                    fc.channel_gas, fc.channel_autonomy))
        ch = [0] * n
        ch[self.fc.channel_nick] = round(nick * fs)
        ch[self.fc.channel_roll] = round(roll * fs)
        ch[self.fc.channel_yaw] = round(self.yaw(t) * fs)
        ch[self.fc.channel_gas] = round(self.gas(t, s) * 2 * fs - fs)
        ch[self.fc.channel_autonomy] = fs if self.autonomy(t) else -fs
        return tuple(ch)
