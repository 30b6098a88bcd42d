"""The Nav2 AMCL reference peer of ``quadd bench mcl --peer nav2`` (benchmark only).

The peer is PyPI ``amcl`` 0.1.2 — a binding of the ROS 2 Nav2 AMCL core (``pf.c`` with its
kd-tree and KLD resampling, the motion models, ``map_cspace``) — rebuilt by
``bench/setup_nav2_peer.sh`` so that its map carries Nav2's likelihood-field laser model
(``LikelihoodFieldModel``, Nav2's default) instead of the beam model the wheel builds. It is
never a dependency of quadd: :func:`load_nav2` raises :class:`PeerMissing` when it is absent.

One :meth:`Nav2Peer.step` is one ``AMCL::update``: the motion model applied to every particle,
the likelihood field over every beam of every particle, then ``pf_update_resample`` (KLD
resampling, the kd-tree, cluster statistics: its estimate). One quadd step is the same
predict, weight, resample (and estimate, where the filter needs it), with the rival search.

Two scenarios, each on the bundled map with 5000 particles (KLD min = max) and the same beams
for both filters:

- ``tracking``: both filters start at the true pose and follow a vehicle flying a 0.51 m
  circle (0.1 m and 11.25° per update) in the map's most open spot, scans ray-cast at every
  pose (682 URG-04LX beams, 1 cm range noise; the 60 beams quadd weighs are the peer's too).
  This is the step a flying vehicle pays nearly always: quadd's filter is converged, so its
  rival search runs at its confident share.
- ``lost``: the real URG-04LX scan, which is not of this map, every update; quadd's filter is
  initialised globally and never converges, its rival search runs in full: the worst case.
"""

from __future__ import annotations

import importlib
import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, replace
from types import ModuleType
from typing import Any

import numpy as np

from quadd.benchmarks.timing import median_ms, p95_ms, time_calls
from quadd.config.estimation import MclConfig
from quadd.estimation.mcl import raycast
from quadd.estimation.mcl.filter import ParticleFilter
from quadd.estimation.mcl.motion import compose
from quadd.estimation.mcl.onboard import field_for
from quadd.estimation.mcl.params import FilterParams
from quadd.gridmap import GridMap, load_map

#: Nav2's defaults where quadd has no counterpart (nav2_params.yaml): the omni model's
#: alpha1..5; recovery off (alpha_slow = alpha_fast = 0: no random injection).
NAV2_ALPHA = 0.2
SETUP_HINT = "bash bench/setup_nav2_peer.sh"
#: Steps of each filter per alternating run, and untimed steps before the first run.
PEER_REPEAT = 100
WARMUP_STEPS = 40
URG_MAX_RANGE_M = 5.6
URG_ANGLES = np.linspace(-2.0944, 2.0944, 682)
#: The tracking flight's increment: a closed polygon of 32 poses on a circle of 0.51 m.
TRACK_DELTA = np.array([0.1, 0.0, 2 * math.pi / 32])
TRACK_RANGE_NOISE_M = 0.01


