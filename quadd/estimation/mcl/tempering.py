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


def ess_of(log_w: np.ndarray, out: np.ndarray | None = None) -> float:
    """ESS (Σw)²/Σw² of unnormalised log weights (P,); ``out`` (may be ``log_w``) is
    scratch."""
    w = np.subtract(log_w, log_w.max(), out=out)
    np.exp(w, out=w)
    s = w.sum()
    return float(s * s / np.dot(w, w))


def ess_of_counts(log_w: np.ndarray, counts: np.ndarray, out: np.ndarray | None = None
                  ) -> float:
    """:func:`ess_of` of a set in which ``counts[i]`` (G,) members share the log weight
    ``log_w[i]`` (G,); ``out`` (may be ``log_w``) is scratch."""
    w = np.subtract(log_w, log_w.max(), out=out)
    np.exp(w, out=w)
    cw = counts * w
    s = float(cw.sum())
    return s * s / float(np.dot(cw, w))


def tempered_exponent(ll: np.ndarray, base: np.ndarray, hi: float, target: float,
                      counts: np.ndarray | None = None) -> float:
    """The largest exponent γ ≤ ``hi`` (to a :data:`TEMPERING_STEPS`-step bisection) at which
    the log weights ``base`` + γ·``ll`` ((P,) each) keep an ESS ≥ ``target``; ``hi`` when
    they do at ``hi`` or ``target`` ≤ 0. With ``counts`` (P,), ``ll`` and ``base`` are the
    distinct members of a larger set, ``counts[i]`` of them alike (the same ESS, up to the
    rounding of its sums, over fewer values)."""
    if target <= 0:
        return hi
    buf = np.empty(ll.shape[0])  # one scratch array for all the bisection's trials

    def ess_at(gamma: float) -> float:  # the ESS of base + γ·ll, in buf
        np.multiply(ll, gamma, out=buf)
        np.add(buf, base, out=buf)
        if counts is not None:
            return ess_of_counts(buf, counts, out=buf)
        return ess_of(buf, out=buf)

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
