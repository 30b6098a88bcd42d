"""The command line's lazy subcommand table: complete, truthful, and light where it must be."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import subprocess
import sys

import pytest

import quadd.cli
from quadd.cli import COMMANDS, build_parser, main

#: Modules no light command may import: the numerical stack, logging, the event loop, msgpack.
HEAVY = ("numpy", "scipy", "structlog", "msgpack", "asyncio", "serial")


def _subcommand_modules() -> set[str]:
    return {f"quadd.cli.{m.name}" for m in pkgutil.iter_modules(quadd.cli.__path__)
            if not m.name.startswith("_")}


def test_the_table_lists_every_subcommand_module():
    listed = {c.module for c in COMMANDS.values()}
    missing = _subcommand_modules() - listed
    assert not missing, f"add these to quadd.cli.COMMANDS: {sorted(missing)}"
    assert listed <= _subcommand_modules(), "the table names a module that does not exist"


@pytest.mark.parametrize("name", list(COMMANDS))
def test_each_module_registers_its_name_with_the_tables_help(name):
    parser = argparse.ArgumentParser(prog="quadd")
    sub = parser.add_subparsers(dest="command")
    importlib.import_module(COMMANDS[name].module).register(sub)
    assert list(sub.choices) == [name]
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert helps == {name: COMMANDS[name].help}


def test_help_lists_the_table_in_order(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert main([]) == 0  # no command: the same help
    assert capsys.readouterr().out == out
    positions = [out.index(f"    {name} ") for name in COMMANDS]
    assert positions == sorted(positions)
    for cmd in COMMANDS.values():
        assert cmd.help.split()[0] in out


def test_the_second_pass_parses_the_chosen_subcommand():
    args = build_parser("config").parse_args(["--log-level", "debug", "config", "check", "-q"])
    assert (args.command, args.config_command, args.quiet, args.log_level) == \
        ("config", "check", True, "debug")


def test_unknown_command_and_option_are_usage_errors(capsys):
    for argv in (["no-such-command"], ["--no-such-option"], ["config", "check", "--nope"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2, argv
    assert "invalid choice" in capsys.readouterr().err


def _imported_by(argv: list[str]) -> set[str]:
    """The modules a fresh interpreter has loaded after ``quadd ARGV``."""
    code = ("import sys, json\nfrom quadd.cli import main\ntry:\n    main(sys.argv[1:])\n"
            "except SystemExit:\n    pass\nsys.__stderr__.write(json.dumps(sorted(sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                          timeout=60, check=True)
    return set(json.loads(proc.stderr.splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["config", "check", "-q"]])
def test_light_commands_import_only_what_they_need(argv):
    mods = _imported_by(argv)
    heavy = sorted(m for m in mods if m.split(".")[0] in HEAVY)
    assert not heavy, f"quadd {' '.join(argv)} imported {heavy}"
    chosen = {"quadd.cli.config_cmd"} if argv[0] == "config" else set()
    assert {m for m in mods if m in _subcommand_modules()} == chosen
    areas = {m.split(".")[1] for m in mods if m.startswith("quadd.")}
    assert areas <= {"cli", "config"}, areas
