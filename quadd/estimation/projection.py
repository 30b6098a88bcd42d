"""Eq. 1–2 of Grzonka et al. (2008): laser beams through the vehicle's attitude.

Eq. 1, planar beams: b'ᵢ = T_level←IMU · T_IMU←laser · bᵢ, where T_level←IMU rotates by the
IMU's roll and pitch only (the *level* frame keeps the vehicle's heading, z along −gravity,
origin at the IMU). The x, y of b'ᵢ are the points the scan matcher and MCL use.

Eq. 2, mirror beams: the beams with indices in the mirror range are deflected to the floor; they
are modelled as the beams of a *virtual laser* T_IMU←mirror, so h'ᵢ = T_level←IMU ·
T_IMU←mirror · hᵢ and −h'ᵢ,z is the vertical distance from the IMU origin to the surface below.

Beams that are invalid (0, NaN: the device's error codes), shorter than the minimum or not
shorter than the maximum range (max-range readings carry no endpoint) are dropped.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from quadd.config.estimation import ProjectionConfig
from quadd.estimation.transforms import rot_zyx, se3_from_xyzrpy


@dataclass(frozen=True, slots=True)
class Projection:
    """What one scan gives (eq. 1–2).

    Attributes:
        points_m: (N, 2) float64 planar endpoints [m] in the level frame.
        floor_m: vertical distance [m] from the IMU origin to the surface below (median over the
            valid mirror beams), NaN if none was valid.
        n_floor: number of valid mirror beams.
        floor_spread_m: max − min of the per-beam vertical distances [m] (0 if < 2 beams).
    """

    points_m: np.ndarray
    floor_m: float
    n_floor: int
    floor_spread_m: float



def _xyzrpy(v: Sequence[float]) -> tuple[float, float, float, float, float, float]:
    """A mount transform ``(x, y, z, roll, pitch, yaw)`` [m, rad] as a 6-tuple of floats."""
    if len(v) != 6:
        raise ValueError(f"a mount transform has 6 values (x, y, z, roll, pitch, yaw), "
                         f"got {len(v)}")
    x, y, z, roll, pitch, yaw = (float(a) for a in v)
    return x, y, z, roll, pitch, yaw

class Projector:
    """Projects scans through the calibration and the attitude (pure, thread-safe).

    Args:
        imu_to_laser: T_IMU←laser as (x, y, z, roll, pitch, yaw) [m, rad].
        imu_to_mirror: T_IMU←virtual mirror laser, same layout.
        mirror_beams: (first, last) beam indices (inclusive) deflected by the mirror, or None
            when the laser has no mirror (ground-robot logs).
        min_range_m, max_range_m: valid range window; beams outside are dropped.
    """

    def __init__(self, imu_to_laser: Sequence[float], imu_to_mirror: Sequence[float],
                 mirror_beams: tuple[int, int] | None, min_range_m: float,
                 max_range_m: float) -> None:
        if mirror_beams is not None and mirror_beams[1] < mirror_beams[0]:
            raise ValueError(f"mirror beam range {mirror_beams} is empty (last < first)")
        if not 0 <= min_range_m < max_range_m:
            raise ValueError(f"need 0 ≤ min_range_m < max_range_m, got {min_range_m}, "
                             f"{max_range_m}")
        self._r_il, self._t_il = se3_from_xyzrpy(_xyzrpy(imu_to_laser))
        self._r_im, self._t_im = se3_from_xyzrpy(_xyzrpy(imu_to_mirror))
        self.mirror_beams = mirror_beams
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        # cos and sin of the last beam-angle array seen (a driver sends the same read-only
        # array with every scan): (angles, cos, sin), the angles held so the identity is safe
        self._trig: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _cos_sin(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """cos and sin of the (N,) beam angles ``a`` [rad], reused while the same read-only
        array comes back."""
        t = self._trig
        if t is not None and t[0] is a:
            return t[1], t[2]
        c, s = np.cos(a), np.sin(a)
        if not a.flags.writeable:
            self._trig = (a, c, s)
        return c, s

    def _valid(self, r: np.ndarray, dev_min: float, dev_max: float) -> np.ndarray:
        lo = max(self.min_range_m, dev_min)
        hi = min(self.max_range_m, dev_max)
        with np.errstate(invalid="ignore"):
            ok: np.ndarray = np.isfinite(r) & (r > 0) & (r >= lo) & (r < hi)
        return ok

    @staticmethod
    def _endpoints(r: np.ndarray, c: np.ndarray, s: np.ndarray, rot: np.ndarray,
                   t: np.ndarray) -> np.ndarray:
        """(N, 3) endpoints of beams of ranges ``r`` at angles of cosine ``c`` and sine ``s``
        (each (N,)) of a planar sensor at (rot, t)."""
        # rot · (r cos a, r sin a, 0) + t, written out to skip the z column.
        x = rot[0, 0] * c + rot[0, 1] * s
        y = rot[1, 0] * c + rot[1, 1] * s
        z = rot[2, 0] * c + rot[2, 1] * s
        return np.stack((r * x + t[0], r * y + t[1], r * z + t[2]), axis=1)

    def project(self, ranges_m: np.ndarray, angles_rad: np.ndarray, roll_rad: float,
                pitch_rad: float, device_min_m: float = 0.0,
                device_max_m: float = math.inf) -> Projection:
        """Eq. 1–2 for one scan.

        Args:
            ranges_m: (N,) ranges [m] (0/NaN = invalid).
            angles_rad: (N,) beam angles [rad] in the laser (and virtual laser) frame.
            roll_rad, pitch_rad: attitude of the IMU w.r.t. the level frame at the scan stamp.
            device_min_m, device_max_m: the device's own valid range (intersected with ours).

        Raises:
            ValueError: ``ranges_m`` and ``angles_rad`` differ in shape.
        """
        r = np.asarray(ranges_m, dtype=np.float64)
        a = np.asarray(angles_rad, dtype=np.float64)
        if r.shape != a.shape or r.ndim != 1:
            raise ValueError(f"ranges {r.shape} and angles {a.shape} must be equal 1-D shapes")
        r_li = rot_zyx(roll_rad, pitch_rad, 0.0)  # T_level←IMU (rotation only)
        cos_a, sin_a = self._cos_sin(a)
        valid = self._valid(r, device_min_m, device_max_m)
        planar = valid.copy()
        floor_m, n_floor, spread = math.nan, 0, 0.0
        if self.mirror_beams is not None:
            first, last = self.mirror_beams
            sl = slice(first, min(last + 1, r.shape[0]))
            planar[sl] = False
            mv = valid[sl]
            if mv.any():
                h = self._endpoints(r[sl][mv], cos_a[sl][mv], sin_a[sl][mv],
                                    r_li @ self._r_im, r_li @ self._t_im)
                down = np.sort(-h[:, 2])  # eq. 2: vertical distance below the IMU origin
                n_floor = int(down.shape[0])
                # the median (np.median's value, without its general-case overhead)
                floor_m = 0.5 * float(down[(n_floor - 1) // 2] + down[n_floor // 2])
                spread = float(down[-1] - down[0])
        p = self._endpoints(r[planar], cos_a[planar], sin_a[planar], r_li @ self._r_il,
                            r_li @ self._t_il)
        return Projection(np.ascontiguousarray(p[:, :2]), floor_m, n_floor, spread)


def make_projector(cfg: ProjectionConfig) -> Projector:
    """The projector of ``[estimation.projection]``."""
    return Projector(cfg.imu_to_laser, cfg.imu_to_mirror,
                     (cfg.mirror_first_beam, cfg.mirror_last_beam),
                     cfg.min_range_m, cfg.max_range_m)


def attitude_at(stamps: Sequence[float], rolls: Sequence[float], pitches: Sequence[float],
                t: float, max_age_s: float) -> tuple[float, float] | None:
    """Roll and pitch [rad] at time ``t`` [s], linearly interpolated between IMU samples.

    ``stamps`` ascending. Before the first or after the last sample the nearest sample is used
    if it is at most ``max_age_s`` away; otherwise (or with no samples) None: no usable attitude.
    """
    n = len(stamps)
    if n == 0:
        return None
    k = bisect.bisect_left(stamps, t)
    if k == 0:
        return (rolls[0], pitches[0]) if stamps[0] - t <= max_age_s else None
    if k == n:
        return (rolls[-1], pitches[-1]) if t - stamps[-1] <= max_age_s else None
    t0, t1 = stamps[k - 1], stamps[k]
    if t1 - t0 > 2 * max_age_s:  # a gap in the IMU stream: do not interpolate across it
        if t - t0 <= max_age_s:
            return rolls[k - 1], pitches[k - 1]
        return (rolls[k], pitches[k]) if t1 - t <= max_age_s else None
    w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    return (rolls[k - 1] + w * (rolls[k] - rolls[k - 1]),
            pitches[k - 1] + w * (pitches[k] - pitches[k - 1]))
