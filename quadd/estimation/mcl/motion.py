"""The MCL proposal (eq. 4): planar pose algebra and the sampled motion model.

The proposal moves every particle by the incremental motion ``Δ = (dx, dy, dyaw)`` measured
in the vehicle's previous level frame (the scan matcher's Δx, its yaw from the gyro; the
daemon has no IMU-integrated velocity estimate yet, so :func:`fuse_increments`, which would fuse
one with Δx, has no caller there) plus Gaussian noise whose std. dev.
grows with the travelled distance and rotation (the odometry model of *Probabilistic
Robotics* §5.4, in the Δ-parameterisation AMCL's omnidirectional model uses: a quadrotor
moves sideways as easily as forwards) and with the matcher's own covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, overload

import numpy as np

if TYPE_CHECKING:
    from quadd.config.estimation import MclConfig

#: One turn [rad].
TWO_PI = 2 * math.pi


@overload
def wrap(a: float) -> float: ...
@overload
def wrap(a: np.ndarray) -> np.ndarray: ...
def wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [−π, π) [rad] (a new array for an array)."""
    if not isinstance(a, np.ndarray):
        return (a + math.pi) % TWO_PI - math.pi
    y: np.ndarray = np.add(a, math.pi)
    if y.ndim == 0:
        out: np.ndarray = y % TWO_PI - math.pi
        return out
    # the remainder only where it changes anything: angles are nearly always within one
    # turn already (a remainder over every element costs more than the rest; same bits
    # either way, since the remainder of 0 ≤ y < 2π is y exactly)
    out = (y < 0.0) | (y >= TWO_PI)
    if np.logical_or.reduce(out, axis=None):
        y[out] %= TWO_PI
    y -= math.pi
    return y


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ⊕ b`` for (..., 3) poses (x, y, yaw): b expressed in a's frame → a's parent frame."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    # the columns written into one array (np.stack's Python layer costs more than the
    # arithmetic for the few poses most calls carry)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = wrap(a[..., 2] + b[..., 2])
    return out


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a⁻¹ ⊕ b`` for (..., 3) poses: b expressed in a's frame."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], axis=-1)


@dataclass(frozen=True)
class MotionNoise:
    """Std. dev. of the proposal noise as a function of the increment.

    σ_xy = trans_per_m·|d| + trans_per_rad·|dyaw| + floor_xy_m (per axis, [m]);
    σ_yaw = rot_per_rad·|dyaw| + rot_per_m·|d| + floor_yaw_rad ([rad]). Built from the
    ``noise_*`` keys of the ``[estimation.mcl]`` section (:meth:`from_config`), which hold
    the defaults.
    """

    trans_per_m: float
    trans_per_rad: float
    rot_per_rad: float
    rot_per_m: float
    floor_xy_m: float
    floor_yaw_rad: float

    @classmethod
    def from_config(cls, cfg: MclConfig) -> MotionNoise:
        """The ``noise_<field>`` values of the config section."""
        return cls(**{f.name: getattr(cfg, "noise_" + f.name) for f in fields(cls)})

    def sigmas(self, delta: np.ndarray) -> tuple[float, float]:
        """(σ_xy [m], σ_yaw [rad]) for increment ``delta`` (3,)."""
        d = math.hypot(float(delta[0]), float(delta[1]))
        a = abs(float(delta[2]))
        return (self.trans_per_m * d + self.trans_per_rad * a + self.floor_xy_m,
                self.rot_per_rad * a + self.rot_per_m * d + self.floor_yaw_rad)


def sample_motion(poses: np.ndarray, delta: np.ndarray, noise: MotionNoise,
                  rng: np.random.Generator, cov: np.ndarray | None = None) -> np.ndarray:
    """Eq. 4: draw x_t ~ p(x_t | x_{t−1}, Δ) for every particle.

    Args:
        poses: (P, 3) particle poses (map frame).
        delta: (3,) increment (dx_m, dy_m, dyaw_rad) in the previous level frame.
        cov: optional (3, 3) covariance of ``delta`` (scan matcher), added to the model's.

    Returns:
        (P, 3) new poses (a new array).
    """
    p = poses.shape[0]
    sxy, syaw = noise.sigmas(delta)
    z = rng.standard_normal((3, p))
    # the increments are made in place in z's rows (dx, dy, dyaw): the same products and
    # sums in the same order as written out, without a temporary per term
    if cov is None:
        # the model's covariance is diagonal: its Cholesky factor is the diagonal of square
        # roots (what LAPACK returns for it, bit for bit: the off-diagonal terms are 0), and
        # the zero terms of L·z add nothing (x + 0·z = x), so they are skipped
        d = 1e-12
        for i, sd in enumerate((sxy, sxy, syaw)):
            z[i] *= math.sqrt(sd * sd + d)
            z[i] += delta[i]
    else:
        full = np.diag([sxy * sxy, sxy * sxy, syaw * syaw]) + np.asarray(cov, dtype=np.float64)
        lo = np.linalg.cholesky(full + np.eye(3) * 1e-12)
        # delta + L·z per particle, written out (L is lower-triangular 3 × 3): no BLAS
        # call, whose threads only get in the way for a 3-column product; row i is
        # ((delta_i + L_i0·z_0) + L_i1·z_1) + …, the last row first (it reads the others)
        term = np.empty(p)
        for i in (2, 1, 0):
            acc = np.multiply(z[0], lo[i, 0], out=term if i else None)
            acc += delta[i]
            for j in range(1, i + 1):
                acc += np.multiply(z[j], lo[i, j], out=z[j] if j == i else None)
            z[i] = acc
    dx, dy, dyaw = z
    yaw = poses[:, 2]
    # cos and sin in float32 (numpy vectorises them, ten times faster than float64's): their
    # error, ~1e-7, moves a 1 m increment by 0.1 µm
    y32 = yaw.astype(np.float32)
    c, s = np.cos(y32), np.sin(y32)
    out = np.empty_like(poses, dtype=np.float64)
    tmp = np.empty(p)
    # x + c·dx − s·dy and y + s·dx + c·dy (c, s promoted to float64 in the products, as
    # c * dx would), into the output's columns
    ox, oy = out[:, 0], out[:, 1]
    np.multiply(c, dx, out=ox)
    ox += poses[:, 0]
    ox -= np.multiply(s, dy, out=tmp)
    np.multiply(s, dx, out=oy)
    oy += poses[:, 1]
    oy += np.multiply(c, dy, out=tmp)
    dyaw += yaw
    out[:, 2] = wrap(dyaw)
    return out


def fuse_increments(d1: np.ndarray, c1: np.ndarray, d2: np.ndarray, c2: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Information-weighted fusion of two estimates of one increment (scan matcher ⊕ IMU).

    The IMU estimate is ``v·dt`` from the integrated velocities, rotated into the previous
    level frame by the caller; a degenerate match (long corridor) has a huge variance along
    the corridor, so there the IMU's increment dominates.

    Args:
        d1, d2: (3,) increments; c1, c2: (3, 3) covariances (positive definite).

    Returns:
        (fused increment (3,), fused covariance (3, 3)).

    Raises:
        numpy.linalg.LinAlgError: a singular covariance.
    """
    i1, i2 = np.linalg.inv(c1), np.linalg.inv(c2)
    cov = np.linalg.inv(i1 + i2)
    d2a = np.array(d2, dtype=np.float64)
    d2a[2] = float(d1[2]) + float(wrap(d2a[2] - float(d1[2])))  # same branch as d1's yaw
    fused = cov @ (i1 @ np.asarray(d1, dtype=np.float64) + i2 @ d2a)
    return fused, cov