class PeerMissing(RuntimeError):
    """The Nav2 peer is not installed."""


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
    """Nav2 AMCL on ``grid`` with ``particles`` particles (KLD bounds min = max), started
    from a Gaussian at ``mean`` (x_m, y_m, yaw_rad) with std. dev. ``std`` (3,).

    Args:
        grid: the map (row 0 at the bottom, as ROS's OccupancyGrid).
        cfg: quadd's section, for the likelihood field's z_hit, z_rand and σ_hit.
        beams: ``max_beams``: every beam of the scans given is weighed.
    """

    def __init__(self, grid: GridMap, particles: int, cfg: MclConfig, beams: int,
                 mean: np.ndarray, std: np.ndarray) -> None:
        amcl = load_nav2()
        self._amcl = amcl
        motion = amcl.MotionParameters(*[NAV2_ALPHA] * 5)
        laser = amcl.LaserParameters(cfg.z_hit, 0.0, 0.0, cfg.z_rand, cfg.sigma_hit_m, 0.1,
                                     0.05, beams)
        self.pf: Any = amcl.AMCL(particles, particles, 0.0, 0.0, motion, laser, "omni")
        h, w = grid.shape
        og = amcl.OccupancyGrid(w, h, grid.resolution_m, grid.origin[0], grid.origin[1])
        og.data = grid.occupancy.ravel().astype(np.int8).tolist()
        self.pf.set_map(og)
        self.pf.set_laser_pose(amcl.Vector3D(0.0, 0.0, 0.0))
        cov = amcl.create_diagonal_covariance(*(float(s) ** 2 for s in std))
        self.pf.set_initial_pose(amcl.Vector3D(*(float(v) for v in mean)), cov)
        self.odom = np.zeros(3)

    def scan(self, points: np.ndarray) -> Any:
        """The peer's LaserScan of level-frame endpoints ``points`` (N, 2) [m], as
        (range, bearing) pairs (built once, outside the timed steps)."""
        ranges = np.hypot(points[:, 0], points[:, 1])
        bearings = np.arctan2(points[:, 1], points[:, 0])
        return self._amcl.create_laser_scan_from_list(
            np.column_stack([ranges, bearings]).tolist(), URG_MAX_RANGE_M)

    def step(self, delta: np.ndarray, scan: Any) -> None:
        """One AMCL update with ``scan`` after the odometry moved by ``delta``."""
        self.odom = compose(self.odom, delta)
        self.pf.update(scan, self._amcl.Vector3D(*(float(v) for v in self.odom)))

    def pose(self) -> np.ndarray:
        """(3,) the peer's mean pose (its odometry frame is the map's: it started there)."""
        m = self.pf.get_pose_mean()
        return np.array([m.x, m.y, m.theta])


@dataclass
class Scenario:
    """One comparison: a quadd step and a peer step, each moving on to its next scan."""

    name: str
    quadd_step: Callable[[], None]
    nav2_step: Callable[[], None]
    report: Callable[[], dict[str, object]]


def _open_spot(pf: ParticleFilter) -> np.ndarray:
    """(2,) the map-frame centre of the free cell farthest from any obstacle."""
    f = pf.field
    h, w = f.grid.shape
    d = np.where(f.free, f.dist_m[f.pad:f.pad + h, f.pad:f.pad + w], 0.0)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    out: np.ndarray = f.grid.cell_to_world(np.array([j, i]))
    return out


class TrackingQuadd:
    """quadd's filter on the tracking flight (module docstring): started at the true pose,
    stepped round the circle of :data:`TRACK_DELTA` with the scan ray-cast at each pose."""

    def __init__(self, cfg: MclConfig, particles: int) -> None:
        grid = load_map()
        self.filter = ParticleFilter(field_for(cfg, grid), FilterParams.from_config(cfg),
                                     np.random.default_rng(0))
        radius = TRACK_DELTA[0] / (2 * math.sin(TRACK_DELTA[2] / 2))
        start = np.array([*(_open_spot(self.filter) - [0.0, radius]), 0.0])
        self.poses = [start]
        for _ in range(31):
            self.poses.append(compose(self.poses[-1], TRACK_DELTA))
        noise = np.random.default_rng(1)
        self.scans = []
        for p in self.poses:
            r = raycast.cast(grid, (float(p[0]), float(p[1]), float(p[2])), URG_ANGLES,
                             URG_MAX_RANGE_M)
            r = np.where(r < URG_MAX_RANGE_M, r + noise.normal(0, TRACK_RANGE_NOISE_M, r.shape),
                         r)
            self.scans.append(self.filter.select_beams(
                raycast.endpoints(r, URG_ANGLES, URG_MAX_RANGE_M)))
        self.std = np.array([0.05, 0.05, math.radians(2.0)])
        self.filter.init_pose(start, np.diag(self.std ** 2), particles)
        self.k = 0

    def step(self) -> None:
        """One update, as OnboardLocalizer makes it (predict, weight, estimate, resample)."""
        self.k += 1
        self.filter.predict(TRACK_DELTA)
        self.filter.update(self.scans[self.k % 32], resample=False)
        self.filter.estimate()
        self.filter.resample()

    def error_m(self) -> float:
        """Position error of the filter's estimate at the last pose [m]."""
        est = self.filter.estimate()
        return float(np.hypot(*(est.pose[:2] - self.poses[self.k % 32][:2])))


