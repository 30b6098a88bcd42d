"""``quadd sim`` — fly a scenario in the simulator with the real daemon over pseudo-terminals."""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path
from typing import Any

from quadd.cli._args import finite_float, positive_float


def _new_run_dir() -> Path:
    """A fresh ``./quadd-sim-<timestamp>[-N]/``, created here: two runs started in the same
    second from one directory get their own (a shared one would interleave their flight logs)."""
    stem = f"quadd-sim-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    for n in range(1000):
        path = Path(stem if n == 0 else f"{stem}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise SystemExit(f"quadd sim: no free run directory {stem}-N in {Path.cwd()}")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="fly a simulated scenario (default: the paper's §5)",
                       description="Run the world, the device emulators and the daemon; print "
                       "a summary; write the flight log, report and plots.")
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                   help="bundled scenario name or a scenario TOML file (default: paper)")
    p.add_argument("--list", action="store_true", help="list the bundled scenarios and exit")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's)")
    p.add_argument("--speed", type=finite_float, default=1.0, metavar="K",
                   help="run the simulated clock K× real time (default 1); in lock-step at "
                   "most K× (0 = as fast as it goes)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="deterministic (the default, unless the scenario runs MCL off "
                      "board): the world steps the daemon's clock through a barrier (same "
                      "seed, same report); timing figures are then simulated time")
    mode.add_argument("--realtime", action="store_true",
                      help="free-running: the daemon on real time, measuring its true timing")
    p.add_argument("--step", type=positive_float, default=None, metavar="S",
                   help="lock-step barrier step [s of simulated time] (default: the config's "
                   "sim.lockstep_step_s, 0.005)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory for log, config and report "
                   "(default ./quadd-sim-<timestamp>/)")
    p.add_argument("--report", default=None, metavar="FILE", help="also write the report here")
    p.add_argument("--plots", default=None, metavar="DIR", help="write Fig. 3/4 PNGs here")
    p.add_argument("--telemetry", action="append", default=[], metavar="HOST:PORT",
                   help="add a telemetry peer (repeatable)")
    p.add_argument("--no-status", action="store_true", help="no live status line")
    p.set_defaults(func=_run)


def _output_error(args: argparse.Namespace) -> str | None:
    """Why an output the command line names cannot be written (the run and plot directories
    are made, with their parents, when missing), or None; checked before the flight."""
    for opt, path in (("--out", args.out), ("--plots", args.plots)):
        if path and Path(path).exists() and not Path(path).is_dir():
            return f"{opt} {path}: exists and is not a directory"
    if args.report and Path(args.report).is_dir():
        return f"--report {args.report}: is a directory"
    return None


def _fmt(v: object) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def summary(report: dict[str, Any]) -> str:
    """The report as an aligned text table (one line per figure)."""
    lines = [f"scenario {report.get('scenario')}  seed {report.get('seed')}  "
             f"duration {_fmt(report.get('duration_s'))} s  speed {_fmt(report.get('speed'))}"
             f"  mode {report.get('mode', 'realtime')}"]
    for section in ("altitude", "yaw", "localization", "hold", "clearance", "control", "mixer",
                    "cpu", "rates", "realtime", "lockstep"):
        vals = report.get(section) or {}
        for k, v in vals.items():
            lines.append(f"  {section + '.' + k:<44} {_fmt(v)}")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from quadd import cpu
    from quadd.logsetup import configure
    from quadd.sim.runner import SimError, SimOptions, run_sim
    from quadd.sim.scenario import bundled

    # the daemon's info events would bury the status line: warnings only unless asked
    configure(level=args.log_level or "warning", fmt=args.log_format or "auto")

    if args.list:
        for name in bundled():
            print(name)
        return 0
    if not (args.speed > 0 or (not args.realtime and args.speed == 0)):
        print("--speed must be > 0 (0 = flat out, in lock-step only)", file=sys.stderr)
        return 2
    why = _output_error(args)
    if why is not None:
        print(f"quadd sim: {why}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else _new_run_dir()
    tty = sys.stderr.isatty() and not args.no_status

    def status(line: str) -> None:
        sys.stderr.write("\r" + line[:150].ljust(150) if tty else "")
        sys.stderr.flush()

    opts = SimOptions(scenario=args.scenario, out_dir=out, duration_s=args.duration,
                      speed=args.speed, seed=args.seed, telemetry=tuple(args.telemetry),
                      report_path=Path(args.report) if args.report else None,
                      plots_dir=Path(args.plots) if args.plots else None,
                      status=status if tty else None,
                      lockstep=True if args.lockstep else False if args.realtime else None,
                      lockstep_step_s=args.step)
    try:
        res = cpu.run(run_sim(opts))  # asyncio.run, CPU per component
    except SimError as exc:  # e.g. --lockstep with the off-board peer: a clear refusal
        print(f"quadd sim: {exc}", file=sys.stderr)
        return 2
    if tty:
        sys.stderr.write("\n")
    print(summary(res.report))
    print(f"run directory: {res.out_dir}  flight log: {res.log_path}")
    for p in res.plots:
        print(f"plot: {p}")
    return res.exit_code
