"""``quadd bench corpus`` — odometry and localization on every real log, as a user runs them.

Logs: every CARMEN log under ``$QUADD_DATA`` (``*.log``, ``*.log.gz``, any depth; the corrected
logs carry the reference pose of each scan) and every BreezySLAM ``.dat`` (no reference). One
configuration for all: the defaults, nothing per log.

Per log, each tool run as a subprocess of this interpreter (start-up, parsing, work, writing:
the whole-command time a user waits for):

* ``quadd odom LOG --out T.tum``, and with the ``bench`` extra the small_gicp script
  :mod:`quadd.benchmarks.gicp_odom` on the same scans, alternately first. Against the log's
  poses: the relative error of consecutive scans and of scans 10 apart (translation mean,
  median, p95 [m]; rotation median [°]), the failure rate (consecutive pairs off by more than
  :data:`FAIL_M` or :data:`FAIL_DEG`), the matches ``quadd odom`` reports flagged (degenerate,
  failed: read from its summary line), the whole-command time per scan, and the ratios
  quadd / small_gicp.
* ``quadd map build LOG`` and ``quadd localize LOG --map`` in that map (the map is in the
  log's frame, so the log's poses are the reference): the fraction of scans the filter calls
  converged, the median / p95 / max position error over those, and the confident wrong poses
  (converged and more than :data:`CONFIDENT_WRONG_M` off), read from localize's per-pose CSV.

The last row of each table is the whole corpus (errors pooled over every pair or pose, counts
summed, ratios counted as logs where quadd is no worse). Prints Markdown and writes it with
the JSON of every number to ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadd.datasets.carmen import read_any
from quadd.datasets.tum import increment_errors, read_tum

#: A consecutive pair off by more than this is a failed match [m], [°].
FAIL_M = 0.3
FAIL_DEG = 5.0
#: A converged pose farther than this from the reference is a confident wrong pose [m].
CONFIDENT_WRONG_M = 0.5
#: The "apart" of the second relative-error column [scans].
APART = 10


@dataclass(frozen=True)
class LogEntry:
    """One log of the corpus: its name (path under the data folder), path and format."""

    name: str
    path: Path
    fmt: str


@dataclass
class OdomResult:
    """One odometry tool on one log: wall time [s] and the per-pair errors (None without a
    reference): translation [m] and rotation [rad] of consecutive and ``APART`` pairs."""

    wall_s: float
    scans: int
    flags: dict[str, int | None] = field(default_factory=dict)
    t1: np.ndarray | None = None
    r1: np.ndarray | None = None
    t10: np.ndarray | None = None
    r10: np.ndarray | None = None


@dataclass
class MclResult:
    """``quadd localize`` on one log: wall time [s], scans, the converged flags and the
    position errors [m] of the scans with an estimate (CSV rows)."""

    wall_s: float
    scans: int
    converged: np.ndarray
    error_m: np.ndarray


def data_dir() -> Path:
    """``$QUADD_DATA``, else ``shared/data`` beside the repository."""
    env = os.environ.get("QUADD_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def discover(data: Path) -> list[LogEntry]:
    """Every CARMEN log and BreezySLAM ``.dat`` under ``data``, sorted by name."""
    out = []
    for p in sorted(data.rglob("*")):
        if not p.is_file():
            continue
        name = p.relative_to(data).as_posix()
        if p.name.endswith((".log", ".log.gz")):
            out.append(LogEntry(name, p, "carmen"))
        elif p.suffix == ".dat":
            out.append(LogEntry(name, p, "breezyslam"))
    return out


def _timed(cmd: list[str]) -> tuple[float, str]:
    """(wall time [s], stdout) of ``cmd``; raises RuntimeError with its stderr on failure."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr.strip()}")
    return wall, proc.stdout


def _quadd(*args: str) -> list[str]:
    return [sys.executable, "-m", "quadd", *args]


