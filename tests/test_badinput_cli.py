"""A user's mistakes on the command line: one clear line on stderr naming the file or option
and what is wrong, a non-zero exit status, never a traceback.

Most cases run ``quadd.cli.main`` in the test's process (an exception escaping it fails the
test); the end-to-end cases run the installed command in a subprocess.
"""

from __future__ import annotations

import gzip
import os
import subprocess
import sys
from pathlib import Path

import pytest

from quadd.cli import main
from tests.conftest import data_file

CLI_TIMEOUT_S = 60.0
BUNDLED_MAP = Path(__file__).resolve().parent.parent / "quadd/data/maps/yujin_rnd_hokuyo.yaml"


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """(exit status, stderr) of ``quadd ARGV`` run in this process."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's usage error
        rc = int(exc.code or 0)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def _intel(tmp_path: Path, n: int = 4, pose: str | None = None) -> Path:
    """The first ``n`` FLASER lines of the Intel lab log as a plain log (x of the last pose
    replaced by ``pose``, when given)."""
    lines = []
    with gzip.open(data_file("intel-lab/intel-corrected.log.gz"), "rt") as f:
        for line in f:
            if line.startswith("FLASER"):
                tok = line.split()
                if pose is not None and len(lines) == n - 1:
                    tok[2 + int(tok[1])] = pose
                lines.append(" ".join(tok) + "\n")
                if len(lines) == n:
                    break
    log = tmp_path / "intel.log"
    log.write_text("".join(lines))
    return log


@pytest.mark.parametrize("cmd", [["odom"], ["localize", "--map", "m.yaml"],
                                 ["map", "build"]])
def test_output_in_a_missing_directory_is_refused_before_the_work(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], cmd: list[str]) -> None:
    out = tmp_path / "nodir" / ("x.yaml" if cmd[0] == "map" else "x.tum")
    argv = [*cmd[:1], *(cmd[1:2] if cmd[0] == "map" else []), "never-read.log",
            *(cmd[1:] if cmd[0] == "localize" else []), "--out", str(out)]
    rc, err = _run(argv, capsys)
    assert rc == 2
    assert err.strip().endswith(f"--out {out}: no directory {str(out.parent)!r}")
    assert len(err.strip().splitlines()) == 1


def test_output_that_is_a_directory_is_refused(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(["odom", "x.log", "--out", str(tmp_path)], capsys)
    assert (rc, err.strip()) == (2, f"quadd odom: --out {tmp_path}: is a directory")
    rc, err = _run(["localize", "x.log", "--map", "m.yaml", "--out", str(tmp_path / "t.tum"),
                    "--csv", str(tmp_path)], capsys)
    assert (rc, err.strip()) == (2, f"quadd localize: --csv {tmp_path}: is a directory")


@pytest.mark.parametrize(("argv", "message"), [
    (["odom", "x.log", "--out", "t.tum", "--scans", "-1"], "argument --scans: must be ≥ 0, got -1"),
    (["odom", "x.log", "--out", "t.tum", "--max-range-m", "nan"],
     "argument --max-range-m: expected a finite number, got 'nan'"),
    (["localize", "x.log", "--map", "m.yaml", "--out", "t", "--particles", "100000000000"],
     "argument --particles: must be 10 … 1000000, got 100000000000"),
    (["localize", "x.log", "--map", "m.yaml", "--out", "t", "--scans", "-3"],
     "argument --scans: must be ≥ 0, got -3"),
    (["map", "build", "x.log", "--out", "m.yaml", "--resolution", "nan"],
     "argument --resolution: expected a finite number, got 'nan'"),
    (["sim", "--duration", "nan"], "argument --duration: expected a finite number, got 'nan'"),
    (["sim", "--duration", "-1"], "argument --duration: must be > 0, got '-1'"),
    (["sim", "--step", "inf"], "argument --step: expected a finite number, got 'inf'"),
    (["ground", "--listen", "99999"], "argument --listen: expected [HOST:]PORT, got '99999' "
     "(port must be 0 … 65535, got 99999)"),
    (["ground", "--particles", "0"], "argument --particles: must be 10 … 1000000, got 0"),
    (["ground", "--seed", "-1"], "argument --seed: must be ≥ 0, got -1"),
    (["localize", "x.log", "--map", "m.yaml", "--out", "t", "--seed", "-1"],
     "argument --seed: must be ≥ 0, got -1"),
    (["listen", "--port", "-1"], "argument --port: port must be 0 … 65535, got -1"),
    (["goto", "nan", "1", "--ground", "http://127.0.0.1:9"],
     "argument x: expected a finite number, got 'nan'"),
    (["goto", "1", "1", "--ground", "http://127.0.0.1:9", "--timeout", "-5"],
     "argument --timeout: must be > 0, got '-5'"),
    (["log", "dump", "f.qlog", "--limit", "-2"], "argument --limit: must be ≥ 0, got -2"),
    (["emulate", "hokuyo", "--tcp", "127.0.0.1:99999"], "argument --tcp: expected [HOST:]PORT, "
     "a port 0 … 65535; got '127.0.0.1:99999'"),
    (["bench", "scip2", "--repeat", "0"], "argument --repeat: must be ≥ 1, got 0"),
    (["bench", "xbus", "--repeat", "-4"], "argument --repeat: must be ≥ 1, got -4"),
    (["bench", "cli", "--repeat", "0"], "argument --repeat: must be ≥ 1, got 0"),
    (["bench", "mcl", "--particles", "5"], "argument --particles: must be 10 … 1000000, got 5"),
    (["bench", "mcl", "--runs", "0"], "argument --runs: must be ≥ 1, got 0"),
    (["bench", "corpus", "--jobs", "0"], "argument --jobs: must be ≥ 1, got 0"),
    (["bench", "corpus", "--scans", "-1"], "argument --scans: must be ≥ 0, got -1"),
    (["bench", "scanmatch", "--synthetic-scans", "0"],
     "argument --synthetic-scans: must be ≥ 1, got 0"),
])
def test_bad_option_value_is_a_usage_error(argv: list[str], message: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _run(argv, capsys)
    assert rc == 2
    assert err.strip().splitlines()[-1].endswith(message)


def test_map_build_refuses_a_map_too_large_to_hold(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "m.yaml")
    wild = _intel(tmp_path, pose="1e300")
    rc, err = _run(["map", "build", str(wild), "--out", out], capsys)
    assert rc == 1 and "cells of 0.05 m (at most 1e+08)" in err
    log = _intel(tmp_path)
    rc, err = _run(["map", "build", str(log), "--out", out, "--resolution", "1e-6"], capsys)
    assert rc == 1 and "cells of 1e-06 m (at most 1e+08): a coarser --resolution" in err
    assert not Path(out).exists()
    assert _run(["map", "build", str(log), "--out", out, "--resolution", "0.1"], capsys)[0] == 0


def test_localize_empty_reference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ref = tmp_path / "ref.tum"
    ref.write_text("# nothing but a comment\n\n")
    rc, err = _run(["localize", str(_intel(tmp_path)), "--map",
                    str(BUNDLED_MAP),
                    "--out", str(tmp_path / "t.tum"), "--reference", str(ref)], capsys)
    assert (rc, err.strip()) == (1, f"quadd localize: --reference: {ref}: no pose line")


def test_ground_with_a_bad_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "m.yaml"
    bad.write_text("image: m.pgm\nresolution: fine\norigin: [0, 0, 0]\n")
    rc, err = _run(["ground", "--map", str(bad), "--listen", "127.0.0.1:0", "--no-web"], capsys)
    assert (rc, err.strip()) == (1, f"quadd ground: {bad}: resolution: expected a number, "
                                    "got 'fine'")


@pytest.mark.parametrize("action", [["info"], ["dump"], ["export", "--out", "OUT"]])
def test_log_commands_on_a_file_that_is_no_flight_log(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], action: list[str]) -> None:
    log = _intel(tmp_path)
    empty = tmp_path / "empty.qlog"
    empty.write_bytes(b"")
    argv = [a.replace("OUT", str(tmp_path / "out")) for a in action]
    for path, what in ((log, "no readable record (not a quadd flight log, or cut before its "
                             "first record)"), (empty, "empty")):
        rc, err = _run(["log", argv[0], str(path), *argv[1:]], capsys)
        assert (rc, err.strip()) == (1, f"quadd log: {path}: {what}")


def test_log_export_into_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "taken"
    out.write_text("")
    rc, err = _run(["log", "export", "any.qlog", "--out", str(out)], capsys)
    assert (rc, err.strip()) == (1, f"quadd log: --out {out}: File exists")


def _cli(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "quadd", *argv], cwd=cwd, text=True,
                          capture_output=True, timeout=CLI_TIMEOUT_S, check=False)


def test_end_to_end_truncated_gzip_log_and_bad_map(tmp_path: Path) -> None:
    """The installed command: a cut ``.log.gz`` gives the odometry of the scans before the cut
    with one warning line on stderr; a map with a bad threshold ends in one line on stderr and
    exit 1."""
    real = data_file("intel-lab/intel-corrected.log.gz").read_bytes()
    (tmp_path / "cut.log.gz").write_bytes(real[:20000])
    r = _cli("odom", "cut.log.gz", "--out", "t.tum", cwd=tmp_path)
    assert r.returncode == 0
    assert r.stderr.startswith("quadd odom: warning: cut.log.gz:") and r.stderr.count("\n") == 1
    assert "unreadable gzip data: Compressed file ended" in r.stderr
    assert r.stderr.endswith("; read the lines before it\n")
    assert len((tmp_path / "t.tum").read_text().splitlines()) >= 32
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n"
                                     "occupied_thresh: 0.1\nfree_thresh: 0.9\n")
    r = _cli("localize", "cut.log.gz", "--map", "m.yaml", "--out", "t.tum", cwd=tmp_path)
    assert (r.returncode, r.stderr) == (1, "quadd localize: m.yaml: free_thresh 0.9 and "
                                        "occupied_thresh 0.1: need 0 ≤ free_thresh ≤ "
                                        "occupied_thresh ≤ 1\n")


def test_map_build_out_named_like_its_image(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """``--out MAP.pgm`` would write the image and then the YAML over it."""
    out = tmp_path / "m.pgm"
    rc, err = _run(["map", "build", "never-read.log", "--out", str(out)], capsys)
    assert (rc, err.strip()) == (2, f"quadd map build: --out {out}: the YAML's name (its image "
                                    "is written beside it as m.pgm)")
    (tmp_path / "d.pgm").mkdir()
    rc, err = _run(["map", "build", "never-read.log", "--out", str(tmp_path / "d.yaml")], capsys)
    assert (rc, err.strip()) == (2, f"quadd map build: --out {tmp_path / 'd.pgm'}: is a "
                                    "directory")


def test_config_check_loads_the_maps_it_names(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """``quadd run`` refuses a configuration whose map does not load: so does the check."""
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0]\n")
    conf = tmp_path / "q.toml"
    conf.write_text(f'[estimation.mcl]\nmap_yaml = "{tmp_path / "m.yaml"}"\n')
    rc, err = _run(["config", "check", str(conf)], capsys)
    assert (rc, err.strip()) == (2, f"config error: {conf}: estimation.mcl.map_yaml: "
                                    f"{tmp_path / 'm.yaml'}: origin must be [x, y, yaw]")
    conf.write_text('[sim]\nmap_yaml = "nowhere.yaml"\n')
    rc, err = _run(["config", "check", str(conf)], capsys)
    assert (rc, err.strip()) == (2, f"config error: {conf}: sim.map_yaml: nowhere.yaml: "
                                    "cannot read: No such file or directory")


def test_config_with_a_byte_order_mark(tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    conf = tmp_path / "bom.toml"
    conf.write_bytes(b"\xef\xbb\xbf[control]\nrate_hz = 50.0\n")
    rc, err = _run(["config", "check", "-q", str(conf)], capsys)
    assert (rc, err.strip()) == (2, f"config error: {conf}: starts with a byte-order mark "
                                    "(U+FEFF): TOML is UTF-8 without one; save the file "
                                    "without the BOM")


@pytest.mark.parametrize("cmd", [["odom", "--out", "T"], ["map", "build", "--out", "T.yaml"],
                                 ["localize", "--map", "BUNDLED", "--out", "T"]])
def test_bag_options_on_a_text_log(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   cmd: list[str]) -> None:
    """``--topic`` on a CARMEN log would be ignored without a word: refused, naming it."""
    log = _intel(tmp_path)
    head = cmd[:2] if cmd[0] == "map" else cmd[:1]
    rest = [a.replace("T", str(tmp_path / "t")).replace("BUNDLED", str(BUNDLED_MAP))
            for a in cmd[len(head):]]
    rc, err = _run([*head, str(log), *rest, "--topic", "/scan"], capsys)
    assert (rc, err.strip()) == (1, f"quadd {' '.join(head)}: {log}: --topic applies to ROS "
                                    "bags only; this is read as a carmen log")


def test_replay_without_a_readable_config_record(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "f.qlog"
    log.write_bytes(b"\x00" * 64)
    rc, err = _run(["replay", str(log)], capsys)
    assert rc == 1
    assert err.strip().endswith("give the flight's configuration with --config (quadd sim "
                                "keeps it as config.toml in the run directory)")


@pytest.mark.parametrize(("opt", "what"), [("--out", "exists and is not a directory"),
                                           ("--plots", "exists and is not a directory"),
                                           ("--report", "is a directory")])
def test_sim_outputs_checked_before_the_flight(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               opt: str, what: str) -> None:
    path = tmp_path / ("d" if opt == "--report" else "f")
    path.mkdir() if opt == "--report" else path.write_text("")
    rc, err = _run(["sim", "--duration", "0.1", opt, str(path)], capsys)
    assert (rc, err.strip()) == (2, f"quadd sim: {opt} {path}: {what}")


def test_a_log_without_laser_lines_says_what_is_read(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "odom-only.log"
    log.write_text("# a log of wheel odometry only\nODOM 0 0 0 0 0 0 0.000246 pippo 0.000246\n"
                   "RAWLASER1 0 -1.57 3.14 1.05 8.0 0.01 0 2 1.0 1.0 0 0.1 pippo 0.1\n")
    rc, err = _run(["odom", str(log), "--out", str(tmp_path / "t.tum")], capsys)
    assert (rc, err.strip()) == (1, f"quadd odom: {log}: 0 laser scans, need at least 2; a "
                                    "CARMEN log's FLASER and ROBOTLASER1 lines are read, other "
                                    "lines skipped")
    rc, err = _run(["odom", str(tmp_path / "none.log"), "--out", str(tmp_path / "t.tum")],
                   capsys)
    assert (rc, err.strip()) == (1, f"quadd odom: {tmp_path / 'none.log'}: No such file or "
                                    "directory")


def test_a_mistyped_topic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``listen --topic`` with no such topic would wait in silence for ever: refused."""
    rc, err = _run(["listen", "--topic", "state.psoe"], capsys)
    assert rc == 2
    assert err.startswith("quadd listen: --topic state.psoe: no such topic (topics: ")
    assert "state.pose" in err


