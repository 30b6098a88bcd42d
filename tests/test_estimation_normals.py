"""Surface normals: the vectorised window choice against a per-point loop of its documented rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.estimation import normals as nm
from tests.test_estimation_rooms import (
    URG_ANGLES,
    door_corridor_segments,
    raycast,
    room_segments,
    scan_points,
)


def _window(p: np.ndarray, lo: int, hi: int, sigma: float, min_span: float, max_sigma: float
            ) -> tuple[bool, bool, float, float]:
    """(straight, good, σ_θ, line direction θ) of the window p[lo:hi + 1], computed directly."""
    w = p[lo:hi + 1]
    m = w.shape[0]
    d = w - w.mean(axis=0)
    cxx, cyy, cxy = np.mean(d[:, 0] ** 2), np.mean(d[:, 1] ** 2), np.mean(d[:, 0] * d[:, 1])
    lmin, lmax = np.linalg.eigvalsh(np.array([[cxx, cxy], [cxy, cyy]]))
    span = float(np.hypot(*(p[hi] - p[lo])))
    dof = m - 2.0
    thin_max = sigma ** 2 * (dof + nm.STRAIGHT_CHI2_SIGMAS * math.sqrt(2 * dof)) / m
    straight = (span < nm.NORMAL_MAX_SPAN_M and lmax > 0
                and lmin <= nm.NORMAL_MAX_FLATNESS * lmax and lmin <= thin_max)
    s_theta = sigma * math.sqrt(12.0 / m) / max(span, 1e-9)
    good = straight and s_theta <= max_sigma and span >= min_span
    return straight, good, s_theta, 0.5 * math.atan2(2 * cxy, cxx - cyy)


def _reference(p: np.ndarray, min_span: float, sigma: float, max_sigma: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """The rule of :func:`surface_normals`, point by point: the narrowest good centred window;
    else the narrowest good window ending or starting at the point (then the smaller σ_θ);
    else the straight window of any kind with the smallest σ_θ; else none."""
    n = p.shape[0]
    hs = [h for h in nm.NORMAL_HALF_WINDOWS if 2 * h + 1 <= n]
    out, sig = np.full((n, 2), np.nan), np.full(n, np.nan)
    for i in range(n):
        best = (math.inf, 0.0, 0.0)
        for kind, shift in (("centred", 0), ("end", -1), ("start", 1)):
            for h in hs:
                c = i + shift * h
                if c - h < 0 or c + h >= n:
                    continue
                straight, good, s, th = _window(p, c - h, c + h, sigma, min_span, max_sigma)
                if good:
                    key = 2 * h + 1 if kind == "centred" else 1e4 + 2 * h + 1 + min(s, 1.0)
                elif straight:
                    key = 2e4 + min(s, 10.0)
                else:
                    continue
                if key < best[0]:
                    best = (key, s, th)
        if math.isfinite(best[0]):
            out[i] = (-math.sin(best[2]), math.cos(best[2]))
            sig[i] = best[1]
    return out, sig


@pytest.mark.parametrize("seed", range(3))
def test_window_choice_follows_the_documented_rule(seed: int) -> None:
    """Noisy scans of a room (corners, a box) and of a corridor with a door (depth jumps):
    every point's normal and σ_θ are those of the window the rule picks, and a point gets no
    normal exactly where the rule finds no straight window."""
    rng = np.random.default_rng(seed)
    for segs, pose in ((room_segments(), (0.3, -0.2, 0.2)),
                       (door_corridor_segments(), (-3.0, 0.05, 0.0))):
        r = raycast(segs, pose, URG_ANGLES)
        r = np.where(r > 0, r + rng.normal(0, 0.01, r.shape), 0.0)
        p = scan_points(r, URG_ANGLES)[::3]  # fewer points: the reference loop is slow
        sigma = nm.range_sigma(p)
        want_n, want_s = _reference(p, 0.05, sigma, nm.NORMAL_MAX_SIGMA_RAD)
        got_n, got_s = nm.surface_normals(p, 0.05, sigma)
        assert np.array_equal(np.isnan(got_s), np.isnan(want_s))
        has = ~np.isnan(want_s)
        assert has.mean() > 0.8
        # a normal's sign is the line fit's: compare them as the same line
        dot = np.abs(np.sum(got_n[has] * want_n[has], axis=1))
        assert np.all(dot > 1 - 1e-9)
        np.testing.assert_allclose(got_s[has], want_s[has], rtol=1e-9)
        # asked at some points only, the same answers there
        at = np.sort(rng.choice(p.shape[0], size=40, replace=False))
        sub_n, sub_s = nm.surface_normals(p, 0.05, sigma, at=at)
        np.testing.assert_array_equal(sub_n, got_n[at])
        np.testing.assert_array_equal(sub_s, got_s[at])
