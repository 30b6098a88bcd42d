"""The report's pose-loss and path-length figures on synthetic logs, and the navigation
scenarios' geometry on the bundled map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from quadd.config.control import PositionControlConfig
from quadd.gridmap import load_map
from quadd.msg.control import ControlStatus
from quadd.msg.state import Pose
from quadd.sim.navreport import shortest_from_config
from quadd.sim.posereport import pose_loss_figures
from quadd.sim.scenario import load_scenario

PERIOD = 0.02


def _pose(t: float, converged: bool = True, sigma: float = 0.03) -> tuple[str, Pose]:
    return "state.pose", Pose(stamp=t, seq=0, x_m=1.0, y_m=2.0, yaw_rad=0.0,
                              covariance=np.eye(3) * sigma ** 2, converged=converged,
                              n_particles=500)


def _tick(t: float, engaged: bool, nick: float = 0.0) -> tuple[str, ControlStatus]:
    return "control.status", ControlStatus(stamp=t, seq=0, period_s=PERIOD, lateness_s=0.0,
                                           overruns=0, engaged=True, position_mode="hold",
                                           position_engaged=engaged, program_nick=nick)


def _flight(release_after: int, lost_sigma: float = 1.0) -> list[tuple[str, object]]:
    """Engaged on converged poses, then a spread pose at 1.005 s; released ``release_after``
    ticks after the first tick that saw it."""
    log: list[tuple[str, object]] = []
    for k in range(100):
        t = k * PERIOD
        if k % 5 == 0:
            log.append(_pose(t - 0.005, converged=k < 50, sigma=0.03 if k < 50 else lost_sigma))
        log.append(_tick(t, engaged=k < 50 + release_after, nick=0.1))
    return log


def test_a_release_on_the_first_tick_is_one_tick_within_a_period():
    fig = pose_loss_figures(_flight(0), PositionControlConfig())
    assert fig is not None
    assert fig["losses"] == 1 and fig["engaged_on_lost_ticks"] == 0
    loss = fig["per_loss"][0]
    assert loss["release_ticks"] == 1 and loss["release_s"] == pytest.approx(PERIOD)
    assert fig["max_release_s"] <= 0.02 + 1e-9


def test_a_late_release_and_engagement_on_a_lost_pose_are_counted():
    fig = pose_loss_figures(_flight(3), PositionControlConfig())
    assert fig is not None
    assert fig["engaged_on_lost_ticks"] == 3
    assert fig["per_loss"][0]["release_ticks"] == 4
    assert fig["max_release_s"] == pytest.approx(4 * PERIOD)


def test_a_withdrawn_claim_on_a_tight_pose_is_counted_as_unconfirmed_not_lost():
    fig = pose_loss_figures(_flight(50, lost_sigma=0.03), PositionControlConfig())
    assert fig is not None
    assert fig["losses"] == 0 and fig["engaged_on_lost_ticks"] == 0
    assert fig["unconfirmed_engaged_s"] == pytest.approx(50 * PERIOD)


def test_a_stale_pose_is_lost_and_never_engaging_gives_no_section():
    log = [_pose(0.0), _tick(0.0, True), _tick(0.6, True), _tick(0.62, False)]
    fig = pose_loss_figures(log, PositionControlConfig())
    assert fig is not None and fig["engaged_on_lost_ticks"] == 1
    assert fig["per_loss"][0]["release_ticks"] == 2
    assert pose_loss_figures([_pose(0.0), _tick(0.0, False)], PositionControlConfig()) is None


def test_shortest_path_reference_on_the_bundled_map():
    shortest = shortest_from_config({})
    straight = shortest((16.0, 3.85), (22.0, 3.85))  # along the corridor
    assert 6.0 <= straight <= 6.1
    assert math.isnan(shortest((16.0, 3.85), (100.0, 3.85)))  # outside the map


@pytest.mark.parametrize("name", ["goto", "avoid", "lose"])
def test_the_tour_goals_leave_a_quarter_metre_at_the_vehicle_edge(name: str):
    """Every goal of the corridor tours has ≥ 0.25 m between the vehicle's edge (r 0.25 m)
    and the nearest mapped wall — the tour was laid where the map allows it."""
    sc = load_scenario(name)
    grid = load_map()
    wall = ndimage.distance_transform_edt(~grid.occupied_mask()) * grid.resolution_m
    assert len(sc.goals) >= 4
    for g in sc.goals:
        c = np.floor(grid.world_to_cell(np.array([[g.x_m, g.y_m]]))).astype(int)[0]
        assert wall[c[1], c[0]] - 0.25 >= 0.25, (g.x_m, g.y_m)


def test_nav_plots_draw_planned_and_flown_paths(tmp_path):
    """``nav_paths.png`` and ``hold_error.png`` from a short synthetic go-to log; none of
    them for a flight without goals or position targets."""
    pytest.importorskip("matplotlib")
    from quadd.msg.control import NavPath, Setpoint
    from quadd.msg.sim import SimTruth
    from quadd.sim.navplots import fig_hold_error, fig_nav_paths

    def truth(t: float) -> SimTruth:
        return SimTruth(stamp=t, seq=0, x_m=16.0 + 0.25 * t, y_m=3.85, z_m=0.6, roll_rad=0.0,
                        pitch_rad=0.0, yaw_rad=0.0)

    path = np.array([[16.0, 3.85], [18.0, 3.85]], dtype=np.float32)
    by = {"control.setpoint": [Setpoint(stamp=0.0, seq=0, mode="goto", goal_x_m=18.0,
                                        goal_y_m=3.85)],
          "nav.path": [NavPath(stamp=0.1, seq=0, goal_x_m=18.0, goal_y_m=3.85, points_m=path,
                               length_m=2.0)],
          "sim.truth": [truth(0.1 * k) for k in range(80)],
          "control.status": [ControlStatus(stamp=0.1 * k, seq=k, period_s=0.1, lateness_s=0.0,
                                           overruns=0, engaged=True, position_mode="goto",
                                           position_engaged=k < 60, target_x_m=16.0 + 0.025 * k,
                                           target_y_m=3.85) for k in range(80)]}
    out = fig_nav_paths(by, {}, tmp_path / "nav_paths.png")
    assert out is not None and out.stat().st_size > 10_000
    err = fig_hold_error(by, {}, tmp_path / "hold_error.png")
    assert err is not None and err.stat().st_size > 5_000
    assert fig_nav_paths({"sim.truth": by["sim.truth"]}, {}, tmp_path / "x.png") is None
    assert fig_hold_error({"sim.truth": by["sim.truth"]}, {}, tmp_path / "y.png") is None
