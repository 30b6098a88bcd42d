"""The report of a simulated flight: a pure function of the flight log (and the run's metadata).

Every figure is computed from the logged messages against the logged ground truth
(``sim.truth``), so it can be recomputed from the log alone (:func:`report_from_log`). A part
that did not run (no ``control.status``, no ``state.pose`` …) gives ``null`` figures.

Definitions (time in the clock's simulated seconds):

* **altitude** — error = true IMU height − target. ``settle_time_s``: from the instant the
  program got authority (the ``autonomy_on`` event; ``takeoff`` if there is none) to the first
  instant after which the error stays within ±:data:`ALT_BAND_M` to the end;
  ``rms_error_m`` and ``max_abs_error_m`` over the samples after that instant.
* **yaw** — error = wrap(true yaw − target) [deg] (the target in the map frame; the scenarios
  start at yaw 0, so the scan matcher's odometry frame is the map's). ``recovery_time_s``: the
  largest, over the pilot's releases, time from a ``release`` to the first instant after which
  the true yaw stays within ±:data:`YAW_BAND_DEG` of the *target* for :data:`YAW_STAY_S` (null
  if one never did): a vehicle holding a drifted estimate at the target has not recovered.
  ``max_abs_error_deg_after_release``: the largest |error| from ``release`` +
  :data:`YAW_RECOVERY_S` to the next disturbance (the hold quality after recovering).
  ``rms_error_deg``: after the program got authority, outside [disturbance,
  release + :data:`YAW_RECOVERY_S`].
* **localization** — ``distance_at_convergence_m``: true path length flown from ``takeoff`` to
  the first ``state.pose`` with ``converged``; RMSE over converged poses from then on (truth
  interpolated at each pose's stamp), excluding [kidnap, re-localization];
  ``max_position_error_m`` / ``max_yaw_error_deg``: the largest error over the same poses
  (a bound, not an average);
  ``kidnap_relocalization_s``: kidnap → first converged pose within :data:`RELOC_OK_M`.
* **control** — from ``control.status``: rate = ticks per second of clock time, period
  percentiles [ms of clock time], the last overrun count. ``realtime.achieved_speed``: the
  requested speed × the worst ratio of a measured rate to its nominal one (the flight's
  configuration: ``imu.rate_hz``, ``control.rate_hz``, the laser model's scan rate).
  **mixer** — the largest ``program_fraction``. **cpu** — from the run's metadata: CPU seconds
  (``time.process_time``) of the daemon's process and of the world process over the run's
  wall time, in percent of one core (200 = both cores of a 2-core machine); when the
  daemon's loop accounted its CPU per component (:mod:`quadd.cpu`), ``daemon_without_sim``
  (the daemon's process less the harness's own callbacks) and the breakdown:
  ``drivers``, ``estimation`` (loop side and the worker's scan jobs without MCL), ``mcl``,
  ``control``, ``link``, ``logging`` (the flight log's taps and writer thread), ``event_loop``
  (between callbacks), ``sim`` and ``other`` (the simulator's harness, the daemon's health
  loop), ``loop.<component>`` (the loop thread only), ``unaccounted`` and ``accounting`` (see
  :func:`quadd.cpu.breakdown`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from quadd import config as cfg
from quadd.sim import navreport
from quadd.sim.navreport import clearance_section, goto_figures, hold_figures
from quadd.sim.posereport import pose_loss_figures
from quadd.sim.sensors import GEOMETRIES

ALT_BAND_M = 0.05  # "settled": within ±5 cm of the target
YAW_BAND_DEG = 0.5  # "back at the target": within ±0.5°
YAW_STAY_S = 0.5  # … for at least this long
YAW_RECOVERY_S = 2.0  # the recovery time the paper's figure shows (Fig. 4 left)
RELOC_OK_M = 0.5  # a re-localized pose is within this distance of the truth


#: (stamp [s], event name) of the scenario's events, in time order.
Events = list[tuple[float, str]]


def _f(v: float | None, nd: int = 4) -> float | None:
    """A JSON-safe rounded float (None for NaN/inf/None)."""
    if v is None or not math.isfinite(v):
        return None
    return round(float(v), nd)


Array = npt.NDArray[np.float64]


def _wrap_deg(a: Array) -> Array:
    out: Array = (np.asarray(a) + 180.0) % 360.0 - 180.0
    return out


class _Series:
    """Time series of the fields of one topic's messages: ``t`` [s] and one array per field
    (``series.z_m``), each (n,)."""

    def __init__(self, msgs: list[Any], fields: Iterable[str]) -> None:
        self.t: Array = np.array([m.stamp for m in msgs], dtype=np.float64)
        self._fields = {f: np.array([getattr(m, f) for m in msgs], dtype=np.float64)
                        for f in fields}
        self.n = len(msgs)

    def __getattr__(self, name: str) -> Array:
        try:
            return self.__dict__["_fields"][name]  # type: ignore[no-any-return]  # dict of Array
        except KeyError:
            raise AttributeError(name) from None


def load_messages(log_path: str | Path) -> tuple[list[tuple[str, Any]], dict[str, Any]]:
    """All (topic, message) pairs of a (possibly rotated) flight log, and its config table."""
    from quadd.link.flightlog import log_parts, read_config, read_messages

    msgs: list[tuple[str, Any]] = []
    for part in log_parts(log_path):
        msgs.extend(read_messages(part))
    return msgs, read_config(log_path)


def report_from_log(log_path: str | Path, meta: dict[str, Any]) -> dict[str, Any]:
    """:func:`compute_report` of the flight log at ``log_path``."""
    msgs, config = load_messages(log_path)
    return compute_report(msgs, config, meta)


def _events(truth: list[Any]) -> list[tuple[float, str]]:
    return [(m.stamp, m.event) for m in truth if m.event]


def _stays_within(t: np.ndarray, err: np.ndarray, band: float, t0: float, stay: float,
                  t_end: float) -> float | None:
    """First instant ≥ t0 after which |err| ≤ band for ``stay`` s (or to t_end)."""
    sel = np.flatnonzero((t >= t0) & (t < t_end))
    inside = np.abs(err[sel]) <= band
    for k in np.flatnonzero(inside):
        start = t[sel[k]]
        window = (t[sel] >= start) & (t[sel] <= start + stay)
        if inside[window].all() and (start + stay <= t[sel[-1]] or t_end <= start + stay):
            return float(start)
    return None


def _engage_time(tr: _Series, events: Events) -> float:
    """When the program got authority: the autonomy switch, else the take-off, else start."""
    for name in ("autonomy_on", "takeoff"):
        t = next((t for t, e in events if e == name), None)
        if t is not None:
            return t
    return float(tr.t[0])


def altitude_figures(tr: _Series, events: Events, target: float) -> dict[str, Any]:
    t0 = _engage_time(tr, events)
    err = tr.z_m - target
    sel = tr.t >= t0
    out = {"target_m": _f(target), "settle_time_s": None, "rms_error_m": None,
           "max_abs_error_m": None}
    outside = np.flatnonzero(sel & (np.abs(err) > ALT_BAND_M))
    if not sel.any() or (outside.size and outside[-1] == tr.n - 1):
        return out  # never settled (still outside the band at the end)
    k = outside[-1] + 1 if outside.size else int(np.flatnonzero(sel)[0])
    after = err[k:]
    out.update(settle_time_s=_f(tr.t[k] - t0), rms_error_m=_f(np.sqrt(np.mean(after ** 2))),
               max_abs_error_m=_f(np.max(np.abs(after))))
    return out


def yaw_figures(tr: _Series, events: Events, target_deg: float) -> dict[str, Any]:
    t0 = _engage_time(tr, events)
    t_end = float(tr.t[-1])
    err = _wrap_deg(np.degrees(tr.yaw_rad) - target_deg)
    dist = [t for t, e in events if e == "yaw_disturbance"]
    rel = [t for t, e in events if e == "release"]
    excl = np.zeros(tr.n, dtype=bool)
    for a in dist:
        b = next((r for r in rel if r >= a), t_end)
        excl |= (tr.t >= a) & (tr.t < b + YAW_RECOVERY_S)
    use = (tr.t >= t0) & ~excl
    rec_times: list[float | None] = []
    hold_max = []
    for r in rel:
        nxt = next((a for a in dist if a > r), t_end + 1.0)
        s = _stays_within(tr.t, err, YAW_BAND_DEG, r, YAW_STAY_S, nxt)
        rec_times.append(None if s is None else s - r)
        w = (tr.t >= r + YAW_RECOVERY_S) & (tr.t < nxt)
        if w.any():
            hold_max.append(float(np.max(np.abs(err[w]))))
    if rel:
        done = [x for x in rec_times if x is not None]
        rec = max(done) if len(done) == len(rec_times) else None
        after = max(hold_max) if hold_max else None
    else:
        rec, after = None, (float(np.max(np.abs(err[use]))) if use.any() else None)
    return {
        "target_deg": _f(target_deg),
        "rms_error_deg": _f(np.sqrt(np.mean(err[use] ** 2))) if use.any() else None,
        "max_abs_error_deg_after_release": _f(after),
        "recovery_time_s": _f(rec),
        "releases": len(rel),
        "recovered": sum(x is not None for x in rec_times),
    }


def localization_figures(tr: _Series | None, events: Events, poses: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"converged": None, "distance_at_convergence_m": None,
                           "position_rmse_m": None, "yaw_rmse_deg": None,
                           "max_position_error_m": None, "max_yaw_error_deg": None,
                           "kidnap_relocalization_s": None}
    if not poses or tr is None:
        return out
    pt = np.array([p.stamp for p in poses])
    px = np.array([p.x_m for p in poses])
    py = np.array([p.y_m for p in poses])
    pyaw = np.array([p.yaw_rad for p in poses])
    conv = np.array([bool(p.converged) for p in poses])
    tx = np.interp(pt, tr.t, tr.x_m)
    ty = np.interp(pt, tr.t, tr.y_m)
    tyaw = np.interp(pt, tr.t, np.unwrap(tr.yaw_rad))
    pos_err = np.hypot(px - tx, py - ty)
    yaw_err = _wrap_deg(np.degrees(pyaw - tyaw))
    out["converged"] = bool(conv.any())
    if not conv.any():
        return out
    k = int(np.flatnonzero(conv)[0])
    t0 = next((t for t, e in events if e == "takeoff"), float(tr.t[0]))
    seg = np.hypot(np.diff(tr.x_m), np.diff(tr.y_m))
    kid = [t for t, e in events if e == "kidnap"]
    jump = np.zeros(seg.shape, dtype=bool)  # a kidnap's teleport is not flown distance
    for t in kid:
        i = int(np.searchsorted(tr.t, t))
        jump[max(0, i - 2): i + 2] = True
    seg = np.where(jump, 0.0, seg)
    mid = tr.t[1:]
    flown = float(np.sum(seg[(mid > t0) & (mid <= pt[k])]))
    use = conv & (pt >= pt[k])
    reloc_times = []
    for t in kid:
        ok = np.flatnonzero((pt > t) & conv & (pos_err < RELOC_OK_M))
        t_ok = float(pt[ok[0]]) if ok.size else math.inf
        reloc_times.append(t_ok - t)
        use &= ~((pt >= t) & (pt < t_ok))
    out.update(
        distance_at_convergence_m=_f(flown),
        position_rmse_m=_f(np.sqrt(np.mean(pos_err[use] ** 2))) if use.any() else None,
        yaw_rmse_deg=_f(np.sqrt(np.mean(yaw_err[use] ** 2))) if use.any() else None,
        max_position_error_m=_f(np.max(pos_err[use])) if use.any() else None,
        max_yaw_error_deg=_f(np.max(np.abs(yaw_err[use]))) if use.any() else None,
    )
    if kid:  # null time + relocalized False: kidnapped and never found again
        out["kidnap_relocalization_s"] = _f(max(reloc_times))
        out["kidnap_relocalized"] = bool(all(math.isfinite(x) for x in reloc_times))
    return out


def control_figures(statuses: list[Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    ctl: dict[str, Any] = {"rate_hz": None, "period_p50_ms": None, "period_p99_ms": None,
                           "period_max_ms": None, "overruns": None}
    if len(statuses) < 3:
        return ctl, {"max_program_fraction": None}
    t = np.array([s.stamp for s in statuses])
    per = np.array([s.period_s for s in statuses[1:]]) * 1e3
    ctl.update(rate_hz=_f((len(t) - 1) / (t[-1] - t[0]), 3),
               period_p50_ms=_f(np.percentile(per, 50), 3),
               period_p99_ms=_f(np.percentile(per, 99), 3),
               period_max_ms=_f(np.max(per), 3), overruns=int(statuses[-1].overruns))
    frac = max(float(s.program_fraction) for s in statuses)
    return ctl, {"max_program_fraction": _f(frac)}


def _rate(msgs: list[Any]) -> float | None:
    if len(msgs) < 2:
        return None
    return (len(msgs) - 1) / float(msgs[-1].stamp - msgs[0].stamp)


def _altitude_yaw_sections(tr: _Series | None, ev: list[tuple[float, str]], alt_target: float,
                  yaw_target: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """(altitude, yaw) sections: measured against the truth ``tr``, or empty figures when
    there is no truth or the program never engaged (None)."""
    if tr is not None:
        return altitude_figures(tr, ev, alt_target), yaw_figures(tr, ev, yaw_target)
    return ({"target_m": alt_target, "settle_time_s": None, "rms_error_m": None,
             "max_abs_error_m": None},
            {"target_deg": yaw_target, "rms_error_deg": None,
             "max_abs_error_deg_after_release": None, "recovery_time_s": None})


def _navigation_sections(messages: list[tuple[str, Any]], by: dict[str, list[Any]],
                         ev: list[tuple[float, str]], config: dict[str, Any],
                         meta: dict[str, Any], conf: cfg.Config) -> dict[str, Any]:
    """The ``hold``, ``clearance``, ``goto`` and ``pose_loss`` sections the flight has."""
    truth = by.get("sim.truth", [])
    out: dict[str, Any] = {}
    hold = hold_figures(truth, by.get("control.status", []), ev)
    if hold is not None:
        out["hold"] = hold
    if truth:
        out["clearance"] = clearance_section(truth, config, meta)
    sps = by.get("control.setpoint", [])
    shortest = (navreport.shortest_from_config(config)  # a planner: only for go-to flights
                if any(sp.mode == "goto" for sp in sps) else None)
    goto = goto_figures(truth, sps, by.get("nav.setpoint", []), by.get("nav.path", []),
                        shortest)
    if goto is not None:  # clearance over the tour: from the first goal on
        tour = clearance_section([m for m in truth if m.stamp >= goto["per_goal"][0]["sent_s"]],
                                 config, meta)
        goto.update(min_clearance_m=tour["min_clearance_m"], collisions=tour["collisions"])
        out["goto"] = goto
    pose_loss = pose_loss_figures(messages, conf.control.position)
    if pose_loss is not None:
        out["pose_loss"] = pose_loss
    return out


def compute_report(messages: list[tuple[str, Any]], config: dict[str, Any],
                   meta: dict[str, Any]) -> dict[str, Any]:
    """The report dict of a flight.

    Args:
        messages: the flight log's (topic, message) pairs in log order.
        config: the log's configuration record (targets come from it).
        meta: the run's metadata (scenario, seed, duration, speed, cpu) from the runner.
    """
    by: dict[str, list[Any]] = {}
    for topic, m in messages:
        by.setdefault(topic, []).append(m)
    truth = by.get("sim.truth", [])
    statuses = by.get("control.status", [])
    conf = cfg.from_table(config)
    alt_target = conf.control.altitude.target_m
    yaw_target = conf.control.yaw.target_deg
    rep: dict[str, Any] = {
        "scenario": meta.get("scenario"), "seed": meta.get("seed"),
        "duration_s": meta.get("duration_s"), "speed": meta.get("speed"),
        # "lockstep": simulated time stepped by the barrier (timing figures are clock time,
        # a control tick is exactly one period); "realtime": the free-running simulator
        "mode": meta.get("mode", "realtime"),
    }
    if len(truth) >= 2:
        tr = _Series(truth, ("x_m", "y_m", "z_m", "yaw_rad"))
        ev = _events(truth)
    else:
        tr, ev = None, []
    control_on = any(s.engaged for s in statuses)
    rep["altitude"], rep["yaw"] = _altitude_yaw_sections(tr if control_on else None, ev, alt_target,
                                                yaw_target)
    rep["localization"] = (localization_figures(tr, ev, by.get("state.pose", []))
                           if tr is not None else localization_figures(tr, ev, []))
    rep["control"], rep["mixer"] = control_figures(statuses)
    rep.update(_navigation_sections(messages, by, ev, config, meta, conf))
    rep["cpu"] = _cpu_figures(meta.get("cpu", {}))
    rates = {"laser_hz": _rate(by.get("laser.scan", [])), "imu_hz": _rate(by.get("imu.sample",
                                                                              [])),
             "control_hz": _rate(statuses), "truth_hz": _rate(truth)}
    rep["rates"] = {k: _f(v, 2) for k, v in rates.items()}
    rep["realtime"] = {"wall_s": _f(meta.get("wall_s"), 2),
                       "sim_s": _f(meta.get("sim_end_s"), 2),
                       "achieved_speed": _f(_achieved(meta, rates, conf), 3)}
    rep["events"] = [[_f(t, 3), e] for t, e in ev]
    lockstep = _lockstep_figures(meta)
    if lockstep is not None:
        rep["lockstep"] = lockstep
        # the device rates cannot tell a slow lock-step run (they are exact): say what it made
        rep["realtime"]["achieved_speed"] = lockstep["achieved_speed"]
    return rep


def _cpu_figures(cpu: dict[str, Any]) -> dict[str, Any]:
    """The report's ``cpu`` section: the processes' shares first, then every other
    ``*_percent`` figure of the run's CPU accounting (per component), and its ``*_per_s``
    rates (accounting switches, the loop's selector waits), rounded."""
    out = {k: _f(cpu.get(k), 2) for k in ("process_cpu_percent", "daemon_cpu_percent",
                                          "daemon_without_sim_percent", "world_cpu_percent",
                                          "ground_cpu_percent")}
    out.update({k: _f(v, 2) for k, v in cpu.items()
                if k.endswith(("_percent", "_per_s")) and k not in out})
    return out


def _lockstep_figures(meta: dict[str, Any]) -> dict[str, Any] | None:
    """The barrier's figures of a lock-step run (None for a free-running one). Rates are
    nominal by construction; the speed the run really made is simulated seconds per wall
    second (wall-clock: varies run to run)."""
    ls = meta.get("lockstep")
    if ls is None:
        return None
    wall, sim = meta.get("wall_s"), meta.get("sim_end_s")
    return {"step_s": ls.get("step_s"), "steps": ls.get("daemon", {}).get("steps"),
            "achieved_speed": _f(sim / wall, 3) if wall and sim else None,
            "error": ls.get("daemon", {}).get("error")}


def nominal_rates(conf: cfg.Config) -> dict[str, float]:
    """The rates [Hz] a flight was configured for: the laser's scans, the IMU, the loop."""
    return {"laser_hz": 1.0 / GEOMETRIES[conf.sim.laser_model].scan_period_s,
            "imu_hz": conf.imu.rate_hz, "control_hz": conf.control.rate_hz}


def _achieved(meta: dict[str, Any], rates: dict[str, float | None],
              conf: cfg.Config) -> float | None:
    """Requested speed × the worst ratio of measured to nominal device/loop rates (≤ 1): the
    speed at which the whole system actually kept its timing."""
    speed = meta.get("speed")
    if not speed:
        return None
    ratios = [r / v for k, v in nominal_rates(conf).items()
              if (r := rates.get(k)) is not None and r > 0]
    if not ratios:
        return None
    return float(speed) * min(1.0, min(ratios))
