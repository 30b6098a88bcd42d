"""Step 3 of the scan matcher (eq. 3): point-to-line Gauss-Newton refinement and its covariance.

The current scan's points are moved by the pose x = (tx, ty, θ) into the reference scan's frame,
each is associated *projectively* with the nearest reference point around its bearing, and the
weighted least-squares fit of the point-to-line distances (Cauchy weights for outlier beams) is
solved with a correspondence radius that halves from ``search_xy_m`` to ``fine_radius_m``. A prior
measurement (the constant-velocity guess, the gyro's yaw) enters the normal equations with its
information. The information the normals' predicted direction errors alone put into H is taken
out of it: along a corridor the walls' slightly tilted normals would otherwise pose as x
information.

Frames: ``cur`` points in the current level frame, ``ref`` points in the reference's; x is the
pose of the current frame in the reference frame: p_ref = R(θ) · p_cur + (tx, ty).
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass

import numpy as np

from quadd.estimation.scanfeatures import PAD, ScanFeatures, ScanReference

# A direction of the scan's information counts only where its real part (less what the
# normals' predicted direction errors put there) exceeds this many times the noise's part.
NOISE_TRUST_RATIO = 1.0
# Components of an uninformed direction (unit vector, scaled units) below this are noise.
UNINFORMED_SNAP = 0.15
# The split of the scan's information into real and noise is recomputed every this many
# Gauss-Newton iterations (and for the covariance): it costs as much as an iteration.
HONEST_EVERY = 3
# Converged when an update is smaller than this [m] (|dx| + |dy|) and [rad] (0.2 mrad: the
# points 5 m out move by 1 mm; a tighter test only spends iterations on the association's
# flips between neighbouring reference points).
CONVERGED_M = 1e-3
CONVERGED_RAD = 2e-4
# Cauchy kernel scale [m] of the point-to-line residual: beams farther off weigh little.
CAUCHY_C_M = 0.05
# Prior weight towards the guess, relative to the information matrix trace: keeps a corridor's
# unconstrained axis at the guess without biasing constrained directions measurably.
PRIOR_RELATIVE = 1e-6
# Residual variance floor [m²] for weighing a yaw measurement: (5 mm)², below any real laser's
# noise, so a noise-free synthetic scan does not make the measurement vanish.
SIGMA2_FLOOR_M2 = 0.005 ** 2
# Variance given to an increment the match could not determine at all [m², rad²].
UNKNOWN_VARIANCE = 1.0

# Reference candidates around the bearing of a query point (projective association): the
# offsets −2 … +1 from its insertion index, shifted into the padded coordinates.
_CANDIDATES = np.arange(-2, 2) + PAD


@dataclass(frozen=True, slots=True)
class Refined:
    """The outcome of :func:`refine`.

    Attributes:
        x: (3,) the pose (tx [m], ty [m], θ [rad]) of the current scan in the reference frame.
        iterations: Gauss-Newton iterations run.
        score: fraction of the current scan's points with a correspondence [0, 1].
        h: (3, 3) the scan's information Σ w J Jᵀ, less the normals' noise part (no prior).
        meat: (3, 3) Σ ψ² J Jᵀ of the weighted residuals ψ (sandwich covariance).
        sigma2: the weighted residual variance [m²].
        n_corr: correspondences within the final radius.
    """

    x: np.ndarray
    iterations: int
    score: float
    h: np.ndarray
    meat: np.ndarray
    sigma2: float
    n_corr: int


def refine(ref: ScanFeatures, cur: ScanFeatures, x0: np.ndarray, prior: np.ndarray,
           iterations: int, info: np.ndarray, search_xy_m: float,
           fine_radius_m: float, covariance_terms: bool = True) -> Refined:
    """Point-to-line Gauss-Newton from ``x0`` for at most ``iterations`` iterations.

    ``info``: (3, 3) information [1/units²] of ``prior`` as a measurement (zeros: none). The
    scan's H is in the units of unnormalized residuals, so the prior enters the normal
    equations as Λ = σ²·info (σ² the residual variance, floored); the returned H is the scan's
    alone. The radius starts at ``search_xy_m`` and halves to ``fine_radius_m`` [m].
    ``covariance_terms`` False: ``h`` and ``meat`` are left zero (a hypothesis judged by its
    pose and score only; the last iteration's information split costs about an iteration)."""
    tx, ty, th = (float(v) for v in x0)
    pz = cur.pz
    rr = ref.reference
    units = _units(cur.scale)
    n_pts = pz.shape[0]
    radius = search_xy_m
    h = np.zeros((3, 3))
    sigma2, n_corr, score, it = 0.0, 0, 0.0, 0
    meat = np.zeros((3, 3))
    h_eff = shrink = np.zeros((3, 3))
    fresh = 0
    p0x, p0y, p0t = (float(v) for v in prior)
    info_l = info.tolist()
    # (7, N) rows rewritten each iteration: the matched reference points' x, y [m], their
    # normals' σ_θ² [rad²] and normals n_x, n_y (one gather), then the θ Jacobian and the
    # residual [m], so that rows 3–6 are the Jacobian with the residual: one product gives
    # H, the gradient and the weighted squared residual sum
    buf = np.empty((7, n_pts))
    jr = buf[3:]
    w = o = buf[0]
    visited: list[tuple[float, float, float]] = []  # poses reached at the final radius
    while it < iterations:
        it += 1
        o = pz * complex(math.cos(th), math.sin(th))  # R(θ)·p, then + t: in the reference
        q = o + complex(tx, ty)
        idx, ok = _associate(rr, q, radius)
        n_corr = int(np.count_nonzero(ok))
        score = n_corr / n_pts
        if n_corr < 3:
            break
        rr.table.take(idx, axis=1, out=buf[:5], mode="clip")
        # residual n · (q − m); θ Jacobian n · d(R p)/dθ, d(R p)/dθ = (−o_y, o_x)
        np.add(buf[3] * (q.real - buf[0]), buf[4] * (q.imag - buf[1]), out=buf[6])
        np.subtract(buf[4] * o.real, buf[3] * o.imag, out=buf[5])
        r = buf[6]
        w = ok / (1.0 + (r * (1.0 / CAUCHY_C_M)) ** 2)  # Cauchy (IRLS) weights, 0: unmatched
        m4 = (jr * w) @ jr.T
        if (it - 1) % HONEST_EVERY == 0:  # the split changes slowly between iterations
            h_eff, shrink = _honest(m4[:3, :3], _normal_noise(w * buf[2], buf[3:5], o), units)
            fresh = it
        g = shrink @ m4[:3, 3]
        sigma2 = float(m4[3, 3]) / max(n_corr - 3, 1)
        dx, dy, dt = _prior_step(h_eff, g, sigma2, (tx - p0x, ty - p0y, th - p0t), info_l)
        tx, ty, th = tx + dx, ty + dy, th + dt
        radius = max(fine_radius_m, radius * 0.5)
        if radius > fine_radius_m:
            continue
        if abs(dx) + abs(dy) < CONVERGED_M and abs(dt) < CONVERGED_RAD:
            break
        # back (within the convergence tolerance) at a pose of an earlier iteration: the
        # association cycles between neighbouring reference points, and further iterations
        # go round the cycle
        if any(abs(tx - a) + abs(ty - b) < CONVERGED_M and abs(th - c) < CONVERGED_RAD
               for a, b, c in visited):
            break
        visited.append((tx, ty, th))
    if covariance_terms and n_corr >= 3 and it > 0:  # the covariance's: the last iteration's
        jac = buf[3:6]
        if fresh != it:
            h_eff = _honest(m4[:3, :3], _normal_noise(w * buf[2], buf[3:5], o), units)[0]
        h = h_eff
        sj = jac * (w * buf[6])  # the score ψ = w·r of each residual (sandwich covariance)
        meat = sj @ sj.T
    return Refined(np.array([tx, ty, th]), it, score, h, meat, sigma2, n_corr)


def _associate(ref: ScanReference, q: np.ndarray, radius: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(idx (N,), ok (N,)): the nearest reference point among those around each query point's
    bearing (``q`` (N,) complex x + i·y [m]), and whether it lies within ``radius`` [m]."""
    k = ref.bearing.searchsorted(np.arctan2(q.imag, q.real))
    cand = k[:, None] + _CANDIDATES  # into the padded arrays: bearing neighbours k − 2 … k + 1
    d = np.abs(ref.z_pad.take(cand) - q[:, None])
    j = d.argmin(axis=1)
    near = d.ravel().take(j + _row_starts(d.shape[0], d.shape[1]))  # d[i, j[i]]
    k += j
    k += _CANDIDATES[0] - PAD
    return k, near < radius


@functools.lru_cache(maxsize=64)
def _row_starts(n: int, width: int) -> np.ndarray:
    """(n,) the flat index of the first entry of each row of an (n, width) array (read only:
    shared between calls)."""
    out = np.arange(0, n * width, width)
    out.flags.writeable = False
    return out


def _prior_step(h_eff: np.ndarray, g: np.ndarray, sigma2: float,
                e: tuple[float, float, float], info: list[list[float]]
                ) -> tuple[float, float, float]:
    """The Gauss-Newton step of the scan's (H, g) plus the prior: its information ``info``
    (3 × 3, as nested lists) in H's units (× σ², floored) and a tiny relative pull, ``e`` the
    pose's offset from it."""
    (hxx, hxy, hxt), (_, hyy, hyt), (_, _, htt) = h_eff.tolist()
    (ixx, ixy, ixt), (_, iyy, iyt), (_, _, itt) = info
    gx, gy, gt = g.tolist()
    ex, ey, et = e
    lam = PRIOR_RELATIVE * max(hxx + hyy + htt, 1e-12)
    s2 = max(sigma2, SIGMA2_FLOOR_M2)  # the prior in the units of H
    return _solve3(hxx + lam + s2 * ixx, hxy + s2 * ixy, hxt + s2 * ixt,
                   hyy + lam + s2 * iyy, hyt + s2 * iyt, htt + lam + s2 * itt,
                   -gx - lam * ex - s2 * (ixx * ex + ixy * ey + ixt * et),
                   -gy - lam * ey - s2 * (ixy * ex + iyy * ey + iyt * et),
                   -gt - lam * et - s2 * (ixt * ex + iyt * ey + itt * et))


def covariance(res: Refined, cur: ScanFeatures, info: np.ndarray, min_points: int,
               degenerate_ratio: float, min_score: float) -> tuple[bool, np.ndarray]:
    """(degenerate, covariance (3, 3)) of a refined match.

    Degeneracy is judged on the scan's H alone: fewer than ``min_points`` points or
    correspondences, a weakest/strongest information ratio below ``degenerate_ratio``, or a
    score below ``min_score``. The covariance is (I_scan + info)⁻¹ of the fused increment,
    I_scan the inverse of the sandwich H⁻¹·M·H⁻¹ (M = Σ ψ² J Jᵀ plus the σ² floor): the x of a
    corridor is carried by a few door-frame points whose residuals are larger than the walls',
    which one pooled σ² hides."""
    h, meat = res.h, res.meat
    n = cur.points.shape[0]
    if res.n_corr < 3 or not np.isfinite(h).all():
        return True, np.eye(3) * UNKNOWN_VARIANCE
    _, ss, _ = _units(cur.scale)  # compare directions in common units
    evals = np.linalg.eigvalsh(h * ss)
    ratio = evals[0] / evals[-1] if evals[-1] > 0 else 0.0
    degenerate = bool(n < min_points or res.n_corr < min_points
                      or ratio < degenerate_ratio or res.score < min_score)
    s2 = min(max(res.sigma2, SIGMA2_FLOOR_M2), 1.0)
    i_scan = h / s2
    m = meat + SIGMA2_FLOOR_M2 * h
    with contextlib.suppress(np.linalg.LinAlgError):  # singular: the pooled-σ² one
        i_scan = h @ np.linalg.solve(m, h)
    i_scan = np.minimum(i_scan, i_scan.T)  # exact symmetry: (H M⁻¹ H)ᵀ = H M⁻¹ H
    evals, evecs = np.linalg.eigh((i_scan + info) * ss)
    # An unconstrained direction gets UNKNOWN_VARIANCE, not an astronomic number.
    evals = np.maximum(evals, 1.0 / UNKNOWN_VARIANCE)
    cov = (evecs / evals) @ evecs.T * ss
    return degenerate, 0.5 * (cov + cov.T)


def _normal_noise(v: np.ndarray, n: np.ndarray, o: np.ndarray) -> np.ndarray:
    """(3, 3) what the normals' direction errors alone put into the information H = Σ w J Jᵀ
    in expectation: a normal tilted by e has the Jacobian J + e·K, K = (−n_y, n_x, n·o), so
    E[Ĥ] = H + Σ w·σ_θ²·K Kᵀ. ``v``: (M,) w·σ_θ² [rad²]; ``n``: (2, M) the normals; ``o``:
    (M,) complex, the matched points relative to the translation [m] (o = q − t)."""
    k = np.empty((3, v.shape[0]))
    np.negative(n[1], out=k[0])
    k[1] = n[0]
    np.add(n[0] * o.real, n[1] * o.imag, out=k[2])
    out: np.ndarray = (k * v) @ k.T
    return out


def _units(scale: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scale (3,), S (3, 3), R (3, 3)): a scan's direction units (``ScanFeatures.scale``,
    :func:`~quadd.estimation.scanfeatures.direction_scale`), S = s sᵀ (a matrix in scaled
    units is M·S) and R = s_j / s_i (a gradient map back in the original units is M·R),
    computed once per refinement."""
    return scale, scale[:, None] * scale, scale / scale[:, None]


def _honest(h: np.ndarray, noise: np.ndarray,
            units: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The scan's information less what its normals' direction errors put into it.

    ``h``: (3, 3) the Gauss-Newton information Σ w J Jᵀ; ``noise``: (3, 3) its expected part
    from the normals' predicted direction errors; ``units``: :func:`_units` of the scan's
    direction scale. Returns (H_real (3, 3), S (3, 3)): H_real keeps each eigen-direction (in
    those units) of H − noise with its real information (≥ 0), S scales the gradient along it
    by the real share of H there — so along a corridor, where the walls' tilted normals are
    all the x information, x keeps the prior."""
    _, ss, ratio = units
    nz = noise * ss
    evals, u = np.linalg.eigh(h * ss - nz)
    fake = np.add.reduce((nz @ u) * u, axis=0)  # uᵀ·noise·u per direction; uᵀ·H·u = evals + fake
    # the noise's share fluctuates around its expectation (a scan has a few dozen independent
    # windows): a direction whose real part is not clearly above it carries nothing
    informed = evals > NOISE_TRUST_RATIO * fake
    rs = np.zeros((2, 3))  # rows: the real information, its share of H, per direction
    np.copyto(rs[0], evals, where=informed)
    np.divide(rs[0], np.maximum(evals + fake, 1e-300), out=rs[1])
    hz, sz = (u * rs[:, None, :]) @ u.T  # u·diag(real)·uᵀ, u·diag(share)·uᵀ
    if not informed.all():
        # An uninformed direction's small components are the noise's cross terms (a
        # corridor's axis carries a few % of yaw): left in, the gyro's tight yaw would steer x
        # through the informed directions. Snapped to the axes, it is projected out.
        v = u[:, ~informed]
        v = np.where(np.abs(v) < UNINFORMED_SNAP, 0.0, v)
        if v.shape[1] == 1:
            v = v / max(float(np.sqrt((v * v).sum())), 1e-300)
        else:
            v, _ = np.linalg.qr(v)
        p = np.eye(3) - v @ v.T
        hz, sz = p @ hz @ p, p @ sz @ p
    return hz / ss, sz * ratio


def _solve3(a: float, b: float, c: float, d: float, e: float, f: float, u: float, v: float,
            w: float) -> tuple[float, float, float]:
    """Solve the symmetric system [[a, b, c], [b, d, e], [c, e, f]] · x = (u, v, w) (Cramer)."""
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * c00 + b * c01 + c * c02
    if det == 0.0 or not math.isfinite(det):
        return 0.0, 0.0, 0.0
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    return ((c00 * u + c01 * v + c02 * w) / det, (c01 * u + c11 * v + c12 * w) / det,
            (c02 * u + c12 * v + c22 * w) / det)
