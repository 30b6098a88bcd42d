"""``quadd localize``'s per-pose CSV and its reference: the log's poses only when the log is a
corrected one, a ``--reference`` TUM file matched by stamp, otherwise none."""

from __future__ import annotations

import csv
import gzip
import shutil

import numpy as np
import pytest

from quadd.cli import main
from quadd.cli.localize import (
    CSV_HEADER,
    csv_path,
    elapsed_s,
    match_reference,
)
from quadd.datasets.carmen import is_corrected_log, read_scans
from quadd.datasets.tum import read_tum, write_tum
from tests.conftest import data_file

LOG = "radish-corrected-logs/orebro-corrected.log.gz"
N_SCANS = 40


@pytest.fixture(scope="module")
def orebro(tmp_path_factory):
    log = data_file(LOG)
    d = tmp_path_factory.mktemp("orebro")
    yaml = d / "orebro.yaml"
    assert main(["map", "build", str(log), "--out", str(yaml)]) == 0
    return log, yaml


def _rows(path):
    with open(path, encoding="ascii", newline="") as f:
        return list(csv.DictReader(f))


def test_corrected_log_is_its_own_reference_and_the_csv_has_every_pose(orebro, tmp_path,
                                                                        capsys):
    log, yaml = orebro
    out = tmp_path / "loc.tum"
    assert main(["localize", str(log), "--map", str(yaml), "--out", str(out),
                 "--scans", str(N_SCANS), "--seed", "0"]) == 0
    text = capsys.readouterr().out
    assert "reference: the log's corrected poses" in text
    assert "converged but off by more than 0.5 m" in text
    stamps, _ = read_tum(out)
    rows = _rows(tmp_path / "loc.csv")
    assert list(rows[0]) == CSV_HEADER.split(",")
    assert len(rows) == len(stamps) >= N_SCANS - 2
    assert [float(r["stamp"]) for r in rows] == pytest.approx(list(stamps), abs=1e-6)
    scans = [int(r["scan"]) for r in rows]
    assert scans == sorted(scans) and scans[-1] == N_SCANS - 1
    sig = np.array([[float(r[k]) for k in ("sigma_x_m", "sigma_y_m", "sigma_yaw_rad")]
                    for r in rows])
    assert (sig > 0).all() and np.isfinite(sig).all()
    assert all(r["converged"] in ("0", "1") for r in rows)
    assert all(int(r["hypotheses"]) >= 1 and int(r["rivals"]) >= 0 for r in rows)
    # a look-alike's distance only where one withheld a claim (never at a converged pose)
    assert all(r["lookalike_m"] == "" or (float(r["lookalike_m"]) > 0
                                          and r["converged"] == "0") for r in rows)
    # not converged after so few scans: the global cloud's σ is metres
    first = rows[0]
    assert first["converged"] == "0" and float(first["sigma_x_m"]) > 1.0


def test_raw_log_has_no_reference_unless_one_is_given(orebro, tmp_path, capsys):
    log, yaml = orebro
    raw = tmp_path / "orebro.log.gz"  # the same scans, but the name does not say corrected
    shutil.copy(log, raw)
    out = tmp_path / "loc.tum"
    assert main(["localize", str(raw), "--map", str(yaml), "--out", str(out),
                 "--scans", str(N_SCANS)]) == 0
    text = capsys.readouterr().out
    assert "no reference" in text and "error" not in text.replace("errors not computed", "")
    assert "did not converge" not in text
    # a reference trajectory by stamp: the log's poses written as TUM
    scans = list(read_scans(log))[:N_SCANS]
    ref = tmp_path / "ref.tum"
    with open(ref, "w", encoding="ascii") as f:
        write_tum(f, [s.stamp_s for s in scans], np.array([s.pose for s in scans]))
    assert main(["localize", str(raw), "--map", str(yaml), "--out", str(out),
                 "--scans", str(N_SCANS), "--reference", str(ref)]) == 0
    text = capsys.readouterr().out
    assert f"reference: {ref}" in text and "converged but off by more than 0.5 m" in text


def test_bad_reference_is_refused(orebro, tmp_path, capsys):
    log, yaml = orebro
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n", encoding="ascii")
    assert main(["localize", str(log), "--map", str(yaml), "--out", str(tmp_path / "t.tum"),
                 "--reference", str(bad), "--scans", "5"]) == 1
    assert "--reference" in capsys.readouterr().err


def test_reference_matched_by_nearest_stamp_within_tolerance():
    ref_t = np.array([0.0, 1.0, 2.0, 3.0])
    ref_p = np.arange(12, dtype=float).reshape(4, 3)
    got = match_reference(np.array([1.002, 2.5, 3.0, -1.0]), ref_t, ref_p)
    assert got[0] == pytest.approx(ref_p[1]) and got[2] == pytest.approx(ref_p[3])
    assert np.isnan(got[1]).all() and np.isnan(got[3]).all()
    # unsorted reference stamps are fine
    got = match_reference(np.array([0.0]), ref_t[::-1].copy(), ref_p[::-1].copy())
    assert got[0] == pytest.approx(ref_p[0])


def test_csv_path_and_corrected_names(tmp_path):
    assert csv_path("a/loc.tum", None).as_posix() == "a/loc.csv"
    assert csv_path("loc.csv", None).as_posix() == "loc.csv.csv"
    assert csv_path("loc", "x.csv").as_posix() == "x.csv"
    assert is_corrected_log("data/intel-corrected.log.gz")
    assert not is_corrected_log("data/corrected/intel.clf")
    with gzip.open(tmp_path / "x.log.gz", "wt") as f:
        f.write("")
    assert not is_corrected_log(tmp_path / "x.log.gz")


def test_elapsed_time_skips_steps_back_repeats_and_wraps():
    """A real log's clock (radish infinite-corridor: stamps from −0.4 s stepping back, then
    an unsigned wrap to 4.29e9 s) is no elapsed time."""
    stamps = np.array([-0.446, -0.913, -1.343, 4294967295.5, 4294967295.9, 4294967295.9,
                       4294967296.4])
    assert elapsed_s(stamps) == pytest.approx(0.9)
    assert elapsed_s(np.array([5.0])) == 0.0
