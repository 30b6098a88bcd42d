"""MCL on real data: the fr079 corrected log, localized against a map built from that log."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.cli import main
from quadd.cli.localize import LocalizeRun, error_summary
from quadd.datasets.carmen import read_scans
from quadd.datasets.tum import read_tum
from quadd.estimation.mcl.mapbuild import ScanWithPose, build_map, select_keyframes, write_map
from quadd.gridmap import OCCUPIED, load_map
from tests.conftest import data_file

LOG = "fr079/freiburg-079-corrected.log.gz"
#: Scans localized in the test (≈ 2.5 minutes of the log); the map covers a few more.
N_LOCALIZE = 600
N_MAP = 1200


@pytest.fixture(scope="module")
def fr079(tmp_path_factory):
    scans = list(read_scans(data_file(LOG)))
    keys = select_keyframes([ScanWithPose(s.ranges_m, s.angles_rad, s.pose, s.max_range_m)
                             for s in scans[:N_MAP]])
    yaml = tmp_path_factory.mktemp("fr079") / "fr079.yaml"
    write_map(build_map(keys), yaml)
    return scans, yaml


def test_map_of_the_log_explains_its_scans(fr079):
    scans, yaml = fr079
    grid = load_map(yaml)
    from quadd.config.estimation import MclConfig
    from quadd.estimation.mcl.onboard import field_for

    field = field_for(MclConfig(), grid)
    fits = []
    for s in scans[:N_MAP:50]:
        keep = (s.ranges_m > 0) & (s.ranges_m < 10.0)
        pts = np.column_stack([s.ranges_m[keep] * np.cos(s.angles_rad[keep]),
                               s.ranges_m[keep] * np.sin(s.angles_rad[keep])])
        fits.append(field.inlier_fraction(np.array(s.pose), pts, 0.1))
    assert np.median(fits) > 0.9
    assert (grid.occupancy == OCCUPIED).any()


def test_localize_cli_converges_on_fr079(fr079, tmp_path, capsys):
    scans, yaml = fr079
    log = data_file(LOG)
    out = tmp_path / "traj.tum"
    rc = main(["localize", str(log), "--map", str(yaml), "--out", str(out),
               "--scans", str(N_LOCALIZE), "--seed", "1"])
    text = capsys.readouterr().out
    print(text)
    assert rc == 0
    assert "converged at scan" in text
    stamps, poses = read_tum(out)
    ref = {s.stamp_s: s.pose for s in scans[:N_LOCALIZE]}
    r = np.array([ref[min(ref, key=lambda t0, t=t: abs(t0 - t))] for t in stamps])
    d = np.hypot(*(poses[:, :2] - r[:, :2]).T)
    a = np.abs((poses[:, 2] - r[:, 2] + math.pi) % (2 * math.pi) - math.pi)
    tail = slice(len(d) // 4, None)  # well after convergence
    assert np.median(d[tail]) < 0.15
    assert np.percentile(d[tail], 95) < 0.4
    assert np.median(np.degrees(a[tail])) < 2.0
    assert "converged but off by more than 0.5 m: 0 scans" in text


def test_error_summary_keeps_lost_scans_apart_from_the_claims():
    """A 28 m excursion the filter flagged unconverged is reported as lost, not as the error
    of its claims; a converged pose 0.6 m off is counted as a confident wrong pose."""
    n = 40
    ref = np.zeros((n, 3))
    ref[:, 0] = np.arange(n) * 0.1
    poses = ref.copy()
    poses[:, 0] += 0.05
    conv = np.ones(n, dtype=bool)
    poses[20:25, 0] += 28.0
    conv[20:25] = False
    run = LocalizeRun(np.arange(n) * 0.1, poses, conv, np.full(n, 0.1), ref)
    lines = error_summary(run, 0)
    assert "on the 35 converged poses" in lines[0] and "max 0.050 m" in lines[0]
    assert "not converged on 5 scans after that, max error 28.05 m" in lines[1]
    assert lines[1].endswith(": 0 scans")
    poses[30, 0] += 0.6
    assert error_summary(run, 0)[1].endswith(": 1 scans")


def test_map_build_cli_writes_a_loadable_map(tmp_path, capsys):
    log = data_file("aces/aces-corrected.log.gz")
    out = tmp_path / "aces.yaml"
    assert main(["map", "build", str(log), "--out", str(out), "--resolution", "0.1"]) == 0
    assert "keyframes" in capsys.readouterr().out
    grid = load_map(out)
    assert grid.resolution_m == 0.1
    assert (grid.occupancy == OCCUPIED).sum() > 1000


def test_localize_cli_refuses_bad_input(tmp_path, capsys):
    assert main(["localize", str(tmp_path / "nope.log"), "--map", str(tmp_path / "no.yaml"),
                 "--out", str(tmp_path / "t.tum")]) == 1
    assert "cannot read" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:  # argparse's usage error, exit status 2
        main(["localize", "x.log", "--map", "m.yaml", "--out", "t", "--particles", "3"])
    assert usage.value.code == 2
    assert "--particles: must be 10 … 1000000, got 3" in capsys.readouterr().err
