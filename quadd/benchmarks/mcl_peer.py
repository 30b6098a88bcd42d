"""The Nav2 AMCL reference peer of ``quadd bench mcl --peer nav2`` (benchmark only).

The peer is PyPI ``amcl`` 0.1.2 — a binding of the ROS 2 Nav2 AMCL core (``pf.c`` with its
kd-tree and KLD resampling, the motion models, ``map_cspace``) — rebuilt by
``bench/setup_nav2_peer.sh`` so that its map carries Nav2's likelihood-field laser model
(``LikelihoodFieldModel``, Nav2's default) instead of the beam model the wheel builds. It is
never a dependency of quadd: :func:`load_nav2` raises :class:`PeerMissing` when it is absent.

One :meth:`Nav2Peer.step` is one ``AMCL::update``: the motion model applied to every particle,
the likelihood field over every beam of every particle, then ``pf_update_resample`` (KLD
resampling, the kd-tree, cluster statistics) — the same predict, weight, resample as a quadd
step, on the same map, the same beams and the same particle count.
"""

from __future__ import annotations

import importlib
import math
from types import ModuleType
from typing import Any

import numpy as np

from quadd.gridmap import GridMap

#: Nav2's defaults where quadd has no counterpart (nav2_params.yaml): the omni model's
#: alpha1..5, recovery off (alpha_slow = alpha_fast = 0: no random injection, as in the
#: quadd step timed beside it).
NAV2_ALPHA = 0.2
SETUP_HINT = "bash bench/setup_nav2_peer.sh"


class PeerMissing(RuntimeError):
    """The Nav2 peer is not installed (or was built with the beam model)."""


def load_nav2() -> ModuleType:
    """The peer's module ``amcl``.

    Raises:
        PeerMissing: not installed; the message says how to build it.
    """
    try:  # a benchmark-only extra (untyped extension module), built by bench/
        return importlib.import_module("amcl")
    except ImportError as exc:
        raise PeerMissing(f"the Nav2 peer (PyPI amcl, patched) is not installed: run "
                          f"{SETUP_HINT}") from exc


class Nav2Peer:
    """Nav2 AMCL on ``grid`` with ``particles`` particles (KLD bounds min = max, as the quadd
    filter is held in the benchmark), fed the level-frame beam endpoints ``points`` (N, 2) [m]
    as (range, bearing) pairs, with ``max_beams`` = N so every one of them is weighed.

    Args:
        grid: the map (row 0 at the bottom, as ROS's OccupancyGrid).
        particles: particle count.
        points: the beams quadd weighs (its ``select_beams`` output).
        range_max_m: the scan's maximum range [m] (longer readings are ignored by the model).
        sigma_hit_m, z_hit, z_rand: the likelihood field's parameters (quadd's).
        spread: (3,) std. dev. of the initial Gaussian (x_m, y_m, yaw_rad) about the map's
            centre.
    """

    def __init__(self, grid: GridMap, particles: int, points: np.ndarray, range_max_m: float,
                 *, sigma_hit_m: float, z_hit: float, z_rand: float,
                 spread: tuple[float, float, float]) -> None:
        amcl = load_nav2()
        n = points.shape[0]
        if n < 2:
            raise ValueError("the Nav2 likelihood field needs at least 2 beams")
        self._amcl = amcl
        motion = amcl.MotionParameters(NAV2_ALPHA, NAV2_ALPHA, NAV2_ALPHA, NAV2_ALPHA,
                                       NAV2_ALPHA)
        laser = amcl.LaserParameters(z_hit, 0.0, 0.0, z_rand, sigma_hit_m, 0.1, 0.05, n)
        self.pf: Any = amcl.AMCL(particles, particles, 0.0, 0.0, motion, laser, "omni")
        h, w = grid.shape
        og = amcl.OccupancyGrid(w, h, grid.resolution_m, grid.origin[0], grid.origin[1])
        og.data = grid.occupancy.ravel().astype(np.int8).tolist()
        self.pf.set_map(og)
        self.pf.set_laser_pose(amcl.Vector3D(0.0, 0.0, 0.0))
        cx = grid.origin[0] + 0.5 * w * grid.resolution_m
        cy = grid.origin[1] + 0.5 * h * grid.resolution_m
        cov = amcl.create_diagonal_covariance(spread[0] ** 2, spread[1] ** 2, spread[2] ** 2)
        self.pf.set_initial_pose(amcl.Vector3D(cx, cy, 0.0), cov)
        ranges = np.hypot(points[:, 0], points[:, 1])
        bearings = np.arctan2(points[:, 1], points[:, 0])
        self.scan = amcl.create_laser_scan_from_list(
            np.column_stack([ranges, bearings]).tolist(), range_max_m)
        self.odom = np.zeros(3)

    def step(self, delta: np.ndarray) -> None:
        """One AMCL update after the odometry moved by ``delta`` (dx_m, dy_m, dyaw_rad) in
        the vehicle's frame."""
        x, y, yaw = self.odom
        c, s = math.cos(yaw), math.sin(yaw)
        self.odom = np.array([x + c * delta[0] - s * delta[1], y + s * delta[0] + c * delta[1],
                              math.remainder(yaw + delta[2], 2 * math.pi)])
        self.pf.update(self.scan, self._amcl.Vector3D(*(float(v) for v in self.odom)))
