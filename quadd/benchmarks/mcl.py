"""``quadd bench mcl`` — time one MCL step (predict, weight, resample) and the weighting alone.

Map: the bundled Yujin office map (made by a real robot). Scan: a real Hokuyo URG-04LX scan
from the BreezySLAM data set when ``$QUADD_DATA`` (default ``../shared/data``) has it, else one
ray-cast in the map (the output says which); the weighting cost depends on the particle and
beam counts, not on where the scan was taken. The filter is held at exactly N particles
(min = max = N) and resampled every step; augmented-MCL injection is off (it runs only
when the filter is lost, and costs a scan-guided draw of the injected particles). The step
includes the rival search as it runs (every update scores a pool slice, re-scores the
carried rivals and the places the particles hold, climbs the best and those whose turn it
is, and checks the new ones' history): the scan is not of this map, so the filter never
converges and its rival list stays long — a worst case for the step.
``no_rivals_step_ms_median`` is the same step with the rival search off
(``estimation.mcl.rivals = false``): predict, weight, resample only, the step of the paper and
of Nav2 AMCL.

``--peer nav2`` times quadd's step beside the Nav2 AMCL core (:mod:`.mcl_peer`, built by
``bench/setup_nav2_peer.sh``) in one process, in two scenarios (tracking a flight, and this
worst case), alternating runs of 100 steps each ``--runs`` times; it prints both medians,
p95s and means and the ratios.

``weight_ms_median`` is what the filter does per update for its particles: the scan's beam
table built, then every particle weighed through it; ``exact_weight_ms_median`` is the
un-binned kernel (:meth:`LikelihoodField.log_likelihood`). The baseline, timed in the same
run, is the straightforward numpy weighting (float64 broadcasting, float table, bounds
clipped per point); every ratio below is against it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
from dataclasses import replace
from pathlib import Path

import numpy as np

from quadd.benchmarks.mcl_peer import PeerMissing, run_peer
from quadd.benchmarks.timing import median_ms, p95_ms, time_calls
from quadd.cli._args import particle_count, positive_int
from quadd.config.estimation import MclConfig
from quadd.estimation.mcl import raycast
from quadd.estimation.mcl.filter import ParticleFilter
from quadd.estimation.mcl.likelihood import LikelihoodField
from quadd.estimation.mcl.onboard import field_for
from quadd.estimation.mcl.params import FilterParams
from quadd.gridmap import load_map

#: Timed repetitions per measurement (medians are reported).
REPEAT = 200
URG_MAX_RANGE_M = 5.6


def _real_scan() -> tuple[np.ndarray, str] | None:
    data = Path(os.environ.get("QUADD_DATA", Path(__file__).resolve().parents[2].parent
                               / "shared" / "data"))
    path = data / "breezyslam-urg04lx" / "exp1.dat"
    if not path.exists():
        return None
    from quadd.datasets.carmen import read_breezyslam  # only when the data is there

    scan = next(s for i, s in enumerate(read_breezyslam(path)) if i == 100)
    pts = raycast.endpoints(scan.ranges_m, scan.angles_rad, URG_MAX_RANGE_M)
    return pts, f"{path.name} scan 100"


def baseline_log_likelihood(field: LikelihoodField, poses: np.ndarray,
                            points: np.ndarray) -> np.ndarray:
    """The straightforward vectorised weighting (reference for the ratio)."""
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    x = poses[:, 0:1] + c * points[:, 0] - s * points[:, 1]
    y = poses[:, 1:2] + s * points[:, 0] + c * points[:, 1]
    cr = field.grid.world_to_cell(np.stack([x, y], -1)) + field.pad
    hp, wp = field.log_p.shape
    iu = np.clip(np.floor(cr[..., 0]).astype(np.int64), 0, wp - 1)
    iv = np.clip(np.floor(cr[..., 1]).astype(np.int64), 0, hp - 1)
    out: np.ndarray = field.log_p[iv, iu].astype(np.float64).sum(axis=1)
    return out


#: The odometry increment of every timed step (dx_m, dy_m, dyaw_rad).
DELTA = np.array([0.1, 0.0, math.radians(2.0)])


def _bench_filter(particles: int, beams: int, *, rivals: bool = True,
                  field: LikelihoodField | None = None) -> tuple[ParticleFilter, MclConfig]:
    """A filter held at ``particles`` on the bundled map, globally initialised (seed 0);
    ``field`` reuses another bench filter's likelihood field (it does not depend on
    ``rivals``)."""
    # recovery off: the scan is not of this map, and a real step injects only when lost
    cfg = replace(MclConfig(), max_particles=particles, min_particles=particles, beams=beams,
                  max_beam_range_m=URG_MAX_RANGE_M, recovery_max_fraction=0.0, rivals=rivals)
    pf = ParticleFilter(field if field is not None else field_for(cfg, load_map()),
                        FilterParams.from_config(cfg), np.random.default_rng(0))
    pf.init_global(particles)
    return pf, cfg


def _scan(pf: ParticleFilter) -> tuple[np.ndarray, str]:
    """The real URG-04LX scan when the data is there, else one ray-cast in the map."""
    real = _real_scan()
    if real is not None:
        return real
    angles = np.linspace(-2.0944, 2.0944, 682)
    pose = tuple(pf.poses[0])
    pts = raycast.endpoints(raycast.cast(pf.field.grid, pose, angles, URG_MAX_RANGE_M),
                            angles, URG_MAX_RANGE_M - 0.05)
    return pts, "ray-cast in the map (real scan not found)"


def _step(f: ParticleFilter, pts: np.ndarray) -> None:
    """One full step: predict, weight, resample (and the rival search unless it is off)."""
    f.predict(DELTA)
    f.update(pts, resample=False)
    f.resample()


def run(particles: int, beams: int) -> dict[str, object]:
    """The measurements as one dict (medians over :data:`REPEAT` calls)."""
    pf, _ = _bench_filter(particles, beams)
    bare, _ = _bench_filter(particles, beams, rivals=False, field=pf.field)
    field = pf.field
    pts, scan_name = _scan(pf)
    sel = pf.select_beams(pts)
    step_s = time_calls(lambda: _step(pf, pts), REPEAT)
    bare_s = time_calls(lambda: _step(bare, pts), REPEAT)
    weight_s = time_calls(lambda: field.scan_table(sel).log_likelihood(pf.poses), REPEAT)
    exact_s = time_calls(lambda: field.log_likelihood(pf.poses, sel), REPEAT)
    base_s = time_calls(lambda: baseline_log_likelihood(field, pf.poses, sel), REPEAT // 4)
    est_s = time_calls(pf.estimate, REPEAT // 4)
    base = median_ms(base_s)
    return {
        "particles": particles, "beams": int(sel.shape[0]), "scan": scan_name,
        "step_ms_median": round(median_ms(step_s), 3), "step_ms_p95": round(p95_ms(step_s), 3),
        "step_ms_mean": round(statistics.fmean(step_s) * 1e3, 3),
        "no_rivals_step_ms_median": round(median_ms(bare_s), 3),
        "no_rivals_step_ms_p95": round(p95_ms(bare_s), 3),
        "weight_ms_median": round(median_ms(weight_s), 3),
        "exact_weight_ms_median": round(median_ms(exact_s), 3),
        "baseline_weight_ms_median": round(base, 3),
        "weight_speedup_vs_baseline": round(base / median_ms(weight_s), 2),
        "step_over_baseline_weight": round(median_ms(step_s) / base, 3),
        "estimate_ms_median": round(median_ms(est_s), 3),
        "final_particles": pf.n,
    }


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("mcl", help="one MCL step (predict, weight, resample) and the weighting")
    p.add_argument("--particles", type=particle_count, default=5000, help="particles (5000)")
    p.add_argument("--beams", type=positive_int, default=60, help="beams per likelihood (60)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--peer", choices=["nav2"], default=None,
                   help="time the Nav2 AMCL core beside quadd's step, alternating (needs "
                   "bash bench/setup_nav2_peer.sh)")
    p.add_argument("--runs", type=positive_int, default=5, help="alternating runs with --peer (5)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if args.particles < 10 or args.beams < 1:
        print("quadd bench mcl: --particles ≥ 10 and --beams ≥ 1")
        return 2
    if args.peer:
        if args.runs < 1:
            print("quadd bench mcl: --runs ≥ 1")
            return 2
        try:
            pf, _ = _bench_filter(10, args.beams)
            res = run_peer(args.particles, args.beams, args.runs, _scan(pf)[0])
        except PeerMissing as exc:
            print(f"quadd bench mcl: {exc}")
            return 2
    else:
        res = run(args.particles, args.beams)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:28s} {v}")
    return 0
