"""``quadd bench NAME`` — benchmarks run by hand (one module per benchmark)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import quadd.benchmarks


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bench", help="run a benchmark by hand (medians, with a baseline)")
    bsub = p.add_subparsers(dest="bench_command", metavar="NAME", required=True)
    for info in sorted(pkgutil.iter_modules(quadd.benchmarks.__path__), key=lambda i: i.name):
        mod = importlib.import_module(f"quadd.benchmarks.{info.name}")
        if hasattr(mod, "register"):
            mod.register(bsub)