def pair_errors(est: np.ndarray, ref: np.ndarray, delta: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(translation [m], rotation [rad]) error of every pair i → i + delta (empty when the
    log is shorter)."""
    if est.shape[0] <= delta:
        return np.zeros(0), np.zeros(0)
    te, re_, _ = increment_errors(est, ref, delta)
    return te, re_


def parse_flags(stdout: str) -> dict[str, int | None]:
    """The counts of flagged matches in ``quadd odom``'s summary line ("N degenerate",
    "N failed"; None when the line does not say)."""
    out: dict[str, int | None] = {}
    for key in ("degenerate", "failed"):
        m = re.search(rf"(\d+) {key}", stdout)
        out[key] = int(m.group(1)) if m else None
    return out


def _errors_into(res: OdomResult, tum: Path, ref: np.ndarray | None) -> OdomResult:
    if ref is not None:
        _, poses = read_tum(tum)
        res.t1, res.r1 = pair_errors(poses, ref, 1)
        res.t10, res.r10 = pair_errors(poses, ref, APART)
    return res


def run_odometry(entry: LogEntry, tmp: Path, ref: np.ndarray | None, scans: int, n: int,
                 gicp: bool, gicp_first: bool) -> dict[str, OdomResult]:
    """``quadd odom`` and (``gicp``) the small_gicp script on ``entry``, in the given order."""
    lim = ["--scans", str(scans)] if scans > 0 else []
    order = ["quadd", "small_gicp"] if gicp else ["quadd"]
    if gicp and gicp_first:
        order.reverse()
    out = {}
    for who in order:
        tum = tmp / f"{who}.tum"
        if who == "quadd":
            wall, stdout = _timed(_quadd("odom", str(entry.path), "--format", entry.fmt,
                                         "--out", str(tum), *lim))
            res = OdomResult(wall, n, parse_flags(stdout))
        else:
            wall, _ = _timed([sys.executable, "-m", "quadd.benchmarks.gicp_odom",
                              str(entry.path), str(tum), "--format", entry.fmt, *lim])
            res = OdomResult(wall, n)
        out[who] = _errors_into(res, tum, ref)
    return out


def run_mcl(entry: LogEntry, tmp: Path, ref: np.ndarray, scans: int) -> MclResult:
    """``quadd map build`` of the whole log, then ``quadd localize`` of its first ``scans``
    (0: all) in that map; errors from localize's per-pose CSV against ``ref``."""
    lim = ["--scans", str(scans)] if scans > 0 else []
    yaml = tmp / "map.yaml"
    _timed(_quadd("map", "build", str(entry.path), "--out", str(yaml)))
    tum, csv_path = tmp / "loc.tum", tmp / "loc.csv"
    wall, _ = _timed(_quadd("localize", str(entry.path), "--map", str(yaml), "--out",
                            str(tum), "--csv", str(csv_path), *lim))
    rows, est = read_pose_csv(csv_path), read_tum(tum)[1]
    idx = np.array([r[0] for r in rows], dtype=np.int64)
    conv = np.array([r[1] for r in rows], dtype=bool)
    err = np.hypot(*(est[:, :2] - ref[idx, :2]).T) if idx.size else np.zeros(0)
    return MclResult(wall, ref.shape[0], conv, err)


def read_pose_csv(path: Path) -> list[tuple[int, bool]]:
    """(scan index, converged) of every row of ``quadd localize``'s per-pose CSV."""
    with path.open(encoding="ascii", newline="") as f:
        return [(int(r["scan"]), r["converged"] == "1") for r in csv.DictReader(f)]


def _stats(t: np.ndarray | None, r: np.ndarray | None) -> dict[str, float] | None:
    if t is None or r is None or t.size == 0:
        return None
    return {"mean_m": float(t.mean()), "median_m": float(np.median(t)),
            "p95_m": float(np.percentile(t, 95)), "rot_median_deg": float(np.degrees(
                np.median(r)))}


def _fail(t: np.ndarray | None, r: np.ndarray | None) -> float | None:
    if t is None or r is None or t.size == 0:
        return None
    return float(np.mean((t > FAIL_M) | (r > math.radians(FAIL_DEG))))


def odom_summary(rs: list[OdomResult]) -> dict[str, object]:
    """The numbers of one tool over the logs ``rs`` (one log: its row; several: pooled)."""
    def cat(attr: str) -> np.ndarray | None:
        arrs = [getattr(r, attr) for r in rs if getattr(r, attr) is not None]
        return np.concatenate(arrs) if arrs else None

    t1, r1, t10, r10 = cat("t1"), cat("r1"), cat("t10"), cat("r10")
    scans = sum(r.scans for r in rs)
    flags: dict[str, int | None] = {}
    for key in ("degenerate", "failed"):
        vals = [r.flags.get(key) for r in rs]
        flags[key] = None if any(v is None for v in vals) or not vals else \
            sum(v for v in vals if v is not None)
    return {"scans": scans, "consecutive": _stats(t1, r1), f"apart_{APART}": _stats(t10, r10),
            "failure_rate": _fail(t1, r1), "flags": flags,
            "ms_per_scan": 1e3 * sum(r.wall_s for r in rs) / max(scans, 1)}


def mcl_summary(rs: list[MclResult]) -> dict[str, object]:
    """Converged fraction, error over the converged poses, confident wrong poses (pooled)."""
    scans = sum(r.scans for r in rs)
    conv = np.concatenate([r.converged for r in rs]) if rs else np.zeros(0, bool)
    err = np.concatenate([r.error_m for r in rs]) if rs else np.zeros(0)
    ec = err[conv]
    return {"scans": scans, "converged_fraction": float(conv.sum() / max(scans, 1)),
            "median_m": float(np.median(ec)) if ec.size else None,
            "p95_m": float(np.percentile(ec, 95)) if ec.size else None,
            "max_m": float(ec.max()) if ec.size else None,
            "confident_wrong": int(np.sum(ec > CONFIDENT_WRONG_M)),
            "ms_per_scan": 1e3 * sum(r.wall_s for r in rs) / max(scans, 1)}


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
    out["ms_per_scan"] = _ratio(q["ms_per_scan"], g["ms_per_scan"])  # type: ignore[arg-type]  # float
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
                  "| whole command per scan |", "|---|---|---|---|---|"]
        for n, r in rows:
            assert isinstance(r, dict)
            lines.append(f"| {n} | " + " | ".join(_m(r[k], ".2f") for k in
                                                  ("median_m", "mean_m", "failure_rate",
                                                   "ms_per_scan")) + " |")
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


