"""Whole-command time per scan: ``quadd odom LOG --out T.tum`` against bench/gicp_odom.py.

    .venv/bin/python bench/odom_speed.py [--rounds 3] [--logs NAME ...]

Each command runs end to end as a subprocess (interpreter start-up, imports, log parsing,
matching, writing the TUM file); the two alternate, ``--rounds`` times per log. Printed per
log: the median wall time and the median CPU time (user + system of the child) per scan of
each, and quadd's ratio to small_gicp. On a shared machine the CPU time is the steadier figure.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from quadd.datasets.carmen import read_scans

HERE = Path(__file__).resolve().parent
BIN = Path(sys.executable).parent


def _timed(cmd: list[str]) -> tuple[float, float]:
    """(wall [s], child CPU [s]) of one run of ``cmd``; raises if it fails."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--logs", nargs="*", default=None, help="log name substrings to keep")
    args = ap.parse_args()
    data = Path(os.environ.get("QUADD_DATA", "/work/shared/data"))
    logs = sorted(p for p in data.rglob("*.log.gz") if "corrected" in p.name)
    print("| log | scans | quadd wall [ms/scan] | small_gicp wall | quadd CPU [ms/scan] | "
          "small_gicp CPU | CPU ratio |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "t.tum")
        for log in logs:
            if args.logs and not any(k in log.name for k in args.logs):
                continue
            n = sum(1 for _ in read_scans(log))
            cmds = {"quadd": [str(BIN / "quadd"), "odom", str(log), "--out", out],
                    "gicp": [sys.executable, str(HERE / "gicp_odom.py"), str(log), "--out", out]}
            runs: dict[str, list[tuple[float, float]]] = {"quadd": [], "gicp": []}
            for _ in range(args.rounds):
                for name, cmd in cmds.items():
                    runs[name].append(_timed(cmd))
            med = {k: np.median(np.array(v), axis=0) * 1e3 / n for k, v in runs.items()}
            print(f"| {log.name.replace('-corrected.log.gz', '')} | {n} | "
                  f"{med['quadd'][0]:.1f} | {med['gicp'][0]:.1f} | {med['quadd'][1]:.1f} | "
                  f"{med['gicp'][1]:.1f} | {med['quadd'][1] / med['gicp'][1]:.2f} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
