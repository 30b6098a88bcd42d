"""Altitude filter: z, v_z and the vertical accelerometer bias (a 3-state Kalman filter).

Process (IMU rate): the specific force is rotated to the level frame with the IMU's roll and
pitch, gravity is removed, and a_up − b drives z̈ (the "fuse IMU accelerometers with the laser's
floor distance" of Grzonka et al. 2008). Measurement (scan rate): the mirror beams' vertical
distance d to the surface below, d = z − s, where s is the height of that surface above the floor
the vehicle took off from.

Multi-level floors (the journal follow-up's idea): an object passing under the mirror beams makes
d jump while z does not. An innovation larger than ``step_threshold_m`` that is also beyond the
outlier bound is held as a *candidate step*; if the next measurement confirms the new level, s
absorbs the step (``level_change``) and z is unchanged. A jump that is not confirmed was an
outlier and is rejected. Time comes from the sample stamps; dt is clamped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from quadd.config.estimation import AltitudeConfig

GRAVITY_MPS2 = 9.80665  # standard gravity; the XSens reports specific force in m/s²
# Longer IMU gaps are clamped so one late sample cannot blow the prediction up.
MAX_DT_S = 0.1
# Initial uncertainty of v_z [m/s] and of the bias [m/s²]: the vehicle starts roughly at rest.
INIT_VZ_SIGMA = 0.2
INIT_BIAS_SIGMA = 0.3


@dataclass(frozen=True, slots=True)
class HeightEstimate:
    """The filter's state after a step: see :class:`quadd.msg.state.Height`."""

    z_m: float
    vz_mps: float
    variance_m2: float
    acc_bias_mps2: float
    surface_offset_m: float
    level_change: bool
    accepted: bool


#: A 3 × 3 covariance as its rows of floats.
Cov3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _diag(a: float, b: float, c: float) -> Cov3:
    return ((a, 0.0, 0.0), (0.0, b, 0.0), (0.0, 0.0, c))