def _ratio_summary(report: dict[str, dict[str, object]]) -> dict[str, object]:
    """Per ratio: logs where quadd is no worse (≤ 1) out of the logs that have it."""
    out: dict[str, object] = {}
    rs = [r for r in (v.get("ratios") for v in report.values()) if isinstance(r, dict)]
    for key in ("median_m", "mean_m", "failure_rate", "ms_per_scan"):
        vals = [r[key] for r in rs if r[key] is not None]
        out[key] = f"{sum(v <= 1 for v in vals)} of {len(vals)} logs ≤ 1" if vals else None
    return out


def run_corpus(entries: list[LogEntry], scans: int, gicp: bool, mcl: bool
               ) -> dict[str, dict[str, object]]:
    """Every measurement of every log (see the module docstring), plus the "all" row."""
    report: dict[str, dict[str, object]] = {}
    per_tool: dict[str, list[OdomResult]] = {}
    mcls: list[MclResult] = []
    for k, e in enumerate(entries):
        logs = list(read_any(e.path, e.fmt))
        if scans > 0:
            logs = logs[:scans]
        ref = np.array([s.pose for s in logs]) if logs and logs[0].pose is not None else None
        with tempfile.TemporaryDirectory(prefix="quadd-corpus-") as td:
            odo = run_odometry(e, Path(td), ref, scans, len(logs), gicp, gicp_first=k % 2 == 1)
            entry: dict[str, object] = {"scans": len(logs), "reference": ref is not None,
                                        "odometry": {w: odom_summary([r])
                                                     for w, r in odo.items()}}
            for w, r in odo.items():
                per_tool.setdefault(w, []).append(r)
            if "small_gicp" in odo:
                s = entry["odometry"]
                assert isinstance(s, dict)
                entry["ratios"] = ratios(s["quadd"], s["small_gicp"])
            if mcl and ref is not None:
                m = run_mcl(e, Path(td), ref, scans)
                mcls.append(m)
                entry["mcl"] = mcl_summary([m])
        report[e.name] = entry
        _progress(e.name, entry)
    total: dict[str, object] = {"odometry": {w: odom_summary(r) for w, r in per_tool.items()}}
    if "small_gicp" in per_tool:
        total["ratios"] = _ratio_summary(report)
    if mcls:
        total["mcl"] = mcl_summary(mcls)
    report[f"all {len(entries)} logs"] = total
    return report


def _progress(name: str, entry: dict[str, object]) -> None:
    od = entry["odometry"]
    assert isinstance(od, dict)
    parts = [f"{w} {float(s['ms_per_scan']):.1f} ms/scan" for w, s in od.items()]
    m = entry.get("mcl")
    if isinstance(m, dict):
        parts.append(f"MCL {100 * m['converged_fraction']:.0f} % converged, "
                     f"{m['confident_wrong']} confident wrong")
    print(f"{name}: {entry['scans']} scans; " + "; ".join(parts), file=sys.stderr, flush=True)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("corpus", help="odometry and MCL on every real log vs small_gicp")
    p.add_argument("--logs", nargs="*", default=None, metavar="SUBSTRING",
                   help="only the logs whose name contains one of these")
    p.add_argument("--scans", type=int, default=0, help="first N scans of each log (0: all)")
    p.add_argument("--skip-mcl", action="store_true", help="no map build / localize")
    p.add_argument("--skip-gicp", action="store_true", help="no small_gicp comparison")
    p.add_argument("--out", default="corpus", metavar="STEM",
                   help="write STEM.md and STEM.json (default: corpus)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    data = data_dir()
    entries = discover(data)
    if args.logs:
        entries = [e for e in entries if any(s in e.name for s in args.logs)]
    if not entries:
        print(f"quadd bench corpus: no log under {data} (set $QUADD_DATA)", file=sys.stderr)
        return 1
    gicp = not args.skip_gicp
    if gicp:
        try:
            import small_gicp  # noqa: F401
        except ImportError:
            print("small_gicp is not installed (pip install 'quadd[bench]'): comparison "
                  "skipped", file=sys.stderr)
            gicp = False
    try:
        report = run_corpus(entries, args.scans, gicp, not args.skip_mcl)
    except RuntimeError as exc:
        print(f"quadd bench corpus: {exc}", file=sys.stderr)
        return 1
    lines = markdown(report)
    print("\n".join(lines))
    Path(f"{args.out}.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    Path(f"{args.out}.json").write_text(json.dumps(report, indent=1, default=_json) + "\n",
                                        encoding="utf-8")
    return 0


def _json(v: object) -> object:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON: {type(v)}")
