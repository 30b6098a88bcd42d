"""``quadd bench corpus`` — odometry and localization on every real log, as a user runs them.

Logs: every CARMEN log under ``$QUADD_DATA`` (``*.log``, ``*.log.gz``, any depth) and every
BreezySLAM ``.dat``. A corrected log's poses (its file name says so:
:func:`~quadd.datasets.carmen.is_corrected_log`) are the reference of each scan; a raw log's
poses are wheel odometry and a BreezySLAM file has none, so those two get the timing and the
flags only (no errors, no MCL), as ``quadd localize`` reports no error against them. One
configuration for all: the defaults, nothing per log.

Per log, each tool run as a subprocess of this interpreter (start-up, parsing, work, writing:
the whole-command time a user waits for):

* ``quadd odom LOG --out T.tum``, and with the ``bench`` extra the small_gicp script
  :mod:`quadd.benchmarks.gicp_odom` on the same scans, ``--repeats`` times each, alternately
  first (the order reverses every round, and the first round's order alternates between
  logs): the time of each is the median over its runs, as wall time and as the CPU time
  (user + system) the process used. Against the log's
  poses: the relative error of consecutive scans and of scans 10 apart (translation mean,
  median, p95 [m]; rotation median [°]), the failure rate (consecutive pairs off by more than
  :data:`FAIL_M` or :data:`FAIL_DEG`), the matches ``quadd odom`` reports flagged (degenerate,
  failed: read from its summary line), the whole-command time per scan, and the ratios
  quadd / small_gicp.
* ``quadd map build LOG`` and ``quadd localize LOG --map`` in that map (the map is in the
  log's frame, so the log's poses are the reference): the fraction of scans the filter calls
  converged, the median / p95 / max position error over those, and the confident wrong poses
  (converged and more than :data:`CONFIDENT_WRONG_M` off), read from localize's per-pose CSV.

Before timing, the quadd package is byte-compiled (:func:`byte_compile`), as an installed
package is. The last row of each table is the whole corpus (errors pooled over every pair or
pose, counts summed, ratios counted as logs where quadd is no worse). Prints Markdown and
writes it with the JSON of every number to ``--out``.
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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quadd.benchmarks.corpus_table import (
    APART,
    CONFIDENT_WRONG_M,
    FAIL_DEG,
    FAIL_M,
    markdown,
    ratio_summary,
    ratios,
)
from quadd.cli._args import count, positive_int
from quadd.datasets.carmen import SkippedLines, is_corrected_log, log_reference, read_any
from quadd.datasets.tum import increment_errors, read_tum


@dataclass(frozen=True)
class LogEntry:
    """One log of the corpus: its name (path under the data folder), path and format."""

    name: str
    path: Path
    fmt: str


@dataclass
class OdomResult:
    """One odometry tool on one log: wall time [s] and the per-pair errors (None without a
    reference): translation [m] and rotation [rad] of consecutive and ``APART`` pairs; the
    CPU time (user + system) [s] of the process."""

    wall_s: float
    scans: int
    flags: dict[str, int | None] = field(default_factory=dict)
    t1: np.ndarray | None = None
    r1: np.ndarray | None = None
    t10: np.ndarray | None = None
    r10: np.ndarray | None = None
    cpu_s: float = math.nan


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


def _timed(cmd: list[str]) -> tuple[float, float, str]:
    """(wall time [s], CPU time (user + system) [s] of the process, stdout) of ``cmd``;
    raises RuntimeError with its stderr on failure."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)  # the child's own resource usage
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout = out.read().decode("utf-8", "replace")
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: "
                               f"{err.read().decode('utf-8', 'replace').strip()}")
    return wall, usage.ru_utime + usage.ru_stime, stdout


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
                 gicp: bool, gicp_first: bool, repeats: int = 1) -> dict[str, OdomResult]:
    """``quadd odom`` and (``gicp``) the small_gicp script on ``entry``, ``repeats`` rounds,
    the first in the given order and each next one in the reverse of the previous; times are
    the medians over the rounds."""
    lim = ["--scans", str(scans)] if scans > 0 else []
    order = ["quadd", "small_gicp"] if gicp else ["quadd"]
    if gicp and gicp_first:
        order.reverse()
    cmds = {"quadd": _quadd("odom", str(entry.path), "--format", entry.fmt, "--out",
                            str(tmp / "quadd.tum"), *lim),
            "small_gicp": [sys.executable, "-m", "quadd.benchmarks.gicp_odom", str(entry.path),
                           str(tmp / "small_gicp.tum"), "--format", entry.fmt, *lim]}
    runs: dict[str, list[tuple[float, float, str]]] = {w: [] for w in order}
    for _ in range(max(1, repeats)):
        for who in order:
            runs[who].append(_timed(cmds[who]))
        order.reverse()
    out = {}
    for who, rs in runs.items():
        wall = float(np.median([r[0] for r in rs]))
        cpu = float(np.median([r[1] for r in rs]))
        flags = parse_flags(rs[-1][2]) if who == "quadd" else {}
        out[who] = _errors_into(OdomResult(wall, n, flags, cpu_s=cpu), tmp / f"{who}.tum", ref)
    return out


