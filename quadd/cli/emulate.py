"""``quadd emulate DEVICE …`` — one device emulator standalone, for any client to talk to.

Each device's emulator module (``quadd.sim.emulators.<device>``) adds its own sub-parser with
``register_cli(subparsers)``; a device whose emulator is not built yet simply has no entry.
"""

from __future__ import annotations

import argparse
import importlib

#: The emulated devices, in help order.
DEVICES = ("hokuyo", "xsens", "mikrokopter")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("emulate", help="run one device emulator (pty, or TCP for the Hokuyo)")
    dsub = p.add_subparsers(dest="device", metavar="DEVICE", required=True)
    for device in DEVICES:
        try:
            mod = importlib.import_module(f"quadd.sim.emulators.{device}")
        except ModuleNotFoundError as exc:
            if exc.name != f"quadd.sim.emulators.{device}":
                raise  # a missing dependency of a built emulator is a real error
            continue
        if hasattr(mod, "register_cli"):
            mod.register_cli(dsub)
