"""``quadd log info|dump|export FILE`` — read a flight log.

* ``info``: format version, size, duration, records per topic and their rates, and what the
  reader skipped: frames that failed their CRC-32, bad records, bytes skipped in the middle to
  resynchronise, the unreadable tail.
* ``dump``: one JSON object per record (arrays as dtype/shape unless ``--arrays``).
* ``export --out DIR``: TUM trajectories (``state.pose``, ``state.odometry``, ``sim.truth``:
  ``t x y z qx qy qz qw``) and one CSV per topic.
* ``export --format mcap --out F.mcap``: an MCAP file for Foxglove (and ``--layout`` a layout
  beside it); ``--format rosbag2 --out DIR`` / ``rosbag1 --out F.bag``: a ROS bag
  (:mod:`quadd.export`).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import typing
from pathlib import Path
from typing import Any

from quadd.cli._args import count
from quadd.cli._export import warn_skipped
from quadd.export.frames import quat_zyx
from quadd.link.flightlog import ReadStats, read_messages, read_records

EXPORT_FORMATS = ("csv", "mcap", "rosbag2", "rosbag1")

#: Arrays up to this many elements become CSV columns (a 3×3 covariance); larger ones (scans,
#: particle sets) are left out of the CSV — `dump --arrays` or a script has them.
CSV_MAX_ARRAY = 16


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("log", help="inspect or export a flight log")
    lsub = p.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    i = lsub.add_parser("info", help="what the log holds")
    i.add_argument("file", metavar="FILE")
    i.set_defaults(func=_info)
    d = lsub.add_parser("dump", help="print records as JSON lines")
    d.add_argument("file", metavar="FILE")
    d.add_argument("--topic", action="append", default=[], help="only this topic (repeatable)")
    d.add_argument("--arrays", action="store_true", help="print array values too")
    d.add_argument("--limit", type=count, default=0, help="stop after N records (0 = all)")
    d.set_defaults(func=_dump)
    e = lsub.add_parser("export", help="TUM and CSV, MCAP (Foxglove), ROS 1/2 bags")
    e.add_argument("file", metavar="FILE")
    e.add_argument("--format", choices=EXPORT_FORMATS, default="csv",
                   help="csv (default: TUM trajectories and CSV per topic into DIR), mcap "
                   "(Foxglove), rosbag2 (a bag directory), rosbag1 (a .bag file)")
    e.add_argument("--out", required=True, metavar="DIR|FILE",
                   help="output directory (csv, rosbag2) or file (mcap, rosbag1)")
    e.add_argument("--map", default=None, metavar="MAP.yaml",
                   help="map for /map (default: the one in the log's configuration)")
    e.add_argument("--layout", action="store_true",
                   help="mcap: also write a Foxglove layout, OUT with .layout.json")
    e.set_defaults(func=_export)


def _open_error(path: str, exc: OSError) -> int:
    print(f"quadd log: {path}: {exc.strerror}", file=sys.stderr)
    return 1


def _nothing_read(path: str, stats: ReadStats) -> bool:
    """Whether the read found no record at all (printing why on stderr): an empty file, or
    one that is not a flight log (a laser log, a config given by mistake)."""
    if stats.records:
        return False
    what = ("empty" if not stats.size_bytes else
            "no readable record (not a quadd flight log, or cut before its first record)")
    print(f"quadd log: {path}: {what}", file=sys.stderr)
    return True


def _info(args: argparse.Namespace) -> int:
    stats = ReadStats()
    topics: dict[str, list[float]] = {}
    has_config = False
    try:
        for rec in read_records(args.file, stats):
            if rec.topic == "_config":
                has_config = True
                continue
            t = topics.setdefault(rec.topic, [0, rec.stamp, rec.stamp])
            t[0] += 1
            t[2] = rec.stamp
    except OSError as exc:
        return _open_error(args.file, exc)
    if _nothing_read(args.file, stats):
        return 1
    stamps = [v for t in topics.values() for v in t[1:]]
    span = (max(stamps) - min(stamps)) if stamps else 0.0
    print(f"file:        {args.file}")
    print(f"format:      version {stats.version}")
    print(f"size:        {stats.size_bytes} B, unreadable tail {stats.unreadable_bytes} B")
    print(f"records:     {stats.records} ({stats.bad_records} bad skipped)")
    print(f"damage:      {stats.crc_errors} frames failed their CRC-32, "
          f"{stats.corrupt_bytes} B skipped to resynchronise")
    print(f"config:      {'yes' if has_config else 'MISSING'}")
    print(f"duration:    {span:.3f} s")
    print(f"{'topic':<18}{'records':>9}{'rate_hz':>10}")
    for name in sorted(topics):
        n, first, last = topics[name]
        rate = (n - 1) / (last - first) if last > first else float("nan")
        print(f"{name:<18}{n:>9}{rate:>10.2f}")
    return 0


def _plain(v: Any, arrays: bool) -> Any:
    if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}:
        if not arrays:
            return {"dtype": v["dtype"], "shape": v["shape"]}
        import numpy as np
        return np.frombuffer(v["data"], v["dtype"]).reshape(v["shape"]).tolist()
    if isinstance(v, dict):
        return {k: _plain(x, arrays) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x, arrays) for x in v]
    if isinstance(v, bytes):
        return v.hex()
    return v


def _dump(args: argparse.Namespace) -> int:
    n = 0
    stats = ReadStats()
    seen: set[str] = set()
    try:
        for rec in read_records(args.file, stats):
            seen.add(rec.topic)
            if args.topic and rec.topic not in args.topic:
                continue
            print(json.dumps({"topic": rec.topic, "stamp": rec.stamp, "seq": rec.seq,
                              "fields": _plain(rec.fields, args.arrays)}))
            n += 1
            if args.limit and n >= args.limit:
                break
    except OSError as exc:
        return _open_error(args.file, exc)
    except BrokenPipeError:  # `quadd log dump … | head`
        return 0
    if _nothing_read(args.file, stats):
        return 1
    warn_skipped("quadd log", stats)
    missing = [t for t in args.topic if t not in seen]
    if missing and not args.limit:
        print(f"quadd log: {args.file}: no record of topic {missing[0]} (the log's topics: "
              f"{', '.join(sorted(seen))})", file=sys.stderr)
        return 1
    return 0


def _columns(prefix: str, v: Any, var_len: bool) -> dict[str, Any] | None:
    """CSV columns of one field value; None to leave the field out (large arrays).

    Fixed-size values (a 3-vector, a 3×3 covariance) get one column per element; tuples of
    varying length (``tuple[T, ...]``) and dicts one JSON column, so every row has the same
    columns.
    """
    import numpy as np
    if isinstance(v, np.ndarray):
        if v.size > CSV_MAX_ARRAY:
            return None
        return {f"{prefix}_{i}": x for i, x in enumerate(v.ravel().tolist())}
    if isinstance(v, tuple) and not var_len:
        return {f"{prefix}_{i}": x for i, x in enumerate(v)}
    if isinstance(v, (tuple, dict)):
        return {prefix: json.dumps(v, sort_keys=True)}
    return {prefix: v}


_VAR_LEN: dict[type, frozenset[str]] = {}


def _var_len_fields(cls: type) -> frozenset[str]:
    """Fields of ``cls`` declared ``tuple[T, ...]`` (cached per message type)."""
    if cls not in _VAR_LEN:
        hints = typing.get_type_hints(cls)
        _VAR_LEN[cls] = frozenset(n for n, tp in hints.items() if typing.get_origin(tp) is tuple
                                  and typing.get_args(tp)[-1:] == (Ellipsis,))
    return _VAR_LEN[cls]


def _export(args: argparse.Namespace) -> int:
    from quadd.cli._export import export_robotics

    if args.format != "csv":
        return export_robotics(args)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"quadd log: --out {out}: {exc.strerror}", file=sys.stderr)
        return 1
    writers: dict[str, tuple[Any, csv.DictWriter[str]]] = {}
    tum: dict[str, Any] = {}
    height = 0.0  # z of the last state.height: MCL and odometry are planar
    stats = ReadStats()
    try:
        for topic, message in read_messages(args.file, stats):
            msg: Any = message  # the topic says which message type; the branches below read it
            row: dict[str, Any] = {"stamp": msg.stamp, "seq": msg.seq}
            var_len = _var_len_fields(type(msg))
            for name in msg.__dataclass_fields__:
                if name in ("stamp", "seq"):
                    continue
                cols = _columns(name, getattr(msg, name), name in var_len)
                if cols is not None:
                    row.update(cols)
            if topic not in writers:
                f = open(out / f"{topic}.csv", "w", newline="")  # noqa: SIM115 - closed below
                w = csv.DictWriter(f, fieldnames=list(row), extrasaction="ignore")
                w.writeheader()
                writers[topic] = (f, w)
            writers[topic][1].writerow(row)
            if topic == "state.height":
                height = msg.z_m
            elif topic in ("state.pose", "state.odometry", "sim.truth"):
                if topic not in tum:
                    tum[topic] = open(out / f"{topic}.tum", "w")  # noqa: SIM115 - closed below
                if topic == "sim.truth":
                    xyz = (msg.x_m, msg.y_m, msg.z_m)
                    q = quat_zyx(msg.roll_rad, msg.pitch_rad, msg.yaw_rad)
                else:
                    xyz, q = (msg.x_m, msg.y_m, height), quat_zyx(0.0, 0.0, msg.yaw_rad)
                tum[topic].write(" ".join(f"{v:.9g}" for v in (msg.stamp, *xyz, *q)) + "\n")
    except OSError as exc:
        return _open_error(exc.filename or args.file, exc)
    finally:
        for f, _ in writers.values():
            f.close()
        for f in tum.values():
            f.close()
    if _nothing_read(args.file, stats):
        return 1
    for topic in sorted(writers):
        print(f"{out / (topic + '.csv')}")
    for topic in sorted(tum):
        print(f"{out / (topic + '.tum')}")
    warn_skipped("quadd log", stats)
    return 0
