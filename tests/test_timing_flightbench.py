"""``quadd bench flight``: the timing figures, the baseline probe's schedule, the scenario."""

from __future__ import annotations

import asyncio

import pytest

from quadd.benchmarks.flight import probe_loop, timing_figures
from quadd.config.control import ControlConfig
from quadd.sim.scenario import load_scenario

PERIOD_S = 0.02  # the figures below are written for a 50 Hz loop


def _statuses(periods_ms: list[float], overruns_at: dict[int, int] | None = None):
    t, out, over = 0.0, [], 0
    for i, p in enumerate(periods_ms):
        t += p / 1e3
        over += (overruns_at or {}).get(i, 0)
        out.append({"stamp": t, "period_s": p / 1e3, "lateness_s": max(0.0, p - 20.0) / 1e3,
                    "overruns": over, "late_ticks": over})
    return out


def test_on_time_loop_meets_the_target():
    fig = timing_figures(_statuses([20.0] * 500), PERIOD_S)
    assert fig["period_p50_ms"] == pytest.approx(20.0)
    assert fig["period_p99_ms"] == pytest.approx(20.0)
    assert fig["rate_hz"] == pytest.approx(50.0)
    assert fig["overruns"] == 0 and fig["p99_within_1ms"] is True


def test_late_ticks_and_overruns_fail_the_target():
    periods = [20.0] * 490 + [45.0] * 10  # 2 % of ticks 25 ms late: p99 is one of them
    fig = timing_figures(_statuses(periods, {495: 1}), PERIOD_S)
    assert fig["period_p99_ms"] == pytest.approx(45.0)
    assert fig["period_max_ms"] == pytest.approx(45.0)
    assert fig["lateness_max_ms"] == pytest.approx(25.0)
    assert fig["overruns"] == 1 and fig["p99_within_1ms"] is False
    # one overrun alone fails it, even with a perfect p99
    fig = timing_figures(_statuses([20.0] * 500, {10: 1}), PERIOD_S)
    assert fig["p99_within_1ms"] is False


def test_too_few_ticks_give_no_figures():
    fig = timing_figures(_statuses([20.0, 20.0]), PERIOD_S)
    assert fig["ticks"] == 2 and fig["period_p99_ms"] is None and fig["p99_within_1ms"] is None


async def test_probe_runs_the_control_schedule():
    async with asyncio.timeout(10):
        fig = await probe_loop(1.0, 2.0, PERIOD_S, ControlConfig().late_tolerance_s)
    # 50 deadlines in 1 simulated s at 2×, minus any that a loaded box skipped
    assert 25 <= fig["ticks"] <= 51
    # epoll waits in whole milliseconds of real time: ±1 ms real is ±2 ms simulated here
    assert fig["period_p50_ms"] == pytest.approx(20.0, abs=5.0)


def test_endurance_scenario_is_the_paper_flight_continued():
    paper, endurance = load_scenario("paper"), load_scenario("endurance")
    assert endurance.duration_s == 600.0
    assert endurance.waypoints == paper.waypoints
    times = [e.t_s for e in endurance.events]
    assert times[:3] == [e.t_s for e in paper.events]
    assert max(times) < endurance.duration_s and len(times) >= 15
