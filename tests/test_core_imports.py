"""Imports flow one way (STYLE principle 2): a walk over every module's imports."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "quadd"

#: area → areas it must never import. The base (msg, topics, bus, clock, config, component,
#: gridmap, logsetup) may be imported by everyone and imports none of these areas.
FORBIDDEN: dict[str, set[str]] = {
    "msg": {"drivers", "estimation", "control", "link", "sim", "daemon", "app", "cli", "bus"},
    "bus": {"drivers", "estimation", "control", "link", "sim", "daemon", "app", "cli"},
    "config": {"drivers", "estimation", "control", "link", "sim", "daemon", "app", "cli"},
    "drivers": {"estimation", "control", "link", "sim", "daemon", "app", "cli"},
    "estimation": {"drivers", "control", "link", "sim", "daemon", "app", "cli"},
    "control": {"drivers", "estimation", "link", "sim", "daemon", "app", "cli"},
    "link": {"drivers", "estimation", "control", "sim", "daemon", "app", "cli"},
    # offline dataset tools may use estimation helpers (SE(2) algebra); never the reverse
    "datasets": {"drivers", "control", "link", "sim", "daemon", "app", "cli"},
    "sim": {"cli"},
    "ground": {"drivers", "control", "sim", "daemon", "app", "cli"},
}


def _area(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "quadd" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent).with_suffix("")
        yield ".".join(rel.parts), path


@pytest.mark.parametrize(("module", "path"), list(_modules()), ids=lambda v: str(v))
def test_imports_flow_one_way(module, path):
    area = _area(module)
    forbidden = FORBIDDEN.get(area or "", set())
    bad = sorted(m for m in _imports(path) if _area(m) in forbidden)
    assert not bad, f"{module} ({area}) must not import {bad}"


def test_the_walker_catches_a_wrong_import(tmp_path):
    f = tmp_path / "bad.py"
    f.write_text("from quadd.drivers.transport import Backoff\nimport quadd.control.mixer\n")
    assert {_area(m) for m in _imports(f)} == {"drivers", "control"}
