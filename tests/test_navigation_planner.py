"""The grid planner: inflated free space, shortest smoothed paths, speed in narrow places,
blocked paths and unreachable goals."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from quadd.gridmap import FREE, OCCUPIED, UNKNOWN, GridMap, load_map
from quadd.navigation.planner import GridPlanner, PlanError

RES = 0.05


def _room() -> GridMap:
    """An 8 m × 4 m box split by a wall at x = 4 m with a 1.0 m door at y ∈ [1.5, 2.5]."""
    occ = np.full((80, 160), FREE, dtype=np.int8)
    occ[0, :] = occ[-1, :] = OCCUPIED
    occ[:, 0] = occ[:, -1] = OCCUPIED
    occ[:, 80] = OCCUPIED
    occ[30:50, 80] = FREE
    return GridMap(occupancy=occ, resolution_m=RES, origin=(0.0, 0.0, 0.0))


def _planner(grid: GridMap | None = None) -> GridPlanner:
    return GridPlanner(grid or _room(), inflation_m=0.3, preferred_clearance_m=0.8,
                       wall_cost=2.0, max_speed_mps=0.5, min_speed_mps=0.1)


def test_the_path_goes_through_the_door_with_its_clearance_and_slows_there():
    p = _planner()
    path = p.plan((1.0, 0.8), (7.0, 3.2))
    pts = path.corners_m
    assert tuple(pts[0]) == (1.0, 0.8) and tuple(pts[-1]) == (7.0, 3.2)
    # every segment keeps the inflation, and the crossing of x = 4 is inside the door
    for a, b in itertools.pairwise(pts):
        assert p.traversable_segment(a, b)
        if (a[0] - 4.0) * (b[0] - 4.0) < 0:
            y = a[1] + (b[1] - a[1]) * (4.0 - a[0]) / (b[0] - a[0])
            assert 1.5 + 0.3 - RES <= y <= 2.5 - 0.3 + RES  # within a cell of the border
    via_door = math.dist((1.0, 0.8), (4.0, 2.0)) + math.dist((4.0, 2.0), (7.0, 3.2))
    assert path.length_m < 1.1 * via_door
    assert len(pts) <= 6  # smoothed, not a cell staircase
    # the speed limit is lowest at the door (0.5 m from the jambs) and full in the open
    near_door = np.abs(path.points_m[:, 0] - 4.0) < 0.1
    assert near_door.any()
    assert path.speed_mps[near_door].max() < 0.5
    assert path.speed_mps.max() == 0.5
    assert path.speed_mps.min() >= 0.1


def test_a_blocked_door_makes_the_goal_unreachable_and_clearing_restores_it():
    p = _planner()
    wall = np.array([[4.0, y] for y in np.arange(1.5, 2.55, 0.05)])
    assert p.block(wall) > 0
    with pytest.raises(PlanError) as exc:
        p.plan((1.0, 0.8), (7.0, 3.2))
    assert exc.value.reason == "unreachable"
    p.clear_blocked()
    assert p.plan((1.0, 0.8), (7.0, 3.2)).length_m > 0


def test_an_obstacle_on_the_way_is_planned_around():
    p = _planner()
    direct = p.plan((1.0, 2.0), (3.5, 2.0))
    assert len(direct.corners_m) == 2  # line of sight
    box = np.array([[x, y] for x in np.arange(2.0, 2.6, 0.05) for y in np.arange(1.4, 2.6, 0.05)])
    p.block(box)
    around = p.plan((1.0, 2.0), (3.5, 2.0))
    assert len(around.corners_m) > 2 and around.length_m > direct.length_m
    assert (p.clearance_at(around.points_m) > 0.3).all()


@pytest.mark.parametrize(("goal", "reason"), [
    ((20.0, 2.0), "outside_map"),
    ((4.0, 0.5), "goal_blocked"),  # in the wall
    ((7.9, 3.9), "goal_blocked"),  # within the inflation of the corner
])
def test_bad_goals_are_refused_with_a_reason(goal, reason):
    with pytest.raises(PlanError) as exc:
        _planner().plan((1.0, 2.0), goal)
    assert exc.value.reason == reason


def test_unknown_space_is_not_flown_into():
    grid = _room()
    occ = grid.occupancy.copy()
    occ[:, 100:] = UNKNOWN
    with pytest.raises(PlanError):
        _planner(GridMap(occupancy=occ, resolution_m=RES, origin=(0.0, 0.0, 0.0))).plan(
            (1.0, 2.0), (6.0, 2.0))


def test_the_bundled_office_room_to_corridor_path():
    p = GridPlanner(load_map(), inflation_m=0.35, preferred_clearance_m=0.7, wall_cost=2.0,
                    max_speed_mps=0.5, min_speed_mps=0.15)
    path = p.plan((3.0, 2.0), (11.0, 3.85))
    straight = math.dist((3.0, 2.0), (11.0, 3.85))
    assert straight <= path.length_m < 1.2 * straight
    assert path.clearance_m.min() > 0.35


def test_smoothing_keeps_the_centring_of_the_corridor_tour():
    """On the bundled map with the default configuration, every leg of the goto tour keeps
    at least 0.3 m between the vehicle's edge and the walls (the corridor allows ≈ 0.35 m),
    and stays within 1.1× the disc's shortest path, which itself hugs the corners."""
    from quadd.config.navigation import NavigationConfig
    from quadd.navigation.component import make_planner

    cfg = NavigationConfig()
    planner = make_planner(cfg, "")
    shortest = GridPlanner(planner.grid, cfg.vehicle_radius_m, cfg.vehicle_radius_m + 0.05,
                           0.0, 1.0, 1.0)
    tour = [(24.0, 7.5), (15.6, 3.85), (21.05, 2.95), (28.8, 3.75), (24.0, 9.5)]
    for a, b in itertools.pairwise(tour):
        path = planner.plan(a, b)
        assert path.clearance_m.min() - cfg.vehicle_radius_m >= 0.3 - 0.03, (a, b)
        assert path.length_m <= 1.1 * shortest.plan(a, b).length_m
    corners = shortest.plan(tour[0], tour[1]).clearance_m.min()
    assert corners - cfg.vehicle_radius_m < 0.1  # the shortest hugs the corners