async def test_dump_of_a_topic_the_log_does_not_hold(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tests.test_link_cli import _make_log

    path = tmp_path / "f.qlog"
    await _make_log(path)
    capsys.readouterr()  # the daemon's log lines
    rc, err = _run(["log", "dump", str(path), "--topic", "state.psoe"], capsys)
    assert rc == 1
    assert err.startswith(f"quadd log: {path}: no record of topic state.psoe (the log's "
                          "topics: _config, ")
    assert _run(["log", "dump", str(path), "--topic", "state.height"], capsys)[0] == 0


def test_run_refuses_a_flight_log_it_cannot_write(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """An unwritable flight log stops ``quadd run`` at once with exit 2, not a daemon that
    restarts its log writer for ever; so does a flight-log directory that is a symbolic link
    to nothing."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc, err = _run(["run", "--flight-log", str(blocker / "sub" / "f.qlog")], capsys)
    assert rc == 2
    assert err.strip() == (f"quadd run: --flight-log {blocker}/sub/f.qlog: {blocker}: "
                           "not a directory")
    rc, err = _run(["run", "--flight-log", str(tmp_path)], capsys)
    assert (rc, err.strip()) == (2, f"quadd run: --flight-log {tmp_path}: is a directory")
    conf = tmp_path / "q.toml"
    conf.write_text(f'[log]\nflight_log_dir = "{blocker}"\n')
    rc, err = _run(["run", "--config", str(conf)], capsys)
    assert rc == 2
    assert err.strip() == f"config error: {conf}: log.flight_log_dir: {blocker}: not a directory"
    dangling = tmp_path / "card"
    dangling.symlink_to(tmp_path / "not-mounted")
    rc, err = _run(["run", "--flight-log", str(dangling / "f.qlog")], capsys)
    assert (rc, err.strip()) == (2, f"quadd run: --flight-log {dangling}/f.qlog: {dangling}: a "
                                    "symbolic link to nothing (a card not mounted?)")


def test_config_bounds_the_particle_count(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    conf = tmp_path / "q.toml"
    conf.write_text("[estimation.mcl]\nmax_particles = 100000000000\n")
    rc, err = _run(["config", "check", str(conf)], capsys)
    assert rc == 2
    assert "estimation.mcl.max_particles" in err and "1000000" in err


def test_a_key_file_that_is_a_directory(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """``--key DIR`` and ``link.key_file = DIR`` are named, in ``quadd goto``, ``quadd config
    check`` and ``quadd run`` (which checks it before it starts anything)."""
    rc, err = _run(["goto", "1", "1", "--vehicle", "127.0.0.1:9", "--key", str(tmp_path)], capsys)
    assert (rc, err.strip()) == (2, f"config error: link.key_file: {tmp_path}: not a regular file")
    conf = tmp_path / "q.toml"
    conf.write_text(f'[link]\ninbound_port = 9870\nkey_file = "{tmp_path}"\n')
    for cmd in (["config", "check", "-q", str(conf)], ["run", "--config", str(conf)]):
        rc, err = _run(cmd, capsys)
        assert (rc, err.strip()) == (
            2, f"config error: {conf}: link.key_file: {tmp_path}: not a regular file")


def test_a_key_file_that_is_a_fifo_is_refused_without_waiting(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fifo = tmp_path / "key"
    os.mkfifo(fifo)
    rc, err = _run(["goto", "1", "1", "--vehicle", "127.0.0.1:9", "--key", str(fifo)], capsys)
    assert (rc, err.strip()) == (2, f"config error: link.key_file: {fifo}: not a regular file")


def test_a_bad_line_costs_only_itself(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``quadd odom`` and ``quadd map build`` skip a garbled line of a log, say so in one
    warning line, and do the work on the other scans."""
    log = _intel(tmp_path, n=6)
    lines = log.read_text().splitlines(keepends=True)
    log.write_text("".join([*lines[:3], "FLASER 180 1.0 2.0\n", *lines[3:]]))
    rc, err = _run(["odom", str(log), "--out", str(tmp_path / "t.tum")], capsys)
    assert rc == 0
    assert err.strip() == (f"quadd odom: warning: {log}: skipped 1 bad line (the first: "
                           f"{log}:4: bad FLASER line: FLASER with 180 beams needs 189 or 191 "
                           "tokens, got 4)")
    assert len((tmp_path / "t.tum").read_text().splitlines()) == 6
    rc, err = _run(["map", "build", str(log), "--out", str(tmp_path / "m.yaml")], capsys)
    assert rc == 0 and err.strip().startswith(f"quadd map build: warning: {log}: skipped 1")
