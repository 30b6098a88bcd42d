"""``quadd bench cli`` — start-up time of the command line (target: ``quadd --version`` ≤ 0.15 s).

Like hyperfine: each case is a fresh process, timed from ``fork`` to its exit (wall time), run
``--repeat`` times in rounds that alternate the cases, so a load that comes and goes on a shared
machine touches every case alike. The baseline is a bare ``python -c 1`` of the same interpreter
in the same rounds: the difference to it is what quadd's own imports and parsing cost, the
ratio says how much of a start-up is quadd's.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from quadd.benchmarks.timing import median_ms, p95_ms
from quadd.cli._args import positive_int

TARGET_S = 0.15


def _quadd() -> list[str]:
    """The installed ``quadd`` console script beside this interpreter (what a user runs), else
    ``python -m quadd``."""
    script = os.path.join(os.path.dirname(sys.executable), "quadd")
    return [script] if os.access(script, os.X_OK) else [sys.executable, "-m", "quadd"]


def cases() -> dict[str, list[str]]:
    """Label → command line of every case timed, the baseline first."""
    q = _quadd()
    return {"python -c 1 (baseline)": [sys.executable, "-c", "1"],
            "quadd --version": [*q, "--version"],
            "quadd --help": [*q, "--help"],
            "quadd config check -q": [*q, "config", "check", "-q"]}


def time_process(argv: list[str]) -> float:
    """Wall time [s] of one run of ``argv`` (output discarded; a failure raises)."""
    t0 = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def measure(repeat: int, warmup: int = 2) -> dict[str, list[float]]:
    """Label → ``repeat`` wall times [s], measured in alternating rounds after ``warmup``
    untimed rounds (the page cache and the interpreter's .pyc files warm)."""
    todo = cases()
    samples: dict[str, list[float]] = {k: [] for k in todo}
    for r in range(warmup + repeat):
        for label, argv in todo.items():
            t = time_process(argv)
            if r >= warmup:
                samples[label].append(t)
    return samples


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("cli", help="start-up time of quadd --version/--help/config check")
    p.add_argument("--repeat", type=positive_int, default=30, help="timed runs per case")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    samples = measure(args.repeat)
    load = os.getloadavg()
    print(f"command-line start-up, {args.repeat} alternating runs per case "
          f"(load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores)")
    base = median_ms(next(iter(samples.values())))
    for label, ts in samples.items():
        med = median_ms(ts)
        line = f"  {label:24s} median {med:6.1f} ms  p95 {p95_ms(ts):6.1f} ms"
        if med != base:
            line += f"  baseline +{med - base:5.1f} ms  ({med / base:4.2f}x)"
        if label == "quadd --version":
            verdict = "meets" if med <= TARGET_S * 1e3 else "MISSES"
            line += f"  {verdict} the {TARGET_S:.2f} s target"
        print(line)
    return 0
