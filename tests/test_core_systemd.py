"""The systemd unit: hardening exposure, and the README's commands as CI runs them."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.conftest import REPO


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not found")
def test_unit_exposure_at_most_2():
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes",
                        str(REPO / "systemd" / "quadd.service")],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for quadd\.service: ([0-9.]+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.0


def test_unit_is_notify_with_watchdog_and_unprivileged_user():
    text = (REPO / "systemd" / "quadd.service").read_text()
    for line in ("Type=notify", "Restart=on-failure", "User=quadd", "NoNewPrivileges=yes"):
        assert line in text
    assert re.search(r"^WatchdogSec=\d", text, re.M)
    assert "run --config /etc/quadd/quadd.toml" in text


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    block = re.search(r"<!-- test-command -->\n```\n(.+?)\n```\n<!-- /test-command -->", readme,
                      re.S)
    assert block, "README lacks the marked test command"
    assert "pytest" in block.group(1)
    assert "test-command" in (REPO / ".ci" / "run").read_text()