class AltitudeFilter:
    """Kalman filter over x = (z [m], v_z [m/s], b [m/s²]).

    Args:
        acc_noise_mps2: white noise of the vertical acceleration [m/s²].
        bias_walk_mps3: random walk of the bias [m/s³ · √s].
        range_noise_m: σ of the floor distance [m].
        step_threshold_m: a larger innovation may be a floor step.
        outlier_sigma: innovations beyond this many σ are not fused.
    """

    def __init__(self, acc_noise_mps2: float, bias_walk_mps3: float, range_noise_m: float,
                 step_threshold_m: float, outlier_sigma: float) -> None:
        self.q_acc = acc_noise_mps2 ** 2
        self.q_bias = bias_walk_mps3 ** 2
        self.r = range_noise_m ** 2
        self.step_threshold_m = step_threshold_m
        self.outlier_sigma = outlier_sigma
        #: the state (z, v_z, b) and its covariance's rows, as floats: a 3-state filter's steps
        #: are written out in floats (numpy's per-call overhead is ten times their arithmetic)
        self.x: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.p: Cov3 = _diag(1.0, INIT_VZ_SIGMA ** 2, INIT_BIAS_SIGMA ** 2)
        self.initialized = False
        self.surface_offset_m = 0.0  # s [m]
        self.rejected = 0
        self.level_changes = 0
        self._t: float | None = None
        self._candidate: float | None = None  # surface offset a jump suggested, unconfirmed

    def predict(self, stamp_s: float, acc_mps2: tuple[float, float, float], roll_rad: float,
                pitch_rad: float) -> bool:
        """Propagate to ``stamp_s`` with one IMU sample; returns False before initialisation
        or for a sample not newer than the last one (ignored)."""
        if self._t is None or not self.initialized:
            self._t = stamp_s
            return False
        dt = stamp_s - self._t
        if dt <= 0:
            return False
        self._t = stamp_s
        dt = min(dt, MAX_DT_S)
        # The vertical of the specific force is the last row of
        # R = Rz(0)·Ry(θ)·Rx(φ), (−sin θ, cos θ sin φ, cos θ cos φ), applied to it.
        ax, ay, az = acc_mps2
        cp = math.cos(pitch_rad)
        a_up = (-math.sin(pitch_rad) * ax + cp * math.sin(roll_rad) * ay
                + cp * math.cos(roll_rad) * az) - GRAVITY_MPS2
        z, vz, b = self.x
        acc = a_up - b
        h = 0.5 * dt * dt
        self.x = (z + vz * dt + h * acc, vz + acc * dt, b)
        # P ← F P Fᵀ + Q with F = [[1, dt, −h], [0, 1, −dt], [0, 0, 1]] (h = dt²/2) and Q the
        # discrete white-noise acceleration (σ held over dt, g = (h, dt, 0)) plus the bias
        # random walk: rows of F P first, then its columns.
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = self.p
        r00, r01, r02 = p00 + dt * p10 - h * p20, p01 + dt * p11 - h * p21, \
            p02 + dt * p12 - h * p22
        r10, r11, r12 = p10 - dt * p20, p11 - dt * p21, p12 - dt * p22
        qa = self.q_acc
        self.p = (
            (r00 + dt * r01 - h * r02 + h * h * qa, r01 - dt * r02 + h * dt * qa, r02),
            (r10 + dt * r11 - h * r12 + dt * h * qa, r11 - dt * r12 + dt * dt * qa, r12),
            (p20 + dt * p21 - h * p22, p21 - dt * p22, p22 + self.q_bias * dt))
        return True

    def update(self, stamp_s: float, distance_m: float) -> HeightEstimate | None:
        """Fuse one floor distance [m] (NaN → nothing to fuse, returns None)."""
        if not math.isfinite(distance_m):
            return None
        if not self.initialized:
            self.x = (distance_m, 0.0, 0.0)
            self.p = _diag(self.r, INIT_VZ_SIGMA ** 2, INIT_BIAS_SIGMA ** 2)
            self.initialized = True
            self._t = stamp_s if self._t is None else max(self._t, stamp_s)
            return self._estimate(False, True)
        predicted = self.x[0] - self.surface_offset_m
        nu = distance_m - predicted
        s = self.p[0][0] + self.r
        bound = self.outlier_sigma * math.sqrt(s)
        if abs(nu) > bound:
            step = abs(nu) > self.step_threshold_m
            cand = self.x[0] - distance_m  # the surface offset this measurement implies
            if step and self._candidate is not None and abs(cand - self._candidate) <= bound:
                # Confirmed: the surface under the mirror changed, the vehicle did not move.
                self.surface_offset_m = 0.0 if abs(cand) < self.step_threshold_m else cand
                self._candidate = None
                self.level_changes += 1
                return self._fuse(distance_m, level_change=True)
            self._candidate = cand if step else None
            self.rejected += 1
            return self._estimate(False, False)
        self._candidate = None
        return self._fuse(distance_m, level_change=False)

    def _fuse(self, distance_m: float, level_change: bool) -> HeightEstimate:
        nu = distance_m - (self.x[0] - self.surface_offset_m)
        # H = e₀ᵀ: k = P e₀ / s, x ← x + k ν, P ← P − k (row 0 of P) (Joseph-free form is fine
        # here: it keeps symmetry), then P ← (P + Pᵀ) / 2 — element by element, in floats
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = self.p
        s = p00 + self.r
        k0, k1, k2 = p00 / s, p10 / s, p20 / s
        z, vz, b = self.x
        self.x = (z + k0 * nu, vz + k1 * nu, b + k2 * nu)
        q00, q01, q02 = p00 - k0 * p00, p01 - k0 * p01, p02 - k0 * p02
        q10, q11, q12 = p10 - k1 * p00, p11 - k1 * p01, p12 - k1 * p02
        q20, q21, q22 = p20 - k2 * p00, p21 - k2 * p01, p22 - k2 * p02
        self.p = ((0.5 * (q00 + q00), 0.5 * (q01 + q10), 0.5 * (q02 + q20)),
                  (0.5 * (q10 + q01), 0.5 * (q11 + q11), 0.5 * (q12 + q21)),
                  (0.5 * (q20 + q02), 0.5 * (q21 + q12), 0.5 * (q22 + q22)))
        return self._estimate(level_change, True)

    def _estimate(self, level_change: bool, accepted: bool) -> HeightEstimate:
        return HeightEstimate(self.x[0], self.x[1], self.p[0][0], self.x[2],
                              self.surface_offset_m, level_change, accepted)

    def estimate(self) -> HeightEstimate:
        """The current state (no step)."""
        return self._estimate(False, True)


def make_altitude_filter(cfg: AltitudeConfig) -> AltitudeFilter:
    """The altitude filter of ``[estimation.altitude]``."""
    return AltitudeFilter(cfg.acc_noise_mps2, cfg.bias_walk_mps3, cfg.range_noise_m,
                          cfg.step_threshold_m, cfg.outlier_sigma)
