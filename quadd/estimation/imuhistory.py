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
    """The last ``maxlen`` IMU samples (stamps ascending as received).

    Only the samples and their stamps are kept; the look-ups, once per scan, compute what they
    need (the yaw's cosine and sine of the two samples around a stamp, ψ̇ of the samples
    between two stamps) from the samples themselves, so that a sample costs two appends."""

    def __init__(self, maxlen: int = IMU_HISTORY) -> None:
        self.stamps: collections.deque[float] = collections.deque(maxlen=maxlen)
        self.samples: collections.deque[ImuSample] = collections.deque(maxlen=maxlen)
        self.newest_seq = -1

    def add(self, msg: ImuSample) -> None:
        stamps = self.stamps
        if stamps and msg.stamp < stamps[-1]:
            return  # out of order: keep the history sorted for the bisection
        stamps.append(msg.stamp)
        self.samples.append(msg)
        self.newest_seq = msg.seq

    def _rate(self, i: int) -> float:
        """ψ̇ [rad/s] of sample ``i`` (Z-Y-X Euler kinematics of its body rates)."""
        m = self.samples[i]
        return yaw_rate(m.gyro_radps, m.roll_rad, m.pitch_rad)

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
        rates = [self._rate_at(t0, i), *(self._rate(k) for k in range(i + 1, j)),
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
        st = self.stamps
        if i + 1 >= len(st) or st[i + 1] <= st[i]:
            return self._rate(i)
        w = (t - st[i]) / (st[i + 1] - st[i])
        r0 = self._rate(i)
        return r0 + w * (self._rate(i + 1) - r0)

    def attitude(self, t: float, max_age_s: float) -> tuple[float, float, float] | None:
        """(roll, pitch, yaw) [rad] at ``t``, or None if no sample is fresh enough."""
        st = self.stamps
        n = len(st)
        if n == 0:
            return None
        # the samples :func:`attitude_at` can use: the two around t (one at the ends)
        k = bisect.bisect_left(st, t)
        near = [self.samples[i] for i in range(max(k - 1, 0), min(k + 1, n))]
        stamps = [m.stamp for m in near]
        rp = attitude_at(stamps, [m.roll_rad for m in near], [m.pitch_rad for m in near], t,
                         max_age_s)
        if rp is None:
            return None
        # yaw as a unit vector, so interpolating across ±π needs no unwrapping
        cs = attitude_at(stamps, [math.cos(m.yaw_rad) for m in near],
                         [math.sin(m.yaw_rad) for m in near], t, max_age_s)
        assert cs is not None  # same stamps, same rule
        return rp[0], rp[1], math.atan2(cs[1], cs[0])
