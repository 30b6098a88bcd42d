"""The ground view's state (pure) and its map payload."""

from __future__ import annotations

import base64

import numpy as np

from quadd.gridmap import load_map
from quadd.ground.view import ViewState, map_payload
from quadd.msg.sim import SimTruth
from quadd.msg.state import Height, Particles, Pose


def test_map_payload_codes_cells():
    grid = load_map()
    p = map_payload(grid)
    cells = np.frombuffer(base64.b64decode(p["cells_b64"]), dtype=np.uint8)
    assert cells.size == grid.shape[0] * grid.shape[1]
    assert (cells == 2).sum() == (grid.occupancy == 100).sum()
    assert (cells == 0).sum() == (grid.occupancy == 0).sum()
    assert p["origin"] == list(grid.origin)


def test_snapshot_has_estimate_particles_truth_traces():
    v = ViewState()
    rng = np.random.default_rng(0)
    poses = np.c_[rng.normal(1.0, 0.5, 3000), rng.normal(2.0, 0.5, 3000), np.zeros(3000)]
    v.on_message("mcl.particles", Particles(stamp=1.0, seq=0, poses=poses.astype(np.float32),
                                            weights=np.full(3000, 1 / 3000, np.float32)))
    v.on_message("state.pose", Pose(stamp=1.0, seq=0, x_m=1.0, y_m=2.0, yaw_rad=0.1,
                                    covariance=np.diag([0.25, 0.25, 0.01]), converged=False,
                                    n_particles=3000))
    v.on_message("sim.truth", SimTruth(stamp=1.0, seq=0, x_m=1.1, y_m=2.1, z_m=0.6,
                                       roll_rad=0, pitch_rad=0, yaw_rad=0.0))
    for i in range(10):
        v.on_message("state.height", Height(stamp=i * 0.1, seq=i, z_m=0.6, vz_mps=0.0,
                                            variance_m2=1e-4))
    s = v.snapshot()
    assert s["estimate"]["x"] == 1.0 and not s["estimate"]["converged"]
    assert abs(s["estimate"]["sigma_xy_m"] - np.sqrt(0.5)) < 1e-9
    assert len(s["particles"]) <= 1500
    # median distance from the median of a 2-D normal with σ 0.5: 0.5·sqrt(2 ln 2) ≈ 0.59
    assert 0.5 < s["spread_m"] < 0.7
    assert s["truth"]["x"] == 1.1
    # traces are in seconds before the newest stamp seen (the truth at t = 1.0)
    assert len(s["height"]) == 10 and s["height"][-1][0] == -0.1
