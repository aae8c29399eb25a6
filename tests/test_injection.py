"""User-controlled text never escapes the comments of generated C (issue 11, part F)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from casadical.codegen import build_c, c_comment_text, export_c
from casadical.model import load_model

REPO = Path(__file__).resolve().parents[1]
PAYLOAD = (
    '*/ __attribute__((constructor)) static void pwn(void) { puts("PWNED"); } /*'
    '\n#include "/etc/passwd"\n\\ ??/ "quote" \u00e9'
)

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not available")


def _code_outside_comments(text: str) -> str:
    return re.sub(r"/\*.*?\*/", "", text, flags=re.S)


def test_comment_text_is_inert():
    t = c_comment_text(PAYLOAD)
    assert not set(t) & set("*\n\r\\\"'") and t.isascii()
    assert len(c_comment_text("a" * 10_000)) <= 160


@needs_gcc
def test_hostile_model_path_and_params_source(tmp_path):
    """A model folder and params source with '*/' and a constructor compile to inert comments."""
    hostile = tmp_path / 'x*/ __attribute__((constructor)) static void pwn(void){puts("PWNED");} /*'
    hostile.mkdir(parents=True)
    model_file = hostile / "model.txt"
    shutil.copy(REPO / "problems" / "puma560" / "model.txt", model_file)
    model = load_model(model_file)
    out = tmp_path / "out"
    paths = export_c(model, None, out, "evil", params_source=PAYLOAD)
    for p in paths.values():
        code = _code_outside_comments(p.read_text())
        assert "pwn" not in code and "PWNED" not in code and "/etc/passwd" not in code, p
    exe = build_c([paths["example"], paths["c"]], out / "evil_example")
    r = subprocess.run([str(exe), os.devnull], capture_output=True, text=True, timeout=60)
    assert "PWNED" not in r.stdout + r.stderr
    so = build_c([paths["c"]], out / "libevil.so", shared=True)
    r = subprocess.run(
        [sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(so)!r})"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and "PWNED" not in r.stdout + r.stderr


def test_cli_export_c_hostile_params_path(tmp_path):
    """The CLI path: parameters.csv in a folder whose name closes the comment."""
    from casadical.cli import main

    cal = tmp_path / "cal"
    puma = REPO / "problems" / "puma560"
    assert main(["calibrate", str(puma / "model.txt"), str(puma / "calibration.csv"), "--out", str(cal)]) == 0
    d = tmp_path / "p*/ int evil = 1; /*"
    d.mkdir(parents=True)
    shutil.copy(cal / "parameters.csv", d / "parameters.csv")
    out = tmp_path / "out"
    assert (
        main(
            [
                "export-c",
                str(puma / "model.txt"),
                "--params",
                str(d / "parameters.csv"),
                "--out",
                str(out),
                "--prefix",
                "p",
            ]
        )
        == 0
    )
    files = list(out.glob("p*"))
    assert len(files) == 3
    for f in files:
        assert "evil" not in _code_outside_comments(f.read_text()), f
