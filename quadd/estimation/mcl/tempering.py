"""Adaptive tempering of the scan likelihood and the effective sample size (ESS).

One scan must never make the filter sure of a pose that a handful of lucky particles happen
to fit: the likelihood's exponent is lowered until the ESS after the update stays above a
floor, and the rest of the scan's information comes with the next scans (adaptive tempering,
as in annealed SMC).
"""

from __future__ import annotations

import numpy as np

#: Bisection steps of the adaptive tempering: 2⁻¹² of the exponent is far below its effect.
TEMPERING_STEPS = 12


def tempered_exponent(ll: np.ndarray, base: np.ndarray, hi: float, target: float,
                      counts: np.ndarray | None = None) -> float:
    """The largest exponent γ ≤ ``hi`` (to a :data:`TEMPERING_STEPS`-step bisection) at which
    the log weights ``base`` + γ·``ll`` ((P,) each) keep an ESS (Σw)²/Σw² ≥ ``target``; ``hi`` when
    they do at ``hi`` or ``target`` ≤ 0. With ``counts`` (P,), ``ll`` and ``base`` are the
    distinct members of a larger set, ``counts[i]`` of them alike (the same ESS, up to the
    rounding of its sums, over fewer values)."""
    if target <= 0:
        return hi
    buf = np.empty(ll.shape[0])  # one scratch array for all the bisection's trials
    # with one base for all (after a resampling), the largest log weight is the largest
    # ℓ's: γ·ℓ + b rounds monotonically in ℓ for γ ≥ 0, so no pass is needed to find it
    b0 = float(base[0]) if ll.shape[0] and np.minimum.reduce(base) == np.maximum.reduce(base) \
        else None
    ll_max = float(np.maximum.reduce(ll)) if b0 is not None else 0.0
    cf = None if counts is None else counts.astype(np.float64)  # exact: counts < 2⁵³

    def ess_at(gamma: float) -> float:  # the ESS of base + γ·ll, in buf
        np.multiply(ll, gamma, out=buf)
        if b0 is None:
            np.add(buf, base, out=buf)
            top = np.maximum.reduce(buf)
        else:
            np.add(buf, b0, out=buf)
            top = ll_max * gamma + b0
        np.subtract(buf, top, out=buf)
        np.exp(buf, out=buf)
        if cf is None:
            s = np.add.reduce(buf)
            return float(s * s / np.dot(buf, buf))
        cw = cf * buf
        sc = float(np.add.reduce(cw))
        return sc * sc / float(np.dot(cw, buf))

    if ess_at(hi) >= target:
        return hi
    lo = 0.0
    for _ in range(TEMPERING_STEPS):
        mid = 0.5 * (lo + hi)
        if ess_at(mid) >= target:
            lo = mid
        else:
            hi = mid
    return lo
