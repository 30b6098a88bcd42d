"""TUM tools, ``quadd odom`` (synthetic and real logs), ``quadd replay``, the benchmark."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from quadd import config as cfg_mod
from quadd.cli import main
from quadd.config.estimation import EstimationConfig
from quadd.datasets.tum import read_tum, relative_pose_error, write_tum
from quadd.estimation.transforms import se2_compose
from tests.conftest import data_file
from tests.test_estimation_rooms import raycast, room_segments

FLASER_ANGLES = -math.pi / 2 + np.arange(361) * (math.pi / 360)


def test_tum_round_trip_and_rpe(tmp_path) -> None:
    poses = np.array([[0, 0, 0], [1, 0, 0.5], [1.5, 0.8, -3.0]], dtype=float)
    p = tmp_path / "t.tum"
    with p.open("w") as f:
        write_tum(f, [0.0, 0.1, 0.2], poses)
    t, back = read_tum(p)
    np.testing.assert_allclose(t, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(back, poses, atol=1e-6)
    assert relative_pose_error(back, poses).trans_per_m < 1e-5
    biased = poses.copy()
    biased[1:, 0] += 0.1  # the first increment is 0.1 m too long, the second exact
    e = relative_pose_error(biased, poses)
    travelled = 1.0 + math.hypot(0.5, 0.8)
    assert e.trans_per_m == pytest.approx(0.1 / travelled, rel=1e-6)
    with pytest.raises(ValueError, match="TUM"):
        p.write_text("1 2 3\n")
        read_tum(p)


def _synthetic_log(path, n=40):
    segs = room_segments()
    pose = (-1.0, -0.5, 0.1)
    lines = []
    for k in range(n):
        r = raycast(segs, pose, FLASER_ANGLES, max_range_m=30.0)
        r = np.where(r > 0, r, 81.91)
        x, y, th = pose
        lines.append("FLASER 361 " + " ".join(f"{v:.4f}" for v in r)
                     + f" {x} {y} {th} {x} {y} {th} {0.2 * k:.3f} host {0.2 * k:.3f}\n")
        pose = se2_compose(pose, (0.05, 0.0, 0.04))
    path.write_text("".join(lines))


def test_odom_on_a_synthetic_carmen_log(tmp_path, capsys) -> None:
    log, out = tmp_path / "room.log", tmp_path / "room.tum"
    _synthetic_log(log)
    assert main(["odom", str(log), "--out", str(out)]) == 0
    t, est = read_tum(out)
    assert t.shape == (40,) and t[1] == pytest.approx(0.2)
    ref = np.array([se2_compose((0, 0, 0), (0, 0, 0))])  # origin of the odom frame
    assert est[0] == pytest.approx(ref[0])
    printed = capsys.readouterr().out
    assert "40 scans" in printed and "RPE" in printed
    # 40 increments of 5 cm and 0.04 rad: the end pose is exact to a centimetre
    end = (0.0, 0.0, 0.0)
    for _ in range(39):
        end = se2_compose(end, (0.05, 0.0, 0.04))
    assert est[-1][:2] == pytest.approx(end[:2], abs=0.01)
    assert est[-1][2] == pytest.approx(end[2], abs=0.005)


def test_odom_refuses_a_missing_log(tmp_path, capsys) -> None:
    assert main(["odom", str(tmp_path / "nope.log"), "--out", str(tmp_path / "x")]) == 1
    assert "nope.log" in capsys.readouterr().err


def test_odom_on_real_fr079(tmp_path, capsys) -> None:
    log = data_file("fr079/freiburg-079-corrected.log.gz")
    out = tmp_path / "fr079.tum"
    assert main(["odom", str(log), "--out", str(out), "--scans", "300"]) == 0
    t, _ = read_tum(out)
    assert t.shape == (300,)
    assert t[0] == pytest.approx(0.227623)  # the log's own stamps
    printed = capsys.readouterr().out
    assert "failed matches" in printed
    # the drift over 10 scans stays below 10 % of the distance travelled on this stretch
    line = next(ln for ln in printed.splitlines() if "over 10 scan" in ln)
    assert float(line.split(":")[1].split("%")[0]) < 10.0


def _write_flight(tmp_path, cfg: EstimationConfig):
    from quadd.link.codec import encode, encode_config
    from tests.test_estimation_worker import _record

    records, _ = asyncio.run(_record(cfg))
    path = tmp_path / "flight.qlog"
    with path.open("wb") as f:
        f.write(encode_config(cfg_mod.as_table(cfg_mod.Config(estimation=cfg)), 0.0))
        for t, m in records:
            f.write(encode(t, m))
    return path


def test_replay_cli(tmp_path, capsys) -> None:
    path = _write_flight(tmp_path, EstimationConfig())
    assert main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "bit-identical" in out and "state.odometry" in out
    other = tmp_path / "other.toml"
    other.write_text("[estimation.scanmatch]\nvoxel_m = 0.08\n")
    assert main(["replay", str(path), "--config", str(other)]) == 1
    assert "NOT identical" in capsys.readouterr().out


def test_bench_scanmatch_smoke(capsys) -> None:
    data_file("fr079/freiburg-079-corrected.log.gz")
    assert main(["bench", "scanmatch", "--scans", "15", "--synthetic-scans", "8",
                 "--no-gicp"]) == 0
    out = capsys.readouterr().out
    assert "682 beams" in out and "1081 beams" in out and "fr079" in out
