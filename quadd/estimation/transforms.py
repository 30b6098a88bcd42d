"""Small SE(3) / SE(2) helpers (rotation matrices from Euler angles, pose composition)."""

from __future__ import annotations

import math

import numpy as np


def rot_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation R = Rz(yaw) · Ry(pitch) · Rx(roll) (Z-Y-X Euler, the IMU's convention)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def quaternion_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float
                   ) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation Rz(yaw) · Ry(pitch) · Rx(roll) [rad], like :func:`rot_zyx`."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def yaw_of_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    """The yaw [rad] (rotation about z, Z-Y-X Euler) of a unit quaternion."""
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def se3_from_xyzrpy(pose: tuple[float, float, float, float, float, float]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) of a transform given as (x, y, z, roll, pitch, yaw) [m, rad]."""
    x, y, z, roll, pitch, yaw = pose
    return rot_zyx(roll, pitch, yaw), np.array([x, y, z], dtype=np.float64)


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [−π, π) [rad]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def se2_compose(a: tuple[float, float, float], b: tuple[float, float, float]
                ) -> tuple[float, float, float]:
    """a ⊕ b: pose ``b`` (given in frame ``a``) expressed in ``a``'s parent frame."""
    ax, ay, at = a
    c, s = math.cos(at), math.sin(at)
    return (ax + c * b[0] - s * b[1], ay + s * b[0] + c * b[1], wrap_angle(at + b[2]))


def se2_between(a: tuple[float, float, float], b: tuple[float, float, float]
                ) -> tuple[float, float, float]:
    """a⁻¹ ⊕ b: pose ``b`` expressed in frame ``a`` (both given in the same parent frame)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    c, s = math.cos(a[2]), math.sin(a[2])
    return (c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[2] - a[2]))
