"""Replay: re-run the estimators on a recorded flight and compare with what was recorded.

Pure (no I/O): the input is the recorded ``(topic, message)`` sequence in log (bus) order. The
same :class:`~quadd.estimation.worker.EstimationCore` the worker runs is fed exactly as the
worker fed it:

* every ``imu.sample`` → the IMU history and the altitude prediction;
* a recorded ``laser.planar`` marks where the worker processed a scan: its ``scan_seq`` names the
  ``laser.scan`` and its ``imu_seq`` the newest IMU sample the worker had seen, so the IMU
  snapshot is rebuilt from the samples up to that one and the scan job re-run;
* a recorded ``laser.floor`` marks when the altitude update happened; the *replayed* floor
  distance of that scan is fused there.

Replayed ``laser.planar``, ``laser.floor``, ``state.odometry`` and ``state.height`` are compared
with the recorded ones field by field, in order: arrays with ``np.array_equal`` (shape and every
value, NaN equal to NaN), floats with ``==`` (NaN equal to NaN), everything else with ``==``.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from quadd.config.estimation import EstimationConfig
from quadd.estimation.imuhistory import IMU_HISTORY, ImuHistory
from quadd.estimation.worker import EstimationCore, make_core
from quadd.msg.base import Message
from quadd.msg.sensors import ImuSample, LaserScan

COMPARED = ("laser.planar", "laser.floor", "state.odometry", "state.height")
# Scans kept waiting for their recorded `laser.planar`: the worker processes a scan within a
# few scan periods or never (newest wins), so 64 scans (6 s at 10 Hz) is ample.
SCAN_WINDOW = 64
# IMU samples kept to rebuild a snapshot: the history length plus slack for samples that arrive
# between the snapshot and the recorded planar message.
IMU_WINDOW = 4 * IMU_HISTORY
# Outputs the replay may produce after the last recorded one: inputs the live worker had
# queued but not processed when the daemon stopped (a few IMU samples at most).
TAIL_SLACK = 5


@dataclass
class TopicComparison:
    """Per-topic result: messages compared, identical, the largest |difference| of any numeric
    field, and messages present on one side only."""

    topic: str
    compared: int = 0
    identical: int = 0
    max_abs_diff: float = 0.0
    unmatched: int = 0
    first_difference: str = ""
    not_reached: int = 0  # replayed at the log's end, after the live worker was stopped

    @property
    def ok(self) -> bool:
        return self.unmatched == 0 and self.identical == self.compared


@dataclass
class ReplayReport:
    """The comparison of every compared topic; ``ok`` when all are bit-identical."""

    topics: dict[str, TopicComparison] = field(default_factory=dict)
    scans_replayed: int = 0
    missing_scans: int = 0

    @property
    def ok(self) -> bool:
        return self.missing_scans == 0 and all(t.ok for t in self.topics.values()) and any(
            t.compared for t in self.topics.values())


def _num_diff(a: Any, b: Any) -> float:
    try:
        d = np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))
    except (TypeError, ValueError):
        return math.inf
    finite = d[np.isfinite(d)] if d.ndim else (d if np.isfinite(d) else np.zeros(()))
    return float(np.max(finite)) if np.size(finite) else 0.0


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype != b.dtype:
            return False
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return bool(a == b)


def compare_messages(rec: Message, rep: Message) -> tuple[bool, float, str]:
    """(identical, max |numeric difference|, first differing field) of two messages."""
    if type(rec) is not type(rep):
        return False, math.inf, f"type {type(rec).__name__} vs {type(rep).__name__}"
    same, worst, first = True, 0.0, ""
    for f in dataclasses.fields(rec):
        a, b = getattr(rec, f.name), getattr(rep, f.name)
        if not _same(a, b):
            if same:
                first = f.name
            same = False
            if f.name == "points_m" and np.shape(a) != np.shape(b):
                worst = math.inf
            else:
                worst = max(worst, _num_diff(a, b))
    return same, worst, first


def _snapshot_history(window: collections.deque[ImuSample], imu_seq: int) -> ImuHistory:
    hist = ImuHistory()
    if imu_seq < 0:
        return hist
    items = list(window)
    end = max((i for i, m in enumerate(items) if m.seq == imu_seq), default=-1)
    for m in items[:end + 1]:
        hist.add(m)
    return hist


def replay(records: Iterable[tuple[str, Message]], cfg: EstimationConfig,
           core: EstimationCore | None = None) -> ReplayReport:
    """Re-run the estimators over ``records`` and compare (see the module docstring)."""
    core = core or make_core(cfg)
    recorded: dict[str, list[Message]] = {t: [] for t in COMPARED}
    replayed: dict[str, list[Message]] = {t: [] for t in COMPARED}
    scans: collections.OrderedDict[int, LaserScan] = collections.OrderedDict()
    imu_window: collections.deque[ImuSample] = collections.deque(maxlen=IMU_WINDOW)
    floors: dict[int, Message] = {}
    report = ReplayReport()
    for topic, msg in records:
        if topic == "imu.sample":
            imu_window.append(msg)  # type: ignore[arg-type]
            h = core.on_imu(msg)  # type: ignore[arg-type]
            if h is not None:
                replayed["state.height"].append(h)
        elif topic == "laser.scan":
            scans[msg.seq] = msg  # type: ignore[assignment]
            while len(scans) > SCAN_WINDOW:
                scans.popitem(last=False)
        elif topic == "laser.planar":
            recorded[topic].append(msg)
            scan = scans.get(msg.scan_seq)  # type: ignore[attr-defined]
            if scan is None:
                report.missing_scans += 1
                continue
            live_imu = core.imu
            core.imu = _snapshot_history(imu_window, msg.imu_seq)  # type: ignore[attr-defined]
            job = core.snapshot(scan)
            core.imu = live_imu
            for t, m in core.process(job):
                if t == "laser.floor":
                    floors[m.scan_seq] = m  # type: ignore[attr-defined]
                if t in replayed:
                    replayed[t].append(m)
            report.scans_replayed += 1
        elif topic == "laser.floor":
            recorded[topic].append(msg)
            mine = floors.pop(msg.scan_seq, None)  # type: ignore[attr-defined]
            if mine is not None:
                h = core.on_floor(mine)  # type: ignore[arg-type]
                if h is not None:
                    replayed["state.height"].append(h)
        elif topic in recorded:
            recorded[topic].append(msg)
    for t in COMPARED:
        report.topics[t] = _compare_topic(t, recorded[t], replayed[t])
    return report


def _compare_topic(topic: str, a: list[Message], b: list[Message]) -> TopicComparison:
    """The recorded messages ``a`` of ``topic`` against the replayed ``b``, in order."""
    cmp = TopicComparison(topic)
    # The live worker may be stopped with inputs recorded but not yet processed (the last
    # IMU samples before shutdown): replay then yields a few more outputs at the very end.
    # Those are the log ending, not a difference; more than a few, or fewer outputs, are.
    extra = len(b) - len(a)
    cmp.not_reached = min(max(extra, 0), TAIL_SLACK)
    cmp.unmatched = max(-extra, 0) + max(extra - TAIL_SLACK, 0)
    for ra, rb in zip(a, b, strict=False):
        cmp.compared += 1
        same, diff, first = compare_messages(ra, rb)
        cmp.identical += same
        cmp.max_abs_diff = max(cmp.max_abs_diff, diff)
        if not same and not cmp.first_difference:
            cmp.first_difference = f"seq {ra.seq}: {first}"
    return cmp
