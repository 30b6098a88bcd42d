"""MCL behaviour: the Yujin corridor's look-alike rooms, exact look-alikes, kidnap, no reuse."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from quadd.config.estimation import MclConfig
from quadd.estimation.mcl.onboard import OnboardLocalizer, field_for
from quadd.gridmap import FREE, OCCUPIED, GridMap, load_map
from tests.test_mcl_synthetic import LAB_FLIGHT, SCAN_PERIOD_S, Flight, path, pose_error

#: Along the Yujin corridor past the row of near-identical side rooms (x 15…28 m).
CORRIDOR = [(16.0, 3.8), (28.0, 3.8)]


def std_xy(msg) -> float:
    return math.sqrt(max(np.linalg.eigvalsh(msg.covariance[:2, :2])))


@pytest.fixture(scope="module")
def yujin():
    grid = load_map()
    return grid, field_for(MclConfig(), grid)


#: "The covariance says so": an error above this [m] must come with σ_xy at least this large
#: and ``converged`` False.
HONEST_ERROR_M = 0.5


def honest(truth, msg) -> bool:
    """Error ≤ 0.5 m, or the message says it is unsure (not converged, σ_xy ≥ 0.5 m)."""
    d, _ = pose_error(truth, msg)
    return d <= HONEST_ERROR_M or (not msg.converged and std_xy(msg) >= HONEST_ERROR_M)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_corridor_never_confident_and_wrong(yujin, seed):
    grid, field = yujin
    poses = path(CORRIDOR)[:120]  # the first 6 m: the look-alike doors
    loc = OnboardLocalizer(replace(MclConfig(), seed=seed), grid, field=field)
    n = 0
    for _, truth, msg in Flight(grid, poses, seed=seed + 10).run(loc):
        if msg is not None:
            n += 1
            assert honest(truth, msg), (pose_error(truth, msg), std_xy(msg), msg.converged)
    assert n > 100
    # a corridor constrains the along-track position least: 0.2 m there
    assert msg.converged and pose_error(truth, msg)[0] < 0.2


def twin_rooms_map() -> GridMap:
    """A 40 × 8 m hall with two identical 8 × 6 m rooms (x 10…18 and 22…30, doors to the hall
    in the north wall) and one pillar at x ≈ 34 m. Within the laser's 5.6 m the rooms and
    the hall in front of their doors look the same; the pillar is seen only east of room B."""
    res = 0.05
    h, w = int(8 / res), int(40 / res)
    occ = np.full((h, w), FREE, dtype=np.int8)
    occ[[0, -1], :] = OCCUPIED
    occ[:, [0, -1]] = OCCUPIED
    room = np.full((int(6 / res), int(8 / res)), FREE, dtype=np.int8)
    room[[0, -1], :] = OCCUPIED
    room[:, [0, -1]] = OCCUPIED
    room[-1, 70:90] = FREE  # the door (x0 + 3.5 … 4.5 m), on the north side
    room[30:40, 20:25] = OCCUPIED  # the same cupboard in each room
    for x0 in (int(10 / res), int(22 / res)):
        occ[int(0.5 / res):int(0.5 / res) + room.shape[0], x0:x0 + room.shape[1]] = room
    occ[int(7.0 / res):int(7.4 / res), int(34.0 / res):int(34.4 / res)] = OCCUPIED  # pillar
    return GridMap(occ, res, (0.0, 0.0, 0.0), "twin-rooms")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_twin_rooms_keep_both_hypotheses_until_the_view_tells(seed):
    grid = twin_rooms_map()
    loc = OnboardLocalizer(replace(MclConfig(), seed=seed), grid)
    # in room B, out of its door, then east along the hall until the pillar is in view
    poses = path([(24.5, 2.0), (26.0, 2.0), (26.0, 4.5), (26.0, 7.2), (32.0, 7.2)])
    in_room = poses[:, 1] < 6.0
    ambiguous = []
    for k, truth, msg in Flight(grid, poses, seed=seed).run(loc):
        if msg is None:
            continue
        assert honest(truth, msg), (k, pose_error(truth, msg), std_xy(msg), msg.converged)
        if in_room[k]:
            ambiguous.append(loc.estimate.best_weight < 0.9 and not msg.converged)
    # inside the room the two hypotheses are both held most of the time …
    assert np.mean(ambiguous) > 0.5
    # … and once the pillar is in view they are told apart
    assert msg.converged and pose_error(truth, msg)[0] < 0.1


def test_kidnap_is_recovered(yujin):
    """Converged in the corridor, the vehicle is carried into the west lab (its odometry sees
    nothing) and flies on. Augmented MCL must find it again; over four seeds at least half
    recover (the measured times are printed: the README's figure)."""
    grid, field = yujin
    first = path([(9.0, 3.8), (14.0, 3.8)])
    second = path(LAB_FLIGHT)
    poses = np.concatenate([first, second])
    kidnap = len(first)
    times = []
    for seed in range(4):
        flight = Flight(grid, poses, seed=seed)
        flight.carried.add(kidnap)
        loc = OnboardLocalizer(replace(MclConfig(), seed=seed), grid, field=field)
        recovered = None
        for k, truth, msg in flight.run(loc):
            if k >= kidnap and msg.converged and pose_error(truth, msg)[0] < 0.1:
                recovered = k
                break
        times.append(None if recovered is None else (recovered - kidnap) * SCAN_PERIOD_S)
    print("kidnap recovery [s] per seed:", times, f"(flight after the kidnap "
          f"{len(second) * SCAN_PERIOD_S:.1f} s)")
    assert sum(t is not None for t in times) >= 2


def test_scan_used_for_odometry_is_not_weighed_with_it(yujin):
    """The motion into the update of scan k holds no information from scan k: corrupting the
    odometry pose of scan k leaves the particles after that update bit-identical, while
    corrupting the one of scan k−1 changes them."""
    grid, field = yujin
    cfg = replace(MclConfig(), seed=1, max_particles=600, min_particles=100)
    poses = path([(1.0, -1.5), (4.5, -1.5)])[:30]

    def run(stop: int, corrupt: int | None = None):
        """Particles after scan ``stop``, and the scans that caused an update."""
        flight = Flight(grid, poses, seed=3)
        loc = OnboardLocalizer(cfg, grid, field=field)
        updated_at = []
        for k in range(stop + 1):
            odom, planar = flight.messages(k)
            if k == corrupt:
                odom = replace(odom, x_m=odom.x_m + 0.7, yaw_rad=odom.yaw_rad + 0.3)
            before = loc.updates
            loc.update(odom, planar)
            if loc.updates > before:
                updated_at.append(k)
        return loc.filter.poses.copy(), updated_at

    _, ks = run(len(poses) - 1)
    k = next(k for k in ks if k > 10)  # scan k is weighed
    ref, _ = run(k)
    np.testing.assert_array_equal(ref, run(k, corrupt=k)[0])
    assert not np.array_equal(ref, run(k, corrupt=k - 1)[0])