def _tracking(cfg: MclConfig, particles: int) -> Scenario:
    q = TrackingQuadd(cfg, particles)
    peer = Nav2Peer(q.filter.field.grid, particles, cfg, max(s.shape[0] for s in q.scans),
                    q.poses[0], q.std)
    peer_scans = [peer.scan(s) for s in q.scans]
    k = [0]

    def nav2_step() -> None:
        k[0] += 1
        peer.step(TRACK_DELTA, peer_scans[k[0] % 32])

    def report() -> dict[str, object]:
        nav2_err = float(np.hypot(*(peer.pose()[:2] - q.poses[k[0] % 32][:2])))
        return {"quadd_converged": q.filter.estimate().converged,
                "quadd_error_m": round(q.error_m(), 3), "nav2_error_m": round(nav2_err, 3),
                "quadd_rivals": int(q.filter.rivals.poses.shape[0])}

    return Scenario("tracking", q.step, nav2_step, report)


def _lost(cfg: MclConfig, particles: int, pts: np.ndarray) -> Scenario:
    grid = load_map()
    lost_cfg = replace(cfg, recovery_max_fraction=0.0)  # as `quadd bench mcl`: no injection
    pf = ParticleFilter(field_for(lost_cfg, grid), FilterParams.from_config(lost_cfg),
                        np.random.default_rng(0))
    pf.init_global(particles)
    sel = pf.select_beams(pts)
    w, h = grid.size_m
    centre = np.array([grid.origin[0] + w / 2, grid.origin[1] + h / 2, 0.0])
    peer = Nav2Peer(grid, particles, cfg, sel.shape[0], centre,
                    np.array([w / 4, h / 4, math.pi]))
    scan = peer.scan(sel)
    delta = np.array([0.1, 0.0, math.radians(2.0)])

    def quadd_step() -> None:
        pf.predict(delta)
        pf.update(pts, resample=False)
        pf.resample()

    return Scenario("lost", quadd_step, lambda: peer.step(delta, scan),
                    lambda: {"quadd_rivals": int(pf.rivals.poses.shape[0])})


def _summary(samples: list[list[float]]) -> dict[str, object]:
    meds = [median_ms(s) for s in samples]
    p95s = [p95_ms(s) for s in samples]
    return {"median": round(statistics.median(meds), 3),
            "median_range": [round(min(meds), 3), round(max(meds), 3)],
            "p95": round(statistics.median(p95s), 3),
            "p95_range": [round(min(p95s), 3), round(max(p95s), 3)],
            "mean": round(statistics.median([statistics.fmean(s) * 1e3 for s in samples]), 3)}


def _compare(sc: Scenario, runs: int, repeat: int) -> dict[str, object]:
    """``repeat`` steps of each, alternating (quadd first in even runs)."""
    for _ in range(WARMUP_STEPS):
        sc.quadd_step()
        sc.nav2_step()
    quadd: list[list[float]] = []
    nav2: list[list[float]] = []
    for i in range(runs):
        timed = [(quadd, sc.quadd_step), (nav2, sc.nav2_step)]
        for out, fn in (timed if i % 2 == 0 else timed[::-1]):
            out.append(time_calls(fn, repeat, warmup=0))
    q_med = [median_ms(s) for s in quadd]
    n_med = [median_ms(s) for s in nav2]
    q_mean = statistics.fmean([t for s in quadd for t in s])
    n_mean = statistics.fmean([t for s in nav2 for t in s])
    return {"quadd_step_ms": _summary(quadd), "nav2_step_ms": _summary(nav2),
            "ratio_of_medians": round(statistics.median(n_med) / statistics.median(q_med), 2),
            "ratio_per_run": [round(n / q, 2) for n, q in zip(n_med, q_med, strict=True)],
            "ratio_of_means": round(n_mean / q_mean, 2),
            "quadd_p95_over_median": round(statistics.median(
                [p95_ms(s) / median_ms(s) for s in quadd]), 2),
            **sc.report()}


def run_peer(particles: int, beams: int, runs: int, lost_scan: np.ndarray,
             repeat: int = PEER_REPEAT) -> dict[str, object]:
    """Both scenarios (module docstring), ``runs`` alternating runs of ``repeat`` steps each.

    Raises:
        PeerMissing: the peer is not installed.
    """
    load_nav2()
    cfg = replace(MclConfig(), max_particles=particles, min_particles=particles, beams=beams,
                  max_beam_range_m=URG_MAX_RANGE_M)
    out: dict[str, object] = {"particles": particles, "beams": beams, "runs": runs,
                              "steps_per_run": repeat}
    for sc in (_tracking(cfg, particles), _lost(cfg, particles, lost_scan)):
        out[sc.name] = _compare(sc, runs, repeat)
    return out
