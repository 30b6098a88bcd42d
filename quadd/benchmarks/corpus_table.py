"""The tables of ``quadd bench corpus``: Markdown rows of its report and the ratios."""

from __future__ import annotations

import math

#: A consecutive pair off by more than this is a failed match [m], [°].
FAIL_M = 0.3
FAIL_DEG = 5.0
#: A converged pose farther than this from the reference is a confident wrong pose [m].
CONFIDENT_WRONG_M = 0.5
#: The "apart" of the second relative-error column [scans].
APART = 10


def _m(v: object, fmt: str = ".3f") -> str:
    """A number in ``fmt``, a text as it is, None as a dash."""
    if v is None:
        return "—"
    return v if isinstance(v, str) else format(v, fmt)


def _odom_cells(s: dict[str, object]) -> str:
    c, a = s["consecutive"], s[f"apart_{APART}"]
    f = s["flags"]
    assert isinstance(f, dict)
    err = "— (no reference) | — | — | —" if not isinstance(c, dict) else (
        f"{c['mean_m']:.3f} / {c['median_m']:.3f} / {c['p95_m']:.3f} | "
        f"{c['rot_median_deg']:.2f} | "
        + (f"{a['mean_m']:.3f} / {a['median_m']:.3f} / {a['p95_m']:.3f}"
           if isinstance(a, dict) else "—")
        + f" | {100 * float(s['failure_rate']):.1f} %")  # type: ignore[arg-type]  # set with c
    flags = " / ".join(_m(f.get(k), "d") for k in ("degenerate", "failed"))
    return f"{err} | {flags} | {float(s['ms_per_scan']):.2f} |"  # type: ignore[arg-type]


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None:
        return None
    if b == 0:
        return 1.0 if a == 0 else math.inf
    return a / b


def ratios(q: dict[str, object], g: dict[str, object]) -> dict[str, float | None]:
    """quadd / small_gicp of the consecutive median and mean, the failure rate and the
    time per scan (< 1: quadd is better; None without a reference)."""
    qc, gc = q["consecutive"], g["consecutive"]
    out: dict[str, float | None] = {}
    for key in ("median_m", "mean_m"):
        out[key] = _ratio(qc[key], gc[key]) if isinstance(qc, dict) and isinstance(gc, dict) \
            else None
    out["failure_rate"] = _ratio(q["failure_rate"], g["failure_rate"])  # type: ignore[arg-type]  # float | None
    for key in ("ms_per_scan", "cpu_ms_per_scan"):
        out[key] = _ratio(q.get(key), g.get(key))  # type: ignore[arg-type]  # float
    return out


def markdown(report: dict[str, dict[str, object]]) -> list[str]:
    """The report's tables: odometry per log and tool, the ratios, MCL; last row: all."""
    names = list(report)
    lines = ["| log | tool | scans | consecutive error mean / median / p95 [m] | rotation "
             f"median [°] | {APART} apart mean / median / p95 [m] | failures (> {FAIL_M} m or "
             f"> {FAIL_DEG:g}°) | flagged degenerate / failed | whole command [ms/scan] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        for who, s in report[name]["odometry"].items():  # type: ignore[attr-defined]
            lines.append(f"| {name} | {who} | {s['scans']} | {_odom_cells(s)}")
    rows = [(n, report[n]["ratios"]) for n in names if report[n].get("ratios")]
    if rows:
        lines += ["", "| log | quadd / small_gicp: consecutive median | mean | failure rate "
                  "| whole command per scan | its CPU time |", "|---|---|---|---|---|---|"]
        for n, r in rows:
            assert isinstance(r, dict)
            lines.append(f"| {n} | " + " | ".join(_m(r.get(k), ".2f") for k in
                                                  ("median_m", "mean_m", "failure_rate",
                                                   "ms_per_scan", "cpu_ms_per_scan")) + " |")
    mrows = [(n, report[n]["mcl"]) for n in names if isinstance(report[n].get("mcl"), dict)]
    if mrows:
        lines += ["", "| log | scans | converged | error over the converged poses median / "
                  f"p95 / max [m] | confident wrong (> {CONFIDENT_WRONG_M} m) | localize "
                  "[ms/scan] |", "|---|---|---|---|---|---|"]
        for n, m in mrows:
            assert isinstance(m, dict)
            lines.append(f"| {n} | {m['scans']} | {100 * m['converged_fraction']:.1f} % | "
                         f"{_m(m['median_m'])} / {_m(m['p95_m'])} / {_m(m['max_m'])} | "
                         f"{m['confident_wrong']} | {m['ms_per_scan']:.2f} |")
    return lines


def ratio_summary(report: dict[str, dict[str, object]]) -> dict[str, object]:
    """Per ratio: logs where quadd is no worse (≤ 1) out of the logs that have it."""
    out: dict[str, object] = {}
    rs = [r for r in (v.get("ratios") for v in report.values()) if isinstance(r, dict)]
    for key in ("median_m", "mean_m", "failure_rate", "ms_per_scan", "cpu_ms_per_scan"):
        vals = [r[key] for r in rs if r.get(key) is not None]
        out[key] = f"{sum(v <= 1 for v in vals)} of {len(vals)} logs ≤ 1" if vals else None
    return out