def run_mcl(entry: LogEntry, tmp: Path, ref: np.ndarray, scans: int) -> MclResult:
    """``quadd map build`` of the whole log, then ``quadd localize`` of its first ``scans``
    (0: all) in that map; errors from localize's per-pose CSV against ``ref``."""
    lim = ["--scans", str(scans)] if scans > 0 else []
    yaml = tmp / "map.yaml"
    _timed(_quadd("map", "build", str(entry.path), "--out", str(yaml)))
    tum, csv_path = tmp / "loc.tum", tmp / "loc.csv"
    wall, _, _ = _timed(_quadd("localize", str(entry.path), "--map", str(yaml), "--out",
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
            "ms_per_scan": 1e3 * sum(r.wall_s for r in rs) / max(scans, 1),
            "cpu_ms_per_scan": 1e3 * sum(r.cpu_s for r in rs) / max(scans, 1)}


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


def measure_log(k: int, e: LogEntry, scans: int, gicp: bool, mcl: bool, repeats: int = 1
                ) -> tuple[dict[str, object], dict[str, OdomResult], MclResult | None]:
    """Every measurement of log ``e`` (the ``k``-th: odd ones run small_gicp first): its
    report entry, the odometry results per tool (``repeats`` rounds) and the MCL result
    (None: not run)."""
    logs = list(read_any(e.path, e.fmt, SkippedLines()))  # the scans `quadd odom` reads
    if scans > 0:
        logs = logs[:scans]
    ref = log_reference(logs) if is_corrected_log(e.path) else None
    m = None
    with tempfile.TemporaryDirectory(prefix="quadd-corpus-") as td:
        odo = run_odometry(e, Path(td), ref, scans, len(logs), gicp, k % 2 == 1, repeats)
        summ = {w: odom_summary([r]) for w, r in odo.items()}
        entry: dict[str, object] = {"scans": len(logs), "reference": ref is not None,
                                    "odometry": summ}
        if "small_gicp" in summ:
            entry["ratios"] = ratios(summ["quadd"], summ["small_gicp"])
        if mcl and ref is not None:
            m = run_mcl(e, Path(td), ref, scans)
            entry["mcl"] = mcl_summary([m])
    _progress(e.name, entry)
    return entry, odo, m


def run_corpus(entries: list[LogEntry], scans: int, gicp: bool, mcl: bool, jobs: int = 1,
               repeats: int = 1) -> dict[str, dict[str, object]]:
    """Every measurement of every log (see the module docstring), ``jobs`` logs at a time,
    plus the "all" row."""
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        done = list(pool.map(lambda ke: measure_log(ke[0], ke[1], scans, gicp, mcl, repeats),
                             enumerate(entries)))
    report: dict[str, dict[str, object]] = {}
    per_tool: dict[str, list[OdomResult]] = {}
    mcls: list[MclResult] = []
    for e, (entry, odo, m) in zip(entries, done, strict=True):
        report[e.name] = entry
        for w, r in odo.items():
            per_tool.setdefault(w, []).append(r)
        if m is not None:
            mcls.append(m)
    total: dict[str, object] = {"odometry": {w: odom_summary(r) for w, r in per_tool.items()}}
    if "small_gicp" in per_tool:
        total["ratios"] = ratio_summary(report)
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
    p.add_argument("--scans", type=count, default=0, help="first N scans of each log (0: all)")
    p.add_argument("--skip-mcl", action="store_true", help="no map build / localize")
    p.add_argument("--skip-gicp", action="store_true", help="no small_gicp comparison")
    p.add_argument("--repeats", type=positive_int, default=3,
                   help="runs of each odometry command per log, alternated; times are the "
                   "medians (default 3)")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="logs measured at a time (1: the timing is not shared; default 1)")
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
    byte_compile()
    try:
        report = run_corpus(entries, args.scans, gicp, not args.skip_mcl, args.jobs,
                            args.repeats)
    except RuntimeError as exc:
        print(f"quadd bench corpus: {exc}", file=sys.stderr)
        return 1
    lines = markdown(report)
    print("\n".join(lines))
    Path(f"{args.out}.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    Path(f"{args.out}.json").write_text(json.dumps(report, indent=1, default=_json) + "\n",
                                        encoding="utf-8")
    return 0


def byte_compile() -> bool:
    """Byte-compile the quadd package the timed commands import, as installing it does (pip
    compiles every module; an editable install run with ``PYTHONDONTWRITEBYTECODE`` set would
    otherwise compile each imported module at every start). Both tools import quadd, so both
    start as an installed package starts. False when some module could not be written (a
    read-only install: it is compiled already)."""
    import compileall

    import quadd

    return bool(compileall.compile_dir(Path(quadd.__file__).parent, quiet=2))


def _json(v: object) -> object:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"not JSON: {type(v)}")
