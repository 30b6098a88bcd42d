"""The IMU history of the estimation worker: attitude and gyro yaw at a scan's stamp.

:class:`ImuHistory` keeps the last samples in arrival order; :meth:`ImuHistory.attitude`
interpolates roll, pitch and yaw at a stamp (eq. 1's attitude for the projection) and
:meth:`ImuHistory.yaw_increment` integrates the gyro's yaw rate between two stamps (the scan
matcher's yaw prior).
"""

from __future__ import annotations

import bisect
import collections
import itertools
import math

from quadd.estimation.projection import attitude_at
from quadd.msg.sensors import ImuSample

# IMU samples kept for attitude look-ups: ≈ 2.5 s at 200 Hz, enough to bracket a scan stamp
# even behind the laser's latency; older samples can never bracket a new scan.
IMU_HISTORY = 512


def yaw_rate(gyro_radps: tuple[float, float, float], roll_rad: float, pitch_rad: float) -> float:
    """ψ̇ [rad/s] from body rates (p, q, r) at roll φ, pitch θ: (q·sin φ + r·cos φ) / cos θ
    (Z-Y-X Euler kinematics; the attitude keeps |θ| far from 90°)."""
    _, q, r = gyro_radps
    return (q * math.sin(roll_rad) + r * math.cos(roll_rad)) / math.cos(pitch_rad)


class ImuHistory:
    """The last ``maxlen`` IMU samples (stamps ascending as received)."""

    def __init__(self, maxlen: int = IMU_HISTORY) -> None:
        self.stamps: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.rolls: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.pitches: collections.deque[float] = collections.deque(maxlen=maxlen)
        # yaw as a unit vector, so interpolating across ±π needs no unwrapping
        self.cos_yaw: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.sin_yaw: collections.deque[float] = collections.deque(maxlen=maxlen)
        # ψ̇ [rad/s] from the body rates (Z-Y-X Euler kinematics), for the yaw increment
        self.yaw_rates: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.newest_seq = -1

    def add(self, msg: ImuSample) -> None:
        if self.stamps and msg.stamp < self.stamps[-1]:
            return  # out of order: keep the history sorted for the bisection
        self.stamps.append(msg.stamp)
        self.rolls.append(msg.roll_rad)
        self.pitches.append(msg.pitch_rad)
        self.cos_yaw.append(math.cos(msg.yaw_rad))
        self.sin_yaw.append(math.sin(msg.yaw_rad))
        self.yaw_rates.append(yaw_rate(msg.gyro_radps, msg.roll_rad, msg.pitch_rad))
        self.newest_seq = msg.seq

    def yaw_increment(self, t0: float, t1: float, max_gap_s: float) -> float | None:
        """∫ψ̇ dt [rad] from ``t0`` to ``t1`` [s] (trapezoids over the samples, the rate
        interpolated linearly at the ends), or None unless samples bracket both ends with no
        gap longer than ``max_gap_s`` in between (a gap would hide rotation)."""
        st = self.stamps
        n = len(st)
        if n < 2 or not t0 < t1 or st[0] > t0 or st[-1] < t1:
            return None
        i = bisect.bisect_right(st, t0) - 1  # st[i] ≤ t0 < st[i+1]
        j = bisect.bisect_left(st, t1)  # st[j-1] < t1 ≤ st[j]
        ts = [t0, *itertools.islice(st, i + 1, j), t1]
        rates = [self._rate_at(t0, i), *itertools.islice(self.yaw_rates, i + 1, j),
                 self._rate_at(t1, j - 1)]
        total = 0.0
        for k in range(1, len(ts)):
            h = ts[k] - ts[k - 1]
            if h > max_gap_s:
                return None
            total += 0.5 * h * (rates[k] + rates[k - 1])
        return total

    def _rate_at(self, t: float, i: int) -> float:
        """ψ̇ at ``t`` in [stamps[i], stamps[i+1]] (linear)."""
        st, r = self.stamps, self.yaw_rates
        if i + 1 >= len(st) or st[i + 1] <= st[i]:
            return r[i]
        w = (t - st[i]) / (st[i + 1] - st[i])
        return r[i] + w * (r[i + 1] - r[i])


    def attitude(self, t: float, max_age_s: float) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) [rad] at ``t``, or None if no sample is fresh enough."""
        st = list(self.stamps)
        rp = attitude_at(st, list(self.rolls), list(self.pitches), t, max_age_s)
        if rp is None:
            return None
        cs = attitude_at(st, list(self.cos_yaw), list(self.sin_yaw), t, max_age_s)
        assert cs is not None  # same stamps, same rule
        return rp[0], rp[1], math.atan2(cs[1], cs[0])
