"""The shell path stays light: ``casadical --version`` and ``--help`` import no numerical library, and a
command imports only its own module (cli.COMMANDS), checked by what gets imported, not by timing."""

from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from casadical.cli import COMMANDS, build_parser, command_in

HEAVY = ("numpy", "pandas", "casadi", "scipy", "matplotlib", "pyarrow", "cvxpy")


def _imported_after(argv: list[str]) -> set[str]:
    code = (
        "import sys, contextlib, io\n"
        "from casadical.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    try:\n        main({argv!r})\n    except SystemExit:\n        pass\n"
        "print(' '.join(sorted(m.split('.')[0] for m in sys.modules)))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.split())


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["calibrate", "--version"]])
def test_version_and_help_import_no_numerical_library(argv):
    loaded = _imported_after(argv) & set(HEAVY)
    if argv[0] == "calibrate":  # a command loads its own module (and what it needs), never the others'
        assert "cvxpy" not in loaded
    else:
        assert not loaded, f"casadical {' '.join(argv)} imported {sorted(loaded)}"


def test_command_table_matches_what_the_modules_register():
    sub = build_parser()._defaults["_subparsers"]
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert list(sub.choices) == list(COMMANDS)
    for name, (module, text) in COMMANDS.items():
        assert helps[name] == text, name
        assert sub.choices[name].get_default("func").__module__ == module, name


def test_light_parser_lists_every_command_and_runs_only_the_named_one():
    ap = build_parser("fk", full=False)
    sub = ap._defaults["_subparsers"]
    assert list(sub.choices) == list(COMMANDS)
    assert sub.choices["fk"].get_default("func") is not None
    assert sub.choices["calibrate"].get_default("func") is None  # listed only
    assert "calibrate" in ap.format_help()


@pytest.mark.parametrize(
    "argv,command",
    [
        (["calibrate", "m.txt", "d.csv"], "calibrate"),
        (["-q", "--config", "info", "fk", "m"], "fk"),  # --config's value is not the command
        (["--json", "info"], "info"),
        (["--version"], None),
        (["nosuch"], None),
        (["--", "info"], None),
    ],
)
def test_command_in_argv(argv, command):
    assert command_in(argv) == command


def test_unknown_command_is_a_usage_error(capsys):
    from casadical.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["nosuch"])
    assert exc.value.code == 2
    assert "invalid choice: 'nosuch'" in capsys.readouterr().err
    assert isinstance(build_parser(), argparse.ArgumentParser)
