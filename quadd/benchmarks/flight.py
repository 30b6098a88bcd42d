"""``quadd bench flight`` — the control loop's timing over a long simulated flight.

Flies :func:`quadd.sim.runner.run_sim` (default: 600 s of the ``endurance`` scenario, the
paper's §5 flight continued by hovering with periodic pilot yaw disturbances, MCL on board) and
prints the control loop's timing figures, recomputed from the ``control.status`` records of the
flight log: rate, period p50/p99/max, lateness p50/p99/max, overruns, late ticks; and the CPU
shares of the daemon and of the world process.

Baseline, measured in the same run: a *probe* process (``python -m quadd.benchmarks.flight
--probe``) runs nothing but an empty loop at the scenario's ``control.rate_hz`` on the same
absolute-deadline schedule and the same clock speed for the same time, counting a tick late as
the daemon does (``control.late_tolerance_s``). Its lateness is what the machine (scheduler,
other load) costs any process; the daemon's excess over it is what the daemon costs itself. On
a 2-core box shared with other work the probe alone can miss deadlines: read the two side by
side.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from quadd import cpu
from quadd.clock import SimClock
from quadd.config.control import ControlConfig
from quadd.sim.scenario import load_scenario

#: The timing target: period p99 within this of the period [s], and no overrun.
P99_TOLERANCE_S = 0.001
#: Real seconds the probe gets beyond the flight to report (start-up, the report's compute).
PROBE_GRACE_S = 60.0


def timing_figures(statuses: Iterable[dict[str, Any]], period_s: float) -> dict[str, Any]:
    """Timing figures of a stream of ``control.status`` field dicts (in tick order).

    Args:
        statuses: dicts with ``stamp`` [s], ``period_s`` [s], ``lateness_s`` [s], ``overruns``
            and ``late_ticks`` (the counters so far), as in the flight log.
        period_s: the nominal period [s].

    Returns:
        ``ticks``, ``rate_hz``, ``period_{p50,p99,max}_ms``, ``lateness_{p50,p99,max}_ms``,
        ``overruns``, ``late_ticks`` and ``p99_within_1ms`` (|p99 − period| ≤ 1 ms and zero
        overruns). Figures are None when there are fewer than 3 ticks.
    """
    st = list(statuses)
    out: dict[str, Any] = {"ticks": len(st), "rate_hz": None, "period_p50_ms": None,
                           "period_p99_ms": None, "period_max_ms": None,
                           "lateness_p50_ms": None, "lateness_p99_ms": None,
                           "lateness_max_ms": None, "overruns": None, "late_ticks": None,
                           "p99_within_1ms": None}
    if len(st) < 3:
        return out
    t = np.array([s["stamp"] for s in st])
    per = np.array([s["period_s"] for s in st[1:]]) * 1e3  # the first has no predecessor
    late = np.array([s["lateness_s"] for s in st]) * 1e3
    p99 = float(np.percentile(per, 99))
    overruns = int(st[-1]["overruns"])
    out.update(
        rate_hz=round((len(t) - 1) / (t[-1] - t[0]), 3),
        period_p50_ms=round(float(np.percentile(per, 50)), 3), period_p99_ms=round(p99, 3),
        period_max_ms=round(float(per.max()), 3),
        lateness_p50_ms=round(float(np.percentile(late, 50)), 3),
        lateness_p99_ms=round(float(np.percentile(late, 99)), 3),
        lateness_max_ms=round(float(late.max()), 3),
        overruns=overruns, late_ticks=int(st[-1].get("late_ticks", 0)),
        p99_within_1ms=bool(abs(p99 - period_s * 1e3) <= P99_TOLERANCE_S * 1e3
                            and overruns == 0))
    return out


def flight_log_statuses(path: Path) -> list[dict[str, Any]]:
    """The ``control.status`` records of a flight log (all parts) as field dicts."""
    from quadd.link.flightlog import log_parts, read_records

    out = []
    for part in log_parts(path):
        for r in read_records(part):
            if r.topic == "control.status":
                out.append({**r.fields, "stamp": r.stamp})
    return out


# -- the baseline probe ----------------------------------------------------------------------------
async def probe_loop(duration_s: float, speed: float, period_s: float, late_s: float
                     ) -> dict[str, Any]:
    """An empty loop on the control loop's schedule (absolute deadlines, missed ones skipped,
    :class:`SimClock` at ``speed``) for ``duration_s`` simulated seconds; its timing figures
    (a tick more than ``late_s`` after its deadline counts late)."""
    clock = SimClock(speed)
    start = clock.now()
    prev, k, overruns, late_ticks = start, 1, 0, 0
    statuses = []
    while clock.now() - start < duration_s:
        deadline = start + k * period_s
        await clock.sleep_until(deadline)
        now = clock.now()
        lateness = max(0.0, now - deadline)
        missed = int(lateness // period_s)
        k += missed + 1
        overruns += missed
        late_ticks += lateness > late_s
        statuses.append({"stamp": now, "period_s": now - prev, "lateness_s": lateness,
                         "overruns": overruns, "late_ticks": late_ticks})
        prev = now
    return timing_figures(statuses, period_s)


def _start_probe(duration_s: float, speed: float, control: ControlConfig
                 ) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "quadd.benchmarks.flight", "--probe", str(duration_s), str(speed),
         repr(1.0 / control.rate_hz), repr(control.late_tolerance_s)],
        stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)


def _probe_result(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, Any] | None:
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return None
    try:
        result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
        return result
    except (ValueError, IndexError):
        return None


# -- the benchmark -------------------------------------------------------------------------------
def run(scenario: str, duration_s: float, speed: float, seed: int, out_dir: Path,
        baseline: bool = True) -> dict[str, Any]:
    """Fly, then return the figures: ``control`` (the daemon's loop), ``baseline`` (the probe,
    or None), ``cpu`` (percent of one core over the run's wall time), ``run`` (what was flown)."""
    from quadd.sim.runner import SIM_BASE_CONFIG, SimOptions, run_sim

    # the loop's period and lateness bound are the scenario's, as the daemon flies it
    control = load_scenario(scenario).daemon_config(SIM_BASE_CONFIG).control
    probe = _start_probe(duration_s, speed, control) if baseline else None
    try:
        res = cpu.run(run_sim(SimOptions(scenario=scenario, out_dir=out_dir,
                                             duration_s=duration_s, speed=speed, seed=seed,
                                             handle_signals=True, lockstep=False)))
    finally:
        base = (_probe_result(probe, PROBE_GRACE_S + duration_s / speed)
                if probe is not None else None)
    period_s = 1.0 / control.rate_hz
    figures = timing_figures(flight_log_statuses(res.log_path) if res.log_path is not None
                             else [], period_s)
    shares = res.meta.get("cpu", {})
    return {
        "run": {"scenario": scenario, "duration_s": duration_s, "speed": speed, "seed": seed,
                "wall_s": round(res.meta.get("wall_s", float("nan")), 1),
                "out_dir": str(res.out_dir), "daemon_exit_code": res.exit_code},
        "control": figures,
        "baseline": base,
        "cpu": {k: (round(v, 1) if isinstance(v, float) else v) for k, v in shares.items()
                if k.endswith("_percent")},
        "localization": res.report.get("localization", {}),
    }


def _table(res: dict[str, Any]) -> str:
    c, b = res["control"], res["baseline"] or {}
    r = res["run"]
    lines = [f"flight: scenario {r['scenario']}  {r['duration_s']:.0f} s at speed {r['speed']:g}"
             f"  seed {r['seed']}  wall {r['wall_s']} s  ({r['out_dir']})",
             f"  {'figure':<22} {'daemon':>10} {'baseline':>10}"]
    for k in ("ticks", "rate_hz", "period_p50_ms", "period_p99_ms", "period_max_ms",
              "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "overruns",
              "late_ticks", "p99_within_1ms"):
        lines.append(f"  {k:<22} {_cell(c.get(k)):>10} {_cell(b.get(k)):>10}")
    for k, v in res["cpu"].items():
        lines.append(f"  cpu.{k:<18} {_cell(v):>10}")
    return "\n".join(lines)


def _cell(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("flight", help="control-loop timing over a long simulated flight")
    p.add_argument("--scenario", default="endurance", help="scenario (default endurance)")
    p.add_argument("--duration", type=float, default=600.0, metavar="S",
                   help="simulated seconds (default 600)")
    p.add_argument("--speed", type=float, default=1.0, metavar="K", help="clock speed (1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default: a new temporary directory)")
    p.add_argument("--no-baseline", action="store_true", help="no probe process")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from quadd.logsetup import configure

    if not (args.duration > 0 and args.speed > 0):
        print("quadd bench flight: --duration and --speed must be > 0")
        return 2
    configure(level=args.log_level or "warning", fmt=args.log_format or "auto")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="quadd-bench-flight-"))
    res = run(args.scenario, args.duration, args.speed, args.seed, out,
              baseline=not args.no_baseline)
    print(json.dumps(res) if args.json else _table(res))
    return 0 if res["run"]["daemon_exit_code"] == 0 else 1


if __name__ == "__main__":  # the baseline probe, started by run()
    if len(sys.argv) == 6 and sys.argv[1] == "--probe":
        print(json.dumps(asyncio.run(probe_loop(*(float(a) for a in sys.argv[2:6])))))
    else:
        sys.exit("usage: python -m quadd.benchmarks.flight --probe DURATION_S SPEED PERIOD_S "
                 "LATE_S")
