"""Analytic tests of the world, the sensor models and the vehicle model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.config.sim import SensorSimConfig, VehicleSimConfig
from quadd.gridmap import FREE, OCCUPIED, GridMap, load_map
from quadd.sim.sensors import GEOMETRIES, ImuModel, LaserModel
from quadd.sim.sources import GRAVITY_MPS2, MixedControl
from quadd.sim.vehicle import VehicleModel, VehicleState, rotation
from quadd.sim.world import Box, Cylinder, World, table

RES = 0.05
#: Room interior 0.05 … 7.95 × 0.05 … 5.95 m: one wall cell around a 160 × 120 cell grid.
W_CELLS, H_CELLS = 160, 120
X0, X1, Y0, Y1 = RES, (W_CELLS - 1) * RES, RES, (H_CELLS - 1) * RES
CEILING = 2.5
#: A mirror calibration whose centre beam (URG beams 0..11) looks straight down.
MIRROR = (0.02, 0.0, 0.05, math.pi / 2, -0.48166997, math.pi / 2)
LASER = (0.0, 0.0, 0.05, 0.0, 0.0, 0.0)


def room_grid() -> GridMap:
    occ = np.full((H_CELLS, W_CELLS), FREE, dtype=np.int8)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = OCCUPIED
    return GridMap(occ, RES, (0.0, 0.0, 0.0))


def analytic_room(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """First hit of rays in the box [X0,X1]×[Y0,Y1]×[0,CEILING] from the inside."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(d[:, 0] > 0, (X1 - o[:, 0]) / d[:, 0],
                      np.where(d[:, 0] < 0, (X0 - o[:, 0]) / d[:, 0], np.inf))
        ty = np.where(d[:, 1] > 0, (Y1 - o[:, 1]) / d[:, 1],
                      np.where(d[:, 1] < 0, (Y0 - o[:, 1]) / d[:, 1], np.inf))
        tz = np.where(d[:, 2] > 0, (CEILING - o[:, 2]) / d[:, 2],
                      np.where(d[:, 2] < 0, -o[:, 2] / d[:, 2], np.inf))
    return np.minimum(np.minimum(tx, ty), tz)


def laser(world: World, model: str = "URG-04LX", mirror=None) -> LaserModel:
    return LaserModel(world, GEOMETRIES[model], LASER, MIRROR, mirror, 0.0, 0.0,
                      np.random.default_rng(0))


@pytest.mark.parametrize("roll,pitch,yaw", [(0.0, 0.0, 0.0), (0.0, 0.1, 0.3), (0.2, -0.15, 2.0),
                                            (-0.3, 0.3, -1.0)])
def test_tilted_scan_in_rectangular_room(roll, pitch, yaw):
    world = World(room_grid(), ceiling_m=CEILING)
    lm = laser(world, "UTM-30LX")
    state = VehicleState(x_m=3.1, y_m=2.2, z_m=1.0, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw)
    a = lm.geometry.angles()
    r = lm.true_ranges(state, a)
    # the analytic answer: the laser's origin and beam directions straight from the rotation
    rw = rotation(roll, pitch, yaw)
    o = np.array([3.1, 2.2, 1.0]) + rw @ np.array([0, 0, 0.05])
    d = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) @ rw.T
    expect = analytic_room(np.broadcast_to(o, d.shape), d)
    expect[expect > lm.geometry.dmax_m] = np.inf
    np.testing.assert_allclose(r, expect, rtol=0, atol=1e-9)
    if pitch > 0.25:  # nose well down: many beams end on the floor, not on a wall
        end_z = o[2] + r * d[:, 2]
        assert (np.abs(end_z) < 1e-9).sum() > 100


def test_level_scan_matches_static_scene():
    """A level URG scan agrees with the core's RectangularRoom (walls at cell boundaries)."""
    world = World(room_grid(), ceiling_m=CEILING)
    lm = laser(world)
    a = lm.geometry.angles()
    r = lm.true_ranges(VehicleState(x_m=4.0, y_m=3.0, z_m=0.8), a)
    ax, ay = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore"):
        tx = np.where(ax > 0, (X1 - 4.0) / ax, np.where(ax < 0, (X0 - 4.0) / ax, np.inf))
        ty = np.where(ay > 0, (Y1 - 3.0) / ay, np.where(ay < 0, (Y0 - 3.0) / ay, np.inf))
    expect = np.minimum(tx, ty)
    expect[expect > 5.6] = np.inf
    np.testing.assert_allclose(r, expect, atol=1e-9)


