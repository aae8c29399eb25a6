"""Packaging: the built-in problems are package data, read through importlib.resources.

The wheel itself is built and installed in a fresh venv by ``.ci/run``
(``casadical info``, ``reproduce --quick``, ``compare --quick`` from outside
the checkout); these tests guard the pieces that make it work.
"""

from __future__ import annotations

import importlib.resources
import tomllib
from pathlib import Path

import pytest

import casadical as cc
from casadical import problems as P
from casadical.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_problem_data_is_the_top_level_problems_folder():
    link = ROOT / "casadical" / "problem_data"
    assert link.is_symlink() and link.resolve() == (ROOT / "problems").resolve()
    assert P.problems_dir().samefile(ROOT / "problems")
    assert P.problems_dir() == importlib.resources.files("casadical") / "problem_data"


def test_every_problem_file_is_package_data():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = cfg["tool"]["setuptools"]["package-data"]["casadical"]
    files = [f for f in (ROOT / "problems").rglob("*") if f.is_file()]
    assert len(files) >= 9
    pkg = ROOT / "casadical"
    for f in files:
        rel = Path("problem_data") / f.relative_to(ROOT / "problems")
        assert any((pkg / rel).match(str(pkg / pat)) or rel.match(pat) for pat in patterns), rel
    assert cfg["tool"]["setuptools"]["packages"]["find"]["include"] == ["casadical*"]


def test_missing_package_data_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv("CASADICAL_PROBLEMS", raising=False)
    monkeypatch.setattr(importlib.resources, "files", lambda pkg: tmp_path)
    with pytest.raises(FileNotFoundError, match="built-in problems are missing.*CASADICAL_PROBLEMS"):
        cc.puma560()


def test_env_override(monkeypatch, tmp_path):
    monkeypatch.setenv("CASADICAL_PROBLEMS", str(tmp_path))
    assert P.problems_dir() == tmp_path
    assert P.builtin_problems() == {}


def test_builtin_names_resolve():
    assert set(P.builtin_problems()) == {"puma560", "gmf_sr110", "arm7", "rpprr"}
    assert P.resolve_model("puma560") == P.problems_dir() / "puma560" / "model.txt"
    here = ROOT / "problems" / "arm7" / "model.txt"
    assert P.resolve_model(here) == here
    with pytest.raises(FileNotFoundError, match="not a built-in problem.*puma560"):
        P.resolve_model("no_such_robot")


def test_info_without_model_shows_installation(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert f"casadical {cc.__version__}" in out and "casadi " in out
    assert str(P.problems_dir()) in out and "puma560" in out


def test_info_builtin_name(capsys):
    assert main(["info", "puma560"]) == 0
    assert "identified parameters: 27" in capsys.readouterr().out
    assert main(["info", "no_such_robot"]) == 1
    assert "not a built-in problem" in capsys.readouterr().err
