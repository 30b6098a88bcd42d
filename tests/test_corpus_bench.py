"""``quadd bench corpus`` on a small slice of one real log, and its pure parts."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from quadd.benchmarks import corpus
from quadd.cli import main
from tests.conftest import DATA, data_file


def test_discover_finds_carmen_logs_and_breezyslam_files(tmp_path):
    (tmp_path / "a").mkdir()
    for name in ("a/x-corrected.log.gz", "a/y.log", "b.dat", "a/SOURCE.md", "a/m.pgm"):
        (tmp_path / name).write_text("", encoding="ascii")
    got = [(e.name, e.fmt) for e in corpus.discover(tmp_path)]
    assert got == [("a/x-corrected.log.gz", "carmen"), ("a/y.log", "carmen"),
                   ("b.dat", "breezyslam")]


def test_flags_are_read_from_odoms_summary_line():
    assert corpus.parse_flags("9 scans → t.tum  (median 1.2 ms/scan, 3 degenerate)") == \
        {"degenerate": 3, "failed": None}
    assert corpus.parse_flags("(…, 3 degenerate, 1 failed)") == {"degenerate": 3, "failed": 1}


def test_pair_errors_failures_and_pooled_summary():
    ref = np.zeros((30, 3))
    ref[:, 0] = np.arange(30) * 0.5
    est = ref.copy()
    est[15:, 0] += 0.4  # one consecutive pair off by 0.4 m
    est[20:, 2] += math.radians(6.0)  # one off by 6°
    t1, r1 = corpus.pair_errors(est, ref, 1)
    assert t1.shape == (29,) and np.sum(t1 > 0.3) == 1
    res = corpus.OdomResult(2.9, 30, {"degenerate": 2, "failed": None}, t1, r1,
                            *corpus.pair_errors(est, ref, 10))
    s = corpus.odom_summary([res, res])
    assert s["scans"] == 60 and s["failure_rate"] == pytest.approx(2 / 29)
    assert s["flags"] == {"degenerate": 4, "failed": None}
    assert s["ms_per_scan"] == pytest.approx(1e3 * 5.8 / 60)
    assert corpus.pair_errors(est[:5], ref[:5], 10)[0].size == 0


def test_mcl_summary_counts_confident_wrong_poses():
    conv = np.array([False, True, True, True])
    err = np.array([30.0, 0.05, 0.1, 0.7])
    s = corpus.mcl_summary([corpus.MclResult(1.0, 5, conv, err)])
    assert s["converged_fraction"] == pytest.approx(3 / 5)
    assert s["confident_wrong"] == 1 and s["max_m"] == pytest.approx(0.7)
    assert s["median_m"] == pytest.approx(0.1)


def test_corpus_bench_on_a_slice_of_one_log(tmp_path, monkeypatch, capsys):
    data_file("radish-corrected-logs/orebro-corrected.log.gz")
    monkeypatch.setenv("QUADD_DATA", str(DATA))
    stem = tmp_path / "out"
    assert main(["bench", "corpus", "--logs", "orebro", "--scans", "12", "--skip-mcl",
                 "--repeats", "1", "--out", str(stem)]) == 0
    text = capsys.readouterr().out
    md = (tmp_path / "out.md").read_text(encoding="utf-8")
    assert md.strip() == text.strip()
    rep = json.loads((tmp_path / "out.json").read_text(encoding="utf-8"))
    row = rep["radish-corrected-logs/orebro-corrected.log.gz"]
    q = row["odometry"]["quadd"]
    assert q["scans"] == 12 and q["consecutive"]["median_m"] >= 0
    assert q["flags"]["degenerate"] is not None and q["ms_per_scan"] > 0
    assert q["cpu_ms_per_scan"] > 0  # the child's own user + system time
    assert "all 1 logs" in rep and "| radish-corrected-logs/orebro-corrected.log.gz | quadd" in md
    if "small_gicp" in row["odometry"]:
        assert row["ratios"]["ms_per_scan"] > 0


def test_a_raw_logs_poses_are_no_reference(tmp_path, monkeypatch, capsys):
    """A CARMEN log whose name does not say it is corrected has wheel odometry for poses:
    its row gets the timing and flags but no errors, and MCL is not run on it."""
    src = data_file("radish-corrected-logs/orebro-corrected.log.gz")
    data = tmp_path / "data"
    data.mkdir()
    shutil.copyfile(src, data / "orebro.log.gz")
    monkeypatch.setenv("QUADD_DATA", str(data))
    stem = tmp_path / "out"
    assert main(["bench", "corpus", "--scans", "12", "--skip-gicp", "--repeats", "1",
                 "--out", str(stem)]) == 0
    capsys.readouterr()
    row = json.loads((tmp_path / "out.json").read_text(encoding="utf-8"))["orebro.log.gz"]
    assert row["reference"] is False and "mcl" not in row
    q = row["odometry"]["quadd"]
    assert q["scans"] == 12 and q["ms_per_scan"] > 0
    assert q["consecutive"] is None and q["failure_rate"] is None
    md = (tmp_path / "out.md").read_text(encoding="utf-8")
    assert "| orebro.log.gz | quadd | 12 | — (no reference)" in md


def test_byte_compile_writes_the_packages_bytecode():
    import importlib.util
    from pathlib import Path

    assert corpus.byte_compile()
    assert Path(importlib.util.cache_from_source(corpus.__file__)).is_file()