@pytest.mark.parametrize("box_top", [0.0, 0.25, 0.5])
def test_mirror_beams_over_box_of_known_height(box_top):
    objects = [Box(2.0, 5.0, 1.0, 4.0, 0.0, box_top)] if box_top else []
    world = World(room_grid(), objects, ceiling_m=CEILING)
    lm = laser(world, mirror=(0, 11))
    z = 1.2
    a = lm.geometry.angles()
    r = lm.true_ranges(VehicleState(x_m=3.0, y_m=2.5, z_m=z), a)
    m = lm.mirror_mask(a)
    assert m.sum() == 12 and m[:12].all()
    # virtual laser 5 cm above the IMU, centre beam straight down; beam i at angle β_i off
    # vertical measures (z + 0.05 − top) / cos β_i
    beta = a[:12] - (a[0] + a[11]) / 2
    np.testing.assert_allclose(r[:12], (z + 0.05 - box_top) / np.cos(beta), atol=1e-9)
    # what eq. 2 of the estimator recovers from these ranges: the IMU's height above the box
    proj = pytest.importorskip("quadd.estimation.projection")
    p = proj.Projector(LASER, MIRROR, (0, 11), 0.02, 5.5).project(r, a, 0.0, 0.0)
    assert p.floor_m == pytest.approx(z - box_top, abs=1e-9)


def test_mirror_beams_tilted_vehicle_measure_vertical_distance():
    world = World(room_grid(), ceiling_m=CEILING)
    lm = laser(world, mirror=(0, 11))
    a = lm.geometry.angles()
    st = VehicleState(x_m=3.0, y_m=2.5, z_m=0.9, roll_rad=0.1, pitch_rad=-0.12)
    r = lm.true_ranges(st, a)
    proj = pytest.importorskip("quadd.estimation.projection")
    p = proj.Projector(LASER, MIRROR, (0, 11), 0.02, 5.5).project(r, a, 0.1, -0.12)
    assert p.floor_m == pytest.approx(0.9, abs=1e-9)


def test_table_seen_only_below_its_top():
    objs = table(5.0, 3.0, width_m=1.2, depth_m=0.8, height_m=0.75)
    world = World(room_grid(), objs, ceiling_m=CEILING)
    d = np.array([[1.0, 0.0, 0.0]])
    wall = X1 - 2.0
    # above the top: the beam passes over the table to the wall
    for z in (0.80, 1.2):
        assert world.cast(np.array([[2.0, 3.0, z]]), d, 30.0)[0] == pytest.approx(wall)
    # in the top slab: the table's edge at x = 4.4
    assert world.cast(np.array([[2.0, 3.0, 0.74]]), d, 30.0)[0] == pytest.approx(4.4 - 2.0)
    # below the top, between the legs' line (y = 3.0 is between legs at y = 2.65, 3.35): the
    # beam passes under; on a leg's line it hits the leg's round side
    assert world.cast(np.array([[2.0, 3.0, 0.4]]), d, 30.0)[0] == pytest.approx(wall)
    leg_y = 3.0 + (0.4 - 0.05)
    leg_x = 5.0 - (0.6 - 0.05)
    hit = world.cast(np.array([[2.0, leg_y, 0.4]]), d, 30.0)[0]
    assert hit == pytest.approx(leg_x - 0.025 - 2.0)
    # a solid box table (a desk) is seen from below its top only
    desk = World(room_grid(), [Box(4.0, 6.0, 2.0, 4.0, 0.0, 0.75)], ceiling_m=CEILING)
    assert desk.cast(np.array([[2.0, 3.0, 0.5]]), d, 30.0)[0] == pytest.approx(2.0)
    assert desk.cast(np.array([[2.0, 3.0, 0.9]]), d, 30.0)[0] == pytest.approx(wall)
    assert desk.surface_below(5.0, 3.0, 1.0) == 0.75
    assert desk.surface_below(5.0, 3.0, 0.5) == 0.0
    assert desk.surface_below(1.0, 1.0, 1.0) == 0.0


def test_cylinder_person_and_descending_beam_hits_box_top():
    person = Cylinder(5.0, 3.0, 0.25, 0.0, 1.8)
    world = World(room_grid(), [person], ceiling_m=CEILING)
    assert world.cast(np.array([2.0, 3.0, 1.0]), np.array([[1.0, 0, 0]]), 30.0)[0] == \
        pytest.approx(2.75)
    # over the head: passes
    assert world.cast(np.array([2.0, 3.0, 1.9]), np.array([[1.0, 0, 0]]), 30.0)[0] == \
        pytest.approx(X1 - 2.0)
    # a descending beam lands on a box's top
    box = World(room_grid(), [Box(3.0, 6.0, 2.0, 4.0, 0.0, 0.5)], ceiling_m=CEILING)
    d = np.array([[math.cos(-0.3), 0.0, math.sin(-0.3)]])
    t = box.cast(np.array([2.0, 3.0, 1.0]), d, 30.0)[0]
    assert 1.0 + t * d[0, 2] == pytest.approx(0.5)
    assert 2.0 + t * d[0, 0] > 3.0


