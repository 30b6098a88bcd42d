"""Altitude PID, eq. 6 of Grzonka et al. (2008): C_h = Kp(z − z*) + Ki·e_z + Kd·v_z.

Pure code: no clock reads, ``dt`` is passed in. Output is the throttle the program wants, in
normalised gas stick units [0, 1]:

    gas = hover_ff − C_h,   C_h = Kp·(z − z_ref) + I + Kd·v_z,   I = Ki·∫(z − z_ref) dt

so the vehicle gets more gas when it is below the target (z < z*) and when it sinks (v_z < 0).
The derivative acts on the *measured* v_z (from the altitude filter), not on the differenced
error, so a target change makes no derivative kick.

Anti-windup: the integral is capped (``integral_limit``) and is not advanced on a tick where the
output is outside the window the mixer will allow and the error pushes it further out
(conditional integration). The loop passes the mixer's current gas window each tick.

Bumpless engage (:meth:`AltitudePid.engage`): the feed-forward is the pilot's stick (or the
configured hover throttle), the reference starts at the current height and vertical velocity
(the latter limited to ``target_rate_mps``), and the integral starts at −Kd·(v_z − v_ref) so
that the first output equals the feed-forward. With the pilot's stick as feed-forward the first
output is the pilot's stick: the program's part starts at zero. (In ``limit`` gas mode that
means: engage while hovering, then hold the stick higher to give the program room.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadd.config.control import AltitudeControlConfig

#: The defaults of the keyword parameters: ``[control.altitude]``'s, declared there once.
_DEFAULTS = AltitudeControlConfig()

# Reference model: a critically damped 2nd-order filter of the target, speed-limited to
# target_rate_mps. 2 rad/s sits below the closed loop's ≈3 rad/s (Kp 0.5, Kd 0.35 on a vehicle
# with thrust ∝ gas, hover at mid-stick), so the vehicle can follow the reference and the
# integral does not wind up on a tracking lag (30 cm step: overshoot ≈0.5 %, test_control_altitude).
REF_OMEGA_RADPS = 2.0
REF_SUBSTEP_S = 0.005  # the reference filter is integrated in ≤ 5 ms steps (stable for any dt)


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class AltitudeOutput:
    """One step of the altitude controller.

    Attributes:
        gas: wanted throttle [0, 1], clamped into the window passed to :meth:`AltitudePid.step`.
        error_m: z − z* against the final target [m].
        reference_m: the slewed reference the PID tracked this step [m].
        integral: the integral term I, gas stick units.
    """

    gas: float
    error_m: float
    reference_m: float
    integral: float


class AltitudePid:
    """Eq. 6 with feed-forward, output window, anti-windup and a slewed reference.

    Args:
        kp: proportional gain [gas/m].
        ki: integral gain [gas/(m·s)].
        kd: derivative gain on measured v_z [gas·s/m].
        hover_gas: configured hover throttle feed-forward [0, 1].
        hover_from_pilot: :meth:`engage` takes the feed-forward from the pilot's stick.
        integral_limit: |I| cap, gas stick units.
        target_rate_mps: reference slew rate [m/s]; 0 = the reference jumps to the target.

    Raises:
        ValueError: a negative gain, limit or rate, or hover_gas outside [0, 1].

    The keyword parameters default to ``[control.altitude]``'s values.
    """

    def __init__(self, kp: float, ki: float, kd: float, hover_gas: float = _DEFAULTS.hover_gas,
                 hover_from_pilot: bool = _DEFAULTS.hover_from_pilot,
                 integral_limit: float = _DEFAULTS.integral_limit,
                 target_rate_mps: float = _DEFAULTS.target_rate_mps) -> None:
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd), ("integral_limit", integral_limit),
                        ("target_rate_mps", target_rate_mps)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and ≥ 0, got {v!r}")
        if not 0.0 <= hover_gas <= 1.0:
            raise ValueError(f"hover_gas must be in [0, 1], got {hover_gas!r}")
        self.kp, self.ki, self.kd = kp, ki, kd
        self.hover_gas = hover_gas
        self.hover_from_pilot = hover_from_pilot
        self.integral_limit = integral_limit
        self.target_rate_mps = target_rate_mps
        self.engaged = False
        self.feed_forward = hover_gas
        self.reference_m = math.nan
        self.reference_vel_mps = 0.0
        self.integral = 0.0

    @classmethod
    def from_config(cls, cfg: AltitudeControlConfig) -> AltitudePid:
        """The controller of ``[control.altitude]``."""
        return cls(cfg.kp, cfg.ki, cfg.kd, cfg.hover_gas, cfg.hover_from_pilot,
                   cfg.integral_limit, cfg.target_rate_mps)

    def engage(self, z_m: float, vz_mps: float, pilot_gas: float) -> None:
        """Start controlling from the current state (bumpless, see the module docstring).

        Args:
            z_m: current height [m]; vz_mps: current vertical velocity [m/s], up positive.
            pilot_gas: the pilot's throttle stick now [0, 1].
        """
        self.feed_forward = pilot_gas if self.hover_from_pilot else self.hover_gas
        self.reference_m = z_m
        rate = self.target_rate_mps
        self.reference_vel_mps = _clamp(vz_mps, -rate, rate)
        self.integral = _clamp(-self.kd * (vz_mps - self.reference_vel_mps),
                               -self.integral_limit, self.integral_limit)
        self.engaged = True

    def disengage(self) -> None:
        """Forget the state; the next :meth:`step` needs a new :meth:`engage`."""
        self.engaged = False
        self.integral = 0.0
        self.reference_m = math.nan

    def step(self, z_m: float, vz_mps: float, target_m: float, dt_s: float,
             gas_min: float = 0.0, gas_max: float = 1.0) -> AltitudeOutput:
        """Advance by ``dt_s`` and return the wanted throttle.

        Args:
            z_m, vz_mps: measured height [m] and vertical velocity [m/s].
            target_m: the target height z* [m].
            dt_s: time since the previous step [s] (the caller clamps it).
            gas_min, gas_max: the window the mixer allows this tick [0, 1].

        Raises:
            RuntimeError: not engaged.
            ValueError: a non-finite input.
        """
        if not self.engaged:
            raise RuntimeError("AltitudePid.step before engage")
        isfinite = math.isfinite
        if not (isfinite(z_m) and isfinite(vz_mps) and isfinite(target_m) and isfinite(dt_s)):
            raise ValueError(f"non-finite altitude input z={z_m} vz={vz_mps} "
                             f"target={target_m} dt={dt_s}")
        # the reference follows the target smoothly (bumpless engage, smooth new targets)
        self._advance_reference(target_m, dt_s)
        v_ref = self.reference_vel_mps
        e = z_m - self.reference_m
        p_term = self.kp * e
        # damping on the *measured* v_z relative to the reference's own rate: no derivative
        # kick on a target change, and a moving reference is tracked without a lag
        d_term = self.kd * (vz_mps - v_ref)
        trial = _clamp(self.integral + self.ki * e * dt_s,
                       -self.integral_limit, self.integral_limit)
        gas = self.feed_forward - (p_term + trial + d_term)
        # conditional integration: keep the integral if the output is saturated and the error
        # would drive it further into saturation (e < 0 asks for more gas)
        if not ((gas > gas_max and e < 0) or (gas < gas_min and e > 0)):
            self.integral = trial
        gas = self.feed_forward - (p_term + self.integral + d_term)
        return AltitudeOutput(gas=_clamp(gas, gas_min, gas_max), error_m=z_m - target_m,
                              reference_m=self.reference_m, integral=self.integral)


    def _advance_reference(self, target_m: float, dt_s: float) -> None:
        """Move the reference (position, velocity) towards ``target_m`` by ``dt_s``."""
        if self.target_rate_mps <= 0:
            self.reference_m, self.reference_vel_mps = target_m, 0.0
            return
        w = REF_OMEGA_RADPS
        n = max(1, math.ceil(dt_s / REF_SUBSTEP_S))
        h = dt_s / n
        ref, vel, rate = self.reference_m, self.reference_vel_mps, self.target_rate_mps
        for _ in range(n):  # (in locals, the clamp in line: a few substeps every tick)
            acc = w * w * (target_m - ref) - 2 * w * vel
            vel += acc * h
            vel = -rate if vel < -rate else rate if vel > rate else vel
            ref += vel * h
        self.reference_m, self.reference_vel_mps = ref, vel


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