def test_noise_dropouts_seeded_and_range_limits():
    world = World(room_grid(), ceiling_m=CEILING)
    g = GEOMETRIES["URG-04LX"]

    def scan(seed):
        lm = LaserModel(world, g, LASER, MIRROR, (0, 11), 0.01, 0.05,
                        np.random.default_rng(seed))
        return lm.ranges(VehicleState(x_m=3.0, y_m=2.5, z_m=1.0), g.angles())

    a, b, c = scan(1), scan(1), scan(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c, equal_nan=True)
    drops = np.isnan(a).mean()
    assert 0.02 < drops < 0.09
    assert np.isposinf(a).any()  # some beams see nothing within 5.6 m


def test_yujin_map_scan_is_fast_enough_and_sane():
    world = World(load_map(), ceiling_m=2.6)
    lm = laser(world, mirror=(0, 11))
    a = lm.geometry.angles()
    st = VehicleState(x_m=0.0, y_m=0.0, z_m=0.6)
    r = lm.true_ranges(st, a)
    finite = r[np.isfinite(r)]
    assert finite.size > 300 and finite.min() > 0.1


def test_imu_at_rest_and_tilted_feels_gravity():
    cfg = SensorSimConfig(acc_noise_mps2=0.0, acc_bias_mps2=0.0, gyro_noise_radps=0.0,
                          gyro_bias_radps=0.0, attitude_noise_rad=0.0, yaw_noise_rad=0.0)
    imu = ImuModel(cfg, np.random.default_rng(0))
    s = imu.sample(VehicleState(z_m=1.0))
    assert s.acc_mps2 == pytest.approx((0.0, 0.0, GRAVITY_MPS2))
    roll, pitch = 0.2, 0.1
    s = imu.sample(VehicleState(z_m=1.0, roll_rad=roll, pitch_rad=pitch, yaw_rad=1.0))
    g = GRAVITY_MPS2
    assert s.acc_mps2 == pytest.approx((-g * math.sin(pitch), g * math.cos(pitch) * math.sin(roll),
                                        g * math.cos(pitch) * math.cos(roll)))
    assert (s.roll_rad, s.pitch_rad, s.yaw_rad) == pytest.approx((roll, pitch, 1.0))
    s = imu.sample(VehicleState(yaw_rate_radps=0.5))
    assert s.gyro_radps == pytest.approx((0.0, 0.0, 0.5))
    # magnetic north along map x: heading 90° sees the field along body −y
    s = imu.sample(VehicleState(yaw_rad=math.pi / 2))
    assert s.mag == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)


def _fly(model: VehicleModel, u: MixedControl, seconds: float) -> VehicleState:
    dt = 1.0 / model.cfg.step_hz
    for _ in range(round(seconds / dt)):
        model.step(dt, u)
    return model.state


def test_vehicle_hover_stick_lags_and_signs():
    cfg = VehicleSimConfig()
    v = VehicleModel(cfg, VehicleState(z_m=1.0))
    v.state = VehicleState(z_m=1.0, thrust_mps2=GRAVITY_MPS2)
    s = _fly(v, MixedControl(0, 0, 0, cfg.hover_gas, False), 2.0)
    assert s.z_m == pytest.approx(1.0, abs=1e-6)
    # nick forward → pitch towards tilt_full/2 with the lag, accelerating +x
    s = _fly(v, MixedControl(60, 0, 0, cfg.hover_gas, False), cfg.tau_att_s)
    assert s.pitch_rad == pytest.approx(0.5 * cfg.tilt_full_rad * (1 - math.exp(-1)), rel=0.02)
    s = _fly(v, MixedControl(60, 0, 0, cfg.hover_gas, False), 1.0)
    assert s.vx_mps > 0.3 and abs(s.vy_mps) < 1e-9
    # positive roll → right side down → moves to −y
    v2 = VehicleModel(cfg, VehicleState(z_m=1.0, thrust_mps2=GRAVITY_MPS2))
    s = _fly(v2, MixedControl(0, 60, 0, cfg.hover_gas, False), 1.0)
    assert s.vy_mps < -0.3
    # positive yaw stick → counter-clockwise
    v3 = VehicleModel(cfg, VehicleState(z_m=1.0, thrust_mps2=GRAVITY_MPS2))
    s = _fly(v3, MixedControl(0, 0, 120, cfg.hover_gas, False), cfg.tau_yaw_s)
    assert s.yaw_rate_radps == pytest.approx(cfg.yaw_rate_full_radps * (1 - math.exp(-1)),
                                             rel=0.02)


def test_vehicle_gas_climbs_and_ground_holds():
    cfg = VehicleSimConfig()
    v = VehicleModel(cfg)
    s = _fly(v, MixedControl(0, 0, 0, 60, False), 2.0)  # below hover: stays on the floor
    assert s.z_m == cfg.rest_height_m and s.vz_mps == 0
    s = _fly(v, MixedControl(60, 0, 0, 5, False), 1.0)  # idle: motors off, no sliding
    assert s.thrust_mps2 == pytest.approx(0.0, abs=1e-3) and s.x_m == 0.0
    s = _fly(v, MixedControl(0, 0, 0, 1.2 * cfg.hover_gas, False), 2.0)
    assert s.z_m > cfg.rest_height_m + 0.5 and s.vz_mps > 0
